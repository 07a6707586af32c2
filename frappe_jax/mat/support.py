"""The support polygon of a pressure frame and point-to-polygon distances.

Support polygon: the convex hull of the world-xy *centres* of the cells whose reading is at least
a threshold (docs/metrics.md#project-defaults), exact (integer arithmetic on cell indices), as a
fixed number of counter-clockwise vertex slots plus a validity mask.

The polygon routines (``nearest_point_on_polygon``, ``point_polygon_distance``) are general convex
geometry on the slots-plus-mask layout; ``support_polygon`` ties them to the mat.
"""

import functools
import math

import jax
import jax.numpy as jnp

from .geometry import _as_frames, _axis_centers, _oriented, get_geometry

# --- support polygon -----------------------------------------------------------------------------


@functools.cache
def max_hull_vertices(rows: int, cols: int) -> int:
  """An upper bound on the vertex count of the convex hull of any set of cells of the grid.

  The edges of a convex lattice polygon are distinct primitive directions ``p_k`` (times integer
  lengths) whose x and y components sum in absolute value to twice its width and twice its
  height, so ``sum_k |p_k|_1 <= 2 (cols - 1) + 2 (rows - 1)``; the bound is the largest number of
  distinct primitive vectors that fit that L1 budget (there are ``4 phi(d)`` of L1 norm ``d``).
  It is tight for 2 x 2 to 4 x 4 grids (4, 6, 8; the tests enumerate every subset) and is 95 for
  the 160 x 120 mat.
  """
  budget = 2 * (rows - 1) + 2 * (cols - 1)
  count, cost, d = 0, 0, 1
  while True:
    n_d = 4 * sum(1 for a in range(1, d + 1) if math.gcd(a, d) == 1)
    if cost + n_d * d > budget:
      count += (budget - cost) // d
      break
    count, cost, d = count + n_d, cost + n_d * d, d + 1
  # At most two extreme cells per row (and per column) can be vertices.
  return max(1, min(count, 2 * min(rows, cols)))


def _reduce_last(x, pairwise, reduce):
  """``reduce`` over the last axis, first halving it with ``pairwise`` while its length is even.

  XLA:CPU vectorises a reduction along the minor axis poorly (about 10x slower than this for
  1280 x 160 x 120 cells); elementwise halving does the bulk of the work in wide SIMD operations.
  """
  while x.shape[-1] % 2 == 0 and x.shape[-1] > 16:
    half = x.shape[-1] // 2
    x = pairwise(x[..., :half], x[..., half:])
  return reduce(x, axis=-1)


def _push(stack, top, px, py, sign, active):
  """One step of Andrew's monotone chain on a batch of stacks (exact integer arithmetic).

  Pops the top while the turn ``(s[top-1], s[top], p)`` is not strictly ``sign`` (+1 left,
  -1 right), then pushes ``p``. The pops are a batched while loop, so a step costs
  ``O(B x pops)`` rather than ``O(B x S)``. Frames whose row has no loaded cell (``active``
  False) keep their stack.

  Args:
    stack: ``(B, S, 2)`` int32 points ``(col, row)``; entries above ``top`` are stale.
    top: ``(B,)`` index of the top entry, -1 for an empty stack.
    px, py: ``(B,)`` the new point; sign: +1 or -1; active: ``(B,)`` bool.
  """
  batch = jnp.arange(stack.shape[0])
  point = jnp.stack([px, py], axis=-1)

  def must_pop(t):
    a = stack[batch, jnp.maximum(t - 1, 0)]
    b = stack[batch, jnp.maximum(t, 0)]
    turn = (b[:, 0] - a[:, 0]) * (py - b[:, 1]) - (b[:, 1] - a[:, 1]) * (px - b[:, 0])
    return active & (t >= 1) & (sign * turn <= 0)

  top = jax.lax.while_loop(lambda t: jnp.any(must_pop(t)), lambda t: t - must_pop(t), top)
  new_top = jnp.where(active, top + 1, top)
  slot = jnp.where(active, new_top, stack.shape[1])  # out of range: dropped
  return stack.at[batch, slot].set(point, mode="drop"), new_top


@functools.partial(jax.jit, static_argnames=("geometry", "max_vertices"))
def support_polygon(pressure, geometry, threshold=1.0, max_vertices=None):
  """Convex hull (world xy) of the centres of the cells whose reading is at least ``threshold``.

  Exact: only the leftmost and rightmost loaded cell of each oriented row can be a vertex, so a
  scan over the rows runs the monotone chain on the right extremes (the hull's right side) and
  the left extremes (its left side) in integer cell indices; no sorting, no float predicates.

  Args:
    pressure: raw readings ``(..., H, W)``.
    geometry: ``MatGeometry`` or preset name (static).
    threshold: minimum reading of a cell of the support region (raw units).
    max_vertices: number ``K`` of vertex slots (static). The default ``max_hull_vertices(H, W)``
      (95 for the 160 x 120 mat) is never exceeded; with a smaller ``K`` the vertices past the
      ``K``-th are dropped (an inner approximation).

  Returns:
    ``points (..., K, 2)`` world xy in metres, the hull's vertices counter-clockwise starting at
    the lowest-y, lowest-x one, without repeats or collinear points; and ``valid (..., K)`` bool,
    True on the first ``n`` slots for a hull of ``n`` vertices (1: a single cell, 2: a segment,
    0: an empty frame). Unused slots repeat the first vertex (zeros for an empty frame), so every
    entry is finite.
  """
  geometry = get_geometry(geometry)
  frames = _as_frames(pressure, geometry)
  lead = frames.shape[:-2]
  h, w = geometry.shape
  loaded = _oriented(geometry, frames >= threshold).reshape(-1, h, w)
  bound = max_hull_vertices(h, w)
  k_out = bound if max_vertices is None else int(max_vertices)
  if k_out < 1:
    raise ValueError(f"max_vertices must be a positive int, got {max_vertices!r}")

  cols = jnp.arange(w, dtype=jnp.int32)
  any_row = jnp.any(loaded, axis=-1)  # (B, H)
  left = _reduce_last(jnp.where(loaded, cols, w), jnp.minimum, jnp.min)
  right = _reduce_last(jnp.where(loaded, cols, -1), jnp.maximum, jnp.max)
  b = loaded.shape[0]
  # Each stack holds a strictly convex lattice chain (at most one point per row), so `bound`
  # entries suffice.
  size = min(h, bound)
  empty = (jnp.zeros((b, size, 2), jnp.int32), jnp.full((b,), -1, jnp.int32))

  def step(carry, row):
    (rs, rt), (ls, lt) = carry
    active, xl, xr, i = row
    iy = jnp.full_like(xl, i)
    return (_push(rs, rt, xr, iy, 1, active), _push(ls, lt, xl, iy, -1, active)), None

  xs = (any_row.T, left.T, right.T, jnp.arange(h, dtype=jnp.int32))
  ((rs, rt), (ls, lt)), _ = jax.lax.scan(step, (empty, empty), xs)

  # Counter-clockwise: bottom-left, the right chain upwards, then the left chain downwards.
  def at(stack, idx):
    return jnp.take_along_axis(stack, idx[:, None, None], axis=1)[:, 0]

  nonempty = lt >= 0
  bottom_split = jnp.any(ls[:, 0] != rs[:, 0], axis=-1)
  top_split = jnp.any(at(ls, lt) != at(rs, rt), axis=-1)
  j = jnp.arange(size)[None, :]
  cand = jnp.concatenate([ls[:, :1], rs, ls[:, :0:-1]], axis=1)  # (B, 2 size, 2)
  j_left = j[:, :0:-1]
  ok = jnp.concatenate(
    [
      nonempty[:, None],
      (j <= rt[:, None]) & ((j > 0) | bottom_split[:, None]),
      (j_left <= lt[:, None]) & ((j_left < lt[:, None]) | top_split[:, None]),
    ],
    axis=1,
  )
  pos = jnp.where(ok, jnp.cumsum(ok, axis=1) - 1, k_out)
  batch = jnp.arange(b)[:, None]
  slots = jnp.zeros((b, k_out, 2), jnp.int32).at[batch, pos].set(cand, mode="drop")
  count = jnp.minimum(jnp.sum(ok, axis=1), k_out)
  valid = jnp.arange(k_out)[None, :] < count[:, None]
  slots = jnp.where(valid[..., None], slots, slots[:, :1])
  # The same numbers as `cell_centers` gives for those cells.
  y_of, x_of = (jnp.asarray(a, jnp.float32) for a in _axis_centers(geometry, oriented=True))
  points = jnp.stack([x_of[slots[..., 0]], y_of[slots[..., 1]]], axis=-1)
  points = jnp.where(nonempty[:, None, None], points, 0.0)
  return points.reshape(lead + (k_out, 2)), valid.reshape(lead + (k_out,))


def _edge_feet(xy, points, valid):
  """Closest points of each polygon edge to ``xy``: ``foot (..., K, 2)``, squared gaps
  ``(..., K)`` (inf for invalid slots), ``inside (...)`` and the vertex count ``(...)``."""
  k = points.shape[-2]
  idx = jnp.arange(k)
  # Each valid vertex's successor: the next valid slot, cyclically.
  marked = jnp.where(valid, idx, k)
  shifted = jnp.concatenate([marked[..., 1:], jnp.full_like(marked[..., :1], k)], axis=-1)
  later = jax.lax.cummin(shifted, axis=valid.ndim - 1, reverse=True)
  nxt = jnp.where(later < k, later, jnp.min(marked, axis=-1, keepdims=True))
  nxt = jnp.where(valid, nxt, idx)  # invalid slots: zero-length edges, masked below anyway
  a = points
  edge = jnp.take_along_axis(points, nxt[..., None], axis=-2) - a
  rel = xy[..., None, :] - a
  length2 = jnp.sum(edge * edge, axis=-1)
  t = jnp.clip(jnp.sum(rel * edge, axis=-1) / jnp.where(length2 > 0, length2, 1.0), 0.0, 1.0)
  gap = rel - t[..., None] * edge
  gap2 = jnp.where(valid, jnp.sum(gap * gap, axis=-1), jnp.inf)
  cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]
  n_valid = jnp.sum(valid, axis=-1)
  inside = (n_valid >= 3) & (
    jnp.all(~valid | (cross >= 0), axis=-1) | jnp.all(~valid | (cross <= 0), axis=-1)
  )
  return a + t[..., None] * edge, gap2, inside, n_valid


@jax.jit
def nearest_point_on_polygon(xy, points, valid):
  """The point of a convex polygon nearest to ``xy``: ``xy`` itself inside, else on the boundary.

  Arguments as for ``point_polygon_distance`` (same shapes, no broadcasting of ``xy`` beyond the
  polygon's leading dims); ``(..., 2)``, undefined (a vertex) for an empty polygon.
  """
  foot, gap2, inside, _ = _edge_feet(xy, points, valid)
  best = jnp.take_along_axis(foot, jnp.argmin(gap2, axis=-1)[..., None, None], axis=-2)[..., 0, :]
  return jnp.where(inside[..., None], xy, best)


@functools.partial(jax.jit, static_argnames=("return_valid",))
def point_polygon_distance(xy, points, valid, *, return_valid=False):
  """Distance from a point to a convex polygon: 0 inside or on it, else to the nearest edge.

  Args:
    xy: ``(..., 2)`` points.
    points: ``(..., K, 2)`` polygon vertices in order (either orientation), e.g. from
      ``support_polygon``; leading dims broadcast against ``xy``'s.
    valid: ``(..., K)`` bool, which slots are vertices (any subset, kept in slot order). One vertex
      is a point, two a segment; three or more must form a strictly convex polygon.
    return_valid: also return the ``(...)`` bool mask of non-empty polygons.

  Returns:
    ``(...)`` distances in the units of ``xy``; NaN where no slot is valid. Gradients are finite
    everywhere (zero inside the polygon).
  """
  xy = jnp.asarray(xy)
  points = jnp.asarray(points)
  valid = jnp.asarray(valid, bool)
  if (
    xy.shape[-1:] != (2,)
    or points.ndim < 2
    or points.shape[-1] != 2
    or valid.shape[-1:] != points.shape[-2:-1]
  ):
    raise ValueError(
      f"expected xy (..., 2), points (..., K, 2) and valid (..., K); got "
      f"{xy.shape}, {points.shape} and {valid.shape}"
    )
  try:
    lead = jnp.broadcast_shapes(xy.shape[:-1], points.shape[:-2], valid.shape[:-1])
  except ValueError:
    raise ValueError(
      f"leading dims of xy {xy.shape}, points {points.shape} and valid "
      f"{valid.shape} do not broadcast"
    ) from None
  xy = jnp.broadcast_to(xy, lead + (2,))
  points = jnp.broadcast_to(points, lead + points.shape[-2:])
  valid = jnp.broadcast_to(valid, lead + valid.shape[-1:])
  _, gap2, inside, n_valid = _edge_feet(xy, points, valid)
  d2 = jnp.min(gap2, axis=-1)
  nonempty = n_valid > 0
  positive = nonempty & ~inside & (d2 > 0)
  dist = jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)
  dist = jnp.where(nonempty, dist, jnp.nan)
  return (dist, nonempty) if return_valid else dist
