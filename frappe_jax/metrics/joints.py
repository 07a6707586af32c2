"""Pose metrics: MPJPE, PA-MPJPE, their lower-body variants, PVE and acceleration error.

All take ``(..., T, J, 3)`` joints (or ``(..., T, V, 3)`` vertices) in metres (float16 and bfloat16
are computed in float32), an optional frame mask ``(..., T)`` (1 = a real frame, 0 = padding), and
return per-frame entries in the reported unit (docs/metrics.md#pose-metrics). The MotionPRO tables
evaluate these in the world (mat) frame after subtracting each body's own root, without rotation, so
heading errors count; fed with camera-frame joints of both bodies they give the camera-frame numbers
of WHAM (the computation does not depend on the frame, only on which coordinates are passed).

``align="first_frame"`` (MPJPE, LMPJPE, PVE, Accel) adds the paper's orientation alignment of its
pose table (``heading_alignment``); PA-MPJPE fits a rotation per frame and needs none.
"""

import jax.numpy as jnp

from . import _common as c

ALIGNMENTS = (None, "first_frame")


def _heading(p, g, frames):
  """``(cos, sin)`` ``(...)`` of the first-frame heading fit of root-relative component-major
  joints ``p, g`` ``(3, ..., T, J)`` with frame mask ``frames`` ``(..., T)``."""
  t = frames.shape[-1]
  first = jnp.argmax(frames, axis=-1)  # the first valid frame (0 when there is none)
  pick = (jnp.arange(t) == first[..., None])[..., None]  # (..., T, 1)
  p0, g0 = (jnp.sum(jnp.where(pick, x, 0.0), axis=-2) for x in (p, g))  # (3, ..., J)
  dot = jnp.sum(p0[0] * g0[0] + p0[1] * g0[1], axis=-1)
  cross = jnp.sum(p0[0] * g0[1] - p0[1] * g0[0], axis=-1)
  r2 = dot * dot + cross * cross
  ok = r2 > 0
  r = jnp.sqrt(jnp.where(ok, r2, 1.0))  # where before sqrt: a finite gradient at r = 0
  return jnp.where(ok, dot / r, 1.0), jnp.where(ok, cross / r, 0.0)


def _turn(x, cos, sin):
  """Component-major points ``(3, ..., T, N)`` rotated about z by ``(cos, sin)`` ``(...)``."""
  cos, sin = cos[..., None, None], sin[..., None, None]
  return jnp.stack([cos * x[0] - sin * x[1], sin * x[0] + cos * x[1], x[2]])


def _check_align(align, root) -> None:
  if align not in ALIGNMENTS:
    raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
  if align is not None and root is None:
    raise ValueError("align needs a root: the heading is fitted to root-relative joints")


def _aligned(p, g, frames, align):
  """``p`` turned by ``align`` (None: as is), for root-relative component-major joints."""
  return p if align is None else _turn(p, *_heading(p, g, frames))


def heading_alignment(pred, target, mask=None, *, root=0):
  """The paper's first-frame orientation alignment: one rotation about the vertical per sequence.

  The paper aligns "each orientation of compared methods with ground truth by using the first
  frame" for its global pose table (Table 3, P:326) without saying how. Our reading: in the mat's
  world frame (z up) every method knows the vertical (gravity, the floor), but a monocular method
  has no reference for its heading; so the heading alone is aligned, once per sequence, at its
  first valid frame, and held for the whole sequence. The angle is the 2D Procrustes fit of the
  root-relative joints' horizontal components at that frame,
  ``theta = atan2(sum_j (p_j x g_j)_z, sum_j p_j . g_j)``, the rotation about z that best maps the
  predicted body onto the ground truth. Tilt errors and the first frame's pose errors stay errors;
  later heading drift stays an error (which is what the table measures).

  Args:
    pred: ``(..., T, J, 3)`` predicted joints, metres, world frame (z up); each item of ``...`` is
      one sequence and ``T`` its time axis.
    target: ``(..., T, J, 3)`` ground-truth joints.
    mask: optional ``(..., T)`` frame mask; the first frame with 1 is used (the first frame when
      none is valid).
    root: root joint(s) subtracted before the fit (see ``mpjpe``).

  Returns:
    ``(..., 3, 3)`` rotations about z; ``R @ (p - root(p))`` is the aligned prediction. The
    identity where the fit is undefined (the horizontal components vanish).
  """
  p, g = (c.components(x) for x in c.pair(pred, target))
  p = p - c.root_point(p, root)[..., None]
  g = g - c.root_point(g, root)[..., None]
  cos, sin = _heading(p, g, c.frame_mask(mask, p.shape[1:-1]))
  zero, one = jnp.zeros_like(cos), jnp.ones_like(cos)
  rows = [[cos, -sin, zero], [sin, cos, zero], [zero, zero, one]]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


@c.jitted("root", "joints", "align", "return_valid")
def mpjpe(pred, target, mask=None, *, root=0, joints=None, align=None, return_valid=False):
  """Mean per-joint position error after root alignment, per frame, in mm.

  ``e_t = 1000 / J' sum_j |(p_tj - root(p_t)) - (g_tj - root(g_t))|`` (docs/metrics.md#mpjpe).

  Args:
    pred: ``(..., T, J, 3)`` predicted joints, metres.
    target: ``(..., T, J, 3)`` ground-truth joints, metres.
    mask: optional ``(..., T)`` frame mask; frames with 0 are excluded.
    root: joint index of the root (0: pelvis, the MotionPRO default), a sequence of indices whose
      mean is the root (``(1, 2)``: WHAM's hip midpoint), or None for no alignment (GMPJPE).
    joints: joints that enter the mean after alignment: None (all), an int ``n`` (the first ``n``,
      e.g. 22) or a sequence of indices. The root always comes from the full set.
    align: None, or ``"first_frame"``: each sequence's prediction turned about the vertical by
      ``heading_alignment`` (fitted on every joint; needs a root).
    return_valid: also return the ``(..., T)`` validity mask.

  Returns:
    ``(..., T)`` errors in mm (0 at masked frames), and the mask if ``return_valid``.
  """
  p, g = (c.components(x) for x in c.pair(pred, target))
  ids = c.joint_ids(joints, p.shape[-1])
  _check_align(align, root)
  frames = c.frame_mask(mask, p.shape[1:-1])
  if root is not None:
    p = p - c.root_point(p, root)[..., None]
    g = g - c.root_point(g, root)[..., None]
  p = _aligned(p, g, frames, align)
  e = c.joint_mean(c.dist(p, g), ids) * c.M2MM
  return c.finish(e, frames, return_valid)


@c.jitted("root", "joints", "align", "return_valid")
def lower_body_mpjpe(
  pred, target, mask=None, *, root=0, joints=c.LOWER_BODY, align=None, return_valid=False
):
  """LMPJPE: ``mpjpe`` over the lower body (pelvis, hips, knees, ankles, feet), mm per frame
  (``align`` fits the heading on every joint, as ``mpjpe``)."""
  return mpjpe(pred, target, mask, root=root, joints=joints, align=align, return_valid=return_valid)


def _procrustes_error(p, g, fit_ids, eval_ids):
  """Per-item similarity (with scale) fitted on ``fit_ids``, mean error over ``eval_ids``, metres.

  ``p, g`` are component-major ``(3, ..., J)``; the result is ``(...)``.
  """
  pf, gf = c.select(p, fit_ids), c.select(g, fit_ids)
  mu_x, mu_y = jnp.mean(pf, axis=-1, keepdims=True), jnp.mean(gf, axis=-1, keepdims=True)
  s, r = c.fit(*c.cross_moments(pf - mu_x, gf - mu_y), scale=True)
  res = c.residual(s, r, c.select(p, eval_ids) - mu_x, c.select(g, eval_ids) - mu_y)
  return jnp.mean(res, axis=-1)


@c.jitted("joints", "fit_on", "return_valid")
def pa_mpjpe(pred, target, mask=None, *, joints=None, fit_on="subset", return_valid=False):
  """Procrustes-aligned MPJPE, per frame, in mm (docs/metrics.md#pa-mpjpe).

  Each frame's prediction is mapped onto the ground truth by its own least-squares similarity
  (scale, proper rotation, translation; reflections excluded) before the MPJPE.

  Args:
    pred: ``(..., T, J, 3)`` predicted joints, metres.
    target: ``(..., T, J, 3)`` ground-truth joints, metres.
    mask: optional ``(..., T)`` frame mask.
    joints: joints of the error (None: all; int ``n``: the first ``n``; or indices).
    fit_on: ``"subset"`` fits the similarity on ``joints`` (default) or ``"all"`` on every joint.
    return_valid: also return the validity mask.

  Returns:
    ``(..., T)`` errors in mm. A frame whose fitted joints all coincide has no defined scale: NaN
    and invalid (as in the references, docs/metrics.md#valid-invalid-and-na).
  """
  p, g = (c.components(x) for x in c.pair(pred, target))
  ids = c.joint_ids(joints, p.shape[-1])
  if fit_on not in ("subset", "all"):
    raise ValueError(f"fit_on must be 'subset' or 'all', got {fit_on!r}")
  e = _procrustes_error(p, g, ids if fit_on == "subset" else None, ids) * c.M2MM
  return c.finish(e, c.frame_mask(mask, e.shape), return_valid)


@c.jitted("joints", "fit_on", "return_valid")
def lower_body_pa_mpjpe(
  pred, target, mask=None, *, joints=c.LOWER_BODY, fit_on="subset", return_valid=False
):
  """LPMPJPE: ``pa_mpjpe`` over the lower body, fitted on it (``fit_on="all"``: on every joint)."""
  return pa_mpjpe(pred, target, mask, joints=joints, fit_on=fit_on, return_valid=return_valid)


@c.jitted("root", "align", "return_valid")
def pve(
  pred,
  target,
  mask=None,
  *,
  pred_joints=None,
  target_joints=None,
  root=0,
  align=None,
  return_valid=False,
):
  """Per-vertex error (MPVPE), per frame, in mm (docs/metrics.md#pve).

  Each mesh is shifted by the root of its own *joints* (not by its vertex centroid).

  Args:
    pred: ``(..., T, V, 3)`` predicted vertices, metres.
    target: ``(..., T, V, 3)`` ground-truth vertices, metres.
    mask: optional ``(..., T)`` frame mask.
    pred_joints: ``(..., T, J, 3)`` joints of the predicted body (required unless ``root=None``).
    target_joints: ``(..., T, J, 3)`` joints of the ground-truth body.
    root: root joint index or indices (see ``mpjpe``), or None for no alignment (VIBE).
    align: None or ``"first_frame"``: the vertices turned by the heading fitted to the joints
      (``heading_alignment``; needs a root).
    return_valid: also return the validity mask.

  Returns:
    ``(..., T)`` mean vertex distances in mm.
  """
  _check_align(align, root)
  p, g = c.pair(pred, target, what="(..., T, V, 3)")
  shape = p.shape
  p, g = c.components(p), c.components(g)
  if root is not None:
    if pred_joints is None or target_joints is None:
      raise ValueError("pve needs pred_joints and target_joints for root alignment (or root=None)")
    pj, gj = c.pair(pred_joints, target_joints, names=("pred_joints", "target_joints"))
    if pj.shape[:-2] != shape[:-2]:
      raise ValueError(f"pred_joints {pj.shape} and pred {shape} must share (..., T)")
    pj, gj = c.components(pj).astype(p.dtype), c.components(gj).astype(g.dtype)
    pr, gr = c.root_point(pj, root)[..., None], c.root_point(gj, root)[..., None]
    p, g = p - pr, g - gr
    if align is not None:
      p = _turn(p, *_heading(pj - pr, gj - gr, c.frame_mask(mask, shape[:-2])))
  e = jnp.mean(c.dist(p, g), axis=-1) * c.M2MM
  return c.finish(e, c.frame_mask(mask, e.shape), return_valid)


@c.jitted("root", "trim_ends", "fps", "unit", "joints", "align", "return_valid")
def accel_error(
  pred,
  target,
  mask=None,
  *,
  root=0,
  trim_ends=True,
  fps=c.FPS,
  unit="m/s^2",
  joints=None,
  align=None,
  return_valid=False,
):
  """Acceleration error of the root-aligned joints (docs/metrics.md#accel).

  ``a_i = x_i - 2 x_{i+1} + x_{i+2}`` for both bodies; ``e_i = 1/J sum_j |a_pred - a_gt|``, scaled
  by ``fps^2`` (m/s^2, WHAM / GVHMR) or by 1000 (``unit="mm/frame^2"``, VIBE).

  Args:
    pred: ``(..., T, J, 3)`` predicted joints, metres.
    target: ``(..., T, J, 3)`` ground-truth joints, metres.
    mask: optional ``(..., T)`` frame mask. An entry counts only if all its frames are real (the
      references' visibility rule); with ``trim_ends`` the frames one step further out must be
      real too, so each run of real frames is trimmed like a whole sequence.
    root: root joint(s) subtracted first (see ``mpjpe``); None for none.
    trim_ends: drop the first and last entry (WHAM / TRAM, default): ``T - 4`` entries, the
      ``k``-th centred on frame ``k + 2``. False (GVHMR): ``T - 2`` entries centred on ``k + 1``.
    fps: frame rate for ``unit="m/s^2"``, a positive finite number (checked for either unit).
    unit: ``"m/s^2"`` or ``"mm/frame^2"``.
    joints: joints that enter the mean (see ``mpjpe``).
    align: None or ``"first_frame"`` (``mpjpe``).
    return_valid: also return the validity mask.

  Returns:
    ``(..., T - 4)`` (or ``T - 2``) errors in ``unit``.
  """
  p, g = (c.components(x) for x in c.pair(pred, target))
  ids = c.joint_ids(joints, p.shape[-1])
  if unit not in ("m/s^2", "mm/frame^2"):
    raise ValueError(f"unit must be 'm/s^2' or 'mm/frame^2', got {unit!r}")
  _check_align(align, root)
  fps = c.frame_rate(fps)
  if root is not None:
    p = p - c.root_point(p, root)[..., None]
    g = g - c.root_point(g, root)[..., None]
  p = _aligned(p, g, c.frame_mask(mask, p.shape[1:-1]), align)
  d = p - g  # linear: the accel of the difference
  acc = d[..., :-2, :] - 2.0 * d[..., 1:-1, :] + d[..., 2:, :]
  e = c.joint_mean(c.norm(acc), ids) * (fps * fps if unit == "m/s^2" else c.M2MM)
  frames = c.frame_mask(mask, p.shape[1:-1])
  if trim_ends:
    e, entries = e[..., 1:-1], c.windows(frames, 5)
  else:
    entries = c.windows(frames, 3)
  return c.finish(e, entries, return_valid)
