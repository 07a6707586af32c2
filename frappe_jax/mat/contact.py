"""Contact labels (the paper's rule), centre of pressure and the total force on the mat.

Contact window (paper §3.4, docs/data.md#contact-labels): the window is
``n = max(1, round(window / cell))`` cells on a side (6 for 0.075 m at 0.0125 m, and at the code
head's 0.01314 m like the authors' 6 x 6 slice). It holds the cells whose centres lie in the
*half-open* square ``[x' - n s/2, x' + n s/2) x [y' - n s/2, y' + n s/2)``, where ``(x', y')`` is
the joint's vertical projection moved by a thousandth of a cell towards -x and -y: exactly ``n x n``
cells wherever the projection falls (a closed square would take ``n + 1`` per axis above a cell
centre), then clipped to the mat. The shift only decides the case of a projection exactly above a
cell centre, which for an even ``n`` has the window's edges on cell centres: it then takes ``n/2``
cells on the -x/-y side and ``n/2 - 1`` on the other, like the authors' ``[p - 3, p + 3)`` slice.
"""

import functools

import jax
import jax.numpy as jnp

from .geometry import (
  _as_frames,
  _axis_centers,
  _oriented,
  _oriented_coords,
  get_geometry,
  in_mat,
  window_cells,
)

# --- contact labels ------------------------------------------------------------------------------


# The window's shift towards -x, -y in cells (module docstring); far above float32 noise for mats
# up to ~10^4 cells.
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
  """The paper's contact rule (paper §3.4): ``P_j >= tau1`` and ``z_j <= tau2``, on the mat only.

  ``P_j`` is ``window_sum`` at the joint's vertical projection. A joint whose projection is off
  the mat (``in_mat`` False) is never in contact, whatever its clipped window holds.

  Args:
    pressure: ``(..., H, W)`` raw readings (any real dtype).
    joints: ``(..., J, 3)`` world joints in metres (z-up, floor at 0); leading dims broadcast
      against the pressure's.
    geometry: ``MatGeometry`` or preset name (static).
    tau1: threshold on ``P_j`` in raw units (1: any non-zero reading, docs/data.md#contact-labels).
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


def total_force(pressure, geometry, calibration=0.25):
  """Total vertical load in newtons, ``(..., H, W) -> (...)``: sum of readings x calibration.

  Args:
    pressure: raw readings ``(..., H, W)``.
    geometry: ``MatGeometry`` or preset name (checks the frame shape).
    calibration: newtons per raw unit per cell (0.25 for the synthetic sensor,
      docs/data.md#centre-of-pressure-and-load).
  """
  geometry = get_geometry(geometry)
  return jnp.sum(_as_frames(pressure, geometry), axis=(-2, -1)) * calibration
