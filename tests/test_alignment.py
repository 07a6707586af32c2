"""Tests for frappe_jax.body.alignment against a float64 NumPy port of the references'
``align_pcl``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax.body import alignment

N = 24


def np_align_pcl(x, y, w=None, scale=True):
  """``align_pcl`` (docs/metrics.md#similarity-alignment-umeyama) literally, float64, on one
  ``(N, 3)`` item (x -> y)."""
  x = np.asarray(x, np.float64)
  y = np.asarray(y, np.float64)
  w = np.ones(len(x)) if w is None else np.asarray(w, np.float64)
  w = w[:, None]
  # The reference multiplies by w before the means and again after centring (its w^2 trick).
  n = w.sum()
  mu_y = (w * y).sum(0) / n
  mu_x = (w * x).sum(0) / n
  y0 = w * (y - mu_y)
  x0 = w * (x - mu_x)
  c = y0.T @ x0 / n
  u, d, vh = np.linalg.svd(c)
  sign = np.ones(3)
  if np.linalg.det(u) * np.linalg.det(vh) < 0:
    sign[2] = -1.0
  r = u @ np.diag(sign) @ vh
  s = np.sum(d * sign) / (np.sum(x0**2) / n) if scale else 1.0
  t = mu_y - s * r @ mu_x
  return s, r, t


def np_batched(x, y, w=None, scale=True):
  """``np_align_pcl`` over the leading dims of equally shaped ``(..., N, 3)`` arrays."""
  lead = x.shape[:-2]
  s, r, t = np.zeros(lead), np.zeros(lead + (3, 3)), np.zeros(lead + (3,))
  for idx in np.ndindex(*lead):
    s[idx], r[idx], t[idx] = np_align_pcl(x[idx], y[idx], None if w is None else w[idx], scale)
  return s, r, t


def random_rotation(rng, reflect=False):
  q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.linalg.det(q))
  return q @ np.diag([1.0, 1.0, -1.0]) if reflect else q


def noisy_pair(rng, lead, n=N):
  """Source points and a noisy similarity of them as target, float32, ``lead + (n, 3)``."""
  x = rng.normal(scale=0.3, size=lead + (n, 3))
  y = np.empty_like(x)
  for idx in np.ndindex(*lead):
    y[idx] = 1.1 * x[idx] @ random_rotation(rng).T + rng.normal(size=3)
  y = y + rng.normal(scale=0.05, size=y.shape)
  return x.astype(np.float32), y.astype(np.float32)


align_jit = jax.jit(alignment.align, static_argnames="scale")
transform_jit = jax.jit(alignment.similarity_transform, static_argnames="scale")


@pytest.mark.parametrize("scale", [True, False])
@pytest.mark.parametrize("lead", [(2, 3), (5,)])
@pytest.mark.parametrize("masked", [False, True])
def test_matches_numpy_reference(lead, scale, masked):
  rng = np.random.default_rng(0)
  x, y = noisy_pair(rng, lead)
  w = (rng.uniform(size=lead + (N,)) > 0.3).astype(np.float32) if masked else None
  s, r, t = transform_jit(x, y, w, scale=scale)
  s_ref, r_ref, t_ref = np_batched(x, y, w, scale)
  assert s.dtype == jnp.float32 and s.shape == lead
  np.testing.assert_allclose(s, s_ref, atol=1e-5)
  np.testing.assert_allclose(r, r_ref, atol=1e-5)
  np.testing.assert_allclose(t, t_ref, atol=1e-5)
  aligned_ref = s_ref[..., None, None] * x @ np.swapaxes(r_ref, -1, -2) + t_ref[..., None, :]
  np.testing.assert_allclose(align_jit(x, y, w, scale=scale), aligned_ref, atol=1e-5)


def test_masked_points_do_not_matter():
  rng = np.random.default_rng(1)
  x, y = noisy_pair(rng, (4,))
  w = (rng.uniform(size=(4, N)) > 0.4).astype(np.float32)
  junk = w[..., None] == 0
  x2 = np.where(junk, rng.normal(scale=10.0, size=x.shape), x).astype(np.float32)
  y2 = np.where(junk, rng.normal(scale=10.0, size=y.shape), y).astype(np.float32)
  for a, b in zip(transform_jit(x, y, w, scale=True), transform_jit(x2, y2, w, scale=True)):
    np.testing.assert_allclose(a, b, atol=1e-5)
  # Dropping the masked points altogether gives the same fit too.
  keep = w[0] > 0
  for a, b in zip(
    transform_jit(x[0], y[0], w[0]),
    transform_jit(x[0][keep], y[0][keep]),
  ):
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_integer_weights_equal_repeated_points():
  # General weights give the standard weighted Umeyama: weight k == the point repeated k times.
  rng = np.random.default_rng(2)
  x, y = noisy_pair(rng, ())
  k = rng.integers(1, 4, size=N)
  weighted = transform_jit(x, y, k.astype(np.float32))
  repeated = transform_jit(np.repeat(x, k, 0), np.repeat(y, k, 0))
  for a, b in zip(weighted, repeated):
    np.testing.assert_allclose(a, b, atol=1e-5)
  # ... which differs from the w^2-weighted reference fit: 0/1 weights only for parity.
  assert abs(float(weighted[0]) - np_align_pcl(x, y, k)[0]) > 1e-3


def test_leading_dims_broadcast():
  rng = np.random.default_rng(3)
  x, y = noisy_pair(rng, (3,))
  w = (rng.uniform(size=N) > 0.2).astype(np.float32)
  got = align_jit(x, y[0], w)
  want = align_jit(x, np.broadcast_to(y[0], x.shape), np.broadcast_to(w, (3, N)))
  assert got.shape == (3, N, 3)
  np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("scale", [True, False])
def test_recovers_known_similarity(scale):
  rng = np.random.default_rng(4)
  x = rng.normal(scale=0.3, size=(N, 3))
  r_true = random_rotation(rng)
  s_true = 1.3 if scale else 1.0
  t_true = np.array([0.4, -1.2, 0.9])
  y = s_true * x @ r_true.T + t_true
  s, r, t = transform_jit(x.astype(np.float32), y.astype(np.float32), scale=scale)
  np.testing.assert_allclose(s, s_true, atol=1e-5)
  np.testing.assert_allclose(r, r_true, atol=1e-5)
  np.testing.assert_allclose(t, t_true, atol=1e-5)
  np.testing.assert_allclose(align_jit(x, y, scale=scale), y, atol=1e-5)


def test_reflection_gives_proper_rotation():
  rng = np.random.default_rng(5)
  x = rng.normal(scale=0.3, size=(2, N, 3))
  y = x @ random_rotation(rng, reflect=True).T
  s, r, t = transform_jit(x.astype(np.float32), y.astype(np.float32))
  np.testing.assert_allclose(np.linalg.det(np.asarray(r, np.float64)), 1.0, atol=1e-5)
  for a, b in zip((s, r, t), np_batched(x, y)):
    np.testing.assert_allclose(a, b, atol=1e-5)
  # The best proper rotation cannot reproduce a reflection of a non-planar set.
  assert np.abs(align_jit(x, y) - y).max() > 0.05


def test_tv7_rotation_about_vertical_is_removed():
  gt = np.array([(0.1, 0, 0), (-0.1, 0, 0), (0.3, 0.5, 0), (0, 1, 0.2)], np.float32)
  pred = gt @ np.diag([-1.0, 1.0, -1.0]).astype(np.float32).T
  np.testing.assert_allclose(np.linalg.norm(pred - gt, axis=-1), [0.2, 0.2, 0.6, 0.4], atol=1e-6)
  aligned = align_jit(pred, gt)
  np.testing.assert_allclose(aligned, gt, atol=1e-6)
  assert float(jnp.mean(jnp.linalg.norm(aligned - gt, axis=-1))) < 1e-6


def test_jit_and_batching_agree():
  rng = np.random.default_rng(6)
  x, y = noisy_pair(rng, (5,))
  w = (rng.uniform(size=(5, N)) > 0.3).astype(np.float32)
  batched = align_jit(x, y, w, scale=True)
  np.testing.assert_allclose(alignment.align(x, y, w), batched, atol=1e-6)
  per_item = np.stack([alignment.align(x[i], y[i], w[i]) for i in range(5)])
  np.testing.assert_allclose(per_item, batched, atol=1e-6)
  np.testing.assert_allclose(jax.vmap(alignment.align)(x, y, w), batched, atol=1e-6)


def central_difference(f, x, eps=1e-6):
  """Jacobian ``f(x).shape + x.shape`` of ``f`` by central differences (call under x64)."""
  f = jax.jit(f)
  out = np.asarray(f(x))
  jac = np.zeros(out.shape + x.shape)
  for idx in np.ndindex(*x.shape):
    dx = np.zeros_like(x)
    dx[idx] = eps
    jac[(...,) + idx] = (np.asarray(f(x + dx)) - np.asarray(f(x - dx))) / (2 * eps)
  return jac


@pytest.mark.parametrize("reflect", [False, True])
def test_kabsch_rotation_jvp_matches_finite_differences(reflect):
  with jax.enable_x64(True):
    rng = np.random.default_rng(7)
    c = random_rotation(rng, reflect) @ np.diag([1.0, 0.6, 0.3]) @ random_rotation(rng)
    assert (np.linalg.det(c) < 0) == reflect
    fd = central_difference(alignment.kabsch_rotation, c)
    for jac in (jax.jacfwd, jax.jacrev):
      np.testing.assert_allclose(jax.jit(jac(alignment.kabsch_rotation))(c), fd, atol=1e-7)


@pytest.mark.parametrize("scale", [True, False])
def test_align_gradient_matches_finite_differences(scale):
  with jax.enable_x64(True):
    rng = np.random.default_rng(8)
    x = rng.normal(scale=0.3, size=(6, 3))
    y = x @ random_rotation(rng).T + rng.normal(scale=0.1, size=(6, 3))
    w = np.array([1.0, 1.0, 0.0, 1.0, 1.0, 1.0])

    def f(a):
      return alignment.align(a, y, w, scale=scale)

    fd = central_difference(f, x)
    jac_rev = jax.jit(jax.jacrev(f))
    np.testing.assert_allclose(jax.jit(jax.jacfwd(f))(x), fd, atol=1e-7)
    np.testing.assert_allclose(jac_rev(x), fd, atol=1e-7)
    # The target side, and reverse mode under vmap over a batch.
    g = lambda b: alignment.align(x, b, w, scale=scale)  # noqa: E731
    np.testing.assert_allclose(jax.jit(jax.jacrev(g))(y), central_difference(g, y), atol=1e-7)
    xs = np.stack([x, x + rng.normal(scale=0.05, size=x.shape)])
    per_item = np.stack([jac_rev(xi) for xi in xs])
    np.testing.assert_allclose(jax.jit(jax.vmap(jax.jacrev(f)))(xs), per_item, atol=1e-10)


def isotropic_points():
  """The 6 points +-e_i: every cross-covariance singular value is equal (1/3)."""
  return np.concatenate([np.eye(3), -np.eye(3)])


def pa_error(a, b):
  return jnp.sum((alignment.align(a, b) - b) ** 2) + 0.1 * jnp.sum(alignment.align(a, b))


pa_error_grad = jax.jit(jax.grad(pa_error, argnums=(0, 1)))
align_jacobian = jax.jit(jax.jacrev(alignment.align, argnums=(0, 1)))


def test_gradient_where_singular_values_coincide():
  with jax.enable_x64(True):
    p = isotropic_points() @ random_rotation(np.random.default_rng(9)).T
    # The rotation (identity) is unique, so the true derivative exists: check it, not just finite.
    jac = jax.jit(jax.jacrev(lambda a: alignment.align(a, p)))(p)
    fd = central_difference(lambda a: alignment.align(a, p), p)
    np.testing.assert_allclose(jac, fd, atol=1e-7)
  # The reflection case with coinciding values: the cross-covariance is -I/3 (exactly for the
  # unrotated set), the best rotation is any half-turn, so it is stop-gradiented; the gradient
  # stays finite and of the size of the well-defined part.
  # For the rotated set rounding leaves |sigma~_1 + sigma~_3| ~ 1e-8 sigma_max: the relative
  # tolerance is what keeps the Jacobian from reaching ~1e6 there.
  for q in (isotropic_points(), p):
    q = q.astype(np.float32)
    for a in pa_error_grad(q, -q) + align_jacobian(q, -q):
      assert np.isfinite(np.asarray(a)).all() and np.abs(np.asarray(a)).max() < 10.0


def test_collinear_points():
  t = np.linspace(-1.0, 1.0, N)[:, None]
  line = (t * np.array([0.3, 0.2, -0.4]) + np.array([0.1, 0.5, 0.9])).astype(np.float32)
  target = (1.2 * line @ random_rotation(np.random.default_rng(10)).T + 0.3).astype(np.float32)
  # The rotation is not unique but the aligned points are.
  np.testing.assert_allclose(align_jit(line, target), target, atol=1e-5)
  # Lines along coordinate axes give a cross-covariance with exactly two zero singular values.
  x_axis = (t * np.array([1.0, 0.0, 0.0])).astype(np.float32)
  yz_line = (t * np.array([0.0, 0.6, 0.8])).astype(np.float32)
  for a, b in ((line, line), (line, target), (x_axis, x_axis), (x_axis, yz_line)):
    for g in pa_error_grad(a, b) + align_jacobian(a, b):
      assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)).max() < 10.0


def test_coincident_source_points_give_nan_scale():
  y = noisy_pair(np.random.default_rng(11), ())[1]
  # Coordinates whose mean is exact in float32, so the centred points are exactly zero.
  x = np.tile(np.array([[0.25, -0.5, 1.0]], np.float32), (N, 1))
  for a, b in ((x, y), (x[:1], y[:1])):
    s, r, t = transform_jit(a, b)
    assert np.isnan(s) and np.isnan(t).all() and np.isfinite(r).all()
    assert np.isnan(align_jit(a, b)).all()
    # Without scale the fit is the translation onto the target's centroid.
    aligned = align_jit(a, b, scale=False)
    np.testing.assert_allclose(aligned, np.broadcast_to(b.mean(0), b.shape), atol=1e-5)


def test_zero_total_weight_is_nan():
  x, y = noisy_pair(np.random.default_rng(12), ())
  s, r, t = transform_jit(x, y, np.zeros(N, np.float32))
  assert np.isnan(s) and np.isnan(r).all() and np.isnan(t).all()


def test_bad_input_raises():
  x = np.zeros((2, N, 3), np.float32)
  with pytest.raises(ValueError, match="source"):
    alignment.align(np.zeros((N, 2)), x)
  with pytest.raises(ValueError, match="target"):
    alignment.align(x, np.zeros((N,)))
  with pytest.raises(ValueError, match="same number of points"):
    alignment.align(x, np.zeros((2, N - 1, 3)))
  with pytest.raises(ValueError, match="weights"):
    alignment.align(x, x, np.ones((2, N, 1)))
  with pytest.raises(ValueError, match="do not broadcast"):
    alignment.align(x, np.zeros((3, N, 3)))


def test_half_precision_rotation_is_decomposed_in_float32():
  # LAPACK has no float16 / bfloat16 SVD: the rotation is found in float32 and returned rounded.
  rng = np.random.default_rng(7)
  x, y = noisy_pair(rng, (3,))
  for dtype in (jnp.float16, jnp.bfloat16):
    xh, yh = jnp.asarray(x, dtype), jnp.asarray(y, dtype)
    s, r, t = alignment.similarity_transform(xh, yh)
    assert r.dtype == s.dtype == t.dtype == dtype
    c = jnp.asarray(rng.normal(size=(5, 3, 3)), dtype)
    want = alignment.kabsch_rotation(c.astype(jnp.float32)).astype(dtype)
    np.testing.assert_array_equal(
      np.asarray(alignment.kabsch_rotation(c), np.float32), want.astype(jnp.float32)
    )
    _, ref, _ = np_batched(np.asarray(xh, np.float64), np.asarray(yh, np.float64))
    np.testing.assert_allclose(np.asarray(r, np.float64), ref, atol=3 * float(jnp.finfo(dtype).eps))
  grad = jax.grad(lambda c: jnp.sum(alignment.kabsch_rotation(c)[..., 0, 0]))(c)
  assert grad.dtype == jnp.bfloat16 and np.all(np.isfinite(np.asarray(grad, np.float32)))
