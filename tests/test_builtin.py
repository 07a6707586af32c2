"""The built-in body model against every numeric criterion of docs/body.md#criteria."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body
from frappe_jax.body import builtin

H = builtin.STATURE


@pytest.fixture(scope="module")
def m(builtin_model):
  return builtin_model


@pytest.fixture(scope="module")
def arrays(m):
  return {
    k: np.asarray(getattr(m, k), np.float64)
    for k in ("v_template", "shapedirs", "J_regressor", "weights")
  }


@pytest.fixture(scope="module")
def faces(m):
  return np.asarray(m.faces)


def _stature(v):
  return np.ptp(v[:, 1])


def _volume(v, f):
  a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
  return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def _components(n, f):
  parent = list(range(n))

  def find(i):
    while parent[i] != i:
      parent[i] = parent[parent[i]]
      i = parent[i]
    return i

  for a, b, c in f:
    for x, y in ((a, b), (b, c)):
      parent[find(x)] = find(y)
  roots = np.array([find(i) for i in range(n)])
  return [np.flatnonzero(roots == r) for r in np.unique(roots)]


def test_layout_and_size(m):
  v = m.num_vertices
  assert 3000 <= v <= 7000
  assert m.v_template.shape == (v, 3) and m.shapedirs.shape == (v, 3, 10)
  assert (
    m.posedirs.shape == (v, 3, 207) and not np.any(np.asarray(m.posedirs)) and not m.has_posedirs
  )
  assert m.J_regressor.shape == (24, v) and m.weights.shape == (v, 24) and m.faces.shape[1] == 3
  assert m.parents == body.SMPL_PARENTS and m.name == builtin.NAME
  assert len(m.landmark_ids) == 21 and len(m.foot_ids) == 4


def test_deterministic():
  fresh = builtin._build.__wrapped__()
  cached = builtin._build()
  for a, b in zip(fresh[1:5], cached[1:5]):
    if isinstance(a, np.ndarray):
      np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(fresh[1].vertices, cached[1].vertices)
  np.testing.assert_array_equal(fresh[1].faces, cached[1].faces)
  assert fresh[5:] == cached[5:]


def test_every_component_is_closed_oriented_and_positive(arrays, faces):
  v = arrays["v_template"]
  directed = collections.Counter(
    map(tuple, np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]))
  )
  assert all(n == 1 for n in directed.values()), "a directed edge repeats: inconsistent orientation"
  assert all((b, a) in directed for a, b in directed), "an edge with one face: not watertight"
  comps = _components(len(v), faces)
  assert len(comps) == 14
  for ids in comps:
    sel = np.isin(faces, ids).all(1)
    assert _volume(v, faces[sel]) > 1e-5  # > 10 cm^3, outward normals
  assert np.all(
    np.linalg.norm(
      np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]), axis=1
    )
    > 0
  )


def test_stature_and_anthropometric_joints(arrays):
  assert _stature(arrays["v_template"]) == pytest.approx(H, abs=1e-6)
  j = arrays["J_regressor"] @ arrays["v_template"]
  np.testing.assert_allclose(j, builtin.anthropometric_joints(), atol=1e-3)
  floor = arrays["v_template"][:, 1].min()
  hip_height = (j[1, 1] - floor) / H
  knee_height = (j[4, 1] - floor) / H
  assert 0.45 < hip_height < 0.55 and 0.25 < knee_height < 0.31  # Drillis & Contini ballpark
  np.testing.assert_allclose(j[1] * [-1, 1, 1], j[2], atol=1e-6)  # left/right mirror images


def test_regressor_is_convex_and_reproduces_joints_for_every_beta(arrays):
  reg = arrays["J_regressor"]
  assert reg.min() >= 0
  np.testing.assert_allclose(reg.sum(1), 1.0, atol=1e-9)
  r = np.random.default_rng(0)
  j0 = builtin.anthropometric_joints()
  for betas in r.normal(size=(5, 10)) * 2:
    v = arrays["v_template"] + arrays["shapedirs"] @ betas
    j = reg @ v
    # stature scaling moves every joint radially from the pelvis; girth moves no joint
    expected_j_from_stature = j0 * (1 + 0.07 / H * betas[0])
    v_stature_only = arrays["v_template"] + arrays["shapedirs"][..., 0] * betas[0]
    np.testing.assert_allclose(reg @ v_stature_only, expected_j_from_stature, atol=1e-3)
    v_girth_only = arrays["v_template"] + arrays["shapedirs"][..., 1] * betas[1]
    np.testing.assert_allclose(reg @ v_girth_only, j0, atol=1e-3)
    assert np.all(np.isfinite(j))


def _measures(j):
  return {
    "leg": np.linalg.norm(j[1] - j[4]) + np.linalg.norm(j[4] - j[7]),
    "torso": np.linalg.norm(j[0] - j[12]),
    "arm": np.linalg.norm(j[16] - j[18]) + np.linalg.norm(j[18] - j[20]),
    "shoulders": np.linalg.norm(j[16] - j[17]),
    "hips": np.linalg.norm(j[1] - j[2]),
    "thigh": np.linalg.norm(j[1] - j[4]),
  }


@pytest.mark.parametrize(
  "index, measure",
  [(2, "leg"), (3, "torso"), (4, "arm"), (5, "shoulders"), (6, "hips"), (7, "thigh")],
)
def test_proportion_directions(arrays, index, measure):
  reg = arrays["J_regressor"]
  v0 = arrays["v_template"]
  base = _measures(reg @ v0)
  for sign in (1, -1):
    v = v0 + sign * arrays["shapedirs"][..., index]
    changed = _measures(reg @ v)
    assert sign * (changed[measure] / base[measure] - 1) >= 0.02
    assert abs(_stature(v) - _stature(v0)) < 0.005


def test_stature_direction(arrays):
  v0 = arrays["v_template"]
  for sign in (1, -1):
    assert _stature(v0 + sign * arrays["shapedirs"][..., 0]) - H == pytest.approx(
      sign * 0.07, abs=1e-3
    )


def test_girth_direction(arrays, faces):
  v0 = arrays["v_template"]
  vol0 = _volume(v0, faces)
  for sign in (1, -1):
    v = v0 + sign * arrays["shapedirs"][..., 1]
    assert 0.12 <= sign * (_volume(v, faces) / vol0 - 1) <= 0.18
    assert abs(_stature(v) - H) < 1e-4


def test_last_two_directions_are_zero(arrays):
  assert not np.any(arrays["shapedirs"][..., 8:])


def test_skin_weights(arrays, faces):
  w = arrays["weights"]
  assert w.min() >= 0
  np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
  assert (w > 0).sum(1).max() <= 4
  # Smooth: neighbouring vertices never differ by more than a quarter of a weight, and every joint
  # that has a blend zone takes intermediate values there (not a 0/1 switch).
  edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
  assert np.abs(w[edges[:, 0]] - w[edges[:, 1]]).max() <= 0.25
  for joint in (1, 4, 7, 16, 18, 20):
    col = w[:, joint]
    assert np.any((col > 0.3) & (col < 0.7)), f"joint {joint} has no blend zone"


def test_flat_soles(m, arrays, faces):
  v = arrays["v_template"]
  near = (v[:, 1] - v[:, 1].min()) < 0.002
  tri = faces[near[faces].all(1)]
  a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
  area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
  for side in (1, -1):
    assert area[side * a[:, 0] > 0].sum() >= 80e-4  # m^2, per foot


def _pose(**joints):
  p = np.zeros((24, 3))
  for name, aa in joints.items():
    p[body.SMPL_JOINT_NAMES.index(name)] = aa
  return jnp.asarray(p, jnp.float32)


def _touching(m, pose, down, tol=0.01):
  """Vertices within ``tol`` of the lowest point along ``down`` (canonical frame) and their joints."""
  v = np.asarray(body.forward(m, jnp.zeros(10), pose).vertices)
  depth = v @ np.asarray(down, float)
  touch = depth > depth.max() - tol
  return touch, np.argmax(np.asarray(m.weights), 1)


def _touches(touch, dominant, joints):
  return bool(np.any(touch & np.isin(dominant, joints)))


def test_floor_contact_surfaces(m):
  half = np.pi / 2
  # Lying on the back (floor behind, -z): pelvis and back.
  touch, dom = _touching(m, _pose(), down=[0, 0, -1])
  assert _touches(touch, dom, [0, 3, 6, 9])
  # Sitting on the floor, legs forward (hips flexed 90 deg): pelvis and the backs of the legs.
  touch, dom = _touching(m, _pose(left_hip=[-half, 0, 0], right_hip=[-half, 0, 0]), down=[0, -1, 0])
  assert _touches(touch, dom, [0]) and _touches(touch, dom, [1, 2, 4, 5, 7, 8])
  # Kneeling (knees flexed 90 deg, feet stretched back along the shanks): knees.
  kneel = dict(
    left_knee=[half, 0, 0],
    right_knee=[half, 0, 0],
    left_ankle=[half, 0, 0],
    right_ankle=[half, 0, 0],
  )
  touch, dom = _touching(m, _pose(**kneel), down=[0, -1, 0], tol=0.02)
  assert _touches(touch, dom, [1, 2, 4, 5])
  # Prone plank on straight arms (arms pointing at the floor in front, +z): hands.
  arms_down = dict(left_shoulder=[0, -half, 0], right_shoulder=[0, half, 0])
  touch, dom = _touching(m, _pose(**arms_down), down=[0, 0, 1])
  assert _touches(touch, dom, [20, 21, 22, 23])
  # Forearm plank (forearms flat, pointing at the head): elbows and forearms.
  elbows = dict(arms_down, left_elbow=[0, 0, half], right_elbow=[0, 0, -half])
  touch, dom = _touching(m, _pose(**elbows), down=[0, 0, 1])
  assert _touches(touch, dom, [18, 19])


def test_landmarks_sit_on_their_body_parts(m, arrays):
  v = arrays["v_template"]
  lm = v[list(m.landmark_ids)]
  names = body.EXTRA_JOINT_NAMES
  for i, name in enumerate(names):
    if name.startswith("left"):
      assert lm[i, 0] > 0, name
    elif name.startswith("right"):
      assert lm[i, 0] < 0, name
  nose, heel, toe = (
    lm[names.index("nose")],
    lm[names.index("left_heel")],
    lm[names.index("left_big_toe")],
  )
  assert nose[2] > 0.07 and nose[1] > v[:, 1].max() - 0.2
  assert toe[2] > heel[2] + 0.2 and heel[1] < v[:, 1].min() + 0.02
  ft = v[list(m.foot_ids)]  # left toe, left heel, right toe, right heel
  np.testing.assert_allclose(ft[[0, 1]] * [-1, 1, 1], ft[[2, 3]], atol=1e-6)
  assert np.all(ft[:, 1] < v[:, 1].min() + 0.02)


def test_standing_in_the_world_frame(m):
  # Root Rx(+90 deg) stands the canonical body up in the z-up world, facing -y.
  pose = np.zeros((24, 3))
  pose[0] = [np.pi / 2, 0, 0]
  out = body.forward(m, jnp.zeros(10), jnp.asarray(pose, jnp.float32))
  v = np.asarray(out.vertices)
  assert np.ptp(v[:, 2]) == pytest.approx(H, abs=1e-4)
  nose = v[m.landmark_ids[0]]
  assert nose[1] < -0.05  # the face points to -y, towards the frontal camera


def test_jit_forward_on_builtin(m):
  f = jax.jit(body.forward)
  out = f(m, jnp.zeros((2, 10)), jnp.zeros((2, 24, 3)))
  np.testing.assert_allclose(np.asarray(out.vertices[0]), np.asarray(m.v_template), atol=1e-6)
