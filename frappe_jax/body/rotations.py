"""Rotation conversions, rank-polymorphic over leading dims and finite under ``grad`` everywhere.

Layouts (docs/conventions.md#rotations):

* axis-angle ``(..., 3)``: direction = axis, norm = angle in radians;
* rotation matrix ``(..., 3, 3)``, acting on column vectors (``x' = R @ x``);
* 6D ``(..., 6)`` in the interleaved VIBE/SPIN layout: ``x.reshape(..., 3, 2)`` are the first two
  columns of ``R`` (so the inverse is ``R[..., :, :2].reshape(..., 6)``).

Every function is safe at its singular points: axis-angle at the zero vector (Taylor branches behind
a double ``where``), matrix -> axis-angle at the identity and at pi (a branch-selected quaternion),
6D with degenerate columns (clamped norms).
"""

import jax.numpy as jnp

# Below this squared angle the Taylor series of sin(t)/t and (1 - cos t)/t^2 are exact in float32
# and float64 to rounding (their next terms are t^4/120 and t^4/720).
_SMALL_ANGLE_SQ = 1e-6
_NORM_EPS = 1e-8


def skew(v):
  """``(..., 3) -> (..., 3, 3)``: the cross-product matrix, ``skew(v) @ x == cross(v, x)``."""
  x, y, z = v[..., 0], v[..., 1], v[..., 2]
  o = jnp.zeros_like(x)
  return jnp.stack(
    [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
  )


def axis_angle_to_matrix(aa):
  """Rodrigues' formula: axis-angle ``(..., 3)`` -> rotation matrix ``(..., 3, 3)``.

  ``R = I + a K + b K^2`` with ``K = skew(aa)``, ``a = sin(t)/t``, ``b = (1 - cos t)/t^2``, ``t = |aa|``.
  Near ``t = 0`` the coefficients come from their Taylor series; the exact branch sees a safe
  angle there (double ``where``) so no NaN or inf reaches the gradient. Equal to smplx's
  ``batch_rodrigues`` to float rounding (smplx adds 1e-8 to every component instead).
  """
  aa = jnp.asarray(aa)
  t2 = jnp.sum(aa * aa, axis=-1)
  small = t2 < _SMALL_ANGLE_SQ
  t2_safe = jnp.where(small, 1.0, t2)
  t = jnp.sqrt(t2_safe)
  a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
  b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / t2_safe)
  # K^2 = r r^T - |r|^2 I, so R = (1 - b t^2) I + a K + b r r^T, written out entry by entry
  # (about 1.5x faster forward and backward on CPU than products of 3x3 matrices).
  x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
  d = 1.0 - b * t2
  bxy, bxz, byz = b * x * y, b * x * z, b * y * z
  ax, ay, az = a * x, a * y, a * z
  return jnp.stack(
    [
      jnp.stack([d + b * x * x, bxy - az, bxz + ay], -1),
      jnp.stack([bxy + az, d + b * y * y, byz - ax], -1),
      jnp.stack([bxz - ay, byz + ax, d + b * z * z], -1),
    ],
    -2,
  )


def matrix_to_quaternion(m):
  """Rotation matrix ``(..., 3, 3)`` -> unit quaternion ``(..., 4)`` as ``(w, x, y, z)``, ``w >= 0``.

  Shepperd's method: of the four algebraically equivalent formulas, use the one whose square root
  argument is largest (always >= 1), so the result and its gradient are accurate everywhere,
  including the identity and rotations by pi. The other three branches see a clamped argument.
  """
  m = jnp.asarray(m)
  m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
  m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
  m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
  # 4 w^2, 4 x^2, 4 y^2, 4 z^2 (up to the rounding of a not-quite-orthonormal input).
  diag = jnp.stack(
    [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
  )
  # Row k holds 4 q_k * q; pick the row with the largest 4 q_k^2 and divide by 2 sqrt(diag_k).
  rows = jnp.stack(
    [
      jnp.stack([diag[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
      jnp.stack([m21 - m12, diag[..., 1], m10 + m01, m02 + m20], -1),
      jnp.stack([m02 - m20, m10 + m01, diag[..., 2], m21 + m12], -1),
      jnp.stack([m10 - m01, m02 + m20, m21 + m12, diag[..., 3]], -1),
    ],
    -2,
  )
  best = jnp.argmax(diag, axis=-1)
  denom = 2.0 * jnp.sqrt(jnp.maximum(diag, 0.1))  # the chosen entry is >= 1, the clamp is inert
  cand = rows / denom[..., None]
  q = jnp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
  q = q * jnp.sign(q[..., :1] + (q[..., :1] == 0))  # w >= 0; keep the sign when w == 0 exactly
  return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_axis_angle(q):
  """Unit quaternion ``(..., 4)`` ``(w, x, y, z)`` -> axis-angle ``(..., 3)`` with angle in [0, pi].

  ``aa = v * 2 atan2(|v|, w) / |v|`` for ``w >= 0``; at ``|v| -> 0`` the factor tends to ``2 / w``,
  which the small branch uses, so the identity has a finite gradient (kornia #3949 / #4237).
  """
  q = jnp.asarray(q)
  q = q * jnp.sign(q[..., :1] + (q[..., :1] == 0))
  w, v = q[..., 0], q[..., 1:]
  s2 = jnp.sum(v * v, axis=-1)
  pos = s2 > 1e-12
  s = jnp.sqrt(jnp.where(pos, s2, 1.0))
  w_safe = jnp.where(pos, 1.0, w)
  k = jnp.where(pos, 2.0 * jnp.arctan2(s, w) / s, 2.0 / w_safe)
  return v * k[..., None]


def matrix_to_axis_angle(m):
  """Rotation matrix ``(..., 3, 3)`` -> axis-angle ``(..., 3)``, angle in [0, pi].

  Accurate and with finite gradients at the identity and at pi. At exactly pi the axis sign is
  arbitrary (both representatives are the same rotation); which one comes out depends on the
  quaternion branch.
  """
  return quaternion_to_axis_angle(matrix_to_quaternion(m))


def quaternion_to_matrix(q):
  """Quaternion ``(..., 4)`` ``(w, x, y, z)`` (normalised here) -> rotation matrix ``(..., 3, 3)``."""
  q = jnp.asarray(q)
  q = q / jnp.sqrt(jnp.maximum(jnp.sum(q * q, -1, keepdims=True), _NORM_EPS**2))
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return jnp.stack(
    [
      jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
      jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ],
    -2,
  )


def _normalize(v, eps):
  # sqrt of a clamped square: finite gradient for a zero vector (where |v| is not differentiable).
  return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v, -1, keepdims=True), eps * eps))


def rot6d_to_matrix(x, eps: float = 1e-6):
  """6D ``(..., 6)`` (interleaved layout) -> rotation matrix ``(..., 3, 3)`` by Gram-Schmidt.

  ``a1 = x[..., 0::2]``, ``a2 = x[..., 1::2]``; ``b1 = a1/|a1|``, ``b2`` = normalised part of ``a2``
  orthogonal to ``b1``, ``b3 = b1 x b2``; the b's are the columns. Norms are clamped at ``eps``
  (VIBE/MotionPRO's 1e-6), so degenerate inputs give a finite (singular) matrix and gradient.
  """
  x = jnp.asarray(x)
  pairs = x.reshape(x.shape[:-1] + (3, 2))
  a1, a2 = pairs[..., 0], pairs[..., 1]
  b1 = _normalize(a1, eps)
  b2 = _normalize(a2 - jnp.sum(b1 * a2, -1, keepdims=True) * b1, eps)
  b3 = jnp.cross(b1, b2)
  return jnp.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(m):
  """Rotation matrix ``(..., 3, 3)`` -> 6D ``(..., 6)`` in the interleaved layout."""
  m = jnp.asarray(m)
  return m[..., :, :2].reshape(m.shape[:-2] + (6,))


def rotation_about_axis(axis: str, angle):
  """Rotation matrix ``(..., 3, 3)`` by ``angle`` (radians, any shape) about ``"x"``, ``"y"`` or ``"z"``."""
  angle = jnp.asarray(angle, dtype=jnp.result_type(float))
  c, s = jnp.cos(angle), jnp.sin(angle)
  o, i = jnp.zeros_like(c), jnp.ones_like(c)
  rows = {
    "x": [[i, o, o], [o, c, -s], [o, s, c]],
    "y": [[c, o, s], [o, i, o], [-s, o, c]],
    "z": [[c, -s, o], [s, c, o], [o, o, i]],
  }
  if axis not in rows:
    raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
  return jnp.stack([jnp.stack(r, -1) for r in rows[axis]], -2)
