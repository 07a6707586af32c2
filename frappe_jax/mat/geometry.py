"""The mat's geometry: presets, validation and the mat <-> world mapping.

Conventions (docs/data.md#geometry):

* A pressure frame is the raw ``(..., H, W)`` array as stored in ``pressure.npz``, ``H = rows``,
  ``W = cols``, in raw sensor units (0..255 for uint8 data; nothing here divides by 255).
* The *oriented* grid is the raw frame after the geometry's flips: ``flip_h`` reverses the columns,
  ``flip_v`` the rows (``cv2.flip`` codes 1 and 0). Oriented rows run along world +y and oriented
  columns along world +x, and ``origin`` is the world (x, y) of the mat corner with the smallest x
  and y, i.e. the outer corner of oriented cell (0, 0). Oriented cell (i, k) is centred at
  ``origin + ((k + 1/2) s, (i + 1/2) s)``, z = 0, for the cell pitch ``s``.
* Every function takes and returns raw indices and world coordinates (metres); the oriented grid
  is internal.
"""

import dataclasses
import functools
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _checks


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
    where = f"MatGeometry {self.name!r}:"
    for field in ("rows", "cols"):
      object.__setattr__(self, field, _checks.integer(getattr(self, field), f"{where} {field}"))
    object.__setattr__(
      self, "cell", _checks.positive(self.cell, f"{where} cell", what="size in metres")
    )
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


# The authors' latest code (docs/data.md#geometry-presets): raw cell (row j, col c) of a (110, 37)
# frame lies at (-0.241 + (36 - c + 1/2) s, 1.099 - (j + 1/2) s). It flips horizontally and counts
# rows down from y = 1.099; with our rows along +y that is both flips and the corner
# y = 1.099 - 110 s.
_CODE_HEAD_CELL = (0.494 / 37 + 1.422 / 110) / 2

# The authors' first commit, written for (N, 160, 120) frames: cell 2.0 / 160 = 12.5 mm, and after
# both cv2.flips, flipped cell (row j, col i) at ((i + 1/2) s, -(j + 1/2) s). Undoing the flips, raw
# cell (r, c) lies at ((119 - c + 1/2) s, -2.0 + (r + 1/2) s): columns reversed, rows along +y from
# y = -2.0, i.e. flip_h only and the corner (0, -2.0).
PRESETS = {
  "motionpro_paper": centered_geometry(160, 120, 0.0125, name="motionpro_paper"),
  "motionpro_code_init": MatGeometry(
    "motionpro_code_init", 160, 120, 0.0125, origin=(0.0, -2.0), flip_h=True, flip_v=False
  ),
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
  window = _checks.positive(window, "window", what="size in metres")
  # The 1e-9 keeps a ratio such as 0.075 / 0.05 = 1.4999999999999998 on the intended side.
  return max(1, int(math.floor(window / geometry.cell + 0.5 + 1e-9)))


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
