"""Humanoid-table metrics: discrete Fréchet distance, support-region errors, completeness.

MPJPE-H and MPJPE-R are ``mpjpe`` on the human and on the robot keypoints (``evaluate`` wires
them). E_com and E_cop measure a ground point against the support region of the same frame: the
convex hull, in world xy, of the mat cells whose reading reaches a threshold
(``frappe_jax.mat.support_polygon``; docs/metrics.md#e_com-and-e_cop).
"""

import jax
import jax.numpy as jnp

from frappe_jax import mat

from . import _common as c


@c.jitted()
def frechet(p, q, *, p_len=None, q_len=None):
  """Discrete Fréchet distance between curves ``P (..., n, d)`` and ``Q (..., m, d)``
  (docs/metrics.md#discrete-frechet-distance).

  Eiter and Mannila's coupling recurrence ``ca[i, j] = max(min(ca[i-1, j], ca[i-1, j-1],
  ca[i, j-1]), |P_i - Q_j|)``, evaluated one anti-diagonal ``i + j = k`` per ``lax.scan`` step:
  ``n + m - 1`` sequential steps of ``O(n d)`` vectorised work and ``O(n)`` memory (no ``n x m``
  matrix). Unequal lengths are allowed.

  Args:
    p: ``(..., n, d)`` first curve (any units; the result is in the same units).
    q: ``(..., m, d)`` second curve; leading dims broadcast against ``p``'s.
    p_len: optional ``(...)`` int number of leading points of ``p`` that belong to the curve
      (the rest is padding), default ``n``; likewise ``q_len``. So padded curves of different
      lengths share one compiled function.

  Returns:
    ``(...)`` distances; NaN where a length is below 1.
  """
  p = c.float_array("p", p)
  q = c.float_array("q", q)
  if p.ndim < 2 or q.ndim < 2 or p.shape[-1] != q.shape[-1]:
    raise ValueError(
      f"p and q must have shapes (..., n, d) and (..., m, d), got {p.shape} and {q.shape}"
    )
  dtype = jnp.result_type(p, q)
  p, q = p.astype(dtype), q.astype(dtype)
  n, m = p.shape[-2], q.shape[-2]
  p_len = jnp.asarray(n if p_len is None else p_len, jnp.int32)
  q_len = jnp.asarray(m if q_len is None else q_len, jnp.int32)
  lead = jnp.broadcast_shapes(p.shape[:-2], q.shape[:-2], p_len.shape, q_len.shape)
  p_len, q_len = jnp.broadcast_to(p_len, lead), jnp.broadcast_to(q_len, lead)
  p, q = jnp.broadcast_to(p, lead + p.shape[-2:]), jnp.broadcast_to(q, lead + q.shape[-2:])
  i = jnp.arange(n)
  target = p_len + q_len - 2
  row = jnp.clip(p_len - 1, 0, n - 1)[..., None]
  inf = jnp.asarray(jnp.inf, dtype)

  def shift(x):  # the value at i - 1 for each i
    return jnp.concatenate([jnp.full_like(x[..., :1], jnp.inf), x[..., :-1]], axis=-1)

  def step(carry, k):
    prev1, prev2, res = carry  # couplings on the diagonals k - 1 and k - 2, indexed by i
    j = k - i
    inside = (j >= 0) & (j < m)
    d = jnp.sqrt(jnp.sum(jnp.square(p - jnp.take(q, jnp.clip(j, 0, m - 1), axis=-2)), axis=-1))
    best = jnp.minimum(jnp.minimum(shift(prev1), shift(prev2)), prev1)
    best = jnp.where((i == 0) & (j == 0), -inf, best)
    ca = jnp.where(inside, jnp.maximum(best, d), inf)
    res = jnp.where(k == target, jnp.take_along_axis(ca, row, axis=-1)[..., 0], res)
    return (ca, prev1, res), None

  full = jnp.full(lead + (n,), inf)
  init = (full, full, jnp.full(lead, jnp.nan, dtype))
  (_, _, res), _ = jax.lax.scan(step, init, jnp.arange(n + m - 1))
  return jnp.where((p_len >= 1) & (q_len >= 1), res, jnp.nan)


def _polygon_centroid(points, valid):
  """Area centroid of a convex polygon (vertices in order, any subset valid); if flat, the mean."""
  # Valid vertices first, in order, the unused slots repeating the first one: the cyclic shoelace
  # sum over all slots is then the polygon's.
  order = jnp.argsort(~valid, axis=-1, stable=True)
  pts = jnp.take_along_axis(points, order[..., None], axis=-2)
  count = jnp.sum(valid, axis=-1)
  used = jnp.arange(points.shape[-2]) < count[..., None]
  pts = jnp.where(used[..., None], pts, pts[..., :1, :])
  rel = pts - pts[..., :1, :]  # relative to a vertex: float32 keeps the digits of a small polygon
  nxt = jnp.roll(rel, -1, axis=-2)
  cross = rel[..., 0] * nxt[..., 1] - rel[..., 1] * nxt[..., 0]
  area2 = jnp.sum(cross, axis=-1)
  cen = (
    jnp.sum((rel + nxt) * cross[..., None], axis=-2)
    / (3.0 * jnp.where(area2 != 0, area2, 1.0))[..., None]
  )
  mean = jnp.sum(jnp.where(used[..., None], rel, 0.0), -2) / jnp.maximum(count, 1)[..., None]
  flat = jnp.abs(area2) <= 1e-12 * jnp.max(jnp.sum(rel * rel, -1), -1)
  out = jnp.where(flat[..., None], mean, cen) + pts[..., 0, :]
  return jnp.where((count > 0)[..., None], out, jnp.nan)


def _support_error(xy, support_points, support_valid, mask, mode, return_valid):
  xy = c.float_array("xy", xy)
  if xy.ndim < 2 or xy.shape[-1] not in (2, 3):
    raise ValueError(f"xy must have shape (..., T, 2) (or (..., T, 3), z ignored), got {xy.shape}")
  xy = xy[..., :2]
  pts = c.float_array("support_points", support_points)
  valid = jnp.asarray(support_valid, bool)
  if pts.shape[:-2] != xy.shape[:-1] or pts.shape[-1] != 2 or valid.shape != pts.shape[:-1]:
    raise ValueError(
      f"support_points must be {xy.shape[:-1] + ('K', 2)} and support_valid "
      f"{xy.shape[:-1] + ('K',)}, got {pts.shape} and {valid.shape}"
    )
  if mode == "outside":
    d = mat.point_polygon_distance(xy, pts.astype(xy.dtype), valid)
  elif mode == "centroid":
    d = jnp.linalg.norm(xy - _polygon_centroid(pts.astype(xy.dtype), valid), axis=-1)
  else:
    raise ValueError(f"mode must be 'outside' or 'centroid', got {mode!r}")
  return c.finish(d * c.M2MM, c.frame_mask(mask, d.shape), return_valid)


@c.jitted("mode", "return_valid")
def com_support_error(
  xy, support_points, support_valid, mask=None, *, mode="outside", return_valid=False
):
  """E_com: distance of the body's centre-of-mass ground projection to the support region, mm.

  Args:
    xy: ``(..., T, 2)`` world xy of the centre of mass (``(..., T, 3)`` accepted, z ignored),
      metres; e.g. from ``frappe_jax.body.center_of_mass`` of the predicted body.
    support_points: ``(..., T, K, 2)`` support-polygon vertices in order (``mat.support_polygon``).
    support_valid: ``(..., T, K)`` which vertex slots are used.
    mask: optional ``(..., T)`` frame mask.
    mode: ``"outside"`` (default): 0 inside the polygon, else the distance to it;
      ``"centroid"``: distance to the polygon's area centroid (the paper leaves it open).
    return_valid: also return the validity mask.

  Returns:
    ``(..., T)`` distances in mm; NaN and invalid where the support region is empty (flight).
  """
  return _support_error(xy, support_points, support_valid, mask, mode, return_valid)


@c.jitted("mode", "return_valid")
def cop_support_error(
  xy, support_points, support_valid, mask=None, *, mode="outside", return_valid=False
):
  """E_cop: distance of a centre of pressure to the support region, mm (as ``com_support_error``).

  ``xy`` is a measured CoP ``(..., T, 2)`` (``mat.center_of_pressure``, or a robot's foot-sensor
  CoP). Note that the mat's own CoP is a reading-weighted mean of cell centres, so with
  ``mode="outside"`` it lies in the hull of the loaded cells and E_cop is 0 whenever the support
  threshold does not exceed the smallest non-zero reading; ``mode="centroid"`` is informative
  there.
  """
  return _support_error(xy, support_points, support_valid, mask, mode, return_valid)


@c.jitted("return_valid")
def completeness(completed, mask=None, *, return_valid=False):
  """Completeness: 100 for each sequence (or frame) executed without a fall, else 0, in %.

  Args:
    completed: ``(..., N)`` bool or 0/1 per sequence (or frame) entry.
    mask: optional ``(..., N)`` mask of entries that count.
    return_valid: also return the validity mask.

  Returns:
    ``(..., N)`` entries in % (their pooled mean is the completeness).
  """
  done = jnp.asarray(completed)
  if done.ndim < 1:
    raise ValueError(f"completed must have shape (..., N), got {done.shape}")
  e = jnp.where(done > 0.5, 100.0, 0.0).astype(jnp.result_type(float))
  return c.finish(e, c.frame_mask(mask, e.shape), return_valid)
