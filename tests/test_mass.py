"""Segment masses, mesh volume and centre of mass: hand-checkable solids, de Leva, equivariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body
from frappe_jax.body import mass


def _box(lo, hi, n=3):
  """A closed, outward-oriented box surface with an n x n grid on each face."""
  verts, faces = [], []
  lo, hi = np.asarray(lo, float), np.asarray(hi, float)
  t = np.linspace(0, 1, n + 1)
  for axis in range(3):
    for side in (0, 1):
      a, b = [i for i in range(3) if i != axis]
      base = len(verts)
      for i in t:
        for j in t:
          p = np.empty(3)
          p[axis] = (lo, hi)[side][axis]
          p[a] = lo[a] + i * (hi[a] - lo[a])
          p[b] = lo[b] + j * (hi[b] - lo[b])
          verts.append(p)
      for i in range(n):
        for j in range(n):
          q = [
            base + i * (n + 1) + j,
            base + (i + 1) * (n + 1) + j,
            base + (i + 1) * (n + 1) + j + 1,
            base + i * (n + 1) + j + 1,
          ]
          faces += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
      v, f = np.array(verts), np.array(faces)
      a_, b_, c_ = v[f[-1, 0]], v[f[-1, 1]], v[f[-1, 2]]
      normal = np.cross(b_ - a_, c_ - a_)
      outward = (1 if side else -1) * normal[axis] > 0
      if not outward:
        faces[-2 * n * n :] = [(x, z, y) for x, y, z in faces[-2 * n * n :]]
  return np.array(verts), np.array(faces)


def _two_box_model():
  """Two boxes: one skinned to the pelvis (lower trunk), one to the head, with SMPL's shapes."""
  v1, f1 = _box([-0.1, -0.1, -0.1], [0.1, 0.1, 0.1], n=2)
  v2, f2 = _box([0.0, 0.5, 0.0], [0.2, 0.9, 0.1], n=4)  # an uneven vertex density per face
  v = np.concatenate([v1, v2])
  f = np.concatenate([f1, f2 + len(v1)])
  w = np.zeros((len(v), 24))
  w[: len(v1), 0] = 1.0
  w[len(v1) :, 15] = 1.0
  reg = np.full((24, len(v)), 1.0 / len(v))
  shapedirs = np.zeros((len(v), 3, 10))
  shapedirs[len(v1) :, 1, 0] = v2[:, 1] - 0.5  # beta0 stretches the head box upwards from y = 0.5
  return body.make_body_model(v, shapedirs, np.zeros((len(v), 3, 207)), reg, w, f), v1, v2


def test_mesh_volume_of_boxes():
  m, _, _ = _two_box_model()
  assert float(mass.mesh_volume(m, jnp.zeros(10))) == pytest.approx(0.008 + 0.008, rel=1e-5)
  assert float(mass.mesh_volume(m, jnp.eye(10)[0])) == pytest.approx(0.008 + 0.016, rel=1e-5)


def test_segment_centroids_are_solid_centroids():
  m, _, _ = _two_box_model()
  c = np.asarray(mass.segment_centroids(m, m.v_template))
  seg = mass.SEGMENT_NAMES
  np.testing.assert_allclose(c[seg.index("lower_trunk")], [0, 0, 0], atol=1e-6)
  np.testing.assert_allclose(c[seg.index("head")], [0.1, 0.7, 0.05], atol=1e-6)


def test_de_leva_fractions():
  for table in ("male", "female", "neutral"):
    f = mass.de_leva_fractions(table)
    assert f.shape == (16,) and f.sum() == pytest.approx(1.0)
  male = mass.de_leva_fractions("male")
  assert male[mass.SEGMENT_NAMES.index("left_thigh")] == pytest.approx(0.1416, abs=2e-4)
  assert male[mass.SEGMENT_NAMES.index("head")] == pytest.approx(0.0694, abs=2e-4)
  with pytest.raises(ValueError, match="table"):
    mass.de_leva_fractions("robot")


def test_segment_masses_redistribute_with_shape():
  m, _, _ = _two_box_model()
  f = mass.de_leva_fractions()
  seg = mass.SEGMENT_NAMES
  got = np.asarray(mass.segment_masses(m, jnp.zeros(10), 70.0))
  np.testing.assert_allclose(got, 70.0 * f, rtol=1e-5)
  # Doubling the head box's volume doubles its share before renormalising.
  got = np.asarray(mass.segment_masses(m, jnp.eye(10)[0], jnp.array(70.0)))
  w = f.copy()
  w[seg.index("head")] *= 2
  np.testing.assert_allclose(got, 70.0 * w / w.sum(), rtol=1e-5)


def test_builtin_segment_masses(builtin_model):
  betas = jnp.asarray(np.random.default_rng(0).normal(size=(3, 10)), jnp.float32)
  got = np.asarray(mass.segment_masses(builtin_model, betas, jnp.array([50.0, 70.0, 90.0])))
  np.testing.assert_allclose(got.sum(-1), [50, 70, 90], rtol=1e-5)
  zero = np.asarray(mass.segment_masses(builtin_model, jnp.zeros(10), 70.0))
  np.testing.assert_allclose(zero, 70.0 * mass.de_leva_fractions(), rtol=1e-4)
  longer_arms = np.asarray(mass.segment_masses(builtin_model, jnp.eye(10)[4] * 3, 70.0))
  arm = mass.SEGMENT_NAMES.index("left_forearm")
  assert longer_arms[arm] > zero[arm]


@pytest.fixture(scope="module")
def com_fn():
  return jax.jit(mass.center_of_mass)


def test_builtin_center_of_mass(builtin_model, com_fn):
  m = builtin_model
  com = np.asarray(com_fn(m, jnp.zeros(10), jnp.zeros((24, 3)), None))
  floor = float(np.asarray(m.v_template)[:, 1].min())
  assert abs(com[0]) < 1e-4  # left-right symmetric
  assert 0.53 < (com[1] - floor) / 1.70 < 0.58  # the usual 55-57 % of stature
  # Raising the arms (shoulders rotated 80 deg up about z) raises the centre of mass.
  pose = np.zeros((24, 3))
  pose[16], pose[17] = [0, 0, 1.4], [0, 0, -1.4]
  raised = np.asarray(com_fn(m, jnp.zeros(10), jnp.asarray(pose, jnp.float32), None))
  assert raised[1] > com[1] + 0.02


def test_center_of_mass_equivariance(builtin_model, com_fn):
  m = builtin_model
  r = np.random.default_rng(1)
  betas = jnp.asarray(r.normal(size=10), jnp.float32)
  pose = r.normal(size=(24, 3)) * 0.3
  pose[0] = 0
  base = np.asarray(com_fn(m, betas, jnp.asarray(pose, jnp.float32), None))
  transl = np.array([0.3, -0.1, 0.7], np.float32)
  moved = np.asarray(com_fn(m, betas, jnp.asarray(pose, jnp.float32), jnp.asarray(transl)))
  np.testing.assert_allclose(moved, base + transl, atol=1e-5)
  rz = np.asarray(body.rotation_about_axis("z", 0.9))
  pose[0] = np.asarray(body.matrix_to_axis_angle(jnp.asarray(rz, jnp.float32)))
  turned = np.asarray(com_fn(m, betas, jnp.asarray(pose, jnp.float32), None))
  j0 = np.asarray(body.rest_joints(m, betas))[0]
  np.testing.assert_allclose(turned, rz @ (base - j0) + j0, atol=1e-5)


def test_center_of_mass_batched(builtin_model, com_fn):
  r = np.random.default_rng(2)
  betas = jnp.asarray(r.normal(size=(2, 10)), jnp.float32)
  pose = jnp.asarray(r.normal(size=(2, 24, 3)) * 0.3, jnp.float32)
  both = np.asarray(com_fn(builtin_model, betas, pose, None))
  for i in range(2):
    one = np.asarray(com_fn(builtin_model, betas[i], pose[i], None))
    np.testing.assert_allclose(both[i], one, atol=1e-5)
