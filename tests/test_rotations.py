"""Rotation conversions against NumPy/SciPy references, round trips and gradients at singularities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frappe_jax.body import rotations as rot


def _rodrigues_np(aa):
  """float64 reference: R = exp(skew(aa)) via the matrix exponential series."""
  out = []
  for v in aa.reshape(-1, 3):
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)
    r, term = np.eye(3), np.eye(3)
    for n in range(1, 40):
      term = term @ k / n
      r = r + term
    out.append(r)
  return np.array(out).reshape(aa.shape[:-1] + (3, 3))


def _random_axis_angle(n, seed, max_angle=np.pi):
  r = np.random.default_rng(seed)
  axis = r.normal(size=(n, 3))
  axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
  return axis * r.uniform(0, max_angle, size=(n, 1))


_jit_aa2m = jax.jit(rot.axis_angle_to_matrix)
_jit_m2aa = jax.jit(rot.matrix_to_axis_angle)


def test_axis_angle_to_matrix_matches_series_reference():
  aa = _random_axis_angle(64, 0, max_angle=3.5)
  aa[:4] = [[0, 0, 0], [1e-5, 0, 0], [0, -2e-4, 1e-4], [np.pi, 0, 0]]
  got = np.asarray(_jit_aa2m(jnp.asarray(aa, jnp.float32)))
  np.testing.assert_allclose(got, _rodrigues_np(aa), atol=2e-6)
  np.testing.assert_allclose(
    got @ np.swapaxes(got, -1, -2), np.broadcast_to(np.eye(3), got.shape), atol=2e-6
  )
  np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=2e-6)


def test_axis_angle_arbitrary_leading_dims():
  aa = _random_axis_angle(24, 1).reshape(2, 3, 4, 3)
  got = rot.axis_angle_to_matrix(jnp.asarray(aa, jnp.float32))
  assert got.shape == (2, 3, 4, 3, 3)
  np.testing.assert_allclose(np.asarray(got), _rodrigues_np(aa), atol=2e-6)


def test_rodrigues_continuous_across_the_taylor_threshold():
  # The series branch and the exact branch must agree where they meet (|aa|^2 = 1e-6).
  t = np.sqrt(1e-6)
  axis = np.array([0.6, 0.0, 0.8])
  for f in (1 - 1e-4, 1 + 1e-4):
    aa = axis * t * f
    got = rot.axis_angle_to_matrix(jnp.asarray(aa, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), _rodrigues_np(aa), atol=1e-7)
    g = jax.jacobian(rot.axis_angle_to_matrix)(jnp.asarray(aa, jnp.float32))
    generators = np.stack([np.asarray(rot.skew(jnp.eye(3)[k])) for k in range(3)], -1)
    np.testing.assert_allclose(np.asarray(g), generators, atol=2e-3)  # dR/daa -> skew(e_k) at 0


def test_matrix_to_axis_angle_matches_scipy_and_round_trips():
  aa = _random_axis_angle(200, 2, max_angle=np.pi - 1e-3)
  m = _rodrigues_np(aa)
  got = np.asarray(_jit_m2aa(jnp.asarray(m, jnp.float32)))
  np.testing.assert_allclose(got, Rotation.from_matrix(m).as_rotvec(), atol=2e-6)
  np.testing.assert_allclose(got, aa, atol=2e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, np.pi - 1e-4, np.pi - 1e-6, np.pi])
def test_matrix_to_axis_angle_near_singular_angles(angle):
  axes = np.random.default_rng(3).normal(size=(50, 3))
  axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
  aa = axes * angle
  m = _rodrigues_np(aa)
  got = np.asarray(rot.matrix_to_axis_angle(jnp.asarray(m, jnp.float32)))
  # Compare as rotations: at exactly pi, aa and -aa are the same rotation.
  np.testing.assert_allclose(_rodrigues_np(got.astype(np.float64)), m, atol=3e-6)
  np.testing.assert_allclose(np.linalg.norm(got, axis=-1), angle, atol=3e-6)


def test_diag_1_m1_m1_is_pi_about_x():
  got = np.asarray(rot.matrix_to_axis_angle(jnp.diag(jnp.array([1.0, -1.0, -1.0]))))
  np.testing.assert_allclose(np.abs(got), [np.pi, 0, 0], atol=1e-6)


@pytest.mark.parametrize("point", ["identity", "pi", "generic"])
def test_gradients_finite_at_singular_points(point):
  aa = {
    "identity": np.zeros(3),
    "pi": np.array([np.pi, 0, 0]),
    "generic": np.array([0.3, -0.2, 0.5]),
  }[point]

  def round_trip(v):
    return jnp.sum(
      rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(v)) * jnp.array([1.0, 2.0, 3.0])
    )

  g = jax.grad(round_trip)(jnp.asarray(aa, jnp.float32))
  assert np.all(np.isfinite(np.asarray(g)))
  if (
    point != "pi"
  ):  # away from pi the round trip is the identity map, so the gradient is the weights
    np.testing.assert_allclose(np.asarray(g), [1.0, 2.0, 3.0], atol=1e-4)
  gm = jax.grad(lambda m: jnp.sum(rot.matrix_to_axis_angle(m)))(
    jnp.asarray(_rodrigues_np(aa), jnp.float32)
  )
  assert np.all(np.isfinite(np.asarray(gm)))


def test_rodrigues_gradient_matches_finite_differences():
  f = lambda v: jnp.sum(rot.axis_angle_to_matrix(v) * jnp.arange(9.0).reshape(3, 3))  # noqa: E731
  for v in ([0.3, -0.2, 0.5], [1e-4, 2e-4, -1e-4], [0.0, 0.0, 0.0]):
    v = np.array(v)
    g = np.asarray(jax.grad(f)(jnp.asarray(v, jnp.float32)))
    ref = np.array(
      [
        (
          np.sum(_rodrigues_np(v + e) * np.arange(9.0).reshape(3, 3))
          - np.sum(_rodrigues_np(v - e) * np.arange(9.0).reshape(3, 3))
        )
        / 2e-4
        for e in np.eye(3) * 1e-4
      ]
    )
    np.testing.assert_allclose(g, ref, atol=2e-3)


def test_quaternion_round_trip_and_sign():
  aa = _random_axis_angle(100, 4)
  m = _rodrigues_np(aa)
  q = np.asarray(rot.matrix_to_quaternion(jnp.asarray(m, jnp.float32)))
  assert np.all(q[:, 0] >= 0)
  ref = Rotation.from_matrix(m).as_quat()  # (x, y, z, w)
  ref = np.concatenate([ref[:, 3:], ref[:, :3]], -1)
  ref *= np.sign(ref[:, :1])
  np.testing.assert_allclose(q, ref, atol=2e-6)
  np.testing.assert_allclose(np.asarray(rot.quaternion_to_matrix(jnp.asarray(q))), m, atol=3e-6)


def test_rot6d_interleaved_layout_and_round_trip():
  # SPIN/VIBE mean-params root [1, 0, 0, -1, 0, 0] is diag(1, -1, -1) in the interleaved layout.
  m = np.asarray(rot.rot6d_to_matrix(jnp.array([1.0, 0, 0, -1, 0, 0])))
  np.testing.assert_allclose(m, np.diag([1.0, -1, -1]), atol=1e-7)
  mats = _rodrigues_np(_random_axis_angle(50, 5)).astype(np.float32)
  six = rot.matrix_to_rot6d(jnp.asarray(mats))
  np.testing.assert_array_equal(np.asarray(six), mats[:, :, :2].reshape(50, 6))
  np.testing.assert_allclose(np.asarray(rot.rot6d_to_matrix(six)), mats, atol=2e-6)


def test_rot6d_gram_schmidt_matches_numpy():
  x = np.random.default_rng(6).normal(size=(20, 6))
  got = np.asarray(rot.rot6d_to_matrix(jnp.asarray(x, jnp.float32)))
  a1, a2 = x[:, 0::2], x[:, 1::2]
  b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
  b2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
  b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
  ref = np.stack([b1, b2, np.cross(b1, b2)], -1)
  np.testing.assert_allclose(got, ref, atol=2e-6)


def test_rot6d_degenerate_input_has_finite_gradient():
  for x in (np.zeros(6), np.array([1.0, 1.0, 0, 0, 0, 0])):  # zero columns; parallel columns
    g = jax.grad(lambda v: jnp.sum(rot.rot6d_to_matrix(v) ** 2))(jnp.asarray(x, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))


def test_rotation_about_axis_conventions():
  # Rx(+90 deg) takes SMPL's canonical up (+y) to the world's up (+z)
  # (docs/conventions.md#the-smpl-body-frame-and-global_orient).
  rx = np.asarray(rot.rotation_about_axis("x", np.pi / 2))
  np.testing.assert_allclose(rx @ [0, 1, 0], [0, 0, 1], atol=1e-7)
  np.testing.assert_allclose(rx @ [0, 0, 1], [0, -1, 0], atol=1e-7)  # facing +z -> facing -y
  for axis, vec in (("y", [0, 1.0, 0]), ("z", [0, 0, 1.0])):
    aa = np.asarray(vec) * 0.7
    np.testing.assert_allclose(
      np.asarray(rot.rotation_about_axis(axis, 0.7)), _rodrigues_np(aa), atol=1e-6
    )
  assert rot.rotation_about_axis("z", jnp.zeros((2, 5))).shape == (2, 5, 3, 3)
  with pytest.raises(ValueError, match="axis"):
    rot.rotation_about_axis("w", 0.1)
