"""forward / joints_only against a literal NumPy port of smplx's lbs, plus invariances and input checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body
from frappe_jax.body import model as M

V = 40


def _random_arrays(seed=0):
  r = np.random.default_rng(seed)
  w = r.uniform(size=(V, 24)) ** 4
  w /= w.sum(1, keepdims=True)
  reg = r.uniform(size=(24, V))
  reg /= reg.sum(1, keepdims=True)
  return dict(
    v_template=r.normal(size=(V, 3)) * 0.3,
    shapedirs=r.normal(size=(V, 3, 10)) * 0.01,
    posedirs=r.normal(size=(V, 3, 207)) * 0.01,
    J_regressor=reg,
    weights=w,
    faces=r.integers(0, V, size=(30, 3)),
  )


@pytest.fixture(scope="module")
def arrays():
  return _random_arrays()


@pytest.fixture(scope="module")
def random_model(arrays):
  return body.make_body_model(**arrays, name="random", landmark_ids=np.arange(21) + 5)


def _lbs_reference(a, betas, aa, transl):
  """smplx's lbs() for one frame, written out in float64 with a joint-by-joint loop and 4x4s."""
  v_shaped = a["v_template"] + a["shapedirs"] @ betas
  j = a["J_regressor"] @ v_shaped
  rots = []
  for v in aa:
    t = np.linalg.norm(v + 1e-8)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / t
    rots.append(np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k)
  rots = np.array(rots)
  feature = (rots[1:] - np.eye(3)).reshape(-1)
  v_posed = v_shaped + a["posedirs"].reshape(V * 3, 207).dot(feature).reshape(V, 3)
  g = [None] * 24
  for i, p in enumerate(M.SMPL_PARENTS):
    local = np.eye(4)
    local[:3, :3] = rots[i]
    local[:3, 3] = j[i] - (j[p] if p >= 0 else 0)
    g[i] = local if p < 0 else g[p] @ local
  g = np.array(g)
  posed_joints = g[:, :3, 3]
  a_mats = g.copy()
  a_mats[:, :3, 3] -= np.einsum("jik,jk->ji", g[:, :3, :3], j)
  t_v = np.einsum("vj,jab->vab", a["weights"], a_mats)
  verts = np.einsum("vab,vb->va", t_v, np.concatenate([v_posed, np.ones((V, 1))], 1))[:, :3]
  return verts + transl, posed_joints + transl


def _inputs(n, seed, scale=0.8):
  r = np.random.default_rng(seed)
  return (r.normal(size=(n, 10)), r.normal(size=(n, 24, 3)) * scale, r.normal(size=(n, 3)))


def test_forward_matches_smplx_reference(arrays, random_model):
  betas, aa, transl = _inputs(4, 1)
  aa[0] = 0.0  # the zero pose
  aa[1, 0] = [np.pi, 0, 0]  # a root rotation by pi
  out = jax.jit(body.forward)(
    random_model,
    jnp.asarray(betas, jnp.float32),
    jnp.asarray(aa, jnp.float32),
    jnp.asarray(transl, jnp.float32),
  )
  for i in range(4):
    rv, rj = _lbs_reference(arrays, betas[i], aa[i], transl[i])
    np.testing.assert_allclose(np.asarray(out.vertices[i]), rv, atol=2e-5)
    np.testing.assert_allclose(np.asarray(out.joints[i]), rj, atol=2e-5)


def test_rotation_matrix_input_equals_axis_angle_input(random_model):
  betas, aa, transl = (jnp.asarray(x, jnp.float32) for x in _inputs(3, 2))
  a = body.forward(random_model, betas, aa, transl)
  b = body.forward(random_model, betas, body.axis_angle_to_matrix(aa), transl)
  np.testing.assert_allclose(np.asarray(a.vertices), np.asarray(b.vertices), atol=1e-6)
  np.testing.assert_allclose(np.asarray(a.joints), np.asarray(b.joints), atol=1e-6)


def test_zero_pose_gives_shaped_template(arrays, random_model):
  betas = np.random.default_rng(3).normal(size=10)
  out = body.forward(random_model, jnp.asarray(betas, jnp.float32), jnp.zeros((24, 3)))
  v_shaped = arrays["v_template"] + arrays["shapedirs"] @ betas
  np.testing.assert_allclose(np.asarray(out.vertices), v_shaped, atol=1e-6)
  np.testing.assert_allclose(np.asarray(out.joints), arrays["J_regressor"] @ v_shaped, atol=1e-6)


def test_root_rotates_about_rest_pelvis(arrays, random_model):
  betas = np.random.default_rng(4).normal(size=10)
  r = np.asarray(body.rotation_about_axis("x", np.pi / 2))  # canonical y-up -> world z-up
  pose = np.zeros((24, 3, 3)) + np.eye(3)
  pose[0] = r
  transl = np.array([0.1, -0.2, 0.3])
  out = body.forward(
    random_model,
    jnp.asarray(betas, jnp.float32),
    jnp.asarray(pose, jnp.float32),
    jnp.asarray(transl, jnp.float32),
  )
  v_shaped = arrays["v_template"] + arrays["shapedirs"] @ betas
  j0 = (arrays["J_regressor"] @ v_shaped)[0]
  np.testing.assert_allclose(
    np.asarray(out.vertices), (v_shaped - j0) @ r.T + j0 + transl, atol=2e-6
  )
  # the world pelvis is J_0 + transl, not transl
  np.testing.assert_allclose(np.asarray(out.joints[0]), j0 + transl, atol=1e-6)


def test_joints_only_equals_forward_joints(random_model, builtin_model):
  betas, aa, transl = (jnp.asarray(x, jnp.float32) for x in _inputs(5, 5))
  for m in (random_model, builtin_model):
    full = body.forward(m, betas, aa, transl).joints
    fast = jax.jit(body.joints_only)(m, betas, aa, transl)
    np.testing.assert_allclose(np.asarray(fast), np.asarray(full), atol=1e-6)


def test_45_joints_append_landmark_vertices(random_model):
  betas, aa, transl = (jnp.asarray(x, jnp.float32) for x in _inputs(2, 6))
  out = body.forward(random_model, betas, aa, transl, num_joints=45)
  assert out.joints.shape == (2, 45, 3)
  np.testing.assert_allclose(
    np.asarray(out.joints[:, 24:]), np.asarray(out.vertices[:, 5:26]), atol=1e-7
  )
  no_landmarks = random_model.replace(landmark_ids=None)
  with pytest.raises(ValueError, match="landmark_ids"):
    body.forward(no_landmarks, betas, aa, num_joints=45)


def test_jit_equals_eager_and_batched_equals_unbatched(random_model):
  betas, aa, transl = (jnp.asarray(x, jnp.float32) for x in _inputs(6, 7))
  aa = aa.reshape(2, 3, 24, 3)
  transl = transl.reshape(2, 3, 3)
  betas = betas[:2, None]  # (2, 1, 10): one shape per sequence, broadcast over its frames
  eager = body.forward(random_model, betas, aa, transl)
  jitted = jax.jit(body.forward)(random_model, betas, aa, transl)
  assert eager.vertices.shape == (2, 3, V, 3) and eager.joints.shape == (2, 3, 24, 3)
  np.testing.assert_allclose(np.asarray(jitted.vertices), np.asarray(eager.vertices), atol=1e-6)
  for s in range(2):
    for t in range(3):
      one = body.forward(random_model, betas[s, 0], aa[s, t], transl[s, t])
      np.testing.assert_allclose(
        np.asarray(eager.vertices[s, t]), np.asarray(one.vertices), atol=1e-6
      )
      np.testing.assert_allclose(np.asarray(eager.joints[s, t]), np.asarray(one.joints), atol=1e-6)


def test_one_trace_per_shape(random_model):
  traces = []

  @jax.jit
  def f(m, b, p, t):
    traces.append(1)
    return body.joints_only(m, b, p, t)

  for seed in range(3):  # new values, same shapes: no retrace
    f(random_model, *(jnp.asarray(x, jnp.float32) for x in _inputs(4, seed)))
  assert len(traces) == 1
  f(random_model, *(jnp.asarray(x, jnp.float32) for x in _inputs(5, 0)))  # new shape: one more
  assert len(traces) == 2


def test_gradients_finite_at_zero_pose(random_model):
  betas = jnp.zeros((2, 10))
  pose = jnp.zeros((2, 24, 3))

  def loss(p, b):
    out = body.forward(random_model, b, p)
    return jnp.sum(out.vertices**2) + jnp.sum(body.joints_only(random_model, b, p) ** 2)

  gp, gb = jax.grad(loss, argnums=(0, 1))(pose, betas)
  assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(gb)))
  assert np.abs(np.asarray(gb)).max() > 0


def test_joints_only_gradient_matches_finite_differences(random_model):
  betas, aa, transl = (jnp.asarray(x, jnp.float32) for x in _inputs(1, 8, scale=0.5))
  w = jnp.asarray(np.random.default_rng(9).normal(size=(1, 24, 3)), jnp.float32)
  f = lambda p: jnp.sum(body.joints_only(random_model, betas, p, transl) * w)  # noqa: E731
  g = np.asarray(jax.grad(f)(aa))
  eps = 1e-3
  for j, c in ((0, 0), (4, 1), (16, 2), (20, 0)):
    e = jnp.zeros_like(aa).at[0, j, c].set(eps)
    fd = (f(aa + e) - f(aa - e)) / (2 * eps)
    np.testing.assert_allclose(g[0, j, c], float(fd), rtol=2e-2, atol=2e-3)


def test_forward_kinematics_public_api_matches_loop():
  r = np.random.default_rng(10)
  rots = np.asarray(body.axis_angle_to_matrix(jnp.asarray(r.normal(size=(24, 3)), jnp.float32)))
  rest = r.normal(size=(24, 3)).astype(np.float32)
  g_r, g_t = body.forward_kinematics(jnp.asarray(rots), jnp.asarray(rest))
  ref_r, ref_t = [None] * 24, [None] * 24
  for i, p in enumerate(M.SMPL_PARENTS):
    if p < 0:
      ref_r[i], ref_t[i] = rots[i], rest[i]
    else:
      ref_r[i] = ref_r[p] @ rots[i]
      ref_t[i] = ref_r[p] @ (rest[i] - rest[p]) + ref_t[p]
  np.testing.assert_allclose(np.asarray(g_r), np.array(ref_r), atol=2e-6)
  np.testing.assert_allclose(np.asarray(g_t), np.array(ref_t), atol=2e-6)


@pytest.mark.parametrize(
  "kind, kwargs, error, match",
  [
    ("pose", dict(pose=np.zeros((24, 2))), ValueError, r"pose must have shape \(\.\.\., 24, 3\)"),
    ("pose", dict(pose=np.zeros((23, 3))), ValueError, r"pose must have shape"),
    ("pose", dict(pose=np.zeros((24, 3), np.int32)), TypeError, r"pose must be a floating"),
    ("betas", dict(betas=np.zeros(8)), ValueError, r"betas must have shape \(\.\.\., 10\)"),
    ("betas", dict(betas=np.zeros(10, np.int64)), TypeError, r"betas must be a floating"),
    ("transl", dict(transl=np.zeros(2)), ValueError, r"transl must have shape \(\.\.\., 3\)"),
    (
      "lead",
      dict(pose=np.zeros((4, 24, 3)), betas=np.zeros((3, 10))),
      ValueError,
      r"do not broadcast",
    ),
  ],
)
def test_bad_inputs_name_the_argument(random_model, kind, kwargs, error, match):
  args = dict(betas=np.zeros(10, np.float32), pose=np.zeros((24, 3), np.float32), transl=None)
  args.update(kwargs)
  for fn in (body.forward, body.joints_only, jax.jit(body.joints_only)):
    with pytest.raises(error, match=match):
      fn(random_model, args["betas"], args["pose"], args["transl"])


def test_make_body_model_validates_and_precomputes(arrays):
  m = body.make_body_model(**arrays)
  np.testing.assert_allclose(
    np.asarray(m.J_template), arrays["J_regressor"] @ arrays["v_template"], atol=1e-6
  )
  np.testing.assert_allclose(
    np.asarray(m.J_shapedirs),
    np.einsum("jv,vcl->jcl", arrays["J_regressor"], arrays["shapedirs"]),
    atol=1e-6,
  )
  assert m.has_posedirs and m.parents == M.SMPL_PARENTS and m.faces.dtype == jnp.int32
  flat = dict(
    arrays, posedirs=arrays["posedirs"].reshape(V * 3, 207).T
  )  # smplx's (207, V*3) layout
  np.testing.assert_allclose(
    np.asarray(body.make_body_model(**flat).posedirs), arrays["posedirs"], atol=1e-7
  )
  with pytest.raises(ValueError, match=r"model\.pkl: key 'weights' has shape \(40, 23\)"):
    body.make_body_model(**dict(arrays, weights=arrays["weights"][:, :23]), source="model.pkl")
  with pytest.raises(ValueError, match=r"only SMPL's 24-joint"):
    body.make_body_model(**dict(arrays, J_regressor=np.ones((52, V)) / V))
  with pytest.raises(ValueError, match="NaN"):
    body.make_body_model(**dict(arrays, v_template=np.full((V, 3), np.nan)))
  with pytest.raises(ValueError, match="faces"):
    body.make_body_model(**dict(arrays, faces=np.array([[0, 1, V]])))
  with pytest.raises(ValueError, match="parents before children"):
    body.make_body_model(**arrays, parents=(-1, 2) + M.SMPL_PARENTS[2:])
