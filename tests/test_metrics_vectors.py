"""The reference test vectors (docs/metrics.md#reference-test-vectors) TV1-TV9, hand-made cases and
the NaN-and-flag rules."""

import jax
import numpy as np
import pytest

import frappe_jax.metrics as M
from frappe_jax import mat


@pytest.fixture(autouse=True)
def x64():
  with jax.enable_x64(True):
    yield


@pytest.fixture(scope="module")
def walk():
  """TV1's ground truth: a fixed random body (sigma 0.3 m) translating at 1 m/s along x."""
  body = np.random.default_rng(0).normal(size=(24, 3)) * 0.3
  t = np.arange(200) / 30.0
  return body[None] + np.stack([t, 0 * t, 0 * t], -1)[:, None, :]


def _rz(a):
  return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_tv1_w_wa_invariances(walk):
  c = np.array([0.1, -0.2, 0.05])
  for pred in (walk + c, 1.3 * walk @ _rz(0.7).T + c):
    np.testing.assert_allclose(M.wmpjpe(pred, walk), 0.0, atol=1e-9)
    np.testing.assert_allclose(M.wampjpe(pred, walk), 0.0, atol=1e-9)
    np.testing.assert_allclose(M.pa_mpjpe(pred, walk), 0.0, atol=1e-9)


def test_tv2_w_mpjpe_hand_count(walk):
  v = np.array([0.03, 0.04, 0.0])
  pred = walk + v * ((np.arange(200) % 100) >= 2)[:, None, None]
  w = np.asarray(M.wmpjpe(pred, walk))
  np.testing.assert_allclose(w[[0, 1, 100, 101]], 0.0, atol=1e-9)
  np.testing.assert_allclose(np.delete(w, [0, 1, 100, 101]), 50.0, rtol=1e-12)
  np.testing.assert_allclose(w.mean(), 49.0, rtol=1e-12)
  wa = float(M.wampjpe(pred, walk).mean())
  assert 0.0 < wa <= 50.0 * np.sqrt(0.98)
  vals, valid = M.wmpjpe(pred, walk, chunking="tram", return_valid=True)
  np.testing.assert_array_equal(np.flatnonzero(np.asarray(valid)), np.arange(100))
  np.testing.assert_allclose(np.asarray(vals)[:100].mean(), 49.0, rtol=1e-12)


def test_tv3_rte(walk):
  root = walk[:, 0]
  np.testing.assert_allclose(M.rte(root + [0.1, -0.2, 0.05], root), 0.0, atol=1e-9)
  gt = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
  pct = np.asarray(M.rte(2 * gt, gt, normalize="path_length"))
  np.testing.assert_allclose(pct, [50.0, 0.0, 50.0], atol=1e-9)
  np.testing.assert_allclose(pct.mean(), 100 / 3, rtol=1e-12)
  np.testing.assert_allclose(M.rte(2 * gt, gt), [500.0, 0.0, 500.0], atol=1e-9)  # mm default
  # A static ground truth: zero path length, NaN and invalid on every frame (zero error or not).
  static = np.ones((3, 3))
  for pred in (static, static + np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0.1]])):
    vals, valid = M.rte(pred, static, normalize="path_length", return_valid=True)
    assert np.all(np.isnan(np.asarray(vals))) and not np.any(np.asarray(valid))


def test_tv4_jitter():
  x = np.zeros((10, 2, 3))
  x[:, :, 0] = (np.arange(10) / 30.0)[:, None] ** 3
  np.testing.assert_allclose(M.jitter(x), np.full(7, 0.6), rtol=1e-12)
  t = np.arange(10) / 30.0
  for path in (2.0 * t, 0.5 * t**2 - t):
    x[:, :, 1] = path[:, None]
    x[:, :, 0] = 0.0
    np.testing.assert_allclose(M.jitter(x), 0.0, atol=1e-9)


def test_tv5_foot_sliding():
  gt = np.zeros((5, 4, 3))
  pred = gt + np.arange(5)[:, None, None] * np.array([0.005, 0.0, 0.0])
  vals, valid = M.foot_sliding(pred, gt, return_valid=True)
  assert np.asarray(valid).sum() == 16
  np.testing.assert_allclose(np.asarray(vals), 5.0, rtol=1e-12)
  # Strict "<": a step of exactly the threshold is no contact (a binary-exact threshold here).
  step = 2.0**-7
  moving = np.arange(5)[:, None, None] * np.array([step, 0.0, 0.0]) + gt
  _, valid = M.foot_sliding(pred, moving, threshold=step, return_valid=True)
  assert not np.any(np.asarray(valid))
  # The default 1 cm per frame: no contact, so the pooled mean is NaN with no entry.
  acc = M.MetricAccumulator()
  acc.add(
    "fs", *M.foot_sliding(pred, gt * 0 + np.arange(5)[:, None, None] * 0.0101, return_valid=True)
  )
  res = acc.result("fs")
  assert np.isnan(res.mean) and res.count == 0 and res.invalid == 0


def test_tv6_accel_units_and_trimming():
  gt = np.random.default_rng(1).normal(size=(20, 14, 3))
  pred = gt.copy()
  pred[10, 5] += [0.01, 0.0, 0.0]
  raw = np.asarray(M.accel_error(pred, gt, root=None, trim_ends=False, fps=1.0))
  np.testing.assert_allclose(np.flatnonzero(raw > 1e-12), [8, 9, 10])
  np.testing.assert_allclose(raw[8:11], 0.01 / 14 * np.array([1, 2, 1]), rtol=1e-9)
  np.testing.assert_allclose(M.accel_error(pred, gt, root=None).mean(), 0.160714, atol=1e-6)
  np.testing.assert_allclose(
    M.accel_error(pred, gt, root=None, trim_ends=False).mean(), 0.142857, atol=1e-6
  )
  vibe = M.accel_error(pred, gt, root=None, trim_ends=False, unit="mm/frame^2")
  np.testing.assert_allclose(vibe.mean(), 0.158730, atol=1e-6)
  # With the default root (joint 0) the spike on joint 5 is unchanged; on the root it is not.
  np.testing.assert_allclose(M.accel_error(pred, gt).mean(), 0.160714, atol=1e-6)
  on_root = gt.copy()
  on_root[10, 0] += [0.01, 0.0, 0.0]
  spread = np.asarray(M.accel_error(on_root, gt, trim_ends=False, fps=1.0))
  np.testing.assert_allclose(spread[8:11], 0.01 * 13 / 14 * np.array([1, 2, 1]), rtol=1e-9)


def test_tv7_mpjpe_vs_pa_mpjpe():
  j = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.3, 0.5, 0.0], [0.0, 1.0, 0.2]])[None]
  pred = j @ np.diag([-1.0, 1.0, -1.0])
  np.testing.assert_allclose(M.mpjpe(pred, j, root=(0, 1)), [350.0], rtol=1e-12)
  np.testing.assert_allclose(M.pa_mpjpe(pred, j), [0.0], atol=1e-9)
  # A mirror image is not a rotation: PA-MPJPE excludes reflections.
  assert float(M.pa_mpjpe(j * [-1.0, 1.0, 1.0], j)[0]) > 10.0


def test_tv8_frechet():
  p = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
  assert float(M.frechet(p, p + [0.0, 1.0])) == pytest.approx(1.0)
  assert float(M.frechet(p, np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))) == 0.0
  assert float(M.frechet(p, p[::-1])) == pytest.approx(2.0)


def test_tv9_no_alignment_metrics(walk):
  d = np.array([0.0, 0.03, 0.04])
  pred = walk + d
  np.testing.assert_allclose(M.gtraj(pred, walk), 50.0, rtol=1e-12)
  np.testing.assert_allclose(M.gmpjpe(pred, walk), 50.0, rtol=1e-12)
  for fn in (M.wmpjpe, M.wampjpe):
    np.testing.assert_allclose(fn(pred, walk), 0.0, atol=1e-9)
  np.testing.assert_allclose(M.rte(pred[:, 0], walk[:, 0]), 0.0, atol=1e-9)
  gt, pz = walk.copy(), walk.copy()
  gt[..., 2], pz[..., 2] = 0.0, 0.02
  lab = np.zeros((200, 10))
  lab[::3] = 1.0
  vals, valid = M.wbce(pz, lab, return_valid=True)
  np.testing.assert_allclose(np.asarray(vals)[np.asarray(valid)], 20.0, rtol=1e-12)
  assert np.asarray(valid).sum() == lab.sum()


# --------------------------------------------------------------------------- NaN and flags


def test_degenerate_procrustes_is_nan_and_flagged():
  gt = np.random.default_rng(2).normal(size=(3, 4, 3))
  pred = gt.copy()
  pred[1] = 0.5  # all joints of frame 1 coincide (an exact mean): no scale can be fitted
  vals, valid = M.pa_mpjpe(pred, gt, return_valid=True)
  assert np.isnan(float(vals[1])) and not bool(valid[1])
  np.testing.assert_allclose(np.asarray(vals)[[0, 2]], 0.0, atol=1e-9)
  acc = M.MetricAccumulator()
  acc.add("pa", vals, valid)
  assert acc.result("pa") == M.MetricResult(acc.result("pa").mean, 2, 1)
  # A one-joint trajectory's 1-frame W-MPJPE segment (T = 101) is undefined too.
  one = np.random.default_rng(3).normal(size=(101, 1, 3))
  vals, valid = M.wmpjpe(one + 0.1, one, return_valid=True)
  assert np.isnan(float(vals[100])) and not bool(valid[100]) and np.asarray(valid)[:100].all()


def test_contact_prf_counts_and_nan():
  gt = np.array([[1, 0, 1], [0, 0, 1]], bool)
  pr = np.array([[0.9, 0.6, 0.2], [0.1, 0.0, 0.7]])
  prf = M.contact_prf(pr, gt)
  assert (int(prf.tp), int(prf.fp), int(prf.fn)) == (2, 1, 1)
  np.testing.assert_allclose([prf.precision, prf.recall, prf.f1], [2 / 3, 2 / 3, 2 / 3])
  masked = M.contact_prf(pr, gt, np.array([True, False]))
  assert (int(masked.tp), int(masked.fp), int(masked.fn)) == (1, 1, 1)
  none = M.contact_prf(np.zeros((2, 3)), np.zeros((2, 3)))
  assert np.isnan(float(none.precision)) and np.isnan(float(none.recall))
  acc = M.MetricAccumulator()
  acc.add_prf("contact", prf)
  acc.add_prf("contact", masked)
  assert acc.prf("contact")["tp"] == 3 and acc.prf("contact")["f1"] == pytest.approx(0.6)


def test_support_errors_by_hand():
  """A 10 cm square polygon; the CoM inside, on the edge, 5 cm out; an empty frame is NaN."""
  square = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]])
  pts = np.tile(np.concatenate([square, np.zeros((2, 2))])[None], (4, 1, 1))
  valid = np.tile(np.array([1, 1, 1, 1, 0, 0], bool)[None], (4, 1))
  valid[3] = False
  xy = np.array([[0.05, 0.05], [0.1, 0.05], [0.15, 0.05], [0.0, 0.0]])
  vals, ok = M.com_support_error(xy, pts, valid, return_valid=True)
  np.testing.assert_allclose(np.asarray(vals)[:3], [0.0, 0.0, 50.0], atol=1e-9)
  assert np.isnan(float(vals[3])) and np.asarray(ok).tolist() == [True, True, True, False]
  cen = np.asarray(M.cop_support_error(xy, pts, valid, mode="centroid"))
  np.testing.assert_allclose(cen[:3], [0.0, 50.0, 100.0], atol=1e-9)
  # Centroid of a triangle given in shuffled valid slots, and of a 2-point segment.
  tri = np.array([[[0.0, 0.0], [9.0, 9.0], [0.3, 0.0], [0.0, 0.3]]])
  d = M.cop_support_error(
    np.array([[0.1, 0.1]]), tri, np.array([[True, False, True, True]]), mode="centroid"
  )
  np.testing.assert_allclose(d, [0.0], atol=1e-9)
  seg = np.array([[[0.0, 0.0], [0.2, 0.0], [0.0, 0.0]]])
  d = M.com_support_error(
    np.array([[0.1, 0.0]]), seg, np.array([[True, True, False]]), mode="centroid"
  )
  np.testing.assert_allclose(d, [0.0], atol=1e-9)


def test_support_region_from_a_mat():
  """E_com on a real support polygon; the mat's own CoP lies inside its hull (E_cop = 0)."""
  geom = mat.get_geometry()
  frames = np.zeros((2,) + geom.shape, np.uint8)
  frames[0, 10:20, 30:40] = 50  # one foot-sized patch
  frames[1] = 0  # flight
  pts, valid = mat.support_polygon(frames, geom)
  cop = mat.center_of_pressure(frames, geom)
  e, ok = M.cop_support_error(cop, pts, valid, return_valid=True)
  assert float(e[0]) == 0.0 and bool(ok[0]) and not bool(ok[1])
  centre = np.asarray(pts[0])[np.asarray(valid[0])].mean(0)
  far = np.stack([centre + [0.3, 0.0], centre])
  vals = np.asarray(M.com_support_error(far, pts, valid))
  half = 0.5 * (np.asarray(pts[0])[np.asarray(valid[0]), 0].max() - np.asarray(pts[0])[:, 0].min())
  np.testing.assert_allclose(vals[0], (0.3 - half) * 1000, rtol=1e-5)


def test_completeness_and_accumulator_pooling():
  np.testing.assert_allclose(M.completeness(np.array([1, 0, 1, 1])), [100, 0, 100, 100])
  acc = M.MetricAccumulator()
  acc.add("c", M.completeness(np.array([True, False])))
  acc.add("c", M.completeness(np.array([True, True, True])))
  assert acc.result("c") == M.MetricResult(80.0, 5, 0)  # pooled over entries, not per call
  # Frame-weighted pooling across sequences (docs/metrics.md#pooling): concatenate, then one mean.
  acc.add("m", np.array([1.0, 1.0, np.nan]), np.array([True, True, False]))
  acc.add("m", np.array([4.0, 0.0]), np.array([True, False]))
  assert acc.result("m") == M.MetricResult(2.0, 3, 1)
  with pytest.raises(KeyError, match="nothing|no entries"):
    acc.result("missing")
  with pytest.raises(ValueError, match="shape"):
    acc.add("m", np.zeros(3), np.zeros(2, bool))


def test_bad_input_messages():
  x = np.zeros((4, 24, 3))
  with pytest.raises(ValueError, match="same shape"):
    M.mpjpe(x, x[:3])
  with pytest.raises(ValueError, match=r"\(\.\.\., T, J, 3\)"):
    M.mpjpe(x[..., :2], x[..., :2])
  with pytest.raises(TypeError, match="floating"):
    M.gmpjpe(x.astype(int), x.astype(int))
  with pytest.raises(ValueError, match="mask"):
    M.mpjpe(x, x, np.ones(5))
  with pytest.raises(ValueError, match="root"):
    M.mpjpe(x, x, root=30)
  with pytest.raises(ValueError, match="joints"):
    M.mpjpe(x, x, joints=(0, 40))
  with pytest.raises(ValueError, match="chunking"):
    M.wmpjpe(x, x, chunking="slahmr")
  with pytest.raises(ValueError, match="contact"):
    M.wbce(x, np.ones((4, 9)))
  with pytest.raises(ValueError, match="unit"):
    M.accel_error(x, x, unit="g")
  # Lists are accepted for index options (converted to static tuples).
  np.testing.assert_allclose(M.mpjpe(x + 1, x, root=[1, 2], joints=[0, 3]), 0.0)


def test_bools_and_bad_frame_rates_are_refused():
  # joints=True used to mean "the first joint" (the root: zero error), root=True joint 1,
  # segment=True one-frame segments, fps=0 an all-zero error.
  x, y = np.zeros((6, 24, 3)), np.ones((6, 24, 3))
  for kwargs in ({"joints": True}, {"joints": np.ones(24, bool)}, {"root": True}, {"root": [True]}):
    with pytest.raises(ValueError, match=r"(joints|root) .*bool"):
      M.mpjpe(x, y, **kwargs)
  with pytest.raises(ValueError, match="points .*bool"):
    M.foot_sliding(x, y, points=False)
  with pytest.raises(ValueError, match="segment must be a positive int, got True"):
    M.wmpjpe(x, y, segment=True)
  for fps in (0, -30.0, float("nan"), float("inf"), True):
    with pytest.raises(ValueError, match=r"fps must be a positive finite frame rate"):
      M.accel_error(x, y, fps=fps)
    with pytest.raises(ValueError, match=r"fps must be a positive finite frame rate"):
      M.jitter(x, fps=fps)
  cubic = x.copy()
  cubic[..., 0] = np.arange(6.0)[:, None] ** 3  # jerk 6 m/frame^3 along x: 0.6 in 10 m/s^3 at 1 fps
  np.testing.assert_allclose(M.jitter(cubic, fps=1), 0.6)


def test_half_precision_inputs_are_computed_in_float32():
  # float16 has no LAPACK SVD (the Procrustes metrics failed), and mm errors overflow it past
  # 65.5 m: such inputs are computed in float32, from the same (rounded) values.
  rng = np.random.default_rng(3)
  p, g = (rng.normal(size=(2, 4, 8, 24, 3)) * 0.3).astype(np.float16)
  far = (g + np.float16(100.0)).astype(np.float16)  # 100 m away: 1e5 mm
  for fn, args in (
    (M.pa_mpjpe, (p, g)),
    (M.wmpjpe, (p, g)),
    (M.wampjpe, (p, g)),
    (M.rte, (p[..., 0, :], g[..., 0, :])),
    (M.gtraj, (far, g)),
    (M.mpjpe, (p, g)),
  ):
    half, single = fn(*args), fn(*(a.astype(np.float32) for a in args))
    assert half.dtype == np.float32, fn.__name__
    np.testing.assert_allclose(half, single, rtol=1e-5, atol=1e-3, err_msg=fn.__name__)
  assert np.all(np.isfinite(M.gtraj(far, g))) and float(M.gtraj(far, g)[0, 0]) > 1e5
