"""Dataset evaluation: SMPL parameters of whole sequences in, the paper's tables out.

``evaluate`` is a short runner. For each sequence it derives both bodies with the body model in
fixed-size frame chunks (``body.map_frames`` over one compiled per-chunk function, which also
gives the vertex and support-region metrics), computes the per-frame joint metrics in one fused,
jitted pass over the sequence padded to a bucket length (powers of two, so a dataset of many
lengths compiles a handful of programs), pools the entries over sequences
(``MetricAccumulator``) and fills the tables (``tables.report_from``). The humanoid-table
entries of robot data are their own step (``_add_humanoid``).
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
from .joints import (
  accel_error,
  heading_alignment,
  lower_body_mpjpe,
  lower_body_pa_mpjpe,
  mpjpe,
  pa_mpjpe,
  pve,
)
from .tables import TABLES, UNITS, EvalReport, report_from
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
    gtraj, gmpjpe, accel, wmpjpe, wampjpe, rte, jitter`` (+ ``wbce``, ``fs``), and
    ``mpjpe_ff``, ``accel_ff``: MPJPE and Accel after the first-frame heading alignment
    (``align="first_frame"``, fitted at each sequence's first valid frame).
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
    "mpjpe_ff": mpjpe(pred, target, mask, root=root, align="first_frame", **j, **kw),
    "accel_ff": accel_error(pred, target, mask, root=root, fps=fps, align="first_frame", **kw),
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


# --------------------------------------------------------------------------- per-chunk bodies


@functools.partial(
  jax.jit,
  static_argnames=("root", "vertices", "com", "pressure", "cop", "geometry", "threshold", "mode"),
)
def _body_chunk(
  model,
  pb,
  pp,
  pt,
  gb,
  gp,
  gt,
  *support,
  heading,
  root,
  vertices,
  com,
  pressure,
  cop,
  geometry,
  threshold,
  mode,
):
  """Joints of both bodies and the per-frame vertex / support metrics of one chunk of frames.

  ``support`` holds the chunk's mat readings when ``pressure``, then a ``(C, 2)`` CoP that
  replaces the mat's when ``cop``. ``heading`` (None, or the sequence's ``(3, 3)`` first-frame
  heading alignment) adds PVE-FF: chunks do not see the sequence's first frame, so the rotation
  is fitted before (``_first_frame_heading``).
  """
  out = {}
  if vertices:
    pv, gv = body.forward(model, pb, pp, pt), body.forward(model, gb, gp, gt)
    pj, gj = pv.joints, gv.joints
    out["pve"] = pve(
      pv.vertices, gv.vertices, pred_joints=pj, target_joints=gj, root=root, return_valid=True
    )
    if heading is not None:  # turning about the origin turns the root-relative bodies alike
      out["pve_ff"] = pve(
        pv.vertices @ heading.T,
        gv.vertices,
        pred_joints=pj @ heading.T,
        target_joints=gj,
        root=root,
        return_valid=True,
      )
    if model.foot_ids is not None:
      ids = np.asarray(model.foot_ids)
      out["feet"] = (pv.vertices[:, ids], gv.vertices[:, ids])
    if com:  # its forward pass is the one above (XLA merges the duplicate)
      out["com"] = body.center_of_mass(model, pb, pp, pt)
  else:
    pj, gj = body.joints_only(model, pb, pp, pt), body.joints_only(model, gb, gp, gt)
  out["joints"] = (pj, gj)
  if pressure:
    readings = support[0]
    pts, valid = mat.support_polygon(readings, geometry, threshold)
    if com:
      out["e_com"] = com_support_error(
        out["com"][..., :2], pts, valid, mode=mode, return_valid=True
      )
    xy = support[1] if cop else mat.center_of_pressure(readings, geometry)
    out["e_cop"] = cop_support_error(xy, pts, valid, mode=mode, return_valid=True)
  return out


# --------------------------------------------------------------------------- the runner


@dataclasses.dataclass(frozen=True)
class _Options:
  """``evaluate``'s options, checked once."""

  keys: frozenset  # the metric keys the requested tables need
  root: int | tuple
  joints: int | tuple | None
  fs_points: str
  rte_normalize: str | None
  chunking: str
  geometry: mat.MatGeometry | None
  support_threshold: float
  support_mode: str
  chunk: int

  @property
  def vertices(self) -> bool:
    k = self.keys
    vertex_keys = ("pve", "pve_ff", "e_com")
    return any(key in k for key in vertex_keys) or ("fs" in k and self.fs_points == "vertices")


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
  unknown = [t for t in tables if t not in TABLES]
  if unknown:
    raise ValueError(f"unknown tables {unknown}; choose from {list(TABLES)}")
  if fs_points not in ("vertices", "joints"):
    raise ValueError(f"fs_points must be 'vertices' or 'joints', got {fs_points!r}")
  opts = _Options(
    keys=frozenset(key for t in tables for _, key in TABLES[t][1]),
    root=root if isinstance(root, (int, np.integer)) else tuple(int(r) for r in root),
    joints=_joint_subset(joints),
    fs_points=fs_points,
    rte_normalize=rte_normalize,
    chunking=chunking,
    geometry=None if geometry is None else mat.get_geometry(geometry),
    support_threshold=float(support_threshold),
    support_mode=support_mode,
    chunk=int(chunk),
  )
  if "fs" in opts.keys and fs_points == "vertices" and model.foot_ids is None:
    raise ValueError(f"model {model.name!r} has no foot_ids; use fs_points='joints'")
  sequences = _sequences(pred, target, contact, pressure, humanoid, opts)
  acc = MetricAccumulator()
  for seq in sequences:
    human = _add_sequence(acc, model, seq, opts)
    if seq["robot"] is not None:
      _add_humanoid(acc, seq, human, humanoid, opts)
  if "completeness" in opts.keys and (humanoid or {}).get("completed") is not None:
    for done in humanoid["completed"]:
      acc.add("completeness", completeness(np.atleast_1d(np.asarray(done))))
  units = dict(UNITS, **({"rte": "%"} if rte_normalize == "path_length" else {}))
  return report_from(acc, tables, units=units, synthetic=synthetic, label=label, notes=notes)


def _joint_subset(joints):
  if joints is None or isinstance(joints, (int, np.integer)) and not isinstance(joints, bool):
    return None if joints is None else int(joints)
  return tuple(int(j) for j in joints)


def _sequences(pred, target, contact, pressure, humanoid, opts) -> list[dict]:
  """The inputs per sequence, checked: ``{"where", "pred", "gt", "contact", "pressure", "cop",
  "robot"}`` (parameters as ``(betas (T, L), pose, transl)``)."""
  pred = [pred] if isinstance(pred, Mapping) else list(pred)
  n = len(pred)
  if n == 0:
    raise ValueError("pred holds no sequence")
  target = _per_sequence(target, n, "target")
  contact = _per_sequence(contact, n, "contact")
  pressure = _per_sequence(pressure, n, "pressure")
  if pressure[0] is not None and opts.geometry is None:
    raise ValueError("pressure needs a mat geometry (geometry=...)")
  humanoid = dict(humanoid or {})
  robot = _per_sequence(humanoid.get("robot_joints"), n, "humanoid['robot_joints']")
  robot_cop = _per_sequence(humanoid.get("cop"), n, "humanoid['cop']")
  ids = humanoid.get("robot_joint_ids")
  if robot[0] is not None and (ids is None or 0 not in list(ids)):
    raise ValueError(
      "humanoid['robot_joint_ids'] must list the SMPL joint of each robot "
      "keypoint, including 0 (the pelvis, used as the root)"
    )
  out = []
  for i in range(n):
    where = f"sequence {i}"
    p, g = _params(pred[i], f"pred {where}"), _params(target[i], f"target {where}")
    t = p[1].shape[0]
    if g[1].shape[0] != t:
      raise ValueError(f"{where}: pred has {t} frames, target {g[1].shape[0]}")
    press = None if pressure[i] is None else np.asarray(pressure[i])
    if press is not None and press.shape[0] != t:
      raise ValueError(f"{where}: pressure has {press.shape[0]} frames, the parameters {t}")
    lab = None if contact[i] is None else np.asarray(contact[i])
    if lab is not None and lab.shape != (t, len(body.CONTACT_JOINTS)):
      raise ValueError(
        f"{where}: contact must be ({t}, {len(body.CONTACT_JOINTS)}), got {lab.shape}"
      )
    rj = None if robot[i] is None else np.asarray(robot[i], np.float32)
    if rj is not None and rj.shape != (t, len(ids), 3):
      raise ValueError(f"{where}: robot_joints must be ({t}, {len(ids)}, 3), got {rj.shape}")
    cop = None if robot_cop[i] is None else np.asarray(robot_cop[i], np.float32)
    out.append(
      {
        "where": where,
        "pred": p,
        "gt": g,
        "contact": lab,
        "pressure": press,
        "cop": cop,
        "robot": rj,
      }
    )
  return out


def _add_sequence(acc: MetricAccumulator, model, seq, opts: _Options) -> np.ndarray:
  """Add one sequence's entries of every requested metric; returns the predicted joints."""
  press, keys = seq["pressure"], opts.keys
  support = () if press is None else (press,) + (() if seq["cop"] is None else (seq["cop"],))
  com = "e_com" in keys and press is not None
  heading = None
  if "pve_ff" in keys:
    heading = _first_frame_heading(
      model, *(x[:1] for x in (*seq["pred"], *seq["gt"])), root=opts.root
    )
  out = body.map_frames(
    _body_chunk,
    model,
    *seq["pred"],
    *seq["gt"],
    *support,
    chunk=opts.chunk,
    root=opts.root,
    vertices=opts.vertices,
    com=com,
    pressure=press is not None,
    cop=seq["cop"] is not None,
    heading=heading,
    geometry=opts.geometry,
    threshold=opts.support_threshold,
    mode=opts.support_mode,
  )
  for key in ("pve", "pve_ff", "e_com", "e_cop"):
    if key in out and key in keys:
      acc.add(key, *out[key])
  jp, jg = out["joints"]
  length = bucket_length(jp.shape[0])
  lab = None
  if seq["contact"] is not None:
    lab = pad_frames(seq["contact"].astype(np.float32), length)[0]
  fp = fg = None
  if "fs" in keys:
    if opts.fs_points == "vertices":
      fp, fg = out["feet"]
    else:
      fp, fg = jp[:, list(c.FOOT_JOINTS)], jg[:, list(c.FOOT_JOINTS)]
    fp, fg = pad_frames(fp, length)[0], pad_frames(fg, length)[0]
  (jp_b, mask), (jg_b, _) = pad_frames(jp, length), pad_frames(jg, length)
  res = _sequence_pass(
    jp_b,
    jg_b,
    mask,
    lab,
    fp,
    fg,
    root=opts.root,
    rte_normalize=opts.rte_normalize,
    chunking=opts.chunking,
    joints=opts.joints,
  )
  for key, (values, valid) in res.items():
    if key in keys:
      acc.add(key, values, valid)
  return jp


@functools.partial(jax.jit, static_argnames=("root",))
def _first_frame_heading(model, pb, pp, pt, gb, gp, gt, *, root):
  """``heading_alignment`` of a sequence from its first frame's parameters (one frame each)."""
  pj, gj = body.joints_only(model, pb, pp, pt), body.joints_only(model, gb, gp, gt)
  return heading_alignment(pj, gj, root=root)


def _add_humanoid(acc: MetricAccumulator, seq, human_joints, humanoid, opts: _Options) -> None:
  """MPJPE-R and Fréchet of the robot keypoints against the predicted human that drove them."""
  ids = [int(i) for i in humanoid["robot_joint_ids"]]
  rj = seq["robot"]
  human = np.asarray(human_joints)[:, ids]
  if "mpjpe_r" in opts.keys:
    length = bucket_length(rj.shape[0])
    (robot_b, mask), (human_b, _) = pad_frames(rj, length), pad_frames(human, length)
    acc.add("mpjpe_r", *mpjpe(robot_b, human_b, mask, root=ids.index(0), return_valid=True))
  if "frechet" in opts.keys:
    rs, lengths = _segments_of(rj, 100)
    hs, _ = _segments_of(human, 100)
    acc.add("frechet", _frechet_segments(rs, hs, lengths), lengths > 0)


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


def _params(seq, where):
  """``(betas (T, L), pose (T, 24, 3[, 3]), transl (T, 3))`` float32 of one sequence mapping."""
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
