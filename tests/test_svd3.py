"""Tests for frappe_jax.body.svd3 against np.linalg.svd on random and adversarial 3 x 3 matrices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax.body import svd3 as s3

_svd = jax.jit(s3.svd3)
_kabsch = jax.jit(s3.kabsch_rotation3)
_kabsch_refl = jax.jit(lambda c: s3.kabsch_rotation3(c, allow_reflection=True))


def np_kabsch(c):
  """The references' rotation (docs/metrics.md#similarity-alignment-umeyama):
  ``U diag(1, 1, -1 if det(U) det(Vh) < 0 else 1) Vh``, float64."""
  u, _, vh = np.linalg.svd(c)
  sign = np.ones(c.shape[:-1])
  sign[..., 2] = np.where(np.linalg.det(u) * np.linalg.det(vh) < 0, -1.0, 1.0)
  return (u * sign[..., None, :]) @ vh


def _rotations(rng, n):
  q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
  q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]
  q[np.linalg.det(q) < 0, :, 0] *= -1
  return q


def adversarial(rng):
  """Matrices on which a naive or branchy 3 x 3 SVD breaks, float64 ``(N, 3, 3)``."""
  u, v = _rotations(rng, 64), _rotations(rng, 64)
  spectra = [
    (3.0, 2.0, 1.0),
    (1.0, 1.0, 1.0),
    (2.0, 2.0, 1.0),
    (2.0, 1.0, 1.0),
    (1.0, 1.0, -1.0),
    (1.0, 0.5, 0.0),
    (1.0, 1.0, 0.0),
    (1.0, 0.0, 0.0),
    (0.0, 0.0, 0.0),
    (1.0, 0.5, -1e-7),
    (1.0, 1e-4, 1e-8),
    (1.0, 1.0 - 1e-7, 1e-3),
    (5.0, -4.0, 3.0),
    (1e-3, 1e-3, -1e-3),
  ]
  out = [u[i % 64] @ np.diag(sv) @ v[i % 64].T for i, sv in enumerate(spectra * 4)]
  out += [np.eye(3), -np.eye(3), np.diag([1.0, -1.0, 1.0]), np.diag([0.0, 3.0, -2.0])]
  out += [np.diag([1.0, 2.0, 3.0])[list(p)] for p in ((0, 1, 2), (2, 0, 1), (1, 2, 0), (2, 1, 0))]
  out += [np.outer([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]), np.ones((3, 3)), np.triu(np.ones((3, 3)))]
  # Cross-covariances of exactly collinear and coplanar point sets, as Procrustes builds them.
  line = np.linspace(-1, 1, 24)[:, None] * np.array([0.3, -0.5, 0.8])
  plane = rng.normal(size=(24, 2)) @ np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.2]])
  for pts in (line, plane):
    rot = _rotations(rng, 1)[0]
    out.append((pts @ rot.T).T @ pts)
  return np.stack(out)


def _check_svd(a, u, s, vh, tol):
  a, u, s, vh = (np.asarray(x, np.float64) for x in (a, u, s, vh))
  scale = np.abs(a).max((-2, -1), keepdims=True) + 1e-300
  eye = np.eye(3)
  assert np.abs(u @ np.swapaxes(u, -1, -2) - eye).max() < tol
  assert np.abs(vh @ np.swapaxes(vh, -1, -2) - eye).max() < tol
  np.testing.assert_allclose(np.linalg.det(vh), 1.0, atol=tol)
  assert np.all(s >= 0) and np.all(np.diff(s, axis=-1) <= tol * scale[..., 0])
  rec = (u * s[..., None, :]) @ vh
  assert (np.abs(rec - a) / scale).max() < tol
  ref = np.linalg.svd(a, compute_uv=False)
  assert (np.abs(s - ref) / scale[..., 0]).max() < tol
  # det U carries the sign of det A (checked where det A is clearly non-zero).
  det = np.linalg.det(a / scale)
  clear = np.abs(det) > 1e-3
  np.testing.assert_array_equal(np.sign(np.linalg.det(u))[clear], np.sign(det)[clear])


def _check_kabsch(c, r, tol):
  c, r = np.asarray(c, np.float64), np.asarray(r, np.float64)
  scale = np.abs(c).max((-2, -1)) + 1e-300
  assert np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3)).max() < tol
  np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=tol)
  # Optimality holds also where the maximiser is not unique (rank 1 and 0).
  ref = np_kabsch(c)
  gap = (np.sum(ref * c, (-2, -1)) - np.sum(r * c, (-2, -1))) / scale
  assert gap.max() < tol


def test_svd_random_float32_matches_numpy():
  a = np.random.default_rng(0).normal(size=(20000, 3, 3))
  u, s, vh = _svd(jnp.asarray(a, jnp.float32))
  _check_svd(a, u, s, vh, 1e-5)


def test_kabsch_random_float32_accuracy():
  """~1e-6 on well-conditioned input; error grows like float32 rounding x the condition number."""
  a = np.random.default_rng(1).normal(size=(20000, 3, 3))
  r = np.asarray(_kabsch(jnp.asarray(a, jnp.float32)), np.float64)
  ref = np_kabsch(a)
  d = np.linalg.svd(a, compute_uv=False)
  signed = d * np.stack([np.ones(len(a)), np.ones(len(a)), np.sign(np.linalg.det(a))], -1)
  cond = d[:, 0] / (signed[:, 1] + signed[:, 2])  # sensitivity of the rotation to C
  err = np.abs(r - ref).max((-2, -1))
  assert err[cond < 10].max() < 2e-6
  assert (err / cond).max() < 2e-6
  _check_kabsch(a, r, 1e-5)


def test_float64_reaches_float64_rounding():
  a = np.concatenate(
    [np.random.default_rng(2).normal(size=(2000, 3, 3)), adversarial(np.random.default_rng(3))]
  )
  with jax.enable_x64(True):
    u, s, vh = _svd(jnp.asarray(a))
    r = _kabsch(jnp.asarray(a))
    assert u.dtype == jnp.float64 and r.dtype == jnp.float64
  _check_svd(a, u, s, vh, 1e-12)
  _check_kabsch(a, r, 1e-12)
  well = np.abs(np.linalg.det(a)) > 1e-2 * np.abs(a).max((-2, -1)) ** 3
  np.testing.assert_allclose(
    np.asarray(r)[:2000][well[:2000]], np_kabsch(a[:2000][well[:2000]]), atol=1e-10
  )


def test_adversarial_float32_proper_and_optimal():
  a = adversarial(np.random.default_rng(4))
  a32 = jnp.asarray(a, jnp.float32)
  u, s, vh = _svd(a32)
  _check_svd(a, u, s, vh, 1e-5)
  r = _kabsch(a32)
  _check_kabsch(a, r, 1e-5)
  assert np.all(np.isfinite(np.asarray(r)))


def test_degenerate_cases_by_hand():
  """Zero, rank-1 and reflected input give proper rotations with the expected action."""
  c = np.zeros((4, 3, 3))
  c[1] = np.outer([0.0, 1.0, 0.0], [1.0, 0.0, 0.0])  # rank 1: x maps onto y
  c[2] = np.diag([1.0, 1.0, -1.0])  # a reflection: the best rotation is the identity
  c[3] = np.diag([-1.0, -1.0, 1.0])  # 180 deg about z
  r = np.asarray(_kabsch(jnp.asarray(c, jnp.float32)))
  assert np.all(np.isfinite(r))
  np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)
  np.testing.assert_allclose(r[1] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(r[2], np.eye(3), atol=1e-6)
  np.testing.assert_allclose(r[3], np.diag([-1.0, -1.0, 1.0]), atol=1e-6)
  refl = np.asarray(_kabsch_refl(jnp.asarray(c[2:3], jnp.float32)))[0]
  np.testing.assert_allclose(refl, c[2], atol=1e-6)


def test_allow_reflection_is_orthogonal_procrustes():
  a = np.concatenate(
    [np.random.default_rng(5).normal(size=(500, 3, 3)), adversarial(np.random.default_rng(6))[:56]]
  )
  r = np.asarray(_kabsch_refl(jnp.asarray(a, jnp.float32)), np.float64)
  u, _, vh = np.linalg.svd(a)
  well = np.abs(np.linalg.det(a)) > 1e-3 * np.abs(a).max((-2, -1)) ** 3
  np.testing.assert_allclose(r[:500][well[:500]], (u @ vh)[:500][well[:500]], atol=1e-4)
  np.testing.assert_allclose(np.abs(np.linalg.det(r)), 1.0, atol=1e-5)
  neg = np.linalg.det(a) < -1e-3
  np.testing.assert_allclose(np.linalg.det(r)[neg], -1.0, atol=1e-5)


def test_scale_invariance_extreme_magnitudes():
  a = np.random.default_rng(7).normal(size=(64, 3, 3))
  r1 = np.asarray(_kabsch(jnp.asarray(a, jnp.float32)))
  for k in (1e-30, 1e30):
    rk = np.asarray(_kabsch(jnp.asarray(a * k, jnp.float32)))
    np.testing.assert_allclose(rk, r1, atol=1e-5)
    _, s, _ = _svd(jnp.asarray(a * k, jnp.float32))
    np.testing.assert_allclose(
      np.asarray(s, np.float64) / k, np.linalg.svd(a, compute_uv=False), rtol=1e-5, atol=1e-6
    )


def test_procrustes_recovers_rotation_and_leading_dims():
  """C built from rotated points (any leading dims) gives back the rotation."""
  rng = np.random.default_rng(8)
  rot = _rotations(rng, 6).reshape(2, 3, 3, 3)
  x = rng.normal(size=(2, 3, 24, 3))
  y = np.einsum("...ij,...nj->...ni", rot, x)
  c = np.einsum("...ni,...nj->...ij", y - y.mean(-2, keepdims=True), x - x.mean(-2, keepdims=True))
  r = np.asarray(s3.kabsch_rotation3(jnp.asarray(c, jnp.float32)))
  assert r.shape == (2, 3, 3, 3)
  np.testing.assert_allclose(r, rot, atol=2e-6)
  u, s, vh = s3.svd3(jnp.asarray(c, jnp.float32))
  assert u.shape == (2, 3, 3, 3) and s.shape == (2, 3, 3) and vh.shape == (2, 3, 3, 3)


def test_bad_input():
  with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
    s3.svd3(jnp.zeros((4, 3)))
  with pytest.raises(ValueError, match="c must"):
    s3.kabsch_rotation3(jnp.zeros((2, 3, 4)))
  with pytest.raises(TypeError, match="floating"):
    s3.svd3(jnp.zeros((3, 3), jnp.int32))


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
def test_half_precision_is_computed_in_float32(dtype):
  # Jacobi rotations in 8- or 11-bit mantissas lose several ulps: decomposed in float32 instead,
  # the results are the float32 ones rounded to the input dtype.
  a = jnp.asarray(np.random.default_rng(5).normal(size=(64, 3, 3)), dtype)
  single = [x.astype(dtype) for x in s3.svd3(a.astype(jnp.float32))]
  for got, want in zip(s3.svd3(a), single):
    assert got.dtype == dtype
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))
  r = s3.kabsch_rotation3(a)
  assert r.dtype == dtype
  want = s3.kabsch_rotation3(a.astype(jnp.float32)).astype(dtype)
  np.testing.assert_array_equal(np.asarray(r, np.float32), np.asarray(want, np.float32))
