"""Dataset evaluation: SMPL parameters in, the paper's tables out (DESIGN.md §7).

``evaluate`` derives both bodies with the body model in fixed-size frame chunks (one compiled
chunk function), computes the per-frame metrics of each sequence in one fused, jitted pass over
the sequence padded to a bucket length (powers of two, so a dataset of many lengths compiles a
handful of programs), pools the entries over sequences (``MetricAccumulator``) and assembles the
pressure-only, fusion, trajectory, ablation and humanoid tables, as dicts and as Markdown.
"""

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import body, mat

from . import _common as c
from .accumulate import MetricAccumulator
from .contact import foot_sliding, wbce
from .humanoid import com_support_error, completeness, cop_support_error, frechet
from .joints import accel_error, lower_body_mpjpe, lower_body_pa_mpjpe, mpjpe, pa_mpjpe, pve
from .trajectory import gmpjpe, gtraj, jitter, rte, wampjpe, wmpjpe

# --------------------------------------------------------------------------- padding to buckets


def bucket_length(n: int, *, minimum: int = 64) -> int:
  """The padded length for a sequence of ``n`` frames: the next power of two, at least ``minimum``.

  At most 2x padding; lengths up to 2**k share one compiled program per ``k``.
  """
  if n < 0:
    raise ValueError(f"a sequence length must be >= 0, got {n}")
  return max(int(minimum), 1 << max(int(n) - 1, 0).bit_length())


def pad_frames(x, length: int, *, axis: int = 0):
  """Zero-pad ``x`` along ``axis`` to ``length`` frames; returns ``(padded, mask (length,))``.

  Raises:
    ValueError: if ``x`` has more than ``length`` frames.
  """
  x = jnp.asarray(x)
  axis = axis % x.ndim
  n = x.shape[axis]
  if n > length:
    raise ValueError(f"cannot pad {n} frames to a length of {length}")
  width = [(0, 0)] * x.ndim
  width[axis] = (0, length - n)
  return jnp.pad(x, width), jnp.arange(length) < n


# --------------------------------------------------------------------------- fused joint metrics


def _root(joints, root, name):
  """``(..., T, J, 3) -> (..., T, 3)``: the root joint (or the mean of several)."""
  return jnp.moveaxis(c.root_point(c.components(c.points(name, joints)), root), 0, -1)


@c.jitted("root", "rte_normalize", "chunking", "segment", "fps", "joints")
def joint_metrics(
  pred,
  target,
  mask=None,
  *,
  contact=None,
  pred_feet=None,
  target_feet=None,
  root=0,
  rte_normalize=None,
  chunking="wham",
  segment=100,
  fps=c.FPS,
  joints=None,
):
  """Every joint-based metric of the tables in one traceable pass (jit it once per shape).

  Args:
    pred: ``(..., T, 24, 3)`` predicted world joints, metres.
    target: ``(..., T, 24, 3)`` ground-truth world joints.
    mask: optional ``(..., T)`` frame mask.
    contact: optional ``(..., T, 10)`` ground-truth contact labels (adds ``"wbce"``).
    pred_feet, target_feet: optional ``(..., T, P, 3)`` foot points (the model's foot vertices,
      or joints 7, 8, 10, 11) for ``"fs"``.
    root: root joint(s) of MPJPE, PA-free alignments, GTraj and RTE (0: pelvis).
    rte_normalize: ``None`` (mm) or ``"path_length"`` (WHAM %).
    chunking: W/WA-MPJPE remainder handling (``"wham"`` or ``"tram"``).
    segment: W/WA-MPJPE segment length.
    fps: frame rate of Accel and Jitter.
    joints: the joints of MPJPE, PA-MPJPE, GMPJPE, W-/WA-MPJPE and Jitter: None (all), an int
      ``n`` (the first ``n``; 22 drops SMPL's hands, as the losses do) or a tuple of indices.
      The lower-body columns keep their own joints; Accel, GTraj and RTE use every joint / the root.

  Returns:
    ``{name: (values, valid)}`` with names ``mpjpe, lower_mpjpe, pa_mpjpe, lower_pa_mpjpe,
    gtraj, gmpjpe, accel, wmpjpe, wampjpe, rte, jitter`` (+ ``wbce``, ``fs``).
  """
  kw = {"return_valid": True}
  j = {"joints": joints}
  out = {
    "mpjpe": mpjpe(pred, target, mask, root=root, **j, **kw),
    "lower_mpjpe": lower_body_mpjpe(pred, target, mask, root=root, **kw),
    "pa_mpjpe": pa_mpjpe(pred, target, mask, **j, **kw),
    "lower_pa_mpjpe": lower_body_pa_mpjpe(pred, target, mask, **kw),
    "gtraj": gtraj(pred, target, mask, root=root, **kw),
    "gmpjpe": gmpjpe(pred, target, mask, **j, **kw),
    "accel": accel_error(pred, target, mask, root=root, fps=fps, **kw),
    "wmpjpe": wmpjpe(pred, target, mask, segment=segment, chunking=chunking, **j, **kw),
    "wampjpe": wampjpe(pred, target, mask, segment=segment, chunking=chunking, **j, **kw),
    "rte": rte(
      _root(pred, root, "pred"), _root(target, root, "target"), mask, normalize=rte_normalize, **kw
    ),
    "jitter": jitter(pred, mask, fps=fps, **j, **kw),
  }
  if contact is not None:
    out["wbce"] = wbce(pred, contact, mask, **kw)
  if pred_feet is not None:
    out["fs"] = foot_sliding(pred_feet, target_feet, mask, **kw)
  return out


# --------------------------------------------------------------------------- tables

TABLES = {
  "pressure_only": (
    "Pressure only (paper Table 2)",
    (
      ("MPJPE", "mpjpe"),
      ("LMPJPE", "lower_mpjpe"),
      ("PMPJPE", "pa_mpjpe"),
      ("LPMPJPE", "lower_pa_mpjpe"),
      ("GTraj", "gtraj"),
      ("GMPJPE", "gmpjpe"),
    ),
  ),
  "fusion": (
    "Fusion: pose (paper Table 3)",
    (("MPJPE", "mpjpe"), ("PMPJPE", "pa_mpjpe"), ("PVE", "pve"), ("Accel", "accel")),
  ),
  "trajectory": (
    "Fusion: global trajectory (paper Table 4)",
    (
      ("WMPJPE", "wmpjpe"),
      ("WAMPJPE", "wampjpe"),
      ("RTE", "rte"),
      ("Jitter", "jitter"),
      ("WBCE", "wbce"),
    ),
  ),
  "ablation": (
    "Ablation (paper Table 5)",
    (
      ("GTraj", "gtraj"),
      ("GMPJPE", "gmpjpe"),
      ("Jitter", "jitter"),
      ("MPJPE", "mpjpe"),
      ("FS", "fs"),
    ),
  ),
  "humanoid": (
    "Humanoid (paper Table 6)",
    (
      ("MPJPE-H", "mpjpe"),
      ("MPJPE-R", "mpjpe_r"),
      ("Fréchet", "frechet"),
      ("Complete", "completeness"),
      ("E_com", "e_com"),
      ("E_cop", "e_cop"),
    ),
  ),
}
UNITS = {
  "mpjpe": "mm",
  "lower_mpjpe": "mm",
  "pa_mpjpe": "mm",
  "lower_pa_mpjpe": "mm",
  "gtraj": "mm",
  "gmpjpe": "mm",
  "pve": "mm",
  "accel": "m/s²",
  "wmpjpe": "mm",
  "wampjpe": "mm",
  "rte": "mm",
  "jitter": "10 m/s³",
  "wbce": "mm",
  "fs": "mm",
  "mpjpe_r": "mm",
  "frechet": "mm",
  "completeness": "%",
  "e_com": "mm",
  "e_cop": "mm",
}


@dataclasses.dataclass(frozen=True)
class EvalReport:
  """The evaluated tables.

  Attributes:
    tables: ``{table: {column: MetricResult or None}}`` (None: n/a, the inputs were not given).
    units: ``{metric key: unit}``; ``columns`` maps ``(table, column)`` to the metric key.
    columns: ``{table: ((column, metric key), ...)}``.
    synthetic: the data are synthetic (every table is labelled SYNTHETIC, DESIGN.md §2.2).
    label: the method's row label.
    notes: remarks printed under the tables (e.g. the body-model mismatch).
  """

  tables: dict
  units: dict
  columns: dict
  synthetic: bool = False
  label: str = "ours"
  notes: tuple = ()

  def as_dict(self) -> dict:
    """Plain JSON-ready dict: per table and column ``value`` (None for n/a), unit, counts."""
    out = {}
    for name, cols in self.tables.items():
      row = {}
      for col, key in self.columns[name]:
        res = cols[col]
        row[col] = {
          "value": None if res is None or math.isnan(res.mean) else res.mean,
          "unit": self.units[key],
          "count": 0 if res is None else res.count,
          "invalid": 0 if res is None else res.invalid,
        }
      out[name] = row
    return {
      "synthetic": self.synthetic,
      "label": self.label,
      "tables": out,
      "notes": list(self.notes),
    }

  def markdown(self, digits: int = 1) -> str:
    """The tables as Markdown (``markdown_tables([self], digits)``)."""
    return markdown_tables([self], digits)


def _cell(res, digits) -> str:
  if res is None:  # the inputs it needs were not given
    return "n/a"
  # NaN (0 entries): computed, but no entry is defined (e.g. no contact at all).
  text = "NaN (0 entries)" if res.count == 0 else f"{res.mean:.{digits}f}"
  return text + (f" ({res.invalid} invalid)" if res.invalid else "")


def markdown_tables(reports: Sequence[EvalReport], digits: int = 1) -> str:
  """Markdown tables with one row per report (a method or a baseline), units in the headers.

  The tables and columns are the first report's; a report that lacks a table shows ``n/a``.
  ``n/a``: the inputs the column needs were not given; ``NaN (0 entries)``: computed but empty;
  invalid-entry counts follow the numbers. Humanoid numbers get one more digit, as in the paper.
  Titles and rows say SYNTHETIC when any report is synthetic.
  """
  reports = list(reports)
  if not reports:
    raise ValueError("markdown_tables needs at least one report")
  first, synthetic = reports[0], any(r.synthetic for r in reports)
  lines = []
  for name in first.tables:
    title = TABLES[name][0] if name in TABLES else name
    lines += [f"### {'SYNTHETIC — ' if synthetic else ''}{title}", ""]
    header = ["method"] + [f"{col} ({first.units[key]})" for col, key in first.columns[name]]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for rep in reports:
      cols = rep.tables.get(name, {})
      cells = [rep.label + (" (SYNTHETIC)" if rep.synthetic else "")]
      places = digits + (name == "humanoid")
      cells += [_cell(cols.get(col), places) for col, _ in first.columns[name]]
      lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
  notes = dict.fromkeys(n for rep in reports for n in rep.notes)  # unique, in order
  lines += [f"Note: {n}" for n in notes]
  return "\n".join(lines).rstrip() + "\n"


# --------------------------------------------------------------------------- body chunks


def _params(seq, where):
  if not isinstance(seq, Mapping):
    raise TypeError(f"{where}: a sequence must be a mapping with betas, pose, transl")
  pose = seq.get("pose", seq.get("theta"))
  if pose is None or "betas" not in seq or "transl" not in seq:
    raise ValueError(
      f"{where}: needs keys 'betas', 'pose' (or 'theta') and 'transl', got {sorted(seq)}"
    )
  pose = np.asarray(pose, np.float32)
  transl = np.asarray(seq["transl"], np.float32)
  betas = np.asarray(seq["betas"], np.float32)
  if pose.ndim == 2 and pose.shape[-1] == 72:
    pose = pose.reshape(-1, 24, 3)
  if pose.ndim not in (3, 4) or pose.shape[1] != 24:
    raise ValueError(
      f"{where}: pose must be (T, 24, 3), (T, 72) or (T, 24, 3, 3), got {pose.shape}"
    )
  t = pose.shape[0]
  if transl.shape != (t, 3):
    raise ValueError(f"{where}: transl must be ({t}, 3), got {transl.shape}")
  if betas.ndim == 1:
    betas = np.broadcast_to(betas, (t, betas.shape[0]))
  if betas.shape[0] != t:
    raise ValueError(f"{where}: betas must be (L,) or ({t}, L), got {betas.shape}")
  return betas, pose, transl


def _pad_chunk(x, size):
  n = x.shape[0]
  if n == size:
    return x
  # Repeating the last frame keeps padded frames a valid body (no NaN from degenerate input).
  return np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)], axis=0)


@functools.partial(jax.jit, static_argnames=("root", "vertices", "com", "geometry", "mode"))
def _body_chunk(
  model, pred, gt, mask, pressure, cop, threshold, *, root, vertices, com, geometry, mode
):
  """Joints of both bodies and the per-frame vertex / support metrics of one chunk of frames."""
  out = {}
  if vertices:
    pv = body.forward(model, *pred)
    gv = body.forward(model, *gt)
    pj, gj = pv.joints, gv.joints
    out["pve"] = pve(
      pv.vertices, gv.vertices, mask, pred_joints=pj, target_joints=gj, root=root, return_valid=True
    )
    if model.foot_ids is not None:
      ids = np.asarray(model.foot_ids)
      out["feet"] = (pv.vertices[:, ids], gv.vertices[:, ids])
    if com:  # its forward pass is the one above (XLA merges the duplicate)
      out["com"] = body.center_of_mass(model, *pred)
  else:
    pj, gj = body.joints_only(model, *pred), body.joints_only(model, *gt)
  out["joints"] = (pj, gj)
  if pressure is not None:
    pts, valid = mat.support_polygon(pressure, geometry, threshold)
    if com:
      out["e_com"] = com_support_error(
        out["com"][..., :2], pts, valid, mask, mode=mode, return_valid=True
      )
    xy = mat.center_of_pressure(pressure, geometry) if cop is None else cop
    out["e_cop"] = cop_support_error(xy, pts, valid, mask, mode=mode, return_valid=True)
  return out


# The one program per bucket length (a plain jit, so tests can count its compiles).
@functools.partial(jax.jit, static_argnames=("root", "rte_normalize", "chunking", "joints"))
def _sequence_pass(
  pred, target, mask, contact, pred_feet, target_feet, *, root, rte_normalize, chunking, joints
):
  return joint_metrics(
    pred,
    target,
    mask,
    contact=contact,
    pred_feet=pred_feet,
    target_feet=target_feet,
    root=root,
    rte_normalize=rte_normalize,
    chunking=chunking,
    joints=joints,
  )


@jax.jit
def _frechet_segments(robot, human, lengths):
  """``(S, L, K, 3)`` segments -> ``(S,)`` Fréchet distance averaged over the K joints, mm."""
  d = frechet(
    jnp.moveaxis(robot, -2, -3),
    jnp.moveaxis(human, -2, -3),
    p_len=lengths[:, None],
    q_len=lengths[:, None],
  )
  return jnp.where(lengths > 0, jnp.mean(d, axis=-1) * c.M2MM, 0.0)  # padding segments: 0


def _segments_of(x, length):
  """``(T, ...)`` -> zero-padded ``(S, length, ...)`` and the valid length of each segment."""
  t = x.shape[0]
  s = max(math.ceil(t / length), 1)
  x = np.concatenate([x, np.zeros((s * length - t,) + x.shape[1:], x.dtype)], 0)
  lengths = np.minimum(length, t - length * np.arange(s))
  # Bucket the segment count as well, so sequences of similar length share a compile.
  sb = bucket_length(s, minimum=1)
  x = np.concatenate(
    [x.reshape((s, length) + x.shape[1:]), np.zeros((sb - s, length) + x.shape[1:], x.dtype)]
  )
  return x, np.concatenate([lengths, np.zeros(sb - s, int)]).astype(np.int32)


def _per_sequence(x, n, name):
  """``x`` as a list of ``n`` per-sequence entries (None -> ``n`` Nones; a lone array for n = 1)."""
  if x is None:
    return [None] * n
  if isinstance(x, Mapping) or (n == 1 and not isinstance(x, (list, tuple))):
    x = [x]
  x = list(x)
  if len(x) != n:
    raise ValueError(f"{name} must hold one entry per sequence ({n}), got {len(x)}")
  return x


def evaluate(
  model,
  pred,
  target,
  *,
  contact=None,
  pressure=None,
  geometry=None,
  humanoid=None,
  tables: Sequence[str] = tuple(TABLES),
  root=0,
  joints=None,
  fs_points: str = "vertices",
  rte_normalize=None,
  chunking: str = "wham",
  support_threshold: float = 1.0,
  support_mode: str = "outside",
  chunk: int = 256,
  synthetic: bool = False,
  label: str = "ours",
  notes: Sequence[str] = (),
) -> EvalReport:
  """Evaluate predicted against ground-truth SMPL parameters and build the paper's tables.

  Args:
    model: the ``BodyModel`` that turns parameters into joints and vertices (both bodies).
    pred: predicted sequences: a list of mappings (one per sequence) with ``betas`` ``(L,)`` or
      ``(T, L)``, ``pose`` (or ``theta``) ``(T, 24, 3)`` axis-angle or ``(T, 24, 3, 3)``, and
      ``transl`` ``(T, 3)``; world frame, metres.
    target: ground-truth sequences, the same layout and lengths.
    contact: optional per-sequence ``(T, 10)`` ground-truth contact labels (WBCE).
    pressure: optional per-sequence ``(T, H, W)`` raw mat readings (support region, E_com, E_cop).
    geometry: the mat's ``MatGeometry`` or preset name (needed with ``pressure``).
    humanoid: optional robot data: ``robot_joints`` (per sequence ``(T, K, 3)``, metres, already
      scale-normalised) with ``robot_joint_ids`` (the ``K`` SMPL joints they map to; must
      include 0, the pelvis, for the root alignment) give MPJPE-R (against the predicted human
      that drove the robot) and Fréchet (per mapped joint on 100-frame segments, averaged over
      joints; one entry per segment); ``completed`` (per sequence bool, or per-frame arrays)
      gives completeness; ``cop`` (per sequence ``(T, 2)``) replaces the mat's CoP in E_cop.
    tables: which tables to build (keys of ``TABLES``).
    root: root joint(s) for MPJPE, Accel, GTraj, RTE and PVE (0: pelvis; ``(1, 2)``: WHAM).
    joints: the joints of the joint-error columns (``joint_metrics``): None (all 24) or 22 (the
      losses' joints, SMPL's hands dropped), or a tuple of indices.
    fs_points: ``"vertices"`` (the model's 4 foot vertices, default) or ``"joints"`` (7, 8, 10, 11).
    rte_normalize: None (mm, MotionPRO) or ``"path_length"`` (WHAM %).
    chunking: W/WA-MPJPE remainder handling, ``"wham"`` or ``"tram"``.
    support_threshold: minimum reading of a support-region cell (raw units).
    support_mode: ``"outside"`` or ``"centroid"`` for E_com / E_cop.
    chunk: frames per body-model call (static; one compile).
    synthetic: label every table SYNTHETIC.
    label: the row label.
    notes: extra remarks for the report.

  Returns:
    ``EvalReport``.

  Raises:
    ValueError: on inconsistent inputs, naming the sequence and field.
  """
  pred = [pred] if isinstance(pred, Mapping) else list(pred)
  n_seq = len(pred)
  if n_seq == 0:
    raise ValueError("pred holds no sequence")
  target = _per_sequence(target, n_seq, "target")
  contact = _per_sequence(contact, n_seq, "contact")
  pressure = _per_sequence(pressure, n_seq, "pressure")
  unknown = [t for t in tables if t not in TABLES]
  if unknown:
    raise ValueError(f"unknown tables {unknown}; choose from {list(TABLES)}")
  if fs_points not in ("vertices", "joints"):
    raise ValueError(f"fs_points must be 'vertices' or 'joints', got {fs_points!r}")
  if pressure[0] is not None and geometry is None:
    raise ValueError("pressure needs a mat geometry (geometry=...)")
  geometry = None if geometry is None else mat.get_geometry(geometry)
  root = root if isinstance(root, (int, np.integer)) else tuple(int(r) for r in root)
  if joints is not None:
    joints = int(joints) if isinstance(joints, (int, np.integer)) else tuple(int(j) for j in joints)
  humanoid = dict(humanoid or {})
  robot = _per_sequence(humanoid.get("robot_joints"), n_seq, "humanoid['robot_joints']")
  robot_cop = _per_sequence(humanoid.get("cop"), n_seq, "humanoid['cop']")
  ids = humanoid.get("robot_joint_ids")
  if robot[0] is not None:
    if ids is None or 0 not in list(ids):
      raise ValueError(
        "humanoid['robot_joint_ids'] must list the SMPL joint of each robot "
        "keypoint, including 0 (the pelvis, used as the root)"
      )
    ids = [int(i) for i in ids]
  keys = {key for t in tables for _, key in TABLES[t][1]}
  need_vertices = "pve" in keys or ("fs" in keys and fs_points == "vertices") or "e_com" in keys
  if "fs" in keys and fs_points == "vertices" and model.foot_ids is None:
    raise ValueError(f"model {model.name!r} has no foot_ids; use fs_points='joints'")
  acc = MetricAccumulator()

  for i in range(n_seq):
    where = f"sequence {i}"
    pb, pp, pt = _params(pred[i], f"pred {where}")
    gb, gp, gt = _params(target[i], f"target {where}")
    t = pp.shape[0]
    if gp.shape[0] != t:
      raise ValueError(f"{where}: pred has {t} frames, target {gp.shape[0]}")
    press = None if pressure[i] is None else np.asarray(pressure[i])
    if press is not None and press.shape[0] != t:
      raise ValueError(f"{where}: pressure has {press.shape[0]} frames, the parameters {t}")
    cop = None if robot_cop[i] is None else np.asarray(robot_cop[i], np.float32)
    want_com = "e_com" in keys and press is not None
    joints_p, joints_g, feet_p, feet_g = [], [], [], []
    for s in range(0, t, chunk):
      e = min(s + chunk, t)
      sl = [_pad_chunk(x[s:e], chunk) for x in (pb, pp, pt, gb, gp, gt)]
      m = np.arange(chunk) < e - s
      out = _body_chunk(
        model,
        tuple(sl[:3]),
        tuple(sl[3:]),
        m,
        None if press is None else _pad_chunk(press[s:e], chunk),
        None if cop is None else _pad_chunk(cop[s:e], chunk),
        support_threshold,
        root=root,
        vertices=need_vertices,
        com=want_com,
        geometry=geometry,
        mode=support_mode,
      )
      joints_p.append(out["joints"][0][: e - s])
      joints_g.append(out["joints"][1][: e - s])
      for key in ("pve", "e_com", "e_cop"):
        if key in out and key in keys:
          acc.add(key, *out[key])
      if "feet" in out:
        feet_p.append(out["feet"][0][: e - s])
        feet_g.append(out["feet"][1][: e - s])
    jp, jg = jnp.concatenate(joints_p), jnp.concatenate(joints_g)
    length = bucket_length(t)
    jp_b, mask = pad_frames(jp, length)
    jg_b, _ = pad_frames(jg, length)
    lab = None
    if contact[i] is not None:
      lab = np.asarray(contact[i])
      if lab.shape != (t, len(body.CONTACT_JOINTS)):
        raise ValueError(
          f"{where}: contact must be ({t}, {len(body.CONTACT_JOINTS)}), got {lab.shape}"
        )
      lab = pad_frames(lab.astype(np.float32), length)[0]
    fp = fg = None
    if "fs" in keys:
      if fs_points == "vertices":
        fp, fg = jnp.concatenate(feet_p), jnp.concatenate(feet_g)
      else:
        fp, fg = jp[:, list(c.FOOT_JOINTS)], jg[:, list(c.FOOT_JOINTS)]
      fp, fg = pad_frames(fp, length)[0], pad_frames(fg, length)[0]
    res = _sequence_pass(
      jp_b,
      jg_b,
      mask,
      lab,
      fp,
      fg,
      root=root,
      rte_normalize=rte_normalize,
      chunking=chunking,
      joints=joints,
    )
    for key, (values, valid) in res.items():
      if key in keys:
        acc.add(key, values, valid)
    if robot[i] is not None:
      rj = np.asarray(robot[i], np.float32)
      if rj.shape != (t, len(ids), 3):
        raise ValueError(f"{where}: robot_joints must be ({t}, {len(ids)}, 3), got {rj.shape}")
      human = np.asarray(jp)[:, ids]
      if "mpjpe_r" in keys:
        robot_b, human_b = pad_frames(rj, length)[0], pad_frames(human, length)[0]
        acc.add("mpjpe_r", *mpjpe(robot_b, human_b, mask, root=ids.index(0), return_valid=True))
      if "frechet" in keys:
        rs, lengths = _segments_of(rj, 100)
        hs, _ = _segments_of(human, 100)
        acc.add("frechet", _frechet_segments(rs, hs, lengths), lengths > 0)
  if "completeness" in keys and humanoid.get("completed") is not None:
    for done in humanoid["completed"]:
      acc.add("completeness", completeness(np.atleast_1d(np.asarray(done))))

  units = dict(UNITS)
  if rte_normalize == "path_length":
    units["rte"] = "%"
  built = {}
  for name in tables:
    built[name] = {col: (acc.result(key) if key in acc else None) for col, key in TABLES[name][1]}
  return EvalReport(
    tables=built,
    units=units,
    columns={name: TABLES[name][1] for name in tables},
    synthetic=synthetic,
    label=label,
    notes=tuple(notes),
  )
