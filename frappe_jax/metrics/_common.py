"""Shared pieces of the metrics: constants, input checks, masks, moment-based similarity fits.

Every metric computes in float32 or wider (half-precision inputs are promoted), returns entries in
its reported unit and, with ``return_valid=True``, a bool mask of the entries that enter the mean.
Entries outside the metric's support (padding, frames whose neighbours are padding, joints not in
contact, ...) are 0 and invalid; undefined entries (a degenerate fit, a static ground truth for
RTE %, an empty support polygon) are NaN and invalid, so ``MetricAccumulator`` excludes both and
counts the NaN ones.

Internally points are *component-major*: ``(..., N, 3)`` becomes ``(3, ..., N)`` (``components``)
and every vector operation is written per component. XLA's CPU backend vectorises along the long
point / frame axes then, instead of running scalar code over the 3-element minor axis, which makes
the metrics several times faster; the moved axis is a cheap, fusable transpose.
"""

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _checks
from frappe_jax.body import LOWER_BODY_JOINTS
from frappe_jax.body.alignment import kabsch_rotation
from frappe_jax.body.svd3 import kabsch_rotation3

FPS = 30.0
M2MM = 1000.0
# SMPL joint subsets of docs/conventions.md#joints (CONTACT_JOINTS lives in body).
LOWER_BODY = LOWER_BODY_JOINTS
FOOT_JOINTS = (7, 8, 10, 11)
HIP_MIDPOINT = (1, 2)  # WHAM's pelvis for SMPL-24 joints
# From this many 3 x 3 fits on, the element-wise Jacobi solver (body.svd3, ~10x faster than LAPACK
# per matrix on CPU); below it the LAPACK SVD (body.alignment), which compiles ~10x faster. Both
# give the references' rotation to float rounding.
JACOBI_MIN_BATCH = 1024


def jitted(*static):
  """``jax.jit`` with keyword-only options ``static``; lists and arrays given for them become
  tuples (hashable), so ``joints=[1, 2]`` works like ``joints=(1, 2)``."""

  def wrap(fn):
    compiled = jax.jit(fn, static_argnames=static)

    @functools.wraps(fn)
    def call(*args, **kwargs):
      for key in static:
        if isinstance(kwargs.get(key), (list, np.ndarray)):
          kwargs[key] = tuple(np.asarray(kwargs[key]).tolist())
      return compiled(*args, **kwargs)

    return call

  return wrap


def float_array(name, x):
  """``x`` as a floating array, float16 and bfloat16 promoted to float32: errors in mm overflow
  float16 beyond 65.5 m, and there is no half-precision SVD for the Procrustes fits."""
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    raise TypeError(f"{name} must be a floating-point array, got dtype {x.dtype}")
  return x.astype(jnp.float32) if jnp.finfo(x.dtype).bits < 32 else x


def frame_rate(fps, name="fps"):
  """``fps`` as a float, refused unless a positive finite number (0 made every error 0)."""
  return _checks.positive(fps, name, what="frame rate")


def _no_bools(name, value, what):
  # True is an int to Python and a mask to NumPy: neither is what a bool option could mean here.
  if isinstance(value, (bool, np.bool_)) or np.asarray(value).dtype == bool:
    raise ValueError(f"{name} must be {what}, got {value!r} (a bool or boolean mask is neither)")


def points(name, x, dim=3, what="(..., T, J, 3)"):
  """``x`` as a float array ``(..., T, N, dim)``."""
  x = float_array(name, x)
  if x.ndim < 3 or x.shape[-1] != dim:
    raise ValueError(f"{name} must have shape {what}, got {x.shape}")
  return x


def pair(pred, target, what="(..., T, J, 3)", names=("pred", "target"), ndim=3, dim=3):
  """Validated ``pred, target`` of equal shape ``(..., T, N, dim)`` in a common float dtype."""
  a = float_array(names[0], pred)
  b = float_array(names[1], target)
  for name, x in zip(names, (a, b)):
    if x.ndim < ndim or x.shape[-1] != dim:
      raise ValueError(f"{name} must have shape {what}, got {x.shape}")
  if a.shape != b.shape:
    raise ValueError(
      f"{names[0]} and {names[1]} must have the same shape, got {a.shape} and {b.shape}"
    )
  dtype = jnp.result_type(a, b)
  return a.astype(dtype), b.astype(dtype)


def frame_mask(mask, shape, name="mask"):
  """``mask`` broadcast to the frame shape ``(..., T)`` as bool, or all True when None."""
  if mask is None:
    return jnp.ones(shape, bool)
  m = jnp.asarray(mask)
  try:
    return jnp.broadcast_to(m != 0, shape)
  except ValueError:
    raise ValueError(f"{name} must broadcast to the frame shape {shape}, got {m.shape}") from None


def joint_ids(joints, count, name="joints"):
  """Static joint indices from None (all), an int n (the first n) or a sequence of indices."""
  if joints is None:
    return None
  _no_bools(name, joints, "None, a joint count or joint indices")
  if isinstance(joints, (int, np.integer)):
    if not 1 <= joints <= count:
      raise ValueError(f"{name}={joints} must be in [1, {count}]")
    return np.arange(int(joints))
  ids = np.asarray(joints, dtype=np.int64).reshape(-1)
  if ids.size == 0 or ids.min() < 0 or ids.max() >= count:
    raise ValueError(f"{name} must index the {count} points, got {joints!r}")
  return ids


def components(x):
  """``(..., 3) -> (3, ...)``: component-major points."""
  return jnp.moveaxis(x, -1, 0)


def select(x, ids):
  """``x[..., ids]`` along the point axis (last) of component-major points; all if None."""
  return x if ids is None else x[..., ids]


def joint_mean(values, ids):
  """Mean over the joint axis (last) of ``(..., J)`` values, over ``ids`` only (all if None).

  A prefix is a slice; other subsets are a masked sum rather than a gather, which XLA's CPU
  backend runs several times slower (and the per-joint values are then shared, e.g. MPJPE and
  LMPJPE in one pass, by common-subexpression elimination).
  """
  if ids is None:
    return jnp.mean(values, axis=-1)
  if np.array_equal(ids, np.arange(len(ids))):
    return jnp.mean(values[..., : len(ids)], axis=-1)
  keep = np.zeros(values.shape[-1], bool)
  keep[ids] = True
  return jnp.sum(jnp.where(keep, values, 0.0), axis=-1) / len(ids)


def root_point(x, root):
  """The root ``(3, ..., T)`` of component-major joints ``(3, ..., T, J)``: joint ``root`` or the
  mean of several (e.g. ``(1, 2)``, WHAM's hip midpoint)."""
  _no_bools("root", root, "a joint index or a sequence of them")
  if isinstance(root, (int, np.integer)):
    ids = np.asarray([int(root)])
  elif isinstance(root, Sequence) and len(root) > 0:
    ids = np.asarray(root, dtype=np.int64)
  else:
    raise ValueError(f"root must be a joint index or a non-empty sequence of them, got {root!r}")
  if ids.min() < 0 or ids.max() >= x.shape[-1]:
    raise ValueError(f"root {root!r} is out of range for {x.shape[-1]} joints")
  return x[..., int(ids[0])] if ids.size == 1 else jnp.mean(x[..., ids], axis=-1)


def windows(mask, width):
  """``(..., T) -> (..., T - width + 1)``: True where frames ``i .. i + width - 1`` all count."""
  t = mask.shape[-1]
  n = max(t - width + 1, 0)
  out = mask[..., :n]
  for k in range(1, width):
    out = out & mask[..., k : k + n]
  return out


def norm(v):
  """Euclidean norm of component-major vectors ``(3, ...)`` -> ``(...)``."""
  return jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def dist(a, b):
  """Euclidean distance of component-major points ``(3, ...)`` -> ``(...)``."""
  return norm(a - b)


def finish(values, entries, return_valid):
  """Zero outside ``entries``; with ``return_valid`` also the mask of finite-or-inf entries.

  NaN entries (undefined) stay NaN and are invalid.
  """
  values = jnp.where(entries, values, jnp.zeros((), values.dtype))
  if not return_valid:
    return values
  return values, entries & ~jnp.isnan(values)


def fit(c, var, *, scale):
  """``(s, R)`` of the least-squares similarity ``s R x0 ~ y0`` of centred points, from moments.

  The translation is implied: ``t = mu_y - s R mu_x``. Callers form residuals from the centred
  points, ``s R x0 - y0``, which in float32 keeps the digits that ``t`` (metres) would cancel.

  Args:
    c: ``(..., 3, 3)`` cross-covariance ``sum w y0 x0^T`` (any positive normalisation shared with
      ``var``).
    var: ``(...)`` ``sum w |x0|^2`` with the same normalisation.
    scale: fit the scale; else ``s = 1`` (rigid).

  Returns:
    ``s (...)`` and ``R (..., 3, 3)``, a proper rotation. ``s`` is NaN where ``var`` is 0 (all
    source points coincide), as in the references (docs/metrics.md#similarity-alignment-umeyama).
  """
  r = kabsch_rotation3(c) if math.prod(c.shape[:-2]) >= JACOBI_MIN_BATCH else kabsch_rotation(c)
  if not scale:
    return jnp.ones(var.shape, c.dtype), r
  ok = var > 0
  return jnp.where(ok, jnp.sum(r * c, axis=(-2, -1)) / jnp.where(ok, var, 1.0), jnp.nan), r


def residual(s, r, x0, y0):
  """``|s R x0_i - y0_i|`` for centred component-major points ``(3, ..., N)``.

  ``s (...)`` and ``R (..., 3, 3)`` are one fit per item of ``...`` (shared by its ``N`` points).
  """
  return dist(s[..., None] * rotate(r[..., None, :, :], x0), y0)


def rotate(r, x):
  """``R x`` for ``R (..., 3, 3)`` and component-major ``x (3, ...)``, broadcast.

  Written out per component, with no reduction. (That also avoids a miscompilation in jaxlib
  0.10.2's CPU "YNN" reduce fusion, which gets a reduction over the last axis of a
  reduction-based mat-vec product wrong beyond 32768 elements.)
  """
  return jnp.stack(
    [r[..., i, 0] * x[0] + r[..., i, 1] * x[1] + r[..., i, 2] * x[2] for i in range(3)]
  )


def cross_moments(x0, y0, w=None):
  """Moments of centred component-major points ``(3, ..., N)`` over their last axis.

  Returns ``C (..., 3, 3) = sum_i w_i y0_i x0_i^T`` and ``var (...) = sum_i w_i |x0_i|^2``.
  """
  wx = x0 if w is None else x0 * w
  c = jnp.sum(y0[:, None] * wx[None, :], axis=-1)  # one reduction for the 9 entries
  return jnp.moveaxis(c, (0, 1), (-2, -1)), jnp.sum(wx * x0, axis=(0, -1))
