"""The pressure mat: geometry, mat <-> world mapping, contact labels, CoP, load, support polygon.

A leaf module (DESIGN.md §9): it imports JAX and NumPy only.

Conventions (DESIGN.md §1, §3):

* A pressure frame is the raw ``(..., H, W)`` array as stored in ``pressure.npz``, ``H = rows``,
  ``W = cols``, in raw sensor units (0..255 for uint8 data; nothing here divides by 255).
* The *oriented* grid is the raw frame after the geometry's flips: ``flip_h`` reverses the columns,
  ``flip_v`` the rows (``cv2.flip`` codes 1 and 0). Oriented rows run along world +y and oriented
  columns along world +x, and ``origin`` is the world (x, y) of the mat corner with the smallest x
  and y, i.e. the outer corner of oriented cell (0, 0). Oriented cell (i, k) is centred at
  ``origin + ((k + 1/2) s, (i + 1/2) s)``, z = 0, for the cell pitch ``s``.
* Every function takes and returns raw indices and world coordinates (metres); the oriented grid
  is internal.

Contact window (paper §3.4, DESIGN.md §3): the window is ``n = max(1, round(window / cell))``
cells on a side (6 for 0.075 m at 0.0125 m, and at the code head's 0.01314 m like the authors'
6 x 6 slice). It holds the cells whose centres lie in the *half-open* square
``[x' - n s/2, x' + n s/2) x [y' - n s/2, y' + n s/2)``, where ``(x', y')`` is the joint's vertical
projection moved by a thousandth of a cell towards -x and -y: exactly ``n x n`` cells wherever the
projection falls (a closed square would take ``n + 1`` per axis above a cell centre), then clipped
to the mat. The shift only decides the case of a projection exactly above a cell centre, which
for an even ``n`` has the window's edges on cell centres: it then takes ``n/2`` cells on the
-x/-y side and ``n/2 - 1`` on the other, like the authors' ``[p - 3, p + 3)`` slice.

Support polygon: the convex hull of the world-xy *centres* of the cells whose reading is at least
a threshold (METRICS.md "Project defaults"), exact (integer arithmetic on cell indices), as a
fixed number of counter-clockwise vertex slots plus a validity mask.
"""

import dataclasses
import functools
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class MatGeometry:
  """Where a pressure mat's cells lie in the world; hashable, so usable as a static jit argument.

  Attributes:
    name: a label carried into configs and tables.
    rows: ``H``, the number of rows of a raw frame (oriented rows run along world +y).
    cols: ``W``, the number of columns of a raw frame (oriented columns run along world +x).
    cell: the cell pitch in metres (square cells).
    origin: world ``(x, y)`` in metres of the mat corner with the smallest x and y.
    flip_h: the raw frame's columns are reversed relative to world +x.
    flip_v: the raw frame's rows are reversed relative to world +y.
  """

  name: str
  rows: int
  cols: int
  cell: float
  origin: tuple[float, float] = (0.0, 0.0)
  flip_h: bool = False
  flip_v: bool = False

  def __post_init__(self):
    if not isinstance(self.name, str) or not self.name:
      raise ValueError(f"MatGeometry.name must be a non-empty string, got {self.name!r}")
    for field in ("rows", "cols"):
      value = getattr(self, field)
      if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(
          f"MatGeometry {self.name!r}: {field} must be a positive int, got {value!r}"
        )
      object.__setattr__(self, field, int(value))
    try:
      cell = float(self.cell)
    except (TypeError, ValueError):
      cell = math.nan
    if not (math.isfinite(cell) and cell > 0):
      raise ValueError(
        f"MatGeometry {self.name!r}: cell must be a positive size in metres, got {self.cell!r}"
      )
    object.__setattr__(self, "cell", cell)
    try:
      origin = tuple(float(v) for v in self.origin)
    except (TypeError, ValueError):
      origin = ()
    if len(origin) != 2 or not all(math.isfinite(v) for v in origin):
      raise ValueError(
        f"MatGeometry {self.name!r}: origin must be two finite world coordinates "
        f"(x, y) in metres, got {self.origin!r}"
      )
    object.__setattr__(self, "origin", origin)
    for field in ("flip_h", "flip_v"):
      value = getattr(self, field)
      if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"MatGeometry {self.name!r}: {field} must be a bool, got {value!r}")
      object.__setattr__(self, field, bool(value))

  @property
  def shape(self) -> tuple[int, int]:
    """``(rows, cols)``: the ``(H, W)`` of a raw pressure frame."""
    return (self.rows, self.cols)

  @property
  def bounds(self) -> tuple[float, float, float, float]:
    """``(x_min, y_min, x_max, y_max)`` of the mat in world metres."""
    x0, y0 = self.origin
    return (x0, y0, x0 + self.cols * self.cell, y0 + self.rows * self.cell)

  @property
  def center(self) -> tuple[float, float]:
    """World ``(x, y)`` of the mat's centre, metres."""
    x0, y0, x1, y1 = self.bounds
    return ((x0 + x1) / 2, (y0 + y1) / 2)

  def to_dict(self) -> dict:
    """Plain JSON-ready fields; ``get_geometry(d)`` rebuilds the geometry."""
    out = dataclasses.asdict(self)
    out["origin"] = list(self.origin)
    return out


def centered_geometry(
  rows, cols, cell, *, center=(0.0, 0.0), flip_h=False, flip_v=False, name=None
) -> MatGeometry:
  """A mat of ``rows x cols`` cells of ``cell`` metres whose centre is the world xy ``center``.

  E.g. ``centered_geometry(40, 30, 0.05)`` is a coarse 2.0 m x 1.5 m mat over the world origin.
  """
  cx, cy = (float(v) for v in center)
  if name is None:
    name = f"custom_{rows}x{cols}_{cell}m"
  probe = MatGeometry(name, rows, cols, cell)  # validates before the origin arithmetic
  origin = (cx - probe.cols * probe.cell / 2, cy - probe.rows * probe.cell / 2)
  return dataclasses.replace(probe, origin=origin, flip_h=flip_h, flip_v=flip_v)


# The authors' latest code (SMPL.md §8): raw cell (row j, col c) of a (110, 37) frame lies at
# (-0.241 + (36 - c + 1/2) s, 1.099 - (j + 1/2) s). It flips horizontally and counts rows down
# from y = 1.099; with our rows along +y that is both flips and the corner y = 1.099 - 110 s.
_CODE_HEAD_CELL = (0.494 / 37 + 1.422 / 110) / 2

PRESETS = {
  "motionpro_paper": centered_geometry(160, 120, 0.0125, name="motionpro_paper"),
  "motionpro_code_head": MatGeometry(
    "motionpro_code_head",
    110,
    37,
    _CODE_HEAD_CELL,
    origin=(-0.241, 1.099 - 110 * _CODE_HEAD_CELL),
    flip_h=True,
    flip_v=True,
  ),
}
DEFAULT_GEOMETRY = "motionpro_paper"


def get_geometry(spec=DEFAULT_GEOMETRY) -> MatGeometry:
  """A preset name, a ``MatGeometry``, or a mapping of its fields -> ``MatGeometry``.

  Raises:
    ValueError: unknown preset name or bad fields. TypeError: any other kind of ``spec``.
  """
  if isinstance(spec, MatGeometry):
    return spec
  if isinstance(spec, str):
    if spec not in PRESETS:
      raise ValueError(f"unknown mat geometry {spec!r}; presets: {sorted(PRESETS)}")
    return PRESETS[spec]
  if isinstance(spec, Mapping):
    fields = {f.name for f in dataclasses.fields(MatGeometry)}
    unknown = set(spec) - fields
    if unknown:
      raise ValueError(
        f"mat geometry fields {sorted(unknown)} are unknown; expected {sorted(fields)}"
      )
    try:
      return MatGeometry(**spec)
    except TypeError as e:  # a missing required field
      raise ValueError(f"mat geometry {dict(spec)!r}: {e}") from None
  raise TypeError(
    f"mat geometry must be a preset name, a MatGeometry or a mapping, got {type(spec).__name__}"
  )


def validate_frames(geometry, shape, source="pressure") -> None:
  """Check that pressure frames of ``shape`` (``(..., H, W)``, or an array) fit ``geometry``.

  Raises:
    ValueError: naming ``source`` (e.g. the file) when ``(H, W) != (rows, cols)``.
  """
  geometry = get_geometry(geometry)
  shape = tuple(getattr(shape, "shape", shape))
  if len(shape) < 2 or shape[-2:] != geometry.shape:
    got = "x".join(map(str, shape[-2:])) if len(shape) >= 2 else f"shape {shape}"
    hint = " (transposed?)" if shape[-2:] == geometry.shape[::-1] else ""
    raise ValueError(
      f"{source}: pressure frames are {got} (rows x cols){hint} but mat geometry "
      f"{geometry.name!r} has {geometry.rows}x{geometry.cols} cells"
    )


def window_cells(geometry, window=0.075) -> int:
  """Side of the contact window in cells: ``max(1, round(window / cell))`` (half rounds up)."""
  geometry = get_geometry(geometry)
  try:
    ok = not isinstance(window, bool) and math.isfinite(float(window)) and float(window) > 0
  except (TypeError, ValueError):
    ok = False
  if not ok:
    raise ValueError(f"window must be a positive size in metres, got {window!r}")
  # The 1e-9 keeps a ratio such as 0.075 / 0.05 = 1.4999999999999998 on the intended side.
  return max(1, int(math.floor(float(window) / geometry.cell + 0.5 + 1e-9)))


# --- mat <-> world -------------------------------------------------------------------------------


@functools.cache
def _axis_centers(geometry: MatGeometry, oriented=False) -> tuple[np.ndarray, np.ndarray]:
  """World y of each row ``(H,)`` and world x of each column ``(W,)``, float64.

  Raw rows and columns by default; ``oriented`` gives them before the flips.
  """
  x0, y0 = geometry.origin
  ys = y0 + (np.arange(geometry.rows) + 0.5) * geometry.cell
  xs = x0 + (np.arange(geometry.cols) + 0.5) * geometry.cell
  if not oriented:
    ys = ys[::-1] if geometry.flip_v else ys
    xs = xs[::-1] if geometry.flip_h else xs
  return ys, xs


def cell_centers(geometry) -> jax.Array:
  """``(H, W, 3)`` world position (metres, z = 0) of the centre of each raw cell ``(r, c)``."""
  geometry = get_geometry(geometry)
  ys, xs = _axis_centers(geometry)
  grid = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], 0.0), axis=-1)
  return jnp.asarray(grid, dtype=jnp.float32)


def _oriented_coords(geometry, xy):
  """World ``(..., 2)`` -> oriented ``(col, row)`` in cell units, cell edges at integers."""
  xy = jnp.asarray(xy)
  if xy.shape[-1:] != (2,):
    raise ValueError(f"xy must have shape (..., 2) (world x, y in metres), got {xy.shape}")
  u = (xy[..., 0] - geometry.origin[0]) / geometry.cell
  v = (xy[..., 1] - geometry.origin[1]) / geometry.cell
  return u, v


def world_to_cell(geometry, xy, *, nearest=False):
  """World xy ``(..., 2)`` (metres) -> raw ``(row, col)``, each ``(...)``.

  Args:
    geometry: a ``MatGeometry`` or preset name.
    xy: world points; a z column must be sliced off first.
    nearest: False gives float indices at which integers are cell centres (the exact inverse of
      ``cell_centers``); True gives the int32 index of the nearest cell centre, which for a point
      off the mat is the border cell nearest to it (test with ``in_mat``).
  """
  geometry = get_geometry(geometry)
  u, v = _oriented_coords(geometry, xy)
  if nearest:
    k = jnp.clip(jnp.floor(u), 0, geometry.cols - 1).astype(jnp.int32)
    i = jnp.clip(jnp.floor(v), 0, geometry.rows - 1).astype(jnp.int32)
    last_k, last_i = geometry.cols - 1, geometry.rows - 1
  else:
    k, i = u - 0.5, v - 0.5
    last_k, last_i = geometry.cols - 1.0, geometry.rows - 1.0
  col = last_k - k if geometry.flip_h else k
  row = last_i - i if geometry.flip_v else i
  return row, col


def in_mat(geometry, xy) -> jax.Array:
  """``(..., 2)`` world xy -> ``(...)`` bool: inside the mat's closed rectangle."""
  geometry = get_geometry(geometry)
  u, v = _oriented_coords(geometry, xy)
  return (u >= 0) & (u <= geometry.cols) & (v >= 0) & (v <= geometry.rows)


def _as_frames(pressure, geometry, name="pressure"):
  """Readings as a float array (integer readings become float32, exact below 2**24)."""
  pressure = jnp.asarray(pressure)
  validate_frames(geometry, pressure.shape, source=name)
  if not jnp.issubdtype(pressure.dtype, jnp.floating):
    pressure = pressure.astype(jnp.float32)
  return pressure


def _oriented(geometry, frames):
  """Raw ``(..., H, W)`` -> oriented (rows along +y, columns along +x)."""
  if geometry.flip_h:
    frames = jnp.flip(frames, axis=-1)
  if geometry.flip_v:
    frames = jnp.flip(frames, axis=-2)
  return frames


# --- contact labels ------------------------------------------------------------------------------


# For an even window a projection exactly above a cell centre puts the window's edges exactly on
# cell centres, where float rounding of the projection would pick between the two symmetric
# windows; shifting the square by a thousandth of a cell towards -x, -y (far above float32 noise
# for mats up to ~10^4 cells) makes that case take the authors' [p - n/2, p + n/2).
_WINDOW_SHIFT = 1e-3


@functools.partial(jax.jit, static_argnames=("geometry", "window"))
def window_sum(pressure, xy, geometry, *, window=0.075):
  """The paper's ``P_j``: readings summed over the contact window around each point.

  The window is ``window_cells(geometry, window)`` cells on a side, holds the cells whose centres
  lie in the half-open square of that side centred on the point, and is clipped to the mat
  (module docstring), so a point far off the mat sums to 0.

  Args:
    pressure: ``(..., H, W)`` raw readings (any real dtype).
    xy: ``(..., J, 2)`` world points in metres (e.g. joints' vertical projections); leading dims
      broadcast against the pressure's.
    geometry: ``MatGeometry`` or preset name (static).
    window: window side in metres (static), converted to whole cells per geometry.

  Returns:
    ``(..., J)`` sums in the readings' units (float; exact for integer readings below 2**24).
  """
  geometry = get_geometry(geometry)
  frames = _oriented(geometry, _as_frames(pressure, geometry))
  xy = jnp.asarray(xy)
  if xy.ndim < 2 or xy.shape[-1] != 2:
    raise ValueError(f"xy must have shape (..., J, 2) in metres, got {xy.shape}")
  try:
    lead = jnp.broadcast_shapes(frames.shape[:-2], xy.shape[:-2])
  except ValueError:
    raise ValueError(
      f"pressure leading dims {frames.shape[:-2]} and point leading dims "
      f"{xy.shape[:-2]} do not broadcast"
    ) from None
  frames = jnp.broadcast_to(frames, lead + frames.shape[-2:])
  xy = jnp.broadcast_to(xy, lead + xy.shape[-2:])
  n = window_cells(geometry, window)
  u, v = _oriented_coords(geometry, xy)

  def band(coord, size):
    # Centres k + 1/2 in [c - n/2, c + n/2) with c = coord - _WINDOW_SHIFT  <=>  k in [k0, k0 + n);
    # the arange's range is the clip to the mat.
    k0 = jnp.ceil(coord - _WINDOW_SHIFT - (n + 1) / 2)
    k = jnp.arange(size, dtype=coord.dtype)
    return ((k >= k0[..., None]) & (k < k0[..., None] + n)).astype(frames.dtype)

  # Two masked contractions instead of a summed-area table: no cancellation for float readings,
  # exact for integer readings; HIGHEST keeps GPUs from rounding readings to TF32.
  hi = jax.lax.Precision.HIGHEST
  per_col = jnp.einsum("...hw,...jh->...jw", frames, band(v, geometry.rows), precision=hi)
  return jnp.einsum("...jw,...jw->...j", per_col, band(u, geometry.cols), precision=hi)


@functools.partial(jax.jit, static_argnames=("geometry", "window"))
def contact_labels(pressure, joints, geometry, *, tau1=1.0, tau2=0.15, window=0.075):
  """The paper's contact rule (§3.4): ``P_j >= tau1`` and ``z_j <= tau2``, on the mat only.

  ``P_j`` is ``window_sum`` at the joint's vertical projection. A joint whose projection is off
  the mat (``in_mat`` False) is never in contact, whatever its clipped window holds.

  Args:
    pressure: ``(..., H, W)`` raw readings (any real dtype).
    joints: ``(..., J, 3)`` world joints in metres (z-up, floor at 0); leading dims broadcast
      against the pressure's.
    geometry: ``MatGeometry`` or preset name (static).
    tau1: threshold on ``P_j`` in raw units (1: any non-zero reading, DESIGN.md §3).
    tau2: maximum joint height (world z) in metres.
    window: window side in metres (static), converted to whole cells per geometry.

  Returns:
    ``(..., J)`` bool.
  """
  joints = jnp.asarray(joints)
  if joints.ndim < 2 or joints.shape[-1] != 3:
    raise ValueError(f"joints must have shape (..., J, 3) in metres, got {joints.shape}")
  xy = joints[..., :2]
  p_j = window_sum(pressure, xy, geometry, window=window)
  on_mat = in_mat(geometry, xy)
  return on_mat & (p_j >= tau1) & jnp.broadcast_to(joints[..., 2] <= tau2, p_j.shape)


# --- centre of pressure, load --------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("geometry", "return_valid"))
def center_of_pressure(pressure, geometry, *, return_valid=False):
  """Reading-weighted mean of the cell centres: ``(..., H, W) -> (..., 2)`` world xy, metres.

  Empty frames (total reading 0) give NaN, with a finite zero gradient.

  Args:
    pressure: raw readings ``(..., H, W)`` (non-negative).
    geometry: ``MatGeometry`` or preset name (static).
    return_valid: also return the ``(...)`` bool mask of frames with a positive total.
  """
  geometry = get_geometry(geometry)
  frames = _as_frames(pressure, geometry)
  ys, xs = (jnp.asarray(a, frames.dtype) for a in _axis_centers(geometry))
  total = jnp.sum(frames, axis=(-2, -1))
  valid = total > 0
  safe = jnp.where(valid, total, 1.0)
  # The centres are separable (x depends on the column only, y on the row only).
  cx = jnp.sum(jnp.sum(frames, axis=-2) * xs, axis=-1) / safe
  cy = jnp.sum(jnp.sum(frames, axis=-1) * ys, axis=-1) / safe
  cop = jnp.where(valid[..., None], jnp.stack([cx, cy], axis=-1), jnp.nan)
  return (cop, valid) if return_valid else cop


def load(pressure, geometry, calibration=0.25):
  """Total vertical load in newtons, ``(..., H, W) -> (...)``: sum of readings x calibration.

  Args:
    pressure: raw readings ``(..., H, W)``.
    geometry: ``MatGeometry`` or preset name (checks the frame shape).
    calibration: newtons per raw unit per cell (0.25 for the synthetic sensor, DESIGN.md §3).
  """
  geometry = get_geometry(geometry)
  return jnp.sum(_as_frames(pressure, geometry), axis=(-2, -1)) * calibration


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
