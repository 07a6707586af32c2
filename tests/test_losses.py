"""Losses against NumPy references on small hand-made cases; masks, zeros, continuity, variants."""

import importlib.util

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frappe_jax import body
from frappe_jax.losses import (
  CONTACT_JOINTS,
  FRAPPE_WEIGHTS,
  PRESSURE_WEIGHTS,
  TERMS,
  contact_loss,
  joint_loss,
  pose_loss,
  projection_loss,
  total_loss,
  translation_loss,
)

B, T = 2, 3
MASK = np.array([[True, True, False], [True, False, False]])
FRONTAL_R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], np.float32)


def np_rho(e, kind):
  if kind == "squared":
    return e**2
  a = np.abs(e)
  return np.where(a <= 1.0, 0.5 * e**2, a - 0.5)


def np_masked_mean(per_element, mask):
  """torch's mean over the valid frames' elements (every frame has the same element count)."""
  return per_element[mask].mean()


@pytest.fixture(scope="module")
def case():
  """Random ground truth and predictions; errors span both sides of the Huber knee (|e| = 1)."""
  rng = np.random.default_rng(0)
  theta = rng.normal(scale=1.0, size=(B, T, 24, 3))
  pred_theta = theta + rng.normal(scale=0.8, size=theta.shape)
  return {
    "theta": theta.astype(np.float32),
    "pred_rotmat": Rotation.from_rotvec(pred_theta.reshape(-1, 3))
    .as_matrix()
    .reshape(B, T, 24, 3, 3)
    .astype(np.float32),
    "pred_joints": rng.normal(scale=1.0, size=(B, T, 24, 3)).astype(np.float32),
    "gt_joints": rng.normal(scale=1.0, size=(B, T, 24, 3)).astype(np.float32),
    "pred_transl": rng.normal(scale=1.5, size=(B, T, 3)).astype(np.float32),
    "gt_transl": rng.normal(scale=1.5, size=(B, T, 3)).astype(np.float32),
    "contact": (rng.random((B, T, 10)) < 0.5).astype(np.float32),
    "cam_R": Rotation.random(B, random_state=1).as_matrix().astype(np.float32),
  }


@pytest.mark.parametrize("rho", ["squared", "huber"])
def test_pose_loss_matches_numpy(case, rho):
  gt = (
    Rotation.from_rotvec(case["theta"].reshape(-1, 3).astype(np.float64))
    .as_matrix()
    .reshape(B, T, 24, 3, 3)
  )
  ref = np_masked_mean(np_rho(case["pred_rotmat"] - gt, rho).reshape(B, T, -1).mean(-1), MASK)
  got = pose_loss(case["pred_rotmat"], case["theta"], MASK, rho=rho)
  np.testing.assert_allclose(got, ref, rtol=1e-5)
  aa = (
    Rotation.from_matrix(case["pred_rotmat"].reshape(-1, 3, 3).astype(np.float64))
    .as_rotvec()
    .reshape(B, T, 24, 3)
  )
  ref = np_masked_mean(np_rho(aa - case["theta"], rho).reshape(B, T, -1).mean(-1), MASK)
  got = pose_loss(case["pred_rotmat"], case["theta"], MASK, representation="axis_angle", rho=rho)
  np.testing.assert_allclose(got, ref, rtol=1e-4)


def _np_root_relative(j):
  j = j[..., :22, :]
  return j - j[..., :1, :]


@pytest.mark.parametrize("rho", ["squared", "huber"])
def test_joint_projection_translation_losses_match_numpy(case, rho):
  err = _np_root_relative(case["pred_joints"]) - _np_root_relative(case["gt_joints"])
  ref3d = np_masked_mean(np_rho(err, rho).reshape(B, T, -1).mean(-1), MASK)
  np.testing.assert_allclose(
    joint_loss(case["pred_joints"], case["gt_joints"], MASK, rho=rho), ref3d, rtol=1e-5
  )
  cam = np.einsum("bij,btnj->btni", case["cam_R"], err)[..., :2]  # camera x, y; depth dropped
  ref2d = np_masked_mean(np_rho(cam, rho).reshape(B, T, -1).mean(-1), MASK)
  got = projection_loss(case["pred_joints"], case["gt_joints"], case["cam_R"], MASK, rho=rho)
  np.testing.assert_allclose(got, ref2d, rtol=1e-5)
  ref_t = np_masked_mean(np_rho(case["pred_transl"] - case["gt_transl"], rho).mean(-1), MASK)
  np.testing.assert_allclose(
    translation_loss(case["pred_transl"], case["gt_transl"], MASK, rho=rho), ref_t, rtol=1e-5
  )


@pytest.mark.parametrize("rho", ["squared", "huber"])
def test_contact_loss_matches_a_loop(case, rho):
  total, count = 0.0, 0
  for b in range(B):
    for t in range(T):
      for c, j in enumerate(CONTACT_JOINTS):
        if MASK[b, t] and case["contact"][b, t, c]:
          total += np_rho(case["pred_joints"][b, t, j] - case["gt_joints"][b, t, j], rho).sum()
          count += 1
  assert count > 0
  got = contact_loss(case["pred_joints"], case["gt_joints"], case["contact"], MASK, rho=rho)
  np.testing.assert_allclose(got, total / count, rtol=1e-5)


def test_huber_is_smooth_l1_by_hand():
  """Errors 0.5 and 3 in one frame: squared (0.25 + 9) / 2, Huber (0.125 + 2.5) / 2."""
  pred, gt = np.array([[[0.5, 3.0, 0.0]]], np.float32), np.zeros((1, 1, 3), np.float32)
  m = np.ones((1, 1), bool)
  np.testing.assert_allclose(translation_loss(pred, gt, m), 9.25 / 3, rtol=1e-6)
  np.testing.assert_allclose(translation_loss(pred, gt, m, rho="huber"), 2.625 / 3, rtol=1e-6)


def test_padded_frames_count_nowhere(case):
  """Padded frames may hold anything, NaN included, without changing any term."""
  pad = ~MASK
  changed = {k: v.copy() for k, v in case.items()}
  for k in ("pred_joints", "gt_joints", "pred_transl", "contact"):
    changed[k][pad] = np.nan if k != "contact" else 1.0
  changed["theta"][pad] = 7.0

  def terms(c):
    return [
      joint_loss(c["pred_joints"], c["gt_joints"], MASK),
      projection_loss(c["pred_joints"], c["gt_joints"], c["cam_R"], MASK),
      translation_loss(c["pred_transl"], c["gt_transl"], MASK),
      contact_loss(c["pred_joints"], c["gt_joints"], c["contact"], MASK),
      pose_loss(c["pred_rotmat"], c["theta"], MASK),
    ]

  np.testing.assert_allclose(terms(changed), terms(case), rtol=1e-6)


def test_no_contact_and_all_padding_give_exact_zeros(case):
  grad = jax.grad(contact_loss)
  none = np.zeros_like(case["contact"])
  assert float(contact_loss(case["pred_joints"], case["gt_joints"], none, MASK)) == 0.0
  assert not np.asarray(grad(case["pred_joints"], case["gt_joints"], none, MASK)).any()
  empty = np.zeros_like(MASK)
  for fn, args in (
    (joint_loss, (case["pred_joints"], case["gt_joints"])),
    (translation_loss, (case["pred_transl"], case["gt_transl"])),
    (pose_loss, (case["pred_rotmat"], case["theta"])),
    (contact_loss, (case["pred_joints"], case["gt_joints"], case["contact"])),
  ):
    assert float(fn(*args, empty)) == 0.0
    g = jax.grad(fn)(*args, empty)
    assert np.isfinite(np.asarray(g)).all() and not np.asarray(g).any()


def _root_yaw(deg):
  """A pose whose root is yawed by ``deg`` about world z from the upright Rx(+90 deg)."""
  rot = np.broadcast_to(np.eye(3), (1, 1, 24, 3, 3)).copy()
  rot[0, 0, 0] = Rotation.from_euler("z", deg, degrees=True).as_matrix() @ FRONTAL_R
  return rot.astype(np.float32)


def test_chordal_pose_loss_is_continuous_across_yaw_180():
  m = np.ones((1, 1), bool)

  def losses(pred_deg, gt_deg, representation):
    theta = Rotation.from_matrix(_root_yaw(gt_deg)[0, 0]).as_rotvec()[None, None].astype(np.float32)
    return float(pose_loss(_root_yaw(pred_deg), theta, m, representation=representation))

  across = losses(179.9, -179.9, "chordal")  # 0.2 deg apart through +-180
  near_zero = losses(0.1, -0.1, "chordal")
  expected = 8 * np.sin(np.deg2rad(0.1)) ** 2 / 9 / 24  # ||R1 - R2||_F^2 = 8 sin^2(angle / 2)
  np.testing.assert_allclose([across, near_zero], [expected, expected], rtol=2e-2)
  # The published axis-angle form jumps there: the two root vectors point almost opposite ways.
  assert losses(179.9, -179.9, "axis_angle") > 1000 * losses(0.1, -0.1, "axis_angle")


def test_projection_with_the_default_camera_keeps_world_x_and_z(case):
  if importlib.util.find_spec("frappe_jax.render.camera") is not None:
    from frappe_jax.render.camera import default_camera

    np.testing.assert_allclose(default_camera().R, FRONTAL_R, atol=1e-6)
  cam_R = np.broadcast_to(FRONTAL_R, (B, 3, 3))
  err = _np_root_relative(case["pred_joints"]) - _np_root_relative(case["gt_joints"])
  ref = np_masked_mean((err[..., [0, 2]] ** 2).reshape(B, T, -1).mean(-1), MASK)
  np.testing.assert_allclose(
    projection_loss(case["pred_joints"], case["gt_joints"], cam_R, MASK), ref, rtol=1e-5
  )


def _window_batch(builtin_model, seed=2):
  rng = np.random.default_rng(seed)
  theta = rng.normal(scale=0.3, size=(B, T, 24, 3)).astype(np.float32)
  transl = rng.normal(scale=0.3, size=(B, T, 3)).astype(np.float32)
  betas = rng.normal(scale=0.5, size=(B, 10)).astype(np.float32)
  return {
    "theta": theta,
    "transl": transl,
    "betas": betas,
    "mask": MASK,
    "contact": (rng.random((B, T, 10)) < 0.5).astype(np.float32),
    "cam_R": np.broadcast_to(FRONTAL_R, (B, 3, 3)).copy(),
    "joints": np.full(
      (B, T, 24, 3), 1e3, np.float32
    ),  # ignored: ground-truth joints are recomputed
  }


def test_total_loss_is_the_weighted_sum_of_the_terms(builtin_model):
  batch = _window_batch(builtin_model)
  rng = np.random.default_rng(3)
  pred_theta = batch["theta"] + rng.normal(scale=0.2, size=batch["theta"].shape).astype(np.float32)
  pred = {"rotmat": body.axis_angle_to_matrix(pred_theta), "transl": batch["transl"] + 0.1}
  total, terms = total_loss(pred, batch, FRAPPE_WEIGHTS, builtin_model)
  assert set(terms) == set(TERMS)
  betas = batch["betas"][:, None]
  pj = body.joints_only(builtin_model, betas, pred["rotmat"], pred["transl"])
  gj = body.joints_only(builtin_model, betas, batch["theta"], batch["transl"])
  expected = {
    "pose": pose_loss(pred["rotmat"], batch["theta"], MASK),
    "joints3d": joint_loss(pj, gj, MASK),
    "proj2d": projection_loss(pj, gj, batch["cam_R"], MASK),
    "trans": translation_loss(pred["transl"], batch["transl"], MASK),
    "contact": contact_loss(pj, gj, batch["contact"], MASK),
  }
  for k in TERMS:
    np.testing.assert_allclose(terms[k], expected[k], rtol=1e-5, err_msg=k)
  np.testing.assert_allclose(total, sum(FRAPPE_WEIGHTS[k] * expected[k] for k in TERMS), rtol=1e-5)
  total_p, _ = total_loss(pred, batch, PRESSURE_WEIGHTS, builtin_model)
  np.testing.assert_allclose(total_p, total - 5.0 * expected["proj2d"], rtol=1e-5)
  np.testing.assert_allclose(float(terms["trans"]), 0.01, rtol=1e-5)  # 0.1 m on every axis

  # Per-term rho and the published pose form.
  _, huber = total_loss(
    pred,
    batch,
    FRAPPE_WEIGHTS,
    builtin_model,
    rho={"trans": "huber"},
    pose_representation="axis_angle",
  )
  np.testing.assert_allclose(huber["trans"], 0.005, rtol=1e-5)
  np.testing.assert_allclose(
    huber["pose"], pose_loss(pred["rotmat"], batch["theta"], MASK, representation="axis_angle")
  )

  # The ground truth itself scores 0 everywhere.
  _, zero = total_loss(
    {"rotmat": body.axis_angle_to_matrix(batch["theta"]), "transl": batch["transl"]},
    batch,
    FRAPPE_WEIGHTS,
    builtin_model,
  )
  assert all(float(v) < 1e-10 for v in zero.values())


def test_bad_arguments_raise(case, builtin_model):
  with pytest.raises(ValueError, match="rho"):
    translation_loss(case["pred_transl"], case["gt_transl"], MASK, rho="l1")
  with pytest.raises(ValueError, match="representation"):
    pose_loss(case["pred_rotmat"], case["theta"], MASK, representation="quaternion")
  with pytest.raises(ValueError, match="mask"):
    translation_loss(case["pred_transl"], case["gt_transl"], MASK[:, :2])
  with pytest.raises(ValueError, match="pred_joints and gt_joints"):
    joint_loss(case["pred_joints"][..., :22, :], case["gt_joints"][..., :22, :], MASK)
  with pytest.raises(ValueError, match="cam_R"):
    projection_loss(case["pred_joints"], case["gt_joints"], case["cam_R"][0], MASK)
  with pytest.raises(ValueError, match="contact"):
    contact_loss(case["pred_joints"], case["gt_joints"], case["contact"][..., :9], MASK)
  with pytest.raises(ValueError, match="unknown terms"):
    total_loss(
      {"rotmat": case["pred_rotmat"], "transl": case["pred_transl"]},
      _window_batch(builtin_model),
      {"pose": 1.0, "2d": 5.0},
      builtin_model,
    )
