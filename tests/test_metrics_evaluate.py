"""frappe_jax.metrics.evaluate: SMPL parameters -> pooled tables, against the metrics themselves."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import frappe_jax.metrics as M
from frappe_jax import body, mat
from frappe_jax.metrics import dataset as ev

LENGTHS = (40, 60)  # both in the 64-frame bucket; 2 chunks of 32 frames each
CHUNK = 32
GEOM = mat.centered_geometry(20, 16, 0.1)  # a coarse 2.0 m x 1.6 m mat: small frames


def _model(rng, n=15):
  """A small SMPL-layout model: ``n`` random tetrahedra (closed, so segment volumes and the
  centre of mass are well conditioned), each skinned mostly to one joint."""
  corners = np.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0], [0.0, 0.06, 0.0], [0.0, 0.0, 0.06]])
  verts = (rng.normal(size=(n, 1, 3)) * 0.3 + corners).reshape(-1, 3)
  faces = np.arange(n)[:, None, None] * 4 + np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
  owner = np.repeat(rng.choice(24, size=n, replace=False), 4)
  w = 0.1 * rng.random((4 * n, 24))
  w[np.arange(4 * n), owner] += 1.0
  jr = rng.random((24, 4 * n))
  return body.make_body_model(
    verts,
    rng.normal(size=(4 * n, 3, 10)) * 0.01,
    np.zeros((4 * n, 3, 207)),
    jr / jr.sum(1, keepdims=True),
    w / w.sum(1, keepdims=True),
    faces.reshape(-1, 3),
    name="random-test",
    foot_ids=(0, 1, 2, 3),
    landmark_ids=tuple(range(4, 25)),
  )


def _seq(rng, t, base=None):
  if base is None:
    return {
      "betas": rng.normal(size=10) * 0.5,
      "pose": rng.normal(size=(t, 24, 3)) * 0.3,
      "transl": np.cumsum(rng.normal(size=(t, 3)) * 0.01, 0),
    }
  # A prediction near the ground truth whose feet slide little.
  return {
    "betas": base["betas"] + 0.1,
    "pose": base["pose"] + rng.normal(size=(t, 24, 3)) * 0.02,
    "transl": base["transl"] + rng.normal(size=(t, 3)) * 0.002,
  }


@pytest.fixture(scope="module")
def data():
  rng = np.random.default_rng(0)
  model = _model(rng)
  gt = [_seq(rng, t) for t in LENGTHS]
  # Slow ground truth in the second sequence, so that FS finds contacts.
  gt[1]["pose"] = np.repeat(gt[1]["pose"][::10], 10, axis=0) + rng.normal(size=(60, 24, 3)) * 1e-3
  gt[1]["transl"] = np.zeros((60, 3))
  pred = [_seq(rng, t, g) for t, g in zip(LENGTHS, gt)]
  contact = [rng.random((t, 10)) > 0.5 for t in LENGTHS]
  pressure = []
  for t in LENGTHS:
    p = (rng.random((t,) + GEOM.shape) > 0.8) * rng.integers(1, 200, size=(t,) + GEOM.shape)
    p[5] = 0  # one frame in flight: no support region
    pressure.append(p.astype(np.uint8))
  return model, pred, gt, contact, pressure


_forward = jax.jit(body.forward)
_com = jax.jit(body.center_of_mass)


def _direct(model, seqs):
  """Joints, vertices and CoM of each sequence padded to the 64-frame bucket (its last frame
  repeated), and masks: each function below then compiles once for both sequences."""
  out = []
  for s in seqs:
    pad = 64 - len(s["pose"])
    pose, transl = (
      np.concatenate([x, np.repeat(x[-1:], pad, 0)]) for x in (s["pose"], s["transl"])
    )
    o = _forward(model, s["betas"], pose, transl)
    out.append((o.joints, o.vertices, _com(model, s["betas"], pose, transl)))
  masks = [np.arange(64) < len(s["pose"]) for s in seqs]
  return [list(x) for x in zip(*out)], masks


def _pooled(values):
  """Concatenate-then-mean over sequences of (values, valid) pairs (the references' pooling)."""
  v = np.concatenate([np.asarray(a).ravel() for a, _ in values])
  m = np.concatenate([np.asarray(b).ravel() for _, b in values])
  return v[m].mean(), int(m.sum())


def test_evaluate_equals_pooled_metrics(data):
  model, pred, gt, contact, pressure = data
  done = [True, False]
  (pj, pv, pcom), masks = _direct(model, pred)
  (gj, gv, _), _ = _direct(model, gt)
  ids = [0, 1, 2, 4, 7]
  robot = [
    np.asarray(p)[: len(s["pose"]), ids] + np.array([0.0, 0.03, 0.04]) for p, s in zip(pj, pred)
  ]
  sizes = ev._sequence_pass._cache_size(), ev._body_chunk._cache_size()
  rep = M.evaluate(
    model,
    pred,
    gt,
    contact=contact,
    pressure=pressure,
    geometry=GEOM,
    humanoid={"robot_joints": robot, "robot_joint_ids": ids, "completed": done},
    chunk=CHUNK,
    synthetic=True,
  )
  # Two lengths in one bucket and four chunks of one size: one compile each (at most).
  assert ev._sequence_pass._cache_size() - sizes[0] <= 1
  assert ev._body_chunk._cache_size() - sizes[1] <= 1

  def check(table, col, want, atol=0.0):
    res = rep.tables[table][col]
    assert res is not None and res.count == want[1], (table, col, res)
    np.testing.assert_allclose(res.mean, want[0], rtol=2e-5, atol=atol, err_msg=f"{table}/{col}")

  kw = {"return_valid": True}
  runs = list(zip(pj, gj, masks))
  lab = [M.pad_frames(x.astype(np.float32), 64)[0] for x in contact]
  check("pressure_only", "MPJPE", _pooled([M.mpjpe(p, g, m, **kw) for p, g, m in runs]))
  check("pressure_only", "LMPJPE", _pooled([M.lower_body_mpjpe(p, g, m, **kw) for p, g, m in runs]))
  check("pressure_only", "PMPJPE", _pooled([M.pa_mpjpe(p, g, m, **kw) for p, g, m in runs]))
  check(
    "pressure_only", "LPMPJPE", _pooled([M.lower_body_pa_mpjpe(p, g, m, **kw) for p, g, m in runs])
  )
  check("pressure_only", "GTraj", _pooled([M.gtraj(p, g, m, **kw) for p, g, m in runs]))
  check("ablation", "GMPJPE", _pooled([M.gmpjpe(p, g, m, **kw) for p, g, m in runs]))
  check(
    "fusion",
    "PVE",
    _pooled(
      [
        M.pve(a, b, m, pred_joints=p, target_joints=g, **kw)
        for (p, g, m), a, b in zip(runs, pv, gv)
      ]
    ),
  )
  check("fusion", "Accel", _pooled([M.accel_error(p, g, m, **kw) for p, g, m in runs]))
  check("trajectory", "WMPJPE", _pooled([M.wmpjpe(p, g, m, **kw) for p, g, m in runs]))
  check("trajectory", "WAMPJPE", _pooled([M.wampjpe(p, g, m, **kw) for p, g, m in runs]))
  check("trajectory", "RTE", _pooled([M.rte(p[:, 0], g[:, 0], m, **kw) for p, g, m in runs]))
  check("trajectory", "Jitter", _pooled([M.jitter(p, m, **kw) for p, _, m in runs]))
  check("trajectory", "WBCE", _pooled([M.wbce(p, c, m, **kw) for (p, _, m), c in zip(runs, lab)]))
  fs = [M.foot_sliding(a, b, m, points=model.foot_ids, **kw) for a, b, m in zip(pv, gv, masks)]
  assert _pooled(fs)[1] > 0
  check("ablation", "FS", _pooled(fs))
  # Pooling is frame-weighted: not the mean of the two sequence means.
  per_seq = [
    np.asarray(v)[np.asarray(ok)].mean() for v, ok in (M.mpjpe(p, g, m, **kw) for p, g, m in runs)
  ]
  assert abs(rep.tables["fusion"]["MPJPE"].mean - np.mean(per_seq)) > 1e-3
  # Humanoid: the robot is the predicted human's mapped joints plus a constant 5 cm offset.
  hum = rep.tables["humanoid"]
  np.testing.assert_allclose(hum["MPJPE-R"].mean, 0.0, atol=1e-3)
  assert hum["MPJPE-R"].count == sum(LENGTHS)
  np.testing.assert_allclose(hum["Fréchet"].mean, 50.0, rtol=1e-5)
  assert hum["Fréchet"].count == 1 + 1  # one (partial) 100-frame segment per sequence
  assert hum["Complete"] == M.MetricResult(50.0, 2, 0)
  # E_com from the predicted body's centre of mass; E_cop from the mat's CoP (0 in its hull).
  e_com = []
  for com, press, m in zip(pcom, pressure, masks):
    pts, valid = mat.support_polygon(M.pad_frames(press, 64)[0], GEOM)
    e_com.append(M.com_support_error(com[:, :2], pts, valid, m, **kw))
  check("humanoid", "E_com", _pooled(e_com))
  assert hum["E_com"].invalid == 2 and hum["E_cop"].invalid == 2  # the two flight frames
  assert hum["E_cop"].mean == 0.0


def test_joint_subset_drops_the_hands(data):
  """``joints=22``: the joint-error columns over the losses' 22 joints, against the metrics."""
  model, pred, gt, *_ = data
  (pj, _, _), masks = _direct(model, pred)
  (gj, _, _), _ = _direct(model, gt)
  rep = M.evaluate(model, pred, gt, joints=22, tables=("pressure_only", "trajectory"), chunk=CHUNK)
  kw = {"return_valid": True, "joints": 22}
  runs = list(zip(pj, gj, masks))
  for col, fn in (("MPJPE", M.mpjpe), ("PMPJPE", M.pa_mpjpe), ("GMPJPE", M.gmpjpe)):
    want = _pooled([fn(p, g, m, **kw) for p, g, m in runs])
    np.testing.assert_allclose(rep.tables["pressure_only"][col].mean, want[0], rtol=2e-5)
  want = _pooled([M.jitter(p, m, **kw) for p, _, m in runs])
  np.testing.assert_allclose(rep.tables["trajectory"]["Jitter"].mean, want[0], rtol=2e-5)
  full = M.evaluate(model, pred, gt, tables=("pressure_only",), chunk=CHUNK)
  assert (
    abs(full.tables["pressure_only"]["MPJPE"].mean - rep.tables["pressure_only"]["MPJPE"].mean)
    > 1e-3
  )  # the hands did count
  # GTraj is the root's: the same either way.
  np.testing.assert_allclose(
    full.tables["pressure_only"]["GTraj"].mean, rep.tables["pressure_only"]["GTraj"].mean, rtol=1e-6
  )
  with pytest.raises(ValueError, match="joints"):
    M.evaluate(model, pred, gt, joints=30, tables=("pressure_only",), chunk=CHUNK)


def test_report_dict_markdown_and_na(data):
  model, pred, gt, contact, _ = data
  rep = M.evaluate(
    model,
    pred,
    gt,
    contact=contact,
    chunk=CHUNK,
    synthetic=True,
    rte_normalize="path_length",
    label="FRAPPE",
  )
  d = rep.as_dict()
  json.dumps(d)  # plain JSON
  assert d["synthetic"] and set(d["tables"]) == set(M.TABLES)
  assert d["tables"]["trajectory"]["RTE"]["unit"] == "%"
  assert d["tables"]["humanoid"]["MPJPE-R"]["value"] is None  # no robot data: n/a
  assert d["tables"]["humanoid"]["E_com"]["value"] is None  # no pressure: n/a
  md = rep.markdown()
  assert md.count("SYNTHETIC — ") == len(M.TABLES)
  assert "| method | MPJPE (mm) | PMPJPE (mm) | PVE (mm) | Accel (m/s²) |" in md
  assert "Jitter (10 m/s³)" in md and "RTE (%)" in md and "Complete (%)" in md
  assert "| FRAPPE (SYNTHETIC) |" in md and "n/a" in md
  value = rep.tables["fusion"]["MPJPE"].mean
  assert f"{value:.1f}" in md
  plain = M.evaluate(
    model, pred[:1], gt[:1], contact=contact[:1], tables=("ablation",), chunk=CHUNK
  )
  assert "SYNTHETIC" not in plain.markdown() and list(plain.tables) == ["ablation"]


def test_fs_on_builtin_foot_vertices(builtin_model):
  """A standing body: GT feet static, the prediction drifts 3 mm/frame -> FS = 3.0 mm."""
  t = 12
  pose = np.zeros((t, 24, 3))
  pose[:, 0] = [np.pi / 2, 0.0, 0.0]  # upright in the z-up world
  gt = {"betas": np.zeros(10), "pose": pose, "transl": np.zeros((t, 3))}
  drift = np.arange(t)[:, None] * np.array([0.003, 0.0, 0.0])
  pred = dict(gt, transl=drift)
  for points in ("vertices", "joints"):
    # (Contact labels given only so that the sequence pass reuses the other tests' compile.)
    rep = M.evaluate(
      builtin_model,
      [pred],
      [gt],
      contact=[np.zeros((t, 10))],
      tables=("ablation",),
      fs_points=points,
      chunk=16,
    )
    res = rep.tables["ablation"]["FS"]
    assert res.count == (t - 1) * 4
    np.testing.assert_allclose(res.mean, 3.0, rtol=1e-4)
    np.testing.assert_allclose(
      rep.tables["ablation"]["GMPJPE"].mean, np.mean(drift[:, 0]) * 1000, rtol=1e-4
    )


def test_bad_inputs(data):
  model, pred, gt, contact, pressure = data
  with pytest.raises(ValueError, match="frames"):
    M.evaluate(model, pred[:1], [_seq(np.random.default_rng(1), 50)], chunk=CHUNK)
  with pytest.raises(ValueError, match="'transl'"):
    M.evaluate(model, [{"betas": np.zeros(10), "pose": np.zeros((5, 24, 3))}], gt[:1])
  with pytest.raises(ValueError, match="geometry"):
    M.evaluate(model, pred, gt, pressure=pressure)
  with pytest.raises(ValueError, match="unknown tables"):
    M.evaluate(model, pred, gt, tables=("table7",))
  with pytest.raises(ValueError, match="one entry per sequence"):
    M.evaluate(model, pred, gt, contact=contact[:1])
  with pytest.raises(ValueError, match="robot_joint_ids"):
    M.evaluate(
      model,
      pred,
      gt,
      humanoid={"robot_joints": [np.zeros((40, 2, 3)), None], "robot_joint_ids": [3, 4]},
    )
  no_feet = body.make_body_model(
    model.v_template, model.shapedirs, model.posedirs, model.J_regressor, model.weights, model.faces
  )
  with pytest.raises(ValueError, match="foot_ids"):
    M.evaluate(no_feet, pred, gt, tables=("ablation",))


def test_bucket_padding_helpers():
  x = jnp.arange(10.0).reshape(5, 2)
  padded, mask = M.pad_frames(x, 8)
  assert padded.shape == (8, 2) and np.asarray(mask).tolist() == [True] * 5 + [False] * 3
  padded, mask = M.pad_frames(x.T, 6, axis=-1)
  assert padded.shape == (2, 6) and np.asarray(mask).sum() == 5
  assert [M.bucket_length(n) for n in (1, 64, 65, 1000, 20000)] == [64, 64, 128, 1024, 32768]
  with pytest.raises(ValueError):
    M.bucket_length(-1)
