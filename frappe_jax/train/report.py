"""Reports of a run: ground truth, the baselines B1-B3, metric tables of stitched predictions,
comparisons of trained variables with the baselines, and ``evaluate_workdir`` (``frappe-jax
eval``) with its figures."""

import json
import math
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _files, body, mat, metrics

from .checkpoints import restore_variables
from .config import stored_config
from .run import Run, build_run
from .stitch import SequencePredictions, sequence_rows


def targets(dataset, seq_ids) -> dict:
  """Ground truth of ``seq_ids`` for ``metrics.evaluate``: ``target``, ``contact``, ``pressure``."""
  betas = dataset.array("betas")
  target, contact, pressure = [], [], []
  for i in seq_ids:
    rows = sequence_rows(dataset, i)
    target.append(
      {
        "betas": np.asarray(betas[i]),
        "theta": np.asarray(dataset.array("theta")[rows]),
        "transl": np.asarray(dataset.array("transl")[rows]),
      }
    )
    contact.append(np.asarray(dataset.array("contact")[rows]))
    pressure.append(np.asarray(dataset.array("pressure")[rows]))
  return {"target": target, "contact": contact, "pressure": pressure}


def baseline_predictions(dataset, body_model, seq_ids, kind: str) -> SequencePredictions:
  """The trivial baselines (docs/design.md#baselines) on ``seq_ids``.

  ``"B1"``: the training-set mean pose (root included, ``mean_pose.npz``) with the pelvis at the
  mat centre and the training set's mean pelvis height; ``"B3"``: B1 with the pelvis xy at each
  frame's centre of pressure (the mat centre on an empty frame). B2, the untrained model, is
  ``predict_split`` with the initial variables.
  """
  if kind not in ("B1", "B3"):
    raise ValueError(f"kind must be 'B1' or 'B3' (B2 is the untrained model), got {kind!r}")
  mean = dataset.mean_pose()
  rot = np.asarray(body.rot6d_to_matrix(jnp.asarray(mean["pose6d"])), np.float32)
  train_rows = np.concatenate(
    [np.arange(dataset.num_frames)[sequence_rows(dataset, i)] for i in dataset.split("train")]
  )
  height = float(np.mean(dataset.array("joints")[train_rows, 0, 2]))
  center = np.array(dataset.geometry.center, np.float32)
  rotmat, transl = [], []
  for i in seq_ids:
    rows = sequence_rows(dataset, i)
    n = rows.stop - rows.start
    j0 = np.asarray(body.rest_joints(body_model, jnp.asarray(dataset.array("betas")[i]))[0])
    pelvis = np.broadcast_to(np.array([*center, height], np.float32), (n, 3)).copy()
    if kind == "B3":
      cop, valid = mat.center_of_pressure(
        jnp.asarray(dataset.array("pressure")[rows]), dataset.geometry, return_valid=True
      )
      pelvis[:, :2] = np.where(np.asarray(valid)[:, None], np.asarray(cop), center)
    rotmat.append(np.broadcast_to(rot, (n, 24, 3, 3)))
    transl.append((pelvis - j0).astype(np.float32))
  return SequencePredictions(seq_ids=tuple(seq_ids), rotmat=rotmat, transl=transl)


def report_of(
  predictions: SequencePredictions,
  dataset,
  body_model,
  *,
  label: str,
  tables=tuple(metrics.TABLES),
  truth=None,
  notes=(),
) -> metrics.EvalReport:
  """``metrics.evaluate`` of stitched predictions against the dataset's ground truth.

  Shape is not estimated (docs/design.md#regressor): predictions use the subjects' betas.
  """
  truth = targets(dataset, predictions.seq_ids) if truth is None else truth
  pred = [
    {"betas": t["betas"], "pose": r, "transl": x}
    for t, r, x in zip(truth["target"], predictions.rotmat, predictions.transl)
  ]
  tables = tuple(t for t in tables if t != "humanoid")  # needs robot data we do not have
  return metrics.evaluate(
    body_model,
    pred,
    truth["target"],
    contact=truth["contact"],
    pressure=truth["pressure"],
    geometry=dataset.geometry,
    tables=tables,
    synthetic=dataset.synthetic,
    label=label,
    notes=notes,
  )


def flat_metrics(report: metrics.EvalReport, prefix: str = "val/") -> dict:
  """``{"val/mpjpe": mm, ...}`` from a report (each metric once; None where undefined)."""
  out = {}
  for name, cols in report.tables.items():
    for col, key in report.columns[name]:
      res = cols[col]
      value = None if res is None or res.count == 0 or math.isnan(res.mean) else res.mean
      out.setdefault(prefix + key, value)
  return out


def compare(
  run: Run,
  models: Mapping[str, dict],
  *,
  split="val",
  baselines=("B1", "B2", "B3"),
  tables=tuple(metrics.TABLES),
) -> tuple[dict, dict]:
  """Evaluate named variable sets of ``run``'s model (and the baselines) on ``split``.

  Args:
    run: from ``build_run``.
    models: ``{row label: variables}``.
    baselines: which of B1, B2 (``run.untrained``: the untrained model, same seed) and B3 to add.

  Returns:
    ``({label: EvalReport}, {label: SequencePredictions})``, in row order (models first).
  """
  unknown = set(baselines) - {"B1", "B2", "B3"}
  if unknown:
    raise ValueError(f"baselines must be among B1, B2, B3, got {sorted(unknown)}")
  truth = targets(run.dataset, run.dataset.split(split))
  preds = {label: run.predict(v, split) for label, v in models.items()}
  if "B2" in baselines:
    preds[BASELINE_LABELS["B2"]] = run.predict(run.untrained, split)
  reports = {
    label: report_of(p, run.dataset, run.body_model, label=label, tables=tables, truth=truth)
    for label, p in preds.items()
  }
  fixed = [b for b in ("B1", "B3") if b in baselines]
  more, more_preds = baseline_reports(
    run.dataset, run.body_model, fixed, split=split, tables=tables, truth=truth
  )
  reports, preds = {**reports, **more}, {**preds, **more_preds}
  order = [*models, *(BASELINE_LABELS[b] for b in ("B1", "B2", "B3") if b in baselines)]
  return {k: reports[k] for k in order}, {k: preds[k] for k in order}


BASELINE_LABELS = {"B1": "B1 mean pose", "B2": "B2 untrained", "B3": "B3 mean pose at CoP"}


def baseline_reports(
  dataset,
  body_model,
  baselines=("B1", "B3"),
  *,
  split="val",
  tables=tuple(metrics.TABLES),
  truth=None,
) -> tuple[dict, dict]:
  """The model-free baselines (B1, B3) on ``split``: ``({label: EvalReport}, {label: preds})``."""
  seq_ids = dataset.split(split)
  truth = targets(dataset, seq_ids) if truth is None else truth
  preds = {
    BASELINE_LABELS[b]: baseline_predictions(dataset, body_model, seq_ids, b) for b in baselines
  }
  reports = {
    label: report_of(p, dataset, body_model, label=label, tables=tables, truth=truth)
    for label, p in preds.items()
  }
  return reports, preds


def evaluate_workdir(
  workdir, *, data=None, checkpoint="best", out=print, figures=True, sequences=None
) -> dict:
  """``frappe-jax eval``: restore a run, evaluate it and the baselines, write ``<workdir>/eval``.

  Args:
    workdir: a trained run's directory.
    data: a prepared dataset to evaluate on (default: the one it was trained on).
    checkpoint: ``"best"``, ``"latest"`` or a step number.
    out: where the tables and paths are printed.
    figures: write ``training.png`` and, per validation sequence, the PNGs of
      ``viz.save_eval_figures``.
    sequences: the validation sequences to draw, by name (``"S06/synth/walk"``); None: all.

  Returns:
    ``{"step", "checkpoint", "reports": {label: dict}, "markdown", "figures": [paths]}``.

  Raises:
    OutsideFolderError: (a ``ValueError``, ``_files.check_inside``) ``<workdir>/eval``, or a file
      in it, is a symlink leading out of ``workdir``: checked before the run is restored, so
      nothing is evaluated or written then.
  """
  workdir = os.path.abspath(workdir)
  eval_dir = os.path.join(workdir, "eval")
  # A link planted there would have eval overwrite files elsewhere; refused before the slow part.
  for name in ("report.json", "report.md"):
    _files.check_inside(os.path.join(eval_dir, name), workdir)
  config = stored_config(workdir)
  run = build_run(config, workdir, data=data, out=out)
  variables, step = restore_variables(run, checkpoint, out=out)
  label = f"{config.model.kind} ({config.model.size}, step {step})"
  reports, preds = compare(run, {label: variables})
  markdown = metrics.markdown_tables(list(reports.values()))
  out(markdown)
  _files.makedirs(eval_dir, inside=workdir)
  result = {
    "step": step,
    "checkpoint": checkpoint,
    "reports": {k: r.as_dict() for k, r in reports.items()},
  }
  if jax.process_index() == 0:
    _files.atomic_write_bytes(
      os.path.join(eval_dir, "report.json"), json.dumps(result, indent=2).encode(), inside=workdir
    )
    _files.atomic_write_bytes(
      os.path.join(eval_dir, "report.md"), markdown.encode(), inside=workdir
    )
  result["markdown"] = markdown
  result["figures"] = (
    _figures(
      run, preds[label], eval_dir, os.path.join(workdir, "log.jsonl"), label, sequences, workdir
    )
    if figures and jax.process_index() == 0
    else []
  )
  for path in result["figures"]:
    out(f"wrote {path}")
  return result


@jax.jit
def _joints(model, rotmat, transl, *, betas):
  return body.joints_only(model, betas, rotmat, transl)


def sequence_arrays(run: Run, predictions: SequencePredictions, index: int) -> dict:
  """What the figures of one predicted sequence need, as NumPy arrays.

  Args:
    run: the run (``build_run``) whose dataset the predictions are of.
    predictions: ``run.predict(...)``'s output.
    index: the position in ``predictions.seq_ids``.

  Returns:
    ``{"name", "pred_joints" (T, 24, 3), "gt_joints" (T, 24, 3), "pressure" (T, H, W),
    "contact" (T, 10)}``: world joints in metres, raw readings, ground-truth contact labels.
  """
  seq = predictions.seq_ids[index]
  rows = sequence_rows(run.dataset, seq)
  pred_joints = body.map_frames(
    _joints,
    run.body_model,
    predictions.rotmat[index],
    predictions.transl[index],
    betas=jnp.asarray(run.dataset.array("betas")[seq]),
  )
  return {
    "name": run.dataset.sequences[seq].name,
    "pred_joints": np.asarray(pred_joints),
    "gt_joints": np.asarray(run.dataset.array("joints")[rows]),
    "pressure": np.asarray(run.dataset.array("pressure")[rows]),
    "contact": np.asarray(run.dataset.array("contact")[rows]),
  }


def _figures(
  run: Run, preds: SequencePredictions, eval_dir, log_path, label, sequences, inside=None
):
  """``training.png`` and the figures of every (or each named) validation sequence, in
  ``eval_dir`` (kept inside the folder ``inside``, when given)."""
  from frappe_jax import viz

  names = [run.dataset.sequences[s].name for s in preds.seq_ids]
  chosen = names if sequences is None else list(sequences)
  unknown = sorted(set(chosen) - set(names))
  if unknown:
    raise ValueError(f"no validation sequence {unknown}; they are: {', '.join(names)}")
  paths = []
  if os.path.isfile(log_path):
    curves = viz.plot_training_curves(
      log_path, names=metrics.NAMES, units=metrics.UNITS, title=f"{label}: training"
    )
    paths.append(viz.save_png(curves, os.path.join(eval_dir, "training.png"), inside=inside))
  for i, name in enumerate(names):
    if name not in chosen:
      continue
    arrays = sequence_arrays(run, preds, i)
    paths += viz.save_eval_figures(
      eval_dir,
      pressure=arrays["pressure"],
      geometry=run.dataset.geometry,
      pred_joints=arrays["pred_joints"],
      gt_joints=arrays["gt_joints"],
      contact=arrays["contact"],
      parents=run.body_model.parents,
      name=name,
      label=label,
      inside=inside,
    )
  return paths
