"""World-frame metrics: GTraj, GMPJPE, W-MPJPE, WA-MPJPE, RTE and jitter
(docs/metrics.md#world-frame-metrics).

Inputs are ``(..., T, J, 3)`` world joints (or ``(..., T, 3)`` root trajectories for RTE) in metres,
with an optional frame mask ``(..., T)``; float16 and bfloat16 are computed in float32. Outputs are
per-frame entries in the reported unit.
"""

import math

import jax.numpy as jnp

from frappe_jax import _checks

from . import _common as c


@c.jitted("root", "return_valid")
def gtraj(pred, target, mask=None, *, root=0, return_valid=False):
  """Global trajectory error: ``1000 |root(p_t) - root(g_t)|`` per frame, mm, no alignment.

  Args:
    pred: ``(..., T, J, 3)`` predicted world joints, metres (a root trajectory ``(..., T, 3)``
      can be passed as ``(..., T, 1, 3)``).
    target: ``(..., T, J, 3)`` ground-truth world joints.
    mask: optional ``(..., T)`` frame mask.
    root: root joint index (0: pelvis) or indices whose mean is the root.
    return_valid: also return the validity mask.
  """
  p, g = (c.components(x) for x in c.pair(pred, target))
  e = c.dist(c.root_point(p, root), c.root_point(g, root)) * c.M2MM
  return c.finish(e, c.frame_mask(mask, e.shape), return_valid)


@c.jitted("joints", "return_valid")
def gmpjpe(pred, target, mask=None, *, joints=None, return_valid=False):
  """Global MPJPE: mean joint distance in the world frame with no alignment at all, mm per frame.

  Args:
    pred, target: ``(..., T, J, 3)`` world joints, metres.
    mask: optional ``(..., T)`` frame mask.
    joints: joints that enter the mean (None, an int ``n`` or indices).
    return_valid: also return the validity mask.
  """
  p, g = (c.components(x) for x in c.pair(pred, target))
  ids = c.joint_ids(joints, p.shape[-1])
  e = c.joint_mean(c.dist(p, g), ids) * c.M2MM
  return c.finish(e, c.frame_mask(mask, e.shape), return_valid)


def _segments(real, length, chunking):
  """Segment layout over blocks of ``length`` frames.

  Args:
    real: ``(..., nb * length)`` bool frame mask (already padded to whole blocks).
    length: segment length (static).
    chunking: ``"wham"`` or ``"tram"``.

  Returns:
    ``(in_chunk (..., nb*length), seg (..., nb) or None)``: which frames are evaluated, and the
    segment of each block (None: every block is its own segment).
  """
  frames = real.shape[-1]
  nb = frames // length
  if chunking == "wham":
    return real, None
  # TRAM: over the real span [0, T) (T = last real frame + 1), chunk starts 0, L, ... < T - L;
  # the last chunk runs to T - 1 (its final frame dropped) unless T is a multiple of L, where it
  # is [T - 2L, T - L) and the last L frames are dropped; T <= L gives no chunk.
  idx = jnp.arange(frames)
  span = jnp.max(jnp.where(real, idx + 1, 0), axis=-1)
  count = jnp.where(span > length, (span + length - 1) // length - 1, 0)
  limit = jnp.where(span % length == 0, span - length, span - 1)
  in_chunk = real & (idx < limit[..., None]) & (count[..., None] > 0)
  seg = jnp.minimum(jnp.arange(nb), jnp.maximum(count - 1, 0)[..., None])
  return in_chunk, seg


def _merge(x, seg, axis_extra):
  """Block sums ``(..., nb, *extra)`` -> segment sums at the segment's first block (others 0)."""
  if seg is None:
    return x
  blocks = jnp.arange(x.shape[-1 - axis_extra])
  last = jnp.max(seg, axis=-1, keepdims=True)  # the merged (final) segment
  shape = seg.shape + (1,) * axis_extra
  tail = jnp.sum(
    jnp.where((blocks >= last).reshape(shape), x, 0.0), axis=-1 - axis_extra, keepdims=True
  )
  return jnp.where(
    (blocks < last).reshape(shape), x, jnp.where((blocks == last).reshape(shape), tail, 0.0)
  )


def _spread(x, seg, axis_extra):
  """Segment values ``(..., nb, *extra)`` -> the value of each block's segment."""
  if seg is None:
    return x
  idx = seg.reshape(seg.shape + (1,) * axis_extra)
  return jnp.take_along_axis(
    x, jnp.broadcast_to(idx, seg.shape + x.shape[seg.ndim :]), axis=seg.ndim - 1
  )


def _segment_errors(pred, target, mask, *, first, segment, chunking, joints, return_valid):
  """Shared W-/WA-MPJPE: per-segment similarity fit, applied to the segment's frames."""
  p, g = c.pair(pred, target)
  ids = c.joint_ids(joints, p.shape[-2])
  if chunking not in ("wham", "tram"):
    raise ValueError(f"chunking must be 'wham' or 'tram', got {chunking!r}")
  _checks.integer(segment, "segment")
  p, g = c.select(c.components(p), ids), c.select(c.components(g), ids)  # (3, ..., T, J)
  lead, t, j = p.shape[1:-2], p.shape[-2], p.shape[-1]
  real = c.frame_mask(mask, lead + (t,))
  nb = max(math.ceil(t / segment), 1)
  pad = nb * segment - t
  if pad:
    p = jnp.pad(p, [(0, 0)] * (p.ndim - 2) + [(0, pad), (0, 0)])
    g = jnp.pad(g, [(0, 0)] * (g.ndim - 2) + [(0, pad), (0, 0)])
    real = jnp.pad(real, [(0, 0)] * len(lead) + [(0, pad)])
  in_chunk, seg = _segments(real, segment, chunking)
  w = in_chunk.astype(p.dtype)
  if first is not None:
    # Fit weights: the first `first` evaluated frames of each segment.
    cnt = jnp.cumsum(w, axis=-1).reshape(lead + (nb, segment))
    before = jnp.concatenate([jnp.zeros_like(cnt[..., :1, 0]), cnt[..., :-1, -1]], axis=-1)
    rank = cnt - _spread(before, seg, 0)[..., None]
    w_fit = w * (rank.reshape(w.shape) <= first)
  else:
    w_fit = w
  x, y = (a.reshape((3,) + lead + (nb, segment * j)) for a in (p, g))
  if first is not None:
    # Only the `first` fit frames of each block carry weight: gather them instead of weighting
    # every frame (the same sums, ~segment/first times less work).
    wf = w_fit.reshape(lead + (nb, segment))
    csum = jnp.cumsum(wf, axis=-1)
    ks = jnp.arange(1, first + 1, dtype=csum.dtype)
    pos = jnp.argmax(csum[..., None, :] >= ks[:, None], axis=-1)  # (..., nb, first)
    present = (csum[..., -1:] >= ks).astype(p.dtype)
    fx, fy = (
      jnp.take_along_axis(
        a.reshape((3,) + lead + (nb, segment, j)), pos[None, ..., None], axis=-2
      ).reshape((3,) + lead + (nb, first * j))
      for a in (p, g)
    )
    wp = jnp.repeat(present, j, axis=-1)  # (..., nb, first*J)
  else:
    fx, fy = x, y
    wp = jnp.repeat(w_fit.reshape(lead + (nb, segment)), j, axis=-1)  # (..., nb, L*J)
  # Two passes (means, then centred moments) keep float32 exact for bodies far from the origin.
  n = _merge(jnp.sum(wp, axis=-1), seg, 0)
  sx = _merge(jnp.moveaxis(jnp.sum(wp * fx, axis=-1), 0, -1), seg, 1)  # (..., nb, 3)
  sy = _merge(jnp.moveaxis(jnp.sum(wp * fy, axis=-1), 0, -1), seg, 1)
  safe = jnp.where(n > 0, n, 1.0)[..., None]
  mu_x, mu_y = (c.components(_spread(m / safe, seg, 1))[..., None] for m in (sx, sy))
  x0, y0 = x - mu_x, y - mu_y
  cov, var = c.cross_moments(fx - mu_x, fy - mu_y, wp)
  s, r = c.fit(_merge(cov, seg, 2), _merge(var, seg, 0), scale=True)
  res = c.residual(_spread(s, seg, 0), _spread(r, seg, 2), x0, y0)
  e = jnp.mean(res.reshape(lead + (nb * segment, j)), axis=-1) * c.M2MM
  return c.finish(e[..., :t], in_chunk[..., :t], return_valid)


@c.jitted("segment", "chunking", "joints", "return_valid")
def wmpjpe(
  pred, target, mask=None, *, segment=100, chunking="wham", joints=None, return_valid=False
):
  """W-MPJPE (WHAM's W-MPJPE_100), per frame, mm (docs/metrics.md#w-mpjpe).

  The sequence is cut into segments of ``segment`` frames; each segment's prediction is mapped
  by the similarity (with scale) fitted on the joints of its **first two** frames, then the MPJPE
  without root alignment is taken on every frame of the segment.

  Remainder handling (``chunking``): ``"wham"`` (WHAM / GVHMR, default) ends with a shorter
  segment, down to one frame (fitted on that frame), and evaluates every frame once. ``"tram"``
  reproduces TRAM's loop: the remainder is merged into the previous segment, whose final frame
  is dropped; when ``T`` is a multiple of ``segment`` the last ``segment`` frames are dropped;
  ``T <= segment`` evaluates nothing. Dropped frames are invalid.

  With a mask, segments are fixed blocks of the frame axis; masked frames neither enter a fit
  nor count, and "the first two frames" are the first two real ones of the segment. For a mask
  that only pads the end this is exactly the references on the unpadded sequence.

  Args:
    pred: ``(..., T, J, 3)`` predicted world joints, metres.
    target: ``(..., T, J, 3)`` ground-truth world joints.
    mask: optional ``(..., T)`` frame mask.
    segment: segment length in frames (100).
    chunking: ``"wham"`` or ``"tram"``.
    joints: joints used for the fit and the error (None: all 24).
    return_valid: also return the validity mask.

  Returns:
    ``(..., T)`` errors in mm. A segment whose fit points all coincide is NaN and invalid.
  """
  return _segment_errors(
    pred,
    target,
    mask,
    first=2,
    segment=segment,
    chunking=chunking,
    joints=joints,
    return_valid=return_valid,
  )


@c.jitted("segment", "chunking", "joints", "return_valid")
def wampjpe(
  pred, target, mask=None, *, segment=100, chunking="wham", joints=None, return_valid=False
):
  """WA-MPJPE (WHAM's WA-MPJPE_100), per frame, mm (docs/metrics.md#wa-mpjpe).

  As ``wmpjpe``, but each segment's similarity is fitted on **all** its (real) frames' joints.
  """
  return _segment_errors(
    pred,
    target,
    mask,
    first=None,
    segment=segment,
    chunking=chunking,
    joints=joints,
    return_valid=return_valid,
  )


@c.jitted("normalize", "return_valid")
def rte(pred_root, target_root, mask=None, *, normalize=None, return_valid=False):
  """Root translation error after a rigid fit over the whole sequence (docs/metrics.md#rte).

  The predicted root trajectory is rigidly aligned (rotation and translation, no scale) to the
  ground truth over all real frames; the per-frame error is ``|g_t - (R p_t + t)|``.

  Args:
    pred_root: ``(..., T, 3)`` predicted root positions (pelvis joint 0 for MotionPRO; WHAM uses
      the SMPL ``transl``), metres.
    target_root: ``(..., T, 3)`` ground-truth root positions.
    mask: optional ``(..., T)`` frame mask.
    normalize: None (default, MotionPRO): mm. ``"path_length"`` (WHAM): percent of the ground
      truth path length ``sum_t |g_{t+1} - g_t|`` over consecutive real frames; a static ground
      truth (path length 0) makes every frame of the sequence NaN and invalid.
    return_valid: also return the validity mask.

  Returns:
    ``(..., T)`` errors in mm (or %).
  """
  p, g = c.pair(
    pred_root, target_root, what="(..., T, 3)", names=("pred_root", "target_root"), ndim=2
  )
  if normalize not in (None, "path_length"):
    raise ValueError(f"normalize must be None or 'path_length', got {normalize!r}")
  real = c.frame_mask(mask, p.shape[:-1])
  p, g = c.components(p), c.components(g)  # (3, ..., T)
  w = real.astype(p.dtype)
  n = jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), 1.0)
  x0 = p - jnp.sum(w * p, axis=-1, keepdims=True) / n
  y0 = g - jnp.sum(w * g, axis=-1, keepdims=True) / n
  s, r = c.fit(*c.cross_moments(x0, y0, w), scale=False)
  e = c.residual(s, r, x0, y0)
  if normalize is None:
    e = e * c.M2MM
  else:
    steps = c.dist(g[..., 1:], g[..., :-1])
    path = jnp.sum(jnp.where(c.windows(real, 2), steps, 0.0), axis=-1)[..., None]
    e = jnp.where(path > 0, 100.0 * e / jnp.where(path > 0, path, 1.0), jnp.nan)
  return c.finish(e, real, return_valid)


@c.jitted("fps", "joints", "return_valid")
def jitter(pred, mask=None, *, fps=c.FPS, joints=None, return_valid=False):
  """Jitter of the predicted world joints (docs/metrics.md#jitter), in units of 10 m/s^3.

  ``j_t = x_{t+3} - 3 x_{t+2} + 3 x_{t+1} - x_t``; ``e_t = fps^3 / 10 * 1/J sum_j |j_tj|``. Not an
  error: only the prediction enters, without alignment, so root motion counts.

  Args:
    pred: ``(..., T, J, 3)`` predicted world joints, metres.
    mask: optional ``(..., T)`` frame mask; an entry counts only if its 4 frames are real.
    fps: frame rate, a positive finite number.
    joints: joints that enter the mean (None: all).
    return_valid: also return the validity mask.

  Returns:
    ``(..., T - 3)`` values in 10 m/s^3.
  """
  x = c.points("pred", pred)
  fps = c.frame_rate(fps)
  frames = c.frame_mask(mask, x.shape[:-2])
  ids = c.joint_ids(joints, x.shape[-2])
  x = c.components(x)
  jerk = x[..., 3:, :] - 3.0 * x[..., 2:-1, :] + 3.0 * x[..., 1:-2, :] - x[..., :-3, :]
  e = c.joint_mean(c.norm(jerk), ids) * (fps**3 / 10.0)
  return c.finish(e, c.windows(frames, 4), return_valid)
