"""Synthetic generator: subjects, motion signatures, pressure physics, sensor, files
(docs/design.md#checks).

Every physical check recomputes its reference from the *saved* SMPL parameters with the body
model (``forward``, ``center_of_mass``) and reads forces from the uint8 readings x calibration,
so it tests the whole chain (dynamics, contact band, tilting, rasterisation, sensor, placement)
rather than restating the generator's own intermediate numbers.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body, mat
from frappe_jax.body.builtin import part_of_vertex
from frappe_jax.data import synthetic
from frappe_jax.data.synthetic import motions, physics
from frappe_jax.mat import geometry as mat_geometry

G = 9.81
DT = 1.0 / synthetic.FPS
GEOM = mat.get_geometry("motionpro_paper")
SECONDS = {"walk": 4.5, "jump": 2.7, "jumping_jack": 2.7, "crane": 4.0, "weight_shift": 4.0}


@pytest.fixture(scope="module")
def subject(builtin_model):
  return synthetic.sample_subject(np.random.default_rng(3), builtin_model)


@pytest.fixture(scope="module")
def sequences(builtin_model, subject):
  """One short sequence per motion, plus the saved parameters re-posed by the body model."""
  rng = np.random.default_rng(11)
  out = {}
  for name, motion in motions.MOTIONS.items():
    params = motion.sample(rng)
    seq = synthetic.generate_sequence(
      subject, motion, params, seed=5, body_model=builtin_model, seconds=SECONDS.get(name, 2.0)
    )
    out[name] = _repose(builtin_model, seq)
  return out


_forward = jax.jit(lambda m, b, th, tr: body.forward(m, b, th, tr).vertices)
_com = jax.jit(lambda m, b, th, tr: body.center_of_mass(m, b, th, tr))


def _repose(model, seq):
  """Vertices, CoM and pelvis from the saved float32 axis-angle parameters (chunks of 64)."""
  n = len(seq["transl"])
  theta = np.concatenate([seq["global_orient"][:, None], seq["body_pose"].reshape(n, 23, 3)], 1)
  pad = -(-n // 64) * 64
  th = np.concatenate([theta, np.repeat(theta[-1:], pad - n, 0)])
  tr = np.concatenate([seq["transl"], np.repeat(seq["transl"][-1:], pad - n, 0)])
  b = jnp.asarray(seq["betas"])
  verts = np.concatenate(
    [np.asarray(_forward(model, b, th[i : i + 64], tr[i : i + 64])) for i in range(0, pad, 64)]
  )[:n]
  com = np.concatenate(
    [np.asarray(_com(model, b, th[i : i + 64], tr[i : i + 64])) for i in range(0, pad, 64)]
  )[:n].astype(np.float64)
  load = seq["pressure"].reshape(n, -1).sum(-1) * physics.CALIBRATION
  return {
    **seq,
    "theta": theta,
    "verts": verts,
    "com_ref": com,
    "load": load,
    "pelvis": np.asarray(body.joints_only(model, b, theta, seq["transl"]))[:, 0],
  }


def _zmp(com):
  acc = np.zeros_like(com)
  acc[1:-1] = (com[2:] - 2 * com[1:-1] + com[:-2]) / DT**2
  return com[:, :2] - com[:, 2:3] * acc[:, :2] / (G + acc[:, 2:3]), acc


# --------------------------------------------------------------------------- subjects


def test_subject_stature_and_mass(builtin_model):
  rng = np.random.default_rng(0)
  subjects = [synthetic.sample_subject(rng, builtin_model) for _ in range(4)]
  extremes = [(1.57, 44.0), (1.85, 108.0), (1.57, 70.0), (1.85, 60.0)]
  betas = np.stack(
    [s.betas for s in subjects]
    + [synthetic.subject_betas(builtin_model, h, m) for h, m in extremes]
  )
  target_h = np.array([s.stature for s in subjects] + [h for h, _ in extremes])
  target_m = np.array([s.mass for s in subjects] + [m for _, m in extremes])
  v = np.asarray(body.shaped_vertices(builtin_model, betas))
  stature = v[..., 1].max(-1) - v[..., 1].min(-1)
  mass = np.asarray(body.mesh_volume(builtin_model, betas)) * 1010.0
  np.testing.assert_allclose(stature, target_h, atol=0.003)
  np.testing.assert_allclose(mass, target_m, rtol=0.02)
  for s in subjects:
    assert 1.57 <= s.stature <= 1.85 and 44 <= s.mass <= 108
    assert s.bmi == pytest.approx(s.mass / s.stature**2)
    assert s.betas.shape == (10,) and s.betas.dtype == np.float32
  # Stature comes from beta0, girth (mass at fixed stature) from beta1: distinct subjects differ.
  assert len({round(float(s.betas[1]), 3) for s in subjects}) == len(subjects)


# --------------------------------------------------------------------------- motions


def test_motion_registry():
  assert len(motions.MOTIONS) >= 12
  cats = {m.category for m in motions.MOTIONS.values()}
  assert {"daily", "robot", "flexibility", "aerobic", "traditional"} <= cats
  for m in motions.MOTIONS.values():
    assert len(m.params) >= 3, m.name
    assert all(lo < hi for lo, hi in m.params.values()), m.name


def test_supported_bodies_touch_the_floor_and_stay_on_the_mat(sequences):
  x0, y0, x1, y1 = GEOM.bounds
  for name, s in sequences.items():
    low = s["verts"][..., 2].min(-1)
    assert low.min() >= -0.005, name
    loaded = s["load"] > 0
    assert loaded.mean() > 0.5, name
    # Whenever the mat carries load, the body's lowest point is on the floor.
    assert np.all(np.abs(low[loaded]) <= 0.005), (name, np.abs(low[loaded]).max())
    xy = s["verts"][..., :2]
    assert xy[..., 0].min() >= x0 and xy[..., 0].max() <= x1, name
    assert xy[..., 1].min() >= y0 and xy[..., 1].max() <= y1, name


def test_planted_feet_do_not_slide(sequences):
  part, names = part_of_vertex()
  feet = np.isin(part, [names.index("left_foot"), names.index("right_foot")])
  for name, s in sequences.items():
    v = s["verts"][:, feet]
    down = v[..., 2] <= 0.002
    both = down[1:] & down[:-1]
    step = np.linalg.norm(v[1:, :, :2] - v[:-1, :, :2], axis=-1)
    if both.any():
      assert step[both].max() <= 0.002, (name, step[both].max())


def test_walking_distance_and_turn(sequences):
  s = sequences["walk"]
  path = np.sum(np.linalg.norm(np.diff(s["pelvis"][:, :2], axis=0), axis=-1))
  assert path >= 1.0
  facing = np.asarray(body.axis_angle_to_matrix(s["global_orient"]))[:, :, 2]  # canonical +z
  heading = np.unwrap(np.arctan2(facing[:, 1], facing[:, 0]))
  assert abs(heading[-1] - heading[0]) >= np.pi / 2
  # The body walks where it faces: the pelvis velocity points along the heading on average.
  vel = np.diff(s["pelvis"][:, :2], axis=0)
  along = np.sum(vel * facing[1:, :2], -1) / np.linalg.norm(facing[1:, :2], axis=-1)
  assert along.sum() > 0.8 * path


def test_lying_pelvis_low_and_torso_carries_load(sequences):
  part, names = part_of_vertex()
  torso = part == names.index("torso")
  for name in [n for n, m in motions.MOTIONS.items() if m.lying]:
    s = sequences[name]
    assert s["pelvis"][:, 2].max() < 0.2, name
    shares = []
    for k in range(0, len(s["verts"]), 5):
      v = s["verts"][k, torso]
      v = v[v[:, 2] < 0.02]
      row, col = (np.asarray(a) for a in mat.world_to_cell(GEOM, v[:, :2], nearest=True))
      under = np.zeros(GEOM.shape, bool)
      for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
          under[np.clip(row + dr, 0, GEOM.rows - 1), np.clip(col + dc, 0, GEOM.cols - 1)] = True
      p = s["pressure"][k].astype(np.float64)
      shares.append(p[under].sum() / p.sum())
    assert min(shares) >= 0.3, (name, min(shares))


def _flights(load):
  """``(start, end)`` frame ranges of zero load between loaded frames."""
  zero = load == 0
  out, k = [], 0
  while k < len(zero):
    if zero[k] and k > 0:
      e = k
      while e < len(zero) and zero[e]:
        e += 1
      if e < len(zero):
        out.append((k, e))
      k = e
    else:
      k += 1
  return out


def test_jumps_fly_with_zero_load(sequences):
  for name in [n for n, m in motions.MOTIONS.items() if m.jumping]:
    s = sequences[name]
    flights = _flights(s["load"])
    assert flights, name
    for a, e in flights:
      assert (e - a) * DT >= 0.2, (name, (e - a) * DT)
    low = s["verts"][..., 2].min(-1)
    air = low > 0.005
    assert air.sum() >= 3, name  # the zero-load check below is not vacuous
    # Zero load whenever the whole body is off the floor.
    assert np.all(s["pressure"][air] == 0), name


def test_push_off_impulse_matches_take_off_momentum(sequences, subject):
  s = sequences["jump"]
  a, e = _flights(s["load"])[0]
  com = s["com_ref"]
  low = s["verts"][..., 2].min(-1)
  fly = np.arange(a, e)
  fly = fly[low[fly] > 0.001]
  t = fly * DT
  c2, c1, _ = np.polyfit(t, com[fly, 2], 2)
  assert c2 == pytest.approx(-G / 2, rel=0.02)  # ballistic
  t_off = (a - 0.5) * DT  # between the last loaded frame and the first free one
  v_off = 2 * c2 * t_off + c1
  assert v_off > 1.0
  impulse = np.sum(s["load"][1:a] - subject.mass * G) * DT
  assert impulse == pytest.approx(subject.mass * v_off, rel=0.05)


def test_quasi_static_cop_follows_com(sequences):
  s = sequences["stand"]
  cop = np.asarray(mat.center_of_pressure(s["pressure"], GEOM))
  err = np.linalg.norm(cop - s["com_ref"][:, :2], axis=-1)
  assert err.max() <= 0.01, err.max()


def test_weight_shift_follows_the_lever_rule(sequences):
  s = sequences["weight_shift"]
  part, names = part_of_vertex()
  centres = []
  for foot in ("left_foot", "right_foot"):
    v = s["verts"][:, part == names.index(foot)]
    centres.append(np.array([vk[vk[:, 2] < 0.005, :2].mean(0) for vk in v]))
  left, right = centres
  axis = left - right
  length = np.linalg.norm(axis, axis=-1)
  zmp, _ = _zmp(s["com_ref"])
  lever = np.clip(np.sum((zmp - right) * axis, -1) / length**2, 0, 1)
  cells = np.asarray(mat.cell_centers(GEOM))[..., :2]
  mid = (left + right) / 2
  side = np.einsum("hwk,tk->thw", cells, axis) - np.sum(mid * axis, -1)[:, None, None]
  p = s["pressure"].astype(np.float64)
  share = (p * (side > 0)).sum((1, 2)) / p.sum((1, 2))
  k = slice(1, -1)  # the ZMP needs both neighbours
  assert np.ptp(lever[k]) > 0.25  # a real shift, not standing still
  assert np.abs(share[k] - lever[k]).max() <= 0.1


def test_load_is_weight_plus_vertical_inertia(sequences, subject):
  for name in ("squat", "taiji_sway", "leg_raise"):
    s = sequences[name]
    _, acc = _zmp(s["com_ref"])
    expected = subject.mass * (G + acc[1:-1, 2])
    # Dead-band and rounding lose a little load on every frame.
    np.testing.assert_allclose(s["load"][1:-1], expected, rtol=0.04, atol=5.0)


def test_contact_labels_follow_the_rule(sequences):
  n = mat.window_cells(GEOM)
  ys, xs = (np.asarray(a) for a in mat_geometry._axis_centers(GEOM))
  for name in ("walk", "jump", "leg_raise"):
    s = sequences[name]
    joints = s["keypoints"][:, list(body.CONTACT_JOINTS)].astype(np.float64)
    p = s["pressure"].astype(np.float64)
    # NumPy reference: cells whose centres lie in the n-cell square around the projection.
    half = n * GEOM.cell / 2
    jx, jy = joints[..., 0] - 1e-3 * GEOM.cell, joints[..., 1] - 1e-3 * GEOM.cell
    in_x = (xs[None, None] >= jx[..., None] - half) & (xs[None, None] < jx[..., None] + half)
    in_y = (ys[None, None] >= jy[..., None] - half) & (ys[None, None] < jy[..., None] + half)
    sums = np.einsum("thw,tjh,tjw->tj", p, in_y, in_x)
    expected = (sums >= 1) & (joints[..., 2] <= 0.15)
    assert np.array_equal(s["contact"].astype(bool), expected), name
  assert sequences["walk"]["contact"].any() and not sequences["walk"]["contact"].all()


# --------------------------------------------------------------------------- files


def _tree(root):
  return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_layout_dtypes_and_determinism(tmp_path, builtin_model):
  from frappe_jax._pickle import load_pickled_npy
  from frappe_jax.data.motionpro import read_sequence

  kw = {
    "num_subjects": 1,
    "seconds": 1.0,
    "motions": ["stand", "jump"],
    "seed": 7,
    "frames": False,
    "features": False,
    "body_model": builtin_model,
  }
  summary = synthetic.generate_dataset(tmp_path / "a", **kw)
  synthetic.generate_dataset(tmp_path / "b", **kw)
  a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
  assert a == b  # byte-identical
  other = _tree_after(tmp_path / "c", {**kw, "seed": 8})
  assert other["S01/synth/stand/pressure.npz"] != a["S01/synth/stand/pressure.npz"]
  assert not any(".tmp" in k for k in a)

  root = tmp_path / "a"
  meta = json.loads((root / "frappe_synthetic.json").read_text())
  assert meta == json.loads(json.dumps(summary))
  assert meta["seed"] == 7 and meta["calibration"] == 0.25
  assert meta["body_model"]["name"] == builtin_model.name
  assert len(meta["body_model"]["sha256"]) == 64
  assert mat.get_geometry(meta["geometry"]) == GEOM
  assert set(meta["camera"]) == {"R", "T", "K", "width", "height"}
  folder = root / "S01" / "synth" / "jump"
  with np.load(folder / "pressure.npz") as z:
    assert z.files == ["pressure"]
    p = z["pressure"]
  assert p.dtype == np.uint8 and p.shape == (30, GEOM.rows, GEOM.cols)
  smpl = load_pickled_npy(folder / "smpl.npy")
  assert {k: (v.dtype, v.shape) for k, v in smpl.items()} == {
    "betas": (np.float32, (10,)),
    "body_pose": (np.float32, (30, 69)),
    "global_orient": (np.float32, (30, 3)),
    "transl": (np.float32, (30, 3)),
  }
  kp = np.load(folder / "keypoints.npy")
  assert kp.dtype == np.float32 and kp.shape == (30, 24, 3)
  theta = np.concatenate([smpl["global_orient"][:, None], smpl["body_pose"].reshape(30, 23, 3)], 1)
  ref = np.asarray(body.joints_only(builtin_model, smpl["betas"], theta, smpl["transl"]))
  np.testing.assert_allclose(kp, ref, atol=1e-4)
  contact = np.load(folder / "contact.npy")
  assert contact.shape == (30, 10) and set(np.unique(contact)) <= {0, 1}
  subject = json.loads((folder / "subject.json").read_text())
  assert {"stature", "mass", "betas"} <= set(subject)
  assert json.loads((folder / "camera.json").read_text()) == meta["camera"]
  seq = read_sequence(folder, geometry=GEOM)  # the reader accepts what the generator writes
  assert np.array_equal(np.asarray(seq.pressure), p)


def _tree_after(root, kw):
  synthetic.generate_dataset(root, **kw)
  return _tree(root)


def test_bad_arguments(tmp_path, subject):
  with pytest.raises(ValueError, match="unknown"):
    synthetic.generate_dataset(tmp_path, motions=["moonwalk"])
  with pytest.raises(ValueError, match="num_subjects"):
    synthetic.generate_dataset(tmp_path, num_subjects=0)
  with pytest.raises(ValueError, match="lack"):
    synthetic.generate_sequence(subject, "walk", {}, seed=0)
