"""Parity of ``forward`` and ``joints_only`` with smplx's ``SMPL`` (docs/body.md#forward-pass),
float32 both sides.

(a) On a random 6890-vertex SMPL-layout model written to a temporary ``SMPL_NEUTRAL.pkl`` that
both libraries read: vertices and smplx's 45 joints (24 kinematic joints, then the 21 landmark
vertices of ``vertex_ids["smplh"]``), axis-angle and rotation-matrix poses, betas and transl.
(b) The same on a real SMPL file when ``FRAPPE_SMPL_PATH`` names one.

torch and smplx are not project dependencies; install the CPU build to run these:
``pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu``, then
``pip install smplx``.
"""

import os
import pickle

import jax
import numpy as np
import pytest

from frappe_jax._pickle import safe_load_pickle
from frappe_jax.body import forward, joints_only, load_body_model
from frappe_jax.body.model import SMPL_LANDMARK_IDS, SMPL_PARENTS

INSTALL = (
  "torch and smplx are not installed: "
  "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu && pip install smplx"
)
torch = pytest.importorskip("torch", reason=INSTALL)
smplx = pytest.importorskip("smplx", reason=INSTALL)

SMPL_PATH = os.environ.get("FRAPPE_SMPL_PATH")
V = 6890
ATOL = 1e-5  # metres
_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")

_forward45 = jax.jit(lambda m, b, p, t: forward(m, b, p, t, num_joints=45))
_joints = jax.jit(joints_only)


def _random_smpl_file(path):
  """A random SMPL-layout ``.pkl``: a 1.7 m cloud, sparse skin weights, non-zero blend shapes."""
  rng = np.random.default_rng(0)
  weights = np.zeros((V, 24))
  for k in range(4):  # up to 4 influences per vertex, as in SMPL
    weights[np.arange(V), rng.integers(0, 24, V)] += rng.random(V) + (k == 0)
  jreg = rng.random((24, V)) * (rng.random((24, V)) < 0.01)
  data = {
    "v_template": rng.uniform([-0.8, -1.0, -0.2], [0.8, 0.7, 0.2], size=(V, 3)),
    "shapedirs": rng.normal(scale=0.01, size=(V, 3, 10)),
    "posedirs": rng.normal(scale=0.01, size=(V, 3, 207)),
    "J_regressor": jreg / jreg.sum(1, keepdims=True),
    "weights": weights / weights.sum(1, keepdims=True),
    "kintree_table": np.stack([np.array((2**32 - 1,) + SMPL_PARENTS[1:]), np.arange(24)]),
    "f": rng.integers(0, V, size=(13776, 3)).astype(np.uint32),
  }
  with open(path, "wb") as f:
    pickle.dump(data, f, protocol=2)
  return data


def _read_raw(path):
  """The consumed keys of an SMPL ``.pkl`` as plain arrays, for smplx's ``data_struct``.

  smplx's own loader needs chumpy, which does not import on current numpy and Python, so the raw
  file goes through the restricted unpickler; smplx then applies its own slicing and conversions.
  """
  if path.endswith(".npz"):
    with np.load(path, allow_pickle=False) as z:
      return {k: z[k] for k in _KEYS}
  with open(path, "rb") as f:
    data = safe_load_pickle(f, source=path, encoding="latin1")
  return {k: np.asarray(data[k]) for k in _KEYS}


def _smplx_body(raw, batch):
  return smplx.SMPL(
    model_path="", data_struct=smplx.utils.Struct(**raw), batch_size=batch, num_betas=10
  )


def _random_rotations(rng, n):
  q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
  q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]
  return q * np.sign(np.linalg.det(q))[:, None, None]  # det +1


def _axis_angle_poses(rng):
  """``(6, 24, 3)``: zero pose, small random, moderate, large (2.5-3.1 rad, incl. near pi)."""
  dirs = rng.normal(size=(6, 24, 3))
  dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
  angles = np.stack(
    [
      np.zeros(24),
      rng.uniform(0, 0.3, 24),
      rng.uniform(0, 1.5, 24),
      rng.uniform(0.5, 2.0, 24),
      rng.uniform(2.5, 3.1, 24),
      np.full(24, np.pi - 1e-3),
    ]
  )
  return (dirs * angles[..., None]).astype(np.float32)


def _smplx_run(body, betas, pose, transl):
  """smplx's vertices and 45 joints; ``pose`` ``(B, 24, 3)`` axis-angle or ``(B, 24, 3, 3)``."""
  b = pose.shape[0]
  pose = torch.from_numpy(np.ascontiguousarray(pose))
  # smplx concatenates global_orient and body_pose along dim 1: flat axis-angle (B, 3) + (B, 69),
  # matrices (B, 1, 3, 3) + (B, 23, 3, 3).
  if pose.ndim == 3:
    orient, rest = pose[:, 0], pose[:, 1:].reshape(b, 69)
  else:
    orient, rest = pose[:, :1], pose[:, 1:]
  with torch.no_grad():
    out = body(
      betas=torch.from_numpy(betas),
      global_orient=orient,
      body_pose=rest,
      transl=torch.from_numpy(transl),
      pose2rot=pose.ndim == 3,
    )
  return out.vertices.numpy(), out.joints.numpy()


def _check_parity(model, raw, seed):
  rng = np.random.default_rng(seed)
  aa = _axis_angle_poses(rng)
  n = aa.shape[0]
  rotmats = _random_rotations(rng, n * 24).reshape(n, 24, 3, 3).astype(np.float32)
  betas = rng.normal(scale=1.5, size=(n, 10)).astype(np.float32)
  betas[0] = 0
  transl = rng.normal(size=(n, 3)).astype(np.float32)
  body = _smplx_body(raw, n)
  with jax.default_matmul_precision("highest"):
    for pose, b in ((aa, betas), (rotmats, betas[1:2])):  # per-frame betas; one broadcast shape
      want_v, want_j = _smplx_run(body, np.broadcast_to(b, betas.shape).copy(), pose, transl)
      assert want_j.shape == (n, 45, 3)
      verts, joints = _forward45(model, b, pose, transl)
      np.testing.assert_allclose(np.asarray(verts), want_v, rtol=0, atol=ATOL)
      np.testing.assert_allclose(np.asarray(joints), want_j, rtol=0, atol=ATOL)
      fast = _joints(model, b, pose, transl)
      np.testing.assert_allclose(np.asarray(fast), want_j[:, :24], rtol=0, atol=ATOL)
  return want_v, want_j


@pytest.fixture(scope="module")
def random_smpl(tmp_path_factory):
  path = str(tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.pkl")
  return path, _random_smpl_file(path)


def test_random_model_matches_smplx(random_smpl):
  path, data = random_smpl
  model = load_body_model(path)
  assert model.landmark_ids == SMPL_LANDMARK_IDS and model.has_posedirs
  verts, joints = _check_parity(model, _read_raw(path), seed=1)
  # The poses move the body far from rest and the 21 extra joints are smplx's landmark vertices,
  # so the comparison above is not vacuous.
  assert np.abs(verts - data["v_template"]).max() > 0.5
  np.testing.assert_array_equal(joints[:, 24:], verts[:, list(SMPL_LANDMARK_IDS)])


def test_smplx_reads_the_same_file_natively(random_smpl):
  """smplx's own loader on the plain-array file agrees with the ``data_struct`` route above."""
  path, _ = random_smpl
  native = smplx.create(path, model_type="smpl", gender="neutral", batch_size=1)
  via_struct = _smplx_body(_read_raw(path), 1)
  for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "lbs_weights", "parents"):
    assert torch.equal(getattr(native, name), getattr(via_struct, name)), name


@pytest.mark.skipif(
  not SMPL_PATH, reason="set FRAPPE_SMPL_PATH to a real SMPL file (e.g. SMPL_NEUTRAL.pkl)"
)
def test_real_smpl_file_matches_smplx():
  if not os.path.isfile(SMPL_PATH):
    pytest.fail(f"FRAPPE_SMPL_PATH={SMPL_PATH!r} is not a file")
  model = load_body_model(SMPL_PATH)
  assert model.num_vertices == V and model.landmark_ids == SMPL_LANDMARK_IDS
  _check_parity(model, _read_raw(SMPL_PATH), seed=2)
