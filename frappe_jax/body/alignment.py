"""Similarity alignment (Umeyama / Procrustes / Kabsch), batched over leading dims.

``similarity_transform`` finds ``s, R, t`` minimising ``sum_i w_i |s R x_i + t - y_i|^2`` for a
source (prediction) ``x`` and a target (ground truth) ``y`` (docs/metrics.md#building-blocks):

1. weighted means ``mu_x, mu_y``; centred ``x0 = x - mu_x``, ``y0 = y - mu_y``;
2. cross-covariance ``C = sum_i w_i y0_i x0_i^T / sum_i w_i`` (3 x 3);
3. ``U, D, Vh = svd(C)``; ``S = diag(1, 1, -1 if det(U) det(Vh) < 0 else +1)`` (strict ``< 0``);
4. ``R = U S Vh`` (a proper rotation, ``det R = +1``, also when the data is a reflection);
5. ``s = sum_i D_i S_ii / var`` with ``var = sum_i w_i |x0_i|^2 / sum_i w_i``, or ``s = 1`` (rigid);
6. ``t = mu_y - s R mu_x``.

The forward pass is exact. The gradient does not go through ``jnp.linalg.svd`` (whose derivative
is NaN where singular values coincide, e.g. for any isotropic point set, even though the rotation
is then perfectly well defined): ``kabsch_rotation`` carries the closed-form derivative of the
rotation polar factor instead, see its note.
"""

import jax
import jax.numpy as jnp

_HIGHEST = jax.lax.Precision.HIGHEST


def _mm(a, b):
  # Full float32 products: the default GPU matmul precision (TF32) would break the exact forward.
  return jnp.matmul(a, b, precision=_HIGHEST)


def _t(m):
  return jnp.swapaxes(m, -1, -2)


def _svd_with_sign(c):
  """SVD of ``(..., 3, 3)`` and the reflection-fix signs ``diag(S)`` as ``(..., 3)``."""
  u, d, vh = jnp.linalg.svd(c)
  last = jnp.where(jnp.linalg.det(u) * jnp.linalg.det(vh) < 0, -1.0, 1.0).astype(c.dtype)
  sign = jnp.concatenate([jnp.ones_like(d[..., :2]), last[..., None]], axis=-1)
  return u, d, vh, sign


def _degenerate_rtol(dtype):
  # Sums of signed singular values below this fraction of the largest one are treated as zero.
  # 1e-6 by default; in float32 the rounding noise of an exactly collinear point set already
  # reaches ~1e-7 of the largest singular value, so the bound keeps a margin above eps there.
  return max(1e-6, 100.0 * float(jnp.finfo(dtype).eps))


def kabsch_rotation(c):
  """The rotation ``R = U S Vh`` closest to a cross-covariance ``C`` (Kabsch with reflection fix).

  Args:
    c: ``(..., 3, 3)`` cross-covariance ``C = sum_i w_i y0_i x0_i^T / sum_i w_i`` of centred
      target points ``y0`` and source points ``x0``. float16 and bfloat16 are decomposed in
      float32 (there is no half-precision SVD) and the rotation is returned in their dtype.

  Returns:
    ``(..., 3, 3)`` proper rotation (``det = +1``) maximising ``trace(R^T C)``; ``R`` maps the
    source frame to the target frame.

  .. note::
    The derivative is that of the special orthogonal polar factor, not of the SVD. Write ``C = R P``
    with ``P = V S D V^T`` symmetric (``V = Vh^T``) and signed singular values ``sigma~ = S D``.
    Differentiating, ``R^T dC - dC^T R = Omega P + P Omega`` for ``dR = R Omega``; in the basis
    ``V`` with ``X = U^T dC V`` and ``M = S X - X^T S`` this reads
    ``M_ij = (sigma~_i + sigma~_j) Omega'_ij``, so ``dR = R V Omega' V^T`` with
    ``Omega'_ij = M_ij / (sigma~_i + sigma~_j)``. That is finite where singular values coincide
    (where the SVD's own derivative is NaN). Where ``|sigma~_i + sigma~_j|`` is below
    ``max(1e-6, 100 eps) * sigma_max`` (plus the dtype's smallest normal number) the rotation is not
    unique in that plane -- rank-deficient point sets such as collinear points, or coinciding
    singular values in the reflection case -- and that entry of ``Omega'`` is set to 0: the rotation
    is stop-gradiented there (docs/conventions.md#alignment-and-its-gradient). The rule is linear in
    ``dC``, so reverse mode (``jax.grad``) works by transposition, and it holds under ``jit`` and
    ``vmap``. Second derivatives would differentiate the SVD inside the rule and are not supported.
  """
  c = jnp.asarray(c)
  if jnp.issubdtype(c.dtype, jnp.floating) and jnp.finfo(c.dtype).bits < 32:
    return _kabsch_rotation(c.astype(jnp.float32)).astype(c.dtype)
  return _kabsch_rotation(c)


@jax.custom_jvp
def _kabsch_rotation(c):
  u, _, vh, sign = _svd_with_sign(c)
  return _mm(u * sign[..., None, :], vh)


@_kabsch_rotation.defjvp
def _kabsch_rotation_jvp(primals, tangents):
  (c,), (dc,) = primals, tangents
  u, d, vh, sign = _svd_with_sign(c)
  r = _mm(u * sign[..., None, :], vh)
  v = _t(vh)
  x = _mm(_mm(_t(u), dc), v)
  sx = sign[..., :, None] * x
  m = sx - _t(sx)
  sig = sign * d
  den = sig[..., :, None] + sig[..., None, :]
  # jnp.linalg.svd sorts singular values in descending order, so d[..., 0] is the largest.
  tol = _degenerate_rtol(c.dtype) * d[..., :1, None] + jnp.finfo(c.dtype).tiny
  ok = jnp.abs(den) > tol
  omega = jnp.where(ok, m / jnp.where(ok, den, 1.0), 0.0)
  return r, _mm(_mm(r, v), _mm(omega, vh))


def _check_points(name, a):
  if a.ndim < 2 or a.shape[-1] != 3:
    raise ValueError(f"{name} must have shape (..., N, 3), got {a.shape}")


def similarity_transform(source, target, weights=None, *, scale: bool = True):
  """Find ``s, R, t`` minimising ``sum_i w_i |s R source_i + t - target_i|^2`` (Umeyama).

  With 0/1 weights (padding masks) this equals the references' ``align_pcl`` exactly: its ``w^2``
  trick coincides with ``w`` for 0/1 weights, and points of weight 0 do not influence the result.
  General non-negative weights give the standard weighted Umeyama fit (``align_pcl`` would weight
  the cross-covariance by ``w^2`` instead).

  Args:
    source: ``(..., N, 3)`` points to be mapped (the prediction), e.g. joints in metres.
    target: ``(..., N, 3)`` points to map onto (the ground truth), same units and ``N``; leading
      dims broadcast against ``source``'s.
    weights: optional ``(..., N)`` non-negative point weights (0/1 padding masks); leading dims
      broadcast too. ``None`` weighs every point 1.
    scale: fit the scale; ``False`` gives ``s = 1`` (rigid Kabsch alignment).

  Returns:
    ``(s, R, t)``: scale ``(...,)``, proper rotation ``(..., 3, 3)`` (``det = +1``; a reflection in
    the data is not reproduced) and translation ``(..., 3)`` in the target's units, such that
    ``s R source_i + t ~ target_i``.

  Degenerate input follows the references: if all source points (of non-zero weight) coincide
  (e.g. a single point), the centred source is zero, ``var = 0`` and ``s = 0 / 0 = NaN`` (so are
  ``t`` and the aligned points; with ``scale=False`` the fit is the translation onto the target's
  centroid). When the weighted mean of the coinciding points is not exact in floating point, the
  centred points are rounding noise instead and ``s`` is a finite but meaningless number, as in
  the references. Zero total weight gives NaN means, so ``s``, ``R``
  and ``t`` are all NaN; callers mask such items out (e.g. all-padding chunks) and must not
  differentiate through them. The gradient is finite for non-degenerate input; see
  ``kabsch_rotation`` for where the rotation is stop-gradiented.

  Raises:
    ValueError: if ``source``/``target`` are not ``(..., N, 3)`` with equal ``N``, their leading
      dims do not broadcast, or ``weights`` is not ``(..., N)``.
  """
  source = jnp.asarray(source)
  target = jnp.asarray(target)
  _check_points("source", source)
  _check_points("target", target)
  n = source.shape[-2]
  if target.shape[-2] != n:
    raise ValueError(
      f"source and target must have the same number of points N, got {source.shape} and "
      f"{target.shape}"
    )
  lead_shapes = [source.shape[:-2], target.shape[:-2]]
  if weights is not None:
    weights = jnp.asarray(weights)
    if weights.ndim < 1 or weights.shape[-1] != n:
      raise ValueError(f"weights must have shape (..., N) with N = {n}, got {weights.shape}")
    lead_shapes.append(weights.shape[:-1])
  try:
    lead = jnp.broadcast_shapes(*lead_shapes)
  except ValueError as e:
    raise ValueError(
      f"leading dims of source {source.shape}, target {target.shape}"
      + (f" and weights {weights.shape}" if weights is not None else "")
      + " do not broadcast"
    ) from e
  dtype = jnp.result_type(source, target, 1.0)
  x = jnp.broadcast_to(source.astype(dtype), lead + (n, 3))
  y = jnp.broadcast_to(target.astype(dtype), lead + (n, 3))
  if weights is None:
    w = jnp.ones(lead + (n, 1), dtype)
  else:
    w = jnp.broadcast_to(weights.astype(dtype), lead + (n,))[..., None]

  w_sum = jnp.sum(w, axis=-2)  # (..., 1)
  mu_x = jnp.sum(w * x, axis=-2) / w_sum
  mu_y = jnp.sum(w * y, axis=-2) / w_sum
  x0 = x - mu_x[..., None, :]
  y0 = y - mu_y[..., None, :]
  # Elementwise products and sums rather than a matmul: exact in float32 on every backend.
  c = jnp.sum((w * y0)[..., :, None] * x0[..., None, :], axis=-3) / w_sum[..., None]
  r = kabsch_rotation(c)
  if scale:
    var = jnp.sum(w * x0 * x0, axis=(-2, -1)) / w_sum[..., 0]
    # trace(R^T C) = sum_i D_i S_ii, written through R so that the gradient avoids the SVD.
    s = jnp.sum(r * c, axis=(-2, -1)) / var
  else:
    s = jnp.ones(lead, dtype)
  t = mu_y - s[..., None] * _rotate_points(r, mu_x[..., None, :])[..., 0, :]
  return s, r, t


def align(source, target, weights=None, *, scale: bool = True):
  """``source`` mapped onto ``target`` by the fitted similarity: ``s R source_i + t``.

  Args:
    source: ``(..., N, 3)`` points to be mapped (the prediction).
    target: ``(..., N, 3)`` points to map onto (the ground truth); leading dims broadcast.
    weights: optional ``(..., N)`` 0/1 point weights (see ``similarity_transform``).
    scale: fit the scale (``False``: rigid).

  Returns:
    ``(..., N, 3)`` aligned source points in the target's frame and units (every point is mapped,
    including those of weight 0). NaN where ``similarity_transform`` is NaN.
  """
  s, r, t = similarity_transform(source, target, weights, scale=scale)
  source = jnp.asarray(source).astype(t.dtype)
  return s[..., None, None] * _rotate_points(r, source) + t[..., None, :]


def _rotate_points(r, x):
  """``R x_i`` for rotations ``r (..., 3, 3)`` and points ``x (..., N, 3)``, leading dims broadcast.

  Written per component, with no reduction: jaxlib 0.10.2's CPU backend miscompiles the
  reduction form ``sum(r[..., None, :, :] * x[..., :, None, :], -1)`` once one rotation is
  broadcast over more than 32768 elements of points (outputs from about point 10922 on are
  wrong) unless ``frappe_jax._env.XLA_WORKAROUND`` is in ``XLA_FLAGS``.
  """
  r = r[..., None, :, :]
  return jnp.stack(
    [
      r[..., i, 0] * x[..., 0] + r[..., i, 1] * x[..., 1] + r[..., i, 2] * x[..., 2]
      for i in range(3)
    ],
    axis=-1,
  )
