"""Pressure physics of the synthetic generator (docs/design.md#placement-and-pressure-physics):
vertical dynamics, ground reaction, centre of pressure at the zero moment point, rasterisation onto
the mat and the sensor model.

World frame z-up, floor at z = 0, metres, seconds, newtons; 30 fps unless ``dt`` says otherwise.

* Vertical dynamics (``vertical_dynamics``): while the body is supported its lowest vertex touches
  the floor. The floor can push but not pull, so when keeping the body on the floor would need a
  downward acceleration beyond ``g`` the body takes off and its centre of mass follows the
  discrete ballistic law (second difference exactly ``-g dt^2``) until its lowest vertex would go
  below the floor; it is supported again from that frame on.
* Ground reaction (``ground_reaction``): ``F = m (g + z_com'')`` (0 in flight; clipped at 0) and
  the zero moment point ``x_com - z_com x_com'' / (g + z_com'')``, with central second differences.
* Pressure (``pressure_frames``): the load is spread over the contact band (vertices within
  ``band`` of the floor) with weights ``stiffness x vertex area``, the stiffness falling linearly
  from 1 at the floor to 0 at ``band`` (soft tissue: a rigid mesh touches in points), bilinearly
  splatted onto the cells; then exponentially tilted (``w exp(lambda . x)``, Newton on
  ``lambda``) so the centre of pressure equals the zero moment point clipped to the support
  polygon of the loaded cells (a clipped target moves to 85 % of the way from the untilted
  centre to the polygon's edge, and ``lambda`` is capped, so the load is never piled onto a few
  cells); then the sensor model: newtons / calibration, noise on loaded cells, a dead-band (below
  it a cell reads exactly 0), rounding, saturation at 255, uint8, dead cells read 0.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import mat

G = 9.81  # m/s^2
CALIBRATION = 0.25  # newtons per raw unit per cell (docs/data.md#centre-of-pressure-and-load)
CONTACT_BAND = 0.01  # metres: vertices this close to the floor carry load
NOISE_STD = 0.3  # raw units, on loaded cells only
DEAD_BAND = 0.5  # raw units: a lower value reads 0 (so rounding is unbiased above it)
SATURATION = 255
_NEWTON_STEPS = 8
_MAX_TILT = 40.0  # 1/m: caps lambda, so an unreachable target gives a finite, extreme tilt
_CLIP_SHRINK = 0.85  # a clipped target moves this far from the mean towards the hull edge


def vertex_areas(vertices, faces):
  """``(..., V, 3)`` vertices -> ``(..., V)``: a third of the area of each vertex's faces (m^2)."""
  tri = vertices[..., faces, :]
  area = 0.5 * jnp.linalg.norm(
    jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]), axis=-1
  )
  per_corner = jnp.repeat(area[..., None] / 3.0, 3, axis=-1).reshape(area.shape[:-1] + (-1,))
  out = jnp.zeros(vertices.shape[:-1], vertices.dtype)
  return out.at[..., faces.reshape(-1)].add(per_corner)


def vertical_dynamics(com_z_supported, dt, *, g=G):
  """Centre-of-mass heights with take-off and ballistic flight.

  Args:
    com_z_supported: ``(T,)`` CoM height (m) each frame would have with its lowest vertex on the
      floor.
    dt: frame interval (s).
    g: gravity (m/s^2).

  Returns:
    ``(com_z (T,), airborne (T,) bool)``: the CoM heights and the frames in ballistic flight (the
    take-off frame itself, whose lowest vertex still touches, counts as airborne: its second
    difference is ``-g``, so it carries no load).
  """
  zs = np.asarray(com_z_supported, np.float64)
  z = zs.copy()
  air = np.zeros(len(zs), bool)
  # Sequential by nature (an ODE with a unilateral constraint): a loop over frames.
  for k in range(2, len(zs)):
    ballistic = 2 * z[k - 1] - z[k - 2] - g * dt * dt
    if air[k - 1]:
      if ballistic > zs[k]:
        z[k], air[k] = ballistic, True
      continue
    # Staying on the floor at frame k would need the acceleration at frame k-1 below -g.
    if zs[k] - 2 * z[k - 1] + z[k - 2] < -g * dt * dt:
      air[k - 1] = True
      z[k], air[k] = ballistic, ballistic > zs[k]
      if not air[k]:
        z[k] = zs[k]
  return z, air


def _second_difference(x, dt):
  """Central second difference along axis 0, the end frames copying their neighbours."""
  a = np.zeros_like(x)
  a[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) / (dt * dt)
  a[0], a[-1] = a[1], a[-2]
  return a


def ground_reaction(com, mass, dt, airborne=None, *, g=G):
  """Vertical ground reaction and zero moment point of a centre-of-mass trajectory.

  Args:
    com: ``(T, 3)`` world centre of mass (m).
    mass: body mass (kg).
    dt: frame interval (s).
    airborne: optional ``(T,)`` bool frames without floor contact: their force is 0, and the
      impulse a central difference puts on the last one before a landing (the landing's velocity
      change) moves to the landing frame.

  Returns:
    ``(force (T,) N >= 0, zmp (T, 2) world xy m)``; where the force vanishes the ZMP is the CoM
    projection.
  """
  com = np.asarray(com, np.float64)
  acc = _second_difference(com, dt)
  support = g + acc[:, 2]
  force = np.maximum(mass * support, 0.0)
  if airborne is not None:
    air = np.asarray(airborne, bool)
    landing = np.flatnonzero(air[:-1] & ~air[1:])
    force[landing + 1] += force[landing]
    force[air] = 0.0
  loaded = support > 1e-3 * g
  safe = np.where(loaded, support, 1.0)
  zmp = com[:, :2] - com[:, 2:3] * acc[:, :2] / safe[:, None]
  zmp = np.where(loaded[:, None], zmp, com[:, :2])
  return force, zmp


def _splat(vertices, weights, geometry):
  """Bilinear splat of per-vertex weights onto raw cells: ``(C, V, 3), (C, V) -> (C, H, W)``."""
  h, w = geometry.shape
  row, col = mat.world_to_cell(geometry, vertices[..., :2])
  r0, c0 = jnp.floor(row), jnp.floor(col)
  fr, fc = row - r0, col - c0
  c = vertices.shape[0]
  out = jnp.zeros((c, h * w + 1), weights.dtype)
  frame = jnp.arange(c)[:, None]
  for dr, wr in ((0, 1 - fr), (1, fr)):
    for dc, wc in ((0, 1 - fc), (1, fc)):
      rr, cc = r0 + dr, c0 + dc
      ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
      flat = jnp.where(ok, rr * w + cc, h * w).astype(jnp.int32)
      out = out.at[frame, flat].add(weights * wr * wc)
  return out[:, :-1].reshape(c, h, w)


def _tilt(base, target, geometry):
  """Exponentially tilt cell weights ``(C, H, W)`` so their weighted mean of cell centres is
  ``target (C, 2)`` clipped to the support polygon of the loaded cells. Returns ``(C, H, W)``.

  Newton on ``lambda`` of ``w = base exp(lambda . (x - target))``: the step solves
  ``cov(w) step = target - mean(w)``. The weighted moments come from one product with the fixed
  ``(cells, 6)`` monomials ``[1, x, y, x^2, xy, y^2]`` of cell centres relative to the mat centre.
  """
  c = base.shape[0]
  mid = jnp.array(geometry.center, jnp.float32)
  x = mat.cell_centers(geometry)[..., :2].reshape(-1, 2) - mid  # (N, 2)
  mono = jnp.stack(
    [jnp.ones(x.shape[0]), x[:, 0], x[:, 1], x[:, 0] ** 2, x[:, 0] * x[:, 1], x[:, 1] ** 2], -1
  )
  b = base.reshape(c, -1)
  hi = jax.lax.Precision.HIGHEST

  def moments(w):
    m = jnp.dot(w, mono, precision=hi)
    s = jnp.maximum(m[:, 0], 1e-30)
    mean = m[:, 1:3] / s[:, None]
    cxx = m[:, 3] / s - mean[:, 0] ** 2
    cxy = m[:, 4] / s - mean[:, 0] * mean[:, 1]
    cyy = m[:, 5] / s - mean[:, 1] ** 2
    return mean, cxx, cxy, cyy

  mean, *_ = moments(b)
  points, valid = mat.support_polygon(base, geometry, threshold=1e-30)
  target = target - mid
  points = points - mid
  dist = mat.point_polygon_distance(target, points, valid)
  clipped = mat.nearest_point_on_polygon(target, points, valid)
  target = jnp.where((dist > 0)[:, None], mean + _CLIP_SHRINK * (clipped - mean), target)
  loaded = b > 0

  def weights(lam):
    e = jnp.where(loaded, jnp.dot(lam, x.T, precision=hi), -jnp.inf)
    return b * jnp.exp(e - jnp.max(e, -1, keepdims=True))

  def newton(lam, _):
    mean, cxx, cxy, cyy = moments(weights(lam))
    cxx, cyy = cxx + 1e-8, cyy + 1e-8
    det = cxx * cyy - cxy * cxy
    g = target - mean
    step = jnp.stack([cyy * g[:, 0] - cxy * g[:, 1], cxx * g[:, 1] - cxy * g[:, 0]], -1)
    step = step / jnp.maximum(det, 1e-16)[:, None]
    return jnp.clip(lam + step, -_MAX_TILT, _MAX_TILT), None

  lam, _ = jax.lax.scan(newton, jnp.zeros_like(target), None, length=_NEWTON_STEPS)
  wt = jnp.where(jnp.sum(b, -1, keepdims=True) > 0, weights(lam), 0.0)
  return wt.reshape(base.shape)


@functools.partial(jax.jit, static_argnames=("geometry",))
def pressure_frames(
  vertices,
  areas,
  force,
  zmp,
  key,
  dead,
  geometry,
  *,
  band=CONTACT_BAND,
  calibration=CALIBRATION,
  noise_std=NOISE_STD,
  dead_band=DEAD_BAND,
):
  """Sensor readings of a chunk of frames.

  Args:
    vertices: ``(C, V, 3)`` posed world vertices (m).
    areas: ``(V,)`` vertex areas (m^2), e.g. ``vertex_areas`` of the shaped rest mesh.
    force: ``(C,)`` vertical load (N).
    zmp: ``(C, 2)`` target centre of pressure, world xy (m).
    key: a JAX PRNG key for the sensor noise.
    dead: ``(H, W)`` bool, cells that always read 0.
    geometry: the ``MatGeometry`` (static).
    band, calibration, noise_std, dead_band: contact band (m), N per unit per cell, noise (units),
      dead-band (units).

  Returns:
    ``(C, H, W)`` uint8 readings.
  """
  z = vertices[..., 2]
  stiffness = jnp.clip((band - z) / band, 0.0, 1.0)
  base = _splat(vertices, stiffness * areas, geometry)
  wt = _tilt(base, zmp, geometry)
  total = jnp.sum(wt, (-2, -1), keepdims=True)
  units = force[:, None, None] * wt / jnp.maximum(total, 1e-30) / calibration
  noisy = units + noise_std * jax.random.normal(key, units.shape, units.dtype)
  noisy = jnp.where(units > 0, noisy, 0.0)  # an unloaded cell has no signal to be noisy
  reading = jnp.where(noisy < dead_band, 0.0, jnp.round(noisy))
  reading = jnp.where(dead, 0.0, jnp.clip(reading, 0, SATURATION))
  return reading.astype(jnp.uint8)
