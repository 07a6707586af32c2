"""The humanoid table (paper Table 6) from simulated tracks, and ``frappe-jax humanoid``.

Per sequence the humanoid tracks the motion of a row (a method's prediction, the ground truth or a
baseline); the columns, as ``metrics.TABLES["humanoid"]`` names them:

* MPJPE-H: ``metrics.mpjpe`` of the tracked human motion against the ground truth (all frames;
  world frame after pelvis translation, 24 joints).
* MPJPE-R: ``metrics.mpjpe`` of the simulated humanoid's joints against the motion it tracked
  (frames before the fall). The humanoid has the body's own proportions, so no scale
  normalisation is needed.
* Fréchet: ``metrics.frechet`` between the simulated and the tracked pelvis paths (3-D, frames
  before the fall), mm; one entry per sequence.
* Complete: ``metrics.completeness`` per frame (100 before the fall, 0 after): the pooled number
  is the percentage of all frames executed before a fall.
* E_com / E_cop: ``metrics.com_support_error`` / ``cop_support_error`` of the centre of mass's
  ground projection and of the contact-force centre of pressure against the support polygon of
  the simulated contacts (frames before the fall with a contact). The default ``support_mode`` is
  ``"centroid"`` (distance to the polygon's centroid): a contact-force CoP always lies inside the
  hull of its contact points, so ``"outside"`` makes E_cop identically 0, and the paper's E_cop
  exceeding E_com in every row fits the centroid reading only.
"""

import dataclasses
import json
import os
import time
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from frappe_jax import _files, body, mat, metrics
from frappe_jax.data.synthetic import physics

from .model import build_humanoid
from .tracking import Track, motion_arrays, track


@dataclasses.dataclass(frozen=True)
class HumanoidReport:
  """The humanoid table of one row (a method) and what it was computed from.

  Attributes:
    pooled: the ``metrics.EvalReport`` with the ``"humanoid"`` table (entries pooled over
      sequences; ``metrics.markdown_tables`` prints it).
    sequences: one ``EvalReport`` per sequence (label ``"<row> / <name>"``).
    tracks: the ``Track`` of each sequence.
    seconds: wall time (simulation and metrics).
  """

  pooled: metrics.EvalReport
  sequences: tuple
  tracks: tuple
  seconds: float


def _padded(x, length):
  return metrics.pad_frames(jnp.asarray(x, jnp.float32), length)


def _sequence_metrics(acc, tr: Track, human, truth, mode):
  """Add one sequence's entries to ``acc`` (a ``metrics.MetricAccumulator``)."""
  n = human.shape[0]
  length = metrics.bucket_length(n)
  mask = np.asarray(_padded(np.zeros(n), length)[1])
  valid = np.zeros(length, bool)
  valid[:n] = tr.valid
  human_b = _padded(human, length)[0]
  acc.add("mpjpe", *metrics.mpjpe(human_b, _padded(truth, length)[0], mask, return_valid=True))
  sim_b = _padded(np.nan_to_num(tr.joints), length)[0]
  acc.add("mpjpe_r", *metrics.mpjpe(sim_b, human_b, valid, return_valid=True))
  # Padded to the bucket length with the valid length passed: one compile per bucket.
  sim_pelvis = np.where(valid[:, None], np.asarray(sim_b[:, 0]), 0.0)
  d = metrics.frechet(sim_pelvis, human_b[:, 0], p_len=tr.completed, q_len=tr.completed)
  acc.add("frechet", np.atleast_1d(np.asarray(d) * 1000.0))  # NaN (invalid) if it fell at once
  acc.add("completeness", *metrics.completeness(tr.valid, return_valid=True))
  pts = _padded(tr.support_points, length)[0]
  ok = _padded(tr.support_valid, length)[0].astype(bool)
  for key, xy, fn in (
    ("e_com", tr.com[:, :2], metrics.com_support_error),
    ("e_cop", tr.cop, metrics.cop_support_error),
  ):
    xy = _padded(np.nan_to_num(xy), length)[0]
    values, ok_frames = fn(xy, pts, ok, valid, mode=mode, return_valid=True)
    acc.add(key, values, ok_frames)


def _eval_report(acc, label, synthetic, notes):
  return metrics.EvalReport(
    tables={"humanoid": {col: acc.result(key) for col, key in metrics.TABLES["humanoid"][1]}},
    units=dict(metrics.UNITS),
    columns={"humanoid": metrics.TABLES["humanoid"][1]},
    synthetic=synthetic,
    label=label,
    notes=tuple(notes),
  )


def report(
  motions: Sequence[Mapping],
  truth: Sequence[Mapping],
  *,
  model: body.BodyModel | None = None,
  masses=None,
  names=None,
  label: str = "ours",
  synthetic: bool = False,
  support_mode: str = "centroid",
  notes: Sequence[str] = (),
  **track_options,
) -> HumanoidReport:
  """Track each motion with the humanoid and build the humanoid table.

  Args:
    motions: per sequence, the motion the humanoid tracks: a mapping with ``betas (L,)``,
      ``pose`` (or ``theta``/``rotmat``) and ``transl (T, 3)`` (``track``'s layout).
    truth: per sequence, the ground-truth motion (same layout and lengths) for MPJPE-H.
    model: the body model (default: the built-in one).
    masses: optional per-sequence body masses, kg (default: mesh volume times body density).
    names: optional per-sequence names (labels of the per-sequence reports).
    label: the row label.
    synthetic: label the table SYNTHETIC.
    support_mode: ``"centroid"`` (default, see the module docstring) or ``"outside"``.
    notes: remarks printed under the table.
    **track_options: passed to ``track`` (fall criterion, contact threshold, ...).

  Returns:
    ``HumanoidReport``.

  Raises:
    ValueError: naming the sequence and argument, for mismatched or malformed inputs.
  """
  t0 = time.perf_counter()
  model = body.builtin_body_model() if model is None else model
  motions, truth = list(motions), list(truth)
  if not motions:
    raise ValueError("motions holds no sequence")
  if len(truth) != len(motions):
    raise ValueError(f"truth must hold one sequence per motion ({len(motions)}), got {len(truth)}")
  masses = [None] * len(motions) if masses is None else list(masses)
  names = [str(i) for i in range(len(motions))] if names is None else [str(n) for n in names]
  if len(masses) != len(motions) or len(names) != len(motions):
    raise ValueError(f"masses and names must hold one entry per sequence ({len(motions)})")
  if support_mode not in ("centroid", "outside"):
    raise ValueError(f"support_mode must be 'centroid' or 'outside', got {support_mode!r}")
  pooled = metrics.MetricAccumulator()
  per_seq, tracks = [], []
  for i, (motion, gt) in enumerate(zip(motions, truth)):
    where = f"motions[{i}]"
    if not isinstance(motion, Mapping) or "betas" not in motion:
      raise ValueError(f"{where} must be a mapping with 'betas', 'pose' and 'transl'")
    betas = np.asarray(motion["betas"], np.float32)
    rot, transl = motion_arrays(motion, where)
    gt_rot, gt_transl = motion_arrays(gt, f"truth[{i}]")
    if gt_rot.shape[0] != rot.shape[0]:
      raise ValueError(f"truth[{i}] has {gt_rot.shape[0]} frames, {where} {rot.shape[0]}")
    gt_betas = np.asarray(gt.get("betas", betas), np.float32)
    truth_joints = np.asarray(
      body.joints_only(model, jnp.asarray(gt_betas), jnp.asarray(gt_rot, jnp.float32), gt_transl),
      np.float64,
    )
    hum = build_humanoid(model, betas, mass=masses[i])
    tr = track({"rotmat": rot, "transl": transl}, betas, model=model, humanoid=hum, **track_options)
    acc = metrics.MetricAccumulator()
    for target in (acc, pooled):
      _sequence_metrics(target, tr, tr.reference, truth_joints, support_mode)
    per_seq.append(_eval_report(acc, f"{label} / {names[i]}", synthetic, ()))
    tracks.append(tr)
  return HumanoidReport(
    pooled=_eval_report(pooled, label, synthetic, notes),
    sequences=tuple(per_seq),
    tracks=tuple(tracks),
    seconds=time.perf_counter() - t0,
  )


def zmp_outside_support(
  motion, betas, pressure, geometry, *, model=None, threshold: float = 1.0, fps: float = 30.0
) -> np.ndarray:
  """How far the motion's zero moment point lies outside the support polygon of its pressure, m.

  A rigid-contact humanoid can only produce a centre of pressure inside its support polygon, so
  frames where the ZMP of the tracked motion (``x_com - z_com x_com'' / (g + z_com'')``, the CoM
  from ``body.center_of_mass``) lies outside the polygon of the loaded mat cells demand forces the
  floor cannot give: the motion is not dynamically feasible there, and open-loop tracking of it
  tips the humanoid over.

  Args:
    motion: mapping with ``pose`` (or ``theta``/``rotmat``) and ``transl`` (``track``'s layout).
    betas: ``(L,)`` shape coefficients.
    pressure: ``(T, H, W)`` mat readings of the same frames.
    geometry: the mat's ``MatGeometry`` or preset name.
    model: the body model (default: the built-in one).
    threshold: minimum reading of a support cell (raw units).
    fps: frame rate.

  Returns:
    ``(T,)`` distances, 0 inside the polygon, NaN on frames without a loaded cell.
  """
  model = body.builtin_body_model() if model is None else model
  rot, transl = motion_arrays(motion)
  pressure = np.asarray(pressure)
  if pressure.shape[0] != rot.shape[0]:
    raise ValueError(f"pressure has {pressure.shape[0]} frames, motion {rot.shape[0]}")
  com = body.center_of_mass(
    model,
    jnp.asarray(betas, jnp.float32),
    jnp.asarray(rot, jnp.float32),
    jnp.asarray(transl, jnp.float32),
  )
  _, zmp = physics.ground_reaction(np.asarray(com, np.float64), 1.0, 1.0 / fps)
  pts, valid = mat.support_polygon(jnp.asarray(pressure), geometry, threshold)
  return np.asarray(mat.point_polygon_distance(jnp.asarray(zmp, jnp.float32), pts, valid))


def _refuse_non_finite(preds, names, where) -> None:
  """Refuse predictions with NaN or inf frames before anything is tracked: the humanoid would
  fail on them only after minutes of simulating the other rows, naming no sequence.

  Raises:
    ValueError: naming ``where``, the sequences (up to 5) and how many of their frames.
  """
  bad = []
  for name, rotmat, transl in zip(names, preds.rotmat, preds.transl):
    frames = ~(
      np.isfinite(rotmat).reshape(len(rotmat), -1).all(axis=1) & np.isfinite(transl).all(axis=1)
    )
    if frames.any():
      bad.append(f"{name} ({int(frames.sum())} of {len(frames)} frames)")
  if bad:
    raise ValueError(
      f"{where} predicts NaN or inf for {len(bad)} of {len(names)} validation sequences: "
      f"{', '.join(bad[:5])}{', ...' if len(bad) > 5 else ''}; nothing was tracked (a diverged "
      "checkpoint? choose another with --checkpoint)"
    )


def humanoid_workdir(workdir, *, data=None, checkpoint="best", out=print, **report_options) -> dict:
  """``frappe-jax humanoid``: the humanoid table of a trained run, the ground truth and B1.

  Restores the run of ``workdir`` (its stored config and checkpoint), predicts its validation
  sequences, and tracks with the humanoid: the ground truth, the run's predictions and the B1
  baseline (the training mean pose). Writes ``<workdir>/humanoid/report.json`` and ``report.md``.

  Returns:
    ``{"step", "markdown", "reports": {label: dict}, "sequences": {label: [dict]},
    "seconds": {label: s}, "ground_truth_feasibility": [{"sequence", "complete",
    "zmp_outside"}]}`` (the last: ``zmp_outside_support`` per ground-truth sequence).

  Raises:
    ValueError: the checkpoint predicts NaN or inf frames (the sequences named, nothing tracked
      or written); a symlink under ``<workdir>/humanoid`` leads out of ``workdir``.
  """
  from frappe_jax import train

  workdir = os.path.abspath(workdir)
  config = train.stored_config(workdir)
  run = train.build_run(config, workdir, data=data, out=out)
  variables, step = train.restore_variables(run, checkpoint)
  dataset = run.dataset
  seq_ids = dataset.split("val")
  targets = train.targets(dataset, seq_ids)
  truth = targets["target"]
  names = [dataset.sequences[i].name for i in seq_ids]
  masses = [float(dataset.array("mass")[i]) for i in seq_ids]
  label = f"{config.model.kind} ({config.model.size}, step {step})"
  predictions = run.predict(variables, "val")
  _refuse_non_finite(predictions, names, f"{workdir}: checkpoint step {step}")
  rows = {"ground truth": truth}
  for row, preds in (
    (label, predictions),
    ("B1 mean pose", train.baseline_predictions(dataset, run.body_model, seq_ids, "B1")),
  ):
    rows[row] = [
      {"betas": t["betas"], "rotmat": r, "transl": x}
      for t, r, x in zip(truth, preds.rotmat, preds.transl)
    ]
  reports = {}
  for row, motions in rows.items():
    reports[row] = report(
      motions,
      truth,
      model=run.body_model,
      masses=masses,
      names=names,
      label=row,
      synthetic=dataset.synthetic,
      **report_options,
    )
    out(f"[humanoid {row}: {reports[row].seconds:.1f} s]")
  markdown = metrics.markdown_tables([r.pooled for r in reports.values()])
  # Why the ground truth falls where it does: its ZMP outside the support of its own pressure.
  pressure = targets["pressure"]
  lines = [
    "",
    "Ground truth per sequence: completeness and the share of supported frames whose zero moment "
    "point lies more than 2 cm outside the support polygon of the pressure (not dynamically "
    "feasible there):",
    "",
    "| sequence | complete (%) | ZMP outside support (% of supported frames) |",
    "|---|---|---|",
  ]
  feasibility = []
  for i, (name, gt, tr) in enumerate(zip(names, truth, reports["ground truth"].tracks)):
    d = zmp_outside_support(gt, gt["betas"], pressure[i], dataset.geometry, model=run.body_model)
    outside = float(100.0 * np.mean(d[np.isfinite(d)] > 0.02)) if np.isfinite(d).any() else 0.0
    complete = 100.0 * tr.completed / len(tr.valid)
    feasibility.append({"sequence": name, "complete": complete, "zmp_outside": outside})
    lines.append(f"| {name} | {complete:.1f} | {outside:.1f} |")
  markdown += "\n".join(lines) + "\n"
  out(markdown)
  result = {
    "step": step,
    "checkpoint": checkpoint,
    "reports": {k: r.pooled.as_dict() for k, r in reports.items()},
    "sequences": {k: [s.as_dict() for s in r.sequences] for k, r in reports.items()},
    "seconds": {k: r.seconds for k, r in reports.items()},
    "ground_truth_feasibility": feasibility,
  }
  folder = os.path.join(workdir, "humanoid")
  _files.atomic_write_bytes(
    os.path.join(folder, "report.json"), json.dumps(result, indent=2).encode(), inside=workdir
  )
  _files.atomic_write_bytes(os.path.join(folder, "report.md"), markdown.encode(), inside=workdir)
  result["markdown"] = markdown
  return result
