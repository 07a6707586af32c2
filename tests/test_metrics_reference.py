"""frappe_jax.metrics against NumPy ports of the reference evaluators (docs/metrics.md).

The ports follow the references' evaluation loops step by step (WHAM / GVHMR / TRAM / VIBE loops
included) and run in float64 on random sequences; masks, invariances, vmap and trace counts are
checked too.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import frappe_jax.metrics as M

T, J = 150, 24  # 150 frames: one full 100-frame segment and a 50-frame remainder


@pytest.fixture(autouse=True)
def x64():
  with jax.enable_x64(True):
    yield


# --------------------------------------------------------------------------- NumPy references


def np_align_pcl(y, x, fixed_scale=False):
  """docs/metrics.md#similarity-alignment-umeyama on one ``(N, 3)`` item: ``s, R, t`` with
  ``s R x + t ~ y``."""
  mu_y, mu_x = y.mean(0), x.mean(0)
  y0, x0 = y - mu_y, x - mu_x
  c = y0.T @ x0 / len(x)
  u, d, vh = np.linalg.svd(c)
  sign = np.ones(3)
  if np.linalg.det(u) * np.linalg.det(vh) < 0:
    sign[2] = -1.0
  r = u @ np.diag(sign) @ vh
  s = 1.0 if fixed_scale else np.sum(d * sign) / (np.sum(x0**2) / len(x))
  return s, r, mu_y - s * r @ mu_x


def np_jpe(a, b):
  return np.linalg.norm(a - b, axis=-1).mean(-1)


def np_mpjpe(pred, gt, root=(0,)):
  rp, rg = pred[:, list(root)].mean(1, keepdims=True), gt[:, list(root)].mean(1, keepdims=True)
  return np_jpe(pred - rp, gt - rg) * 1000


def np_first_frame_turn(pred, gt):
  """``pred`` turned about z by the angle that best maps its root-relative frame 0 onto gt's."""
  p, g = pred[0] - pred[0, :1], gt[0] - gt[0, :1]
  a = np.arctan2(
    np.sum(p[:, 0] * g[:, 1] - p[:, 1] * g[:, 0]), np.sum(p[:, 0] * g[:, 0] + p[:, 1] * g[:, 1])
  )
  r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
  return pred @ r.T


def np_procrustes(s1, s2):
  """docs/metrics.md#per-frame-procrustes (VIBE's batch_compute_similarity_transform):
  ``(B, J, 3)`` -> aligned s1."""
  x1, x2 = s1.transpose(0, 2, 1), s2.transpose(0, 2, 1)
  mu1, mu2 = x1.mean(-1, keepdims=True), x2.mean(-1, keepdims=True)
  x1, x2 = x1 - mu1, x2 - mu2
  var1 = np.sum(x1**2, axis=(1, 2))
  k = x1 @ x2.transpose(0, 2, 1)
  u, _, vh = np.linalg.svd(k)
  v = vh.transpose(0, 2, 1)
  z = np.tile(np.eye(3), (len(k), 1, 1))
  z[:, 2, 2] = np.where(np.linalg.det(u @ v.transpose(0, 2, 1)) < 0, -1.0, 1.0)
  r = v @ z @ u.transpose(0, 2, 1)
  scale = np.trace(r @ k, axis1=1, axis2=2) / var1
  t = mu2 - scale[:, None, None] * (r @ mu1)
  return (scale[:, None, None] * (r @ s1.transpose(0, 2, 1)) + t).transpose(0, 2, 1)


def np_pa_mpjpe(pred, gt):
  return np_jpe(np_procrustes(pred, gt), gt) * 1000


def np_accel_wham(gt, pred):
  """WHAM's compute_error_accel (root-aligned input), then [1:-1] and x900 (m/s^2)."""
  a_gt = gt[:-2] - 2 * gt[1:-1] + gt[2:]
  a_pr = pred[:-2] - 2 * pred[1:-1] + pred[2:]
  return np.linalg.norm(a_pr - a_gt, axis=2).mean(axis=1)[1:-1] * 900


def np_chunks(t, scheme):
  if scheme == "wham":
    return [(s, min(t, s + 100)) for s in range(0, t, 100)]
  out = []
  for s in range(0, t - 100, 100):
    out.append((s, t - 1 if s + 200 > t else s + 100))
  return out


def np_w_wa(gt, pred, first, scheme="wham"):
  """WHAM's W-MPJPE (first=True: fit on the chunk's first two frames) or WA-MPJPE, per frame."""
  out, frames = [], []
  for s, e in np_chunks(len(gt), scheme):
    g, p = gt[s:e], pred[s:e]
    fit_g, fit_p = (g[:2], p[:2]) if first else (g, p)
    sc, r, tr = np_align_pcl(fit_g.reshape(-1, 3), fit_p.reshape(-1, 3))
    aligned = sc * np.einsum("ij,tkj->tki", r, p) + tr
    out.append(np_jpe(aligned, g) * 1000)
    frames.append(np.arange(s, e))
  return np.concatenate(out), np.concatenate(frames)


def np_rte(target, pred):
  """compute_rte (docs/metrics.md#rte): percent of the ground-truth path length."""
  _, r, t = np_align_pcl(target, pred, fixed_scale=True)
  aligned = pred @ r.T + t
  disp = np.sum(np.linalg.norm(target[1:] - target[:-1], axis=-1))
  return np.linalg.norm(target - aligned, axis=-1) / disp * 100


def np_jitter(x, fps=30):
  j = (x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]) * fps**3
  return np.linalg.norm(j, axis=2).mean(axis=-1) / 10


def np_foot_sliding(target, pred, thr=1e-2):
  contact = np.linalg.norm(target[1:] - target[:-1], axis=-1) < thr
  return np.linalg.norm(pred[1:] - pred[:-1], axis=-1)[contact] * 1000


def np_frechet(p, q):
  n, m = len(p), len(q)
  d = np.linalg.norm(p[:, None] - q[None], axis=-1)
  ca = np.zeros((n, m))
  for i in range(n):
    for j in range(m):
      if i == 0 and j == 0:
        ca[i, j] = d[0, 0]
      elif i == 0:
        ca[i, j] = max(ca[0, j - 1], d[0, j])
      elif j == 0:
        ca[i, j] = max(ca[i - 1, 0], d[i, 0])
      else:
        ca[i, j] = max(min(ca[i - 1, j], ca[i - 1, j - 1], ca[i, j - 1]), d[i, j])
  return ca[-1, -1]


# --------------------------------------------------------------------------- data


def _motion(rng, t=T, j=J):
  """A random body translating and turning in the world, metres (a smooth-ish trajectory)."""
  body = rng.normal(size=(j, 3)) * 0.3
  yaw = np.cumsum(rng.normal(size=t) * 0.05)
  c, s = np.cos(yaw), np.sin(yaw)
  rot = np.stack(
    [
      np.stack([c, -s, 0 * c], -1),
      np.stack([s, c, 0 * c], -1),
      np.stack([0 * c, 0 * c, 1 + 0 * c], -1),
    ],
    -2,
  )
  wobble = rng.normal(size=(t, j, 3)) * 0.02
  path = np.cumsum(rng.normal(size=(t, 3)) * [0.03, 0.03, 0.005], axis=0) + [1.0, -0.5, 0.9]
  return np.einsum("tij,tkj->tki", rot, body + wobble) + path[:, None]


@pytest.fixture(scope="module")
def seqs():
  rng = np.random.default_rng(0)
  gt = _motion(rng)
  pred = gt + rng.normal(size=gt.shape) * 0.03 + np.cumsum(rng.normal(size=(T, 1, 3)) * 0.01, 0)
  return pred, gt


def _close(a, b, rtol=1e-9):
  np.testing.assert_allclose(np.asarray(a), b, rtol=rtol, atol=1e-9 * max(1.0, np.abs(b).max()))


# --------------------------------------------------------------------------- agreement


def test_pose_metrics_match_reference(seqs):
  pred, gt = seqs
  _close(M.mpjpe(pred, gt), np_mpjpe(pred, gt))
  _close(M.mpjpe(pred, gt, root=M.HIP_MIDPOINT), np_mpjpe(pred, gt, root=(1, 2)))
  lb = list(M.LOWER_BODY)
  _close(
    M.lower_body_mpjpe(pred, gt), np_jpe(pred[:, lb] - pred[:, :1], gt[:, lb] - gt[:, :1]) * 1000
  )
  _close(M.pa_mpjpe(pred, gt), np_pa_mpjpe(pred, gt))
  _close(M.lower_body_pa_mpjpe(pred, gt), np_pa_mpjpe(pred[:, lb], gt[:, lb]))
  aligned_all = np_procrustes(pred, gt)
  _close(
    M.lower_body_pa_mpjpe(pred, gt, fit_on="all"), np_jpe(aligned_all[:, lb], gt[:, lb]) * 1000
  )
  _close(
    M.mpjpe(pred, gt, joints=22), np_jpe(pred[:, :22] - pred[:, :1], gt[:, :22] - gt[:, :1]) * 1000
  )
  pc, gc = pred - pred[:, :1], gt - gt[:, :1]
  _close(M.accel_error(pred, gt), np_accel_wham(gc, pc))
  assert M.accel_error(pred, gt).shape == (T - 4,)
  assert M.accel_error(pred, gt, trim_ends=False).shape == (T - 2,)


def test_pve_uses_the_joint_root(seqs):
  pred, gt = seqs
  rng = np.random.default_rng(1)
  pv, gv = pred[:, :10] + rng.normal(size=(T, 10, 3)) * 0.01, gt[:, :10]
  ref = np_jpe(pv - pred[:, :1], gv - gt[:, :1]) * 1000
  _close(M.pve(pv, gv, pred_joints=pred, target_joints=gt), ref)
  _close(M.pve(pv, gv, root=None), np_jpe(pv, gv) * 1000)
  with pytest.raises(ValueError, match="pred_joints"):
    M.pve(pv, gv)


def test_world_metrics_match_reference(seqs):
  pred, gt = seqs
  _close(M.gtraj(pred, gt), np.linalg.norm(pred[:, 0] - gt[:, 0], axis=-1) * 1000)
  _close(M.gmpjpe(pred, gt), np_jpe(pred, gt) * 1000)
  for first, fn in ((True, M.wmpjpe), (False, M.wampjpe)):
    ref, _ = np_w_wa(gt, pred, first)
    _close(fn(pred, gt), ref)
  _close(M.rte(pred[:, 0], gt[:, 0], normalize="path_length"), np_rte(gt[:, 0], pred[:, 0]))
  disp = np.sum(np.linalg.norm(gt[1:, 0] - gt[:-1, 0], axis=-1))
  _close(M.rte(pred[:, 0], gt[:, 0]), np_rte(gt[:, 0], pred[:, 0]) * disp / 100 * 1000)
  _close(M.jitter(pred), np_jitter(pred))


def test_tram_chunking_rules():
  """TRAM's remainder rules (docs/metrics.md#segments-of-100-frames) on sequences padded to 256
  frames (one compile): T <= 100 evaluates nothing; 101, 150, 250: the remainder merged into the
  previous chunk and the last frame dropped; 200: only [0, 100)."""
  rng = np.random.default_rng(2)
  gt = _motion(rng, 256, 6)
  pred = gt + rng.normal(size=gt.shape) * 0.02
  for first, fn in ((True, M.wmpjpe), (False, M.wampjpe)):
    for t in (100, 101, 150, 200, 250):
      mask = np.arange(256) < t
      vals, valid = fn(pred, gt, mask, chunking="tram", return_valid=True)
      if t == 100:
        assert not np.any(np.asarray(valid))
        continue
      ref, frames = np_w_wa(gt[:t], pred[:t], first, "tram")
      np.testing.assert_array_equal(np.flatnonzero(np.asarray(valid)), frames)
      if t == 200:
        np.testing.assert_array_equal(frames, np.arange(100))
      _close(np.asarray(vals)[frames], ref)


def test_contact_metrics_match_reference(seqs):
  pred, gt = seqs
  rng = np.random.default_rng(3)
  # Feet that often stand still in the ground truth.
  feet_gt = np.repeat(gt[::5, :4], 5, axis=0)[:T] + rng.normal(size=(T, 4, 3)) * 0.002
  feet_pr = feet_gt + rng.normal(size=(T, 4, 3)) * 0.004
  vals, valid = M.foot_sliding(feet_pr, feet_gt, return_valid=True)
  ref = np_foot_sliding(feet_gt, feet_pr)
  assert ref.size > 50
  _close(np.asarray(vals)[np.asarray(valid)], ref)
  # The same with the foot joints picked out of a full skeleton.
  skel_gt, skel_pr = gt.copy(), pred.copy()
  skel_gt[:, list(M.FOOT_JOINTS)], skel_pr[:, list(M.FOOT_JOINTS)] = feet_gt, feet_pr
  vals2, valid2 = M.foot_sliding(skel_pr, skel_gt, points=M.FOOT_JOINTS, return_valid=True)
  ref2 = np_foot_sliding(feet_gt, feet_pr)
  _close(np.asarray(vals2)[np.asarray(valid2)], ref2)
  lab = rng.random((T, 10)) > 0.6
  vals, valid = M.wbce(pred, lab, return_valid=True)
  z = pred[:, list(M.CONTACT_JOINTS), 2]
  np.testing.assert_allclose(
    np.asarray(vals)[np.asarray(valid)].mean(),
    np.sum(lab * np.abs(z)) / lab.sum() * 1000,
    rtol=1e-12,
  )


def test_frechet_matches_reference_and_pads():
  rng = np.random.default_rng(4)
  p, q = rng.normal(size=(13, 3)), rng.normal(size=(9, 3))
  np.testing.assert_allclose(float(M.frechet(p, q)), np_frechet(p, q), rtol=1e-12)
  np.testing.assert_allclose(float(M.frechet(q, p)), np_frechet(q, p), rtol=1e-12)
  # Padded to a common size with explicit lengths: one compiled function for many lengths.
  pp = np.concatenate([p, rng.normal(size=(7, 3)) * 100])
  qq = np.concatenate([q, rng.normal(size=(11, 3)) * 100])
  lens = [(13, 9), (5, 9), (13, 1), (1, 1), (20, 20)]
  p_len, q_len = (np.array(x) for x in zip(*lens))
  got = jax.jit(M.frechet)(np.stack([pp] * 5), np.stack([qq] * 5), p_len=p_len, q_len=q_len)
  want = [np_frechet(pp[:a], qq[:b]) for a, b in lens]
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12)
  assert np.isnan(float(M.frechet(p, q, p_len=0)))


def test_float32_agrees_to_1e5(seqs):
  """float32 inputs (world coordinates of metres) against the float64 references: 1e-5 relative,
  down to the float32 resolution of the coordinates (a few ulp of ~3 m, ~1e-3 mm)."""
  pred, gt = seqs
  p32, g32 = np.float32(pred), np.float32(gt)
  p64, g64 = np.float64(p32), np.float64(g32)
  with jax.enable_x64(False):
    got = {
      "mpjpe": M.mpjpe(p32, g32),
      "pa": M.pa_mpjpe(p32, g32),
      "gmpjpe": M.gmpjpe(p32, g32),
      "w": M.wmpjpe(p32, g32),
      "wa": M.wampjpe(p32, g32),
      "rte": M.rte(p32[:, 0], g32[:, 0], normalize="path_length"),
      "jitter": M.jitter(p32),
    }
  want = {
    "mpjpe": np_mpjpe(p64, g64),
    "pa": np_pa_mpjpe(p64, g64),
    "gmpjpe": np_jpe(p64, g64) * 1000,
    "w": np_w_wa(g64, p64, True)[0],
    "wa": np_w_wa(g64, p64, False)[0],
    "rte": np_rte(g64[:, 0], p64[:, 0]),
    "jitter": np_jitter(p64),
  }
  resolution = 4 * np.finfo(np.float32).eps * np.abs(g64).max()  # metres
  disp = np.sum(np.linalg.norm(g64[1:, 0] - g64[:-1, 0], axis=-1))
  atol = {"rte": resolution / disp * 100, "jitter": 0.0}
  for key, value in got.items():
    assert value.dtype == jnp.float32
    np.testing.assert_allclose(
      np.asarray(value, np.float64),
      want[key],
      rtol=1e-5,
      atol=atol.get(key, resolution * 1000),
      err_msg=key,
    )


def test_long_float32_sequences():
  """20,000 frames in float32 (regression: jaxlib 0.10.2's CPU "YNN" reduce fusion miscomputed a
  mat-vec-then-reduce pattern past 32768 elements, wrecking RTE beyond frame 10922)."""
  rng = np.random.default_rng(8)
  gt = _motion(rng, 20000, 4)
  pred = gt + rng.normal(size=gt.shape) * 0.03
  p32, g32 = np.float32(pred), np.float32(gt)
  with jax.enable_x64(False):
    got = M.rte(p32[:, 0], g32[:, 0], normalize="path_length")
  want = np_rte(np.float64(g32[:, 0]), np.float64(p32[:, 0]))
  np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=1e-3)


# --------------------------------------------------------------------------- invariances


def _random_similarity(rng, shape=()):
  q, r = np.linalg.qr(rng.normal(size=shape + (3, 3)))
  q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]
  q[np.linalg.det(q) < 0, :, 0] *= -1
  return rng.uniform(0.5, 2.0, size=shape), q, rng.normal(size=shape + (3,))


def test_invariances(seqs):
  pred, gt = seqs
  rng = np.random.default_rng(5)
  # PA-MPJPE: one similarity per frame.
  s, r, t = _random_similarity(rng, (T,))
  moved = s[:, None, None] * np.einsum("tij,tkj->tki", r, pred) + t[:, None]
  _close(M.pa_mpjpe(moved, gt), np.asarray(M.pa_mpjpe(pred, gt)), rtol=1e-8)
  # W- and WA-MPJPE: one similarity per 100-frame segment.
  s, r, t = _random_similarity(rng, (2,))
  seg = np.arange(T) // 100
  moved = s[seg, None, None] * np.einsum("tij,tkj->tki", r[seg], pred) + t[seg, None]
  for fn in (M.wmpjpe, M.wampjpe):
    _close(fn(moved, gt), np.asarray(fn(pred, gt)), rtol=1e-8)
  # RTE: one rigid motion for the whole sequence.
  _, r, t = _random_similarity(rng)
  _close(M.rte(pred[:, 0] @ r.T + t, gt[:, 0]), np.asarray(M.rte(pred[:, 0], gt[:, 0])), rtol=1e-8)
  # MPJPE: per-frame translations only; GMPJPE changes under any of these.
  shift = rng.normal(size=(T, 1, 3))
  _close(M.mpjpe(pred + shift, gt), np.asarray(M.mpjpe(pred, gt)), rtol=1e-8)
  assert np.all(np.abs(np.asarray(M.gmpjpe(pred + shift, gt) - M.gmpjpe(pred, gt))) > 1e-3)
  assert np.all(np.abs(np.asarray(M.gmpjpe(moved, gt) - M.gmpjpe(pred, gt))) > 1e-3)
  assert np.mean(np.abs(np.asarray(M.mpjpe(moved, gt) - M.mpjpe(pred, gt)))) > 1.0


# --------------------------------------------------------------------------- masks, vmap, traces


def test_padding_mask_reproduces_the_unpadded_sequence(seqs):
  """Pad 150 -> 256 frames with garbage: the fused pass equals the references on real entries."""
  pred, gt = seqs
  rng = np.random.default_rng(6)
  junk = rng.normal(size=(106, J, 3)) * 50
  pp, gp = np.concatenate([pred, junk]), np.concatenate([gt, junk[::-1]])
  mask = np.arange(256) < T
  lab = rng.random((256, 10)) > 0.5
  got = M.joint_metrics(pp, gp, mask, contact=lab, pred_feet=pp[:, :4], target_feet=gp[:, :4])
  lb, cj = list(M.LOWER_BODY), list(M.CONTACT_JOINTS)
  pc, gc = pred - pred[:, :1], gt - gt[:, :1]
  disp = np.sum(np.linalg.norm(gt[1:, 0] - gt[:-1, 0], axis=-1))
  still = np.linalg.norm(gt[1:, :4] - gt[:-1, :4], axis=-1) < 0.01
  want = {
    "mpjpe": np_mpjpe(pred, gt),
    "lower_mpjpe": np_jpe(pc[:, lb], gc[:, lb]) * 1000,
    "pa_mpjpe": np_pa_mpjpe(pred, gt),
    "lower_pa_mpjpe": np_pa_mpjpe(pred[:, lb], gt[:, lb]),
    "gtraj": np.linalg.norm(pred[:, 0] - gt[:, 0], axis=-1) * 1000,
    "gmpjpe": np_jpe(pred, gt) * 1000,
    "accel": np_accel_wham(gc, pc),
    "mpjpe_ff": np_mpjpe(np_first_frame_turn(pred, gt), gt),
    "accel_ff": np_accel_wham(gc, np_first_frame_turn(pc, gc)),
    "wmpjpe": np_w_wa(gt, pred, True)[0],
    "wampjpe": np_w_wa(gt, pred, False)[0],
    "rte": np_rte(gt[:, 0], pred[:, 0]) * disp * 10,
    "jitter": np_jitter(pred),
    "wbce": np.abs(pred[:, cj, 2])[lab[:T]] * 1000,
    "fs": (np.linalg.norm(pred[1:, :4] - pred[:-1, :4], axis=-1) * 1000)[still],
  }
  sizes = {"accel": T - 4, "accel_ff": T - 4, "jitter": T - 3, "fs": T - 1}
  assert set(got) == set(want)
  for key, ref in want.items():
    vals, valid = (np.asarray(x) for x in got[key])
    n = sizes.get(key, T)
    assert not valid[n:].any(), key
    assert np.all(vals[~valid] == 0), key
    np.testing.assert_allclose(vals[:n][valid[:n]], ref, rtol=1e-9, atol=1e-9, err_msg=key)


def test_jacobi_path_matches_reference():
  """From 1024 frames on, PA-MPJPE's fits use the element-wise Jacobi solver (body.svd3)."""
  rng = np.random.default_rng(7)
  gt = _motion(rng, 1024, 14)
  pred = gt + rng.normal(size=gt.shape) * 0.03
  assert 1024 >= M._common.JACOBI_MIN_BATCH
  _close(M.pa_mpjpe(pred, gt), np_pa_mpjpe(pred, gt))
  with jax.enable_x64(False):
    got = M.pa_mpjpe(np.float32(pred), np.float32(gt))
  np.testing.assert_allclose(
    np.asarray(got, np.float64),
    np_pa_mpjpe(np.float64(np.float32(pred)), np.float64(np.float32(gt))),
    rtol=1e-5,
    atol=1e-3,
  )


def test_mask_holes(seqs):
  """Masked frames count nowhere; entries whose frames include one are invalid."""
  pred, gt = seqs
  mask = np.ones(T, bool)
  mask[[20, 21, 60, 130]] = False
  vals, valid = M.mpjpe(pred, gt, mask, return_valid=True)
  np.testing.assert_array_equal(np.asarray(valid), mask)
  assert np.all(np.asarray(vals)[~mask] == 0)
  _, valid = M.accel_error(pred, gt, mask, trim_ends=False, return_valid=True)
  want = mask[:-2] & mask[1:-1] & mask[2:]
  np.testing.assert_array_equal(np.asarray(valid), want)
  _, valid = M.accel_error(pred, gt, mask, return_valid=True)
  np.testing.assert_array_equal(
    np.asarray(valid), np.all([mask[k : k + T - 4] for k in range(5)], 0)
  )
  _, valid = M.jitter(pred, mask, return_valid=True)
  np.testing.assert_array_equal(
    np.asarray(valid), np.all([mask[k : k + T - 3] for k in range(4)], 0)
  )
  # W-/WA-MPJPE: a segment's fit uses its real frames only ("first two" = the first two real).
  for first, fn in ((True, M.wmpjpe), (False, M.wampjpe)):
    vals, valid = fn(pred, gt, mask, return_valid=True)
    np.testing.assert_array_equal(np.asarray(valid), mask)
    for s, e in ((0, 100), (100, 150)):
      keep = np.flatnonzero(mask[s:e]) + s
      fit = keep[:2] if first else keep
      sc, r, t = np_align_pcl(gt[fit].reshape(-1, 3), pred[fit].reshape(-1, 3))
      ref = np_jpe(sc * pred[keep] @ r.T + t, gt[keep]) * 1000
      _close(np.asarray(vals)[keep], ref)
  # RTE fits on the real frames only.
  vals, valid = M.rte(pred[:, 0], gt[:, 0], mask, normalize="path_length", return_valid=True)
  _, r, t = np_align_pcl(gt[mask, 0], pred[mask, 0], fixed_scale=True)
  steps = np.linalg.norm(gt[1:, 0] - gt[:-1, 0], axis=-1)[mask[1:] & mask[:-1]]
  ref = np.linalg.norm(gt[mask, 0] - (pred[mask, 0] @ r.T + t), axis=-1) / steps.sum() * 100
  _close(np.asarray(vals)[mask], ref)


def test_vmap_and_leading_dims(seqs):
  pred, gt = seqs
  batch_p = np.stack([pred, pred[::-1], pred * 1.1])
  batch_g = np.stack([gt, gt[::-1], gt])
  for fn in (M.pa_mpjpe, M.wampjpe):
    direct = np.asarray(fn(batch_p, batch_g))
    mapped = np.asarray(jax.vmap(fn)(batch_p, batch_g))
    single = np.stack([np.asarray(fn(p, g)) for p, g in zip(batch_p, batch_g)])
    np.testing.assert_allclose(direct, single, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(mapped, single, rtol=1e-10, atol=1e-10)
  rte_b = np.asarray(M.rte(batch_p[:, :, 0], batch_g[:, :, 0]))
  np.testing.assert_allclose(
    rte_b[1], np.asarray(M.rte(batch_p[1, :, 0], batch_g[1, :, 0])), rtol=1e-10
  )


def test_two_lengths_in_one_bucket_compile_once(seqs):
  pred, gt = seqs

  @jax.jit
  @chex.assert_max_traces(n=1)
  def run(p, g, m):
    return M.wmpjpe(p, g, m, return_valid=True)

  for t in (70, 120):
    length = M.bucket_length(t)
    assert length == 128
    p, mask = M.pad_frames(pred[:t], length)
    g, _ = M.pad_frames(gt[:t], length)
    vals, valid = run(p, g, mask)
    ref, _ = np_w_wa(gt[:t], pred[:t], True)
    _close(np.asarray(vals)[np.asarray(valid)], ref)
  assert M.bucket_length(129) == 256 and M.bucket_length(1) == 64 and M.bucket_length(0) == 64
  with pytest.raises(ValueError, match="cannot pad"):
    M.pad_frames(pred, 10)
