"""The simulated humanoid (MuJoCo): generated model, open-loop tracking, the humanoid table."""

import sys

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco", reason="the [humanoid] extra (part of [test]) installs MuJoCo")

from frappe_jax import body, humanoid, mat, metrics
from frappe_jax.data.synthetic import motions
from frappe_jax.humanoid import _mujoco, tracking

MASS = 70.0
PELVIS_HEIGHT = 0.9265  # the built-in body's pelvis above its soles at betas = 0
STAND_ROOT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Rx(+90 deg): standing, z up


@pytest.fixture(scope="module")
def model():
  return body.builtin_body_model()


@pytest.fixture(scope="module")
def betas(model):
  return np.zeros(model.num_betas, np.float32)


@pytest.fixture(scope="module")
def hum(model, betas):
  return humanoid.build_humanoid(model, betas, mass=MASS)


def _still(pose_fn, frames=120):
  """A motion holding one pose: joints at rest except what ``pose_fn(rot)`` sets, the soles of
  the built-in body (pelvis 0.9265 m above them, at its rest joint 0 = origin) on the floor."""
  rot = np.broadcast_to(np.eye(3), (frames, 24, 3, 3)).copy()
  rot[:, 0] = STAND_ROOT
  pose_fn(rot)
  return {"rotmat": rot, "transl": np.tile([0.0, 0.0, PELVIS_HEIGHT], (frames, 1))}


def _arms_down(rot):
  rot[:, 16] = motions.rz(np.full(len(rot), -1.35))
  rot[:, 17] = motions.rz(np.full(len(rot), 1.35))


def _lean(rot):  # both ankles dorsiflexed 30 deg: the straight body leans far over its toes
  _arms_down(rot)
  rot[:, 7] = rot[:, 8] = motions.rx(np.full(len(rot), -0.52))


@pytest.fixture(scope="module")
def stand_track(hum, betas, model):
  return humanoid.track(_still(_arms_down), betas, model=model, humanoid=hum)


def test_model_loads_with_the_body_mass(hum, model, betas):
  m = hum.compile()
  assert (m.nq, m.nv, m.nu, m.nbody) == (7 + 69, 6 + 69, 69, 25)
  np.testing.assert_allclose(np.sum(m.body_mass), MASS, rtol=1e-6)
  np.testing.assert_allclose(hum.body_masses.sum(), MASS, rtol=1e-9)
  # Each de Leva segment's mass is split among its joints' bodies, nothing lost or added.
  seg = np.asarray(body.segment_masses(model, jnp.asarray(betas), MASS))
  np.testing.assert_allclose(hum.body_masses[[7, 10]].sum(), seg[14], rtol=1e-6)  # left foot
  np.testing.assert_allclose(hum.body_masses[[12, 15]].sum(), seg[0], rtol=1e-6)  # head
  assert np.all(m.body_mass[1:] > 0) and np.all(m.body_inertia[1:] > 0)
  # The default mass is the mesh volume at the body density (1010 kg/m^3).
  default = humanoid.build_humanoid(model, betas)
  np.testing.assert_allclose(
    default.mass, 1010.0 * float(body.mesh_volume(model, jnp.asarray(betas))), rtol=1e-6
  )


def test_same_betas_give_the_same_file(model, hum, betas):
  again = humanoid.build_humanoid(model, betas.copy(), mass=MASS)
  assert again.xml.encode() == hum.xml.encode()
  other = humanoid.build_humanoid(model, betas + np.eye(model.num_betas)[0], mass=MASS)
  assert other.xml != hum.xml


def test_joint_ranges_are_mirrored_and_cover_the_generator(hum, model):
  # Right side = the left side mirrored (x ranges equal, y and z ranges negated).
  left, right = np.array(humanoid.joint_axes(16)), np.array(humanoid.joint_axes(17))
  np.testing.assert_array_equal(left[:, 0], right[:, 0])
  for (axis, lo, hi), (_, rlo, rhi) in zip(left, right):
    assert (rlo, rhi) == ((lo, hi) if axis == 0 else (-hi, -lo))
  rng = np.random.default_rng(0)
  joints = np.asarray(body.rest_joints(model, jnp.zeros(model.num_betas)), np.float64)
  for name, motion in motions.MOTIONS.items():
    rot = motion.build(np.arange(90) / 30, motion.sample(rng), joints)["rot"]
    ang = humanoid.continuous_angles(humanoid.euler_angles(rot[:, 1:], hum.orders))
    assert np.all(ang >= hum.ranges[..., 0] - 1e-9) and np.all(ang <= hum.ranges[..., 1] + 1e-9), (
      name
    )


def test_euler_angles_match_scipy_and_recompose():
  spt = pytest.importorskip("scipy.spatial.transform")
  orders = np.array([[0, 2, 1], [1, 2, 0], [0, 1, 2], [2, 1, 0]])
  rot = spt.Rotation.random(50 * 4, random_state=4).as_matrix().reshape(50, 4, 3, 3)
  ang = humanoid.euler_angles(rot, orders)
  for j, order in enumerate(orders):
    seq = "".join("XYZ"[a] for a in order)  # upper case: intrinsic rotations
    ref = spt.Rotation.from_euler(seq, ang[:, j]).as_matrix()
    np.testing.assert_allclose(ref, rot[:, j], atol=1e-9)
    np.testing.assert_allclose(
      ang[:, j], spt.Rotation.from_matrix(rot[:, j]).as_euler(seq), atol=1e-9
    )
  assert np.all(np.abs(ang[..., 1]) <= np.pi / 2)


def test_continuous_angles_unwrap_through_pi():
  # A rotation about the first axis of the order sweeping 170 -> 190 deg: principal angles jump
  # from +pi to -pi; the continuous ones keep increasing.
  sweep = np.radians(np.linspace(170, 190, 21))
  rot = motions.rx(sweep)[:, None]
  ang = humanoid.continuous_angles(humanoid.euler_angles(rot, np.array([[0, 2, 1]])))
  np.testing.assert_allclose(ang[:, 0, 0], sweep, atol=1e-9)
  np.testing.assert_allclose(ang[:, 0, 1:], 0.0, atol=1e-9)


def test_quiet_stand_does_not_fall_and_cop_equals_com(stand_track, hum):
  tr = stand_track
  assert tr.fall_frame is None and tr.completed == 120
  assert tr.contact[30:].all()  # both feet loaded
  # Quasi-static: after 1 s of settling the contact CoP equals the CoM ground projection to 1 mm.
  gap = np.linalg.norm(tr.cop[30:] - tr.com[30:, :2], axis=-1)
  assert gap.max() < 1e-3, gap.max()
  # It tracks the pose: pelvis-relative joint error below 1 cm, pelvis at its standing height.
  rel = (tr.joints - tr.joints[:, :1]) - (tr.reference - tr.reference[:, :1])
  assert np.linalg.norm(rel, axis=-1).mean() < 0.01
  assert hum.standing_pelvis_height == pytest.approx(PELVIS_HEIGHT, abs=1e-6)
  np.testing.assert_allclose(tr.joints[30:, 0, 2], PELVIS_HEIGHT, atol=0.01)


def test_quiet_stand_table(model, betas):
  motion = {"betas": betas, **_still(_arms_down)}
  rep = humanoid.report([motion], [motion], model=model, masses=[MASS], support_mode="outside")
  cols = rep.pooled.tables["humanoid"]
  assert cols["MPJPE-H"].mean == 0.0  # the motion is the ground truth
  assert cols["Complete"].mean == 100.0 and cols["Complete"].count == 120
  assert cols["E_com"].mean < 0.5  # mm: the CoM projection stays inside the feet
  assert cols["E_cop"].mean == 0.0  # a contact CoP is always inside its contacts' hull
  # Millimetres of settling into the soft contacts; the pelvis paths are 1 cm apart at most.
  assert cols["MPJPE-R"].mean < 10.0 and cols["Fréchet"].mean < 10.0
  text = metrics.markdown_tables([rep.pooled])
  assert "Humanoid (paper Table 6)" in text and "MPJPE-R (mm)" in text
  # Centroid mode: the CoM is over the ankles, behind the middle of the soles.
  centroid = humanoid.report([motion], [motion], model=model, masses=[MASS])
  assert 10.0 < centroid.pooled.tables["humanoid"]["E_com"].mean < 100.0


def test_leaning_far_over_the_toes_falls(model, betas, hum):
  tr = humanoid.track(_still(_lean), betas, model=model, humanoid=hum)
  assert tr.fall_frame is not None and 0 < tr.fall_frame < 60
  assert tr.completed == tr.fall_frame and not tr.valid[tr.fall_frame :].any()
  assert np.isnan(tr.joints[tr.fall_frame :]).all()
  # Falling forward: the pelvis moved towards the toes (world -y is the body's front).
  last = tr.fall_frame - 1
  assert tr.joints[last, 0, 1] < tr.joints[0, 0, 1] - 0.1
  whole = humanoid.track(_still(_lean), betas, model=model, humanoid=hum, stop_at_fall=False)
  assert whole.fall_frame == tr.fall_frame and np.isfinite(whole.joints).all()
  lean = {"betas": betas, **_still(_lean)}
  rep = humanoid.report([lean], [lean], model=model, masses=[MASS])
  np.testing.assert_allclose(
    rep.pooled.tables["humanoid"]["Complete"].mean, 100.0 * tr.fall_frame / 120
  )


def test_tracking_is_deterministic(stand_track, model, betas, hum):
  again = humanoid.track(_still(_arms_down), betas, model=model, humanoid=hum)
  for name in ("joints", "com", "cop", "contact", "support_points", "support_valid", "valid"):
    np.testing.assert_array_equal(getattr(again, name), getattr(stand_track, name), err_msg=name)


def test_bad_input_names_the_argument(model, betas, hum):
  good = _still(_arms_down, frames=4)
  nan = {**good, "rotmat": good["rotmat"].copy()}
  nan["rotmat"][2, 5, 0, 0] = np.nan
  with pytest.raises(ValueError, match=r"rotmat.*NaN"):
    humanoid.track(nan, betas, model=model, humanoid=hum)
  with pytest.raises(ValueError, match=r"pose.*\(T, 24, 3\)"):
    humanoid.track({"pose": np.zeros((4, 23, 3)), "transl": np.zeros((4, 3))}, betas)
  with pytest.raises(ValueError, match=r"transl.*\(4, 3\)"):
    humanoid.track({**good, "transl": np.zeros((3, 3))}, betas, model=model, humanoid=hum)
  with pytest.raises(ValueError, match="transl.*NaN"):
    humanoid.track({**good, "transl": np.full((4, 3), np.nan)}, betas, model=model, humanoid=hum)
  with pytest.raises(ValueError, match="betas"):
    humanoid.track(good, np.zeros(3), model=model, humanoid=hum)
  with pytest.raises(ValueError, match="segment_masses"):
    humanoid.build_humanoid(model, betas, segment_masses=np.ones(15))
  with pytest.raises(ValueError, match="mass"):
    humanoid.build_humanoid(model, betas, mass=-1.0)
  # A body model whose skinning leaves a segment without a mesh part has no mass for it.
  weights = np.asarray(model.weights).copy()
  for hand, forearm in ((20, 18), (22, 18)):
    weights[:, forearm] += weights[:, hand]
    weights[:, hand] = 0.0
  handless = model.replace(weights=jnp.asarray(weights))
  with pytest.raises(ValueError, match=r"model .*left_hand"):
    humanoid.build_humanoid(handless, betas)


def test_missing_mujoco_names_the_extra(monkeypatch):
  monkeypatch.setitem(sys.modules, "mujoco", None)
  _mujoco.mujoco_module.cache_clear()
  try:
    with pytest.raises(ImportError, match=r"frappe_jax\[humanoid\]"):
      humanoid.mujoco_module()
  finally:
    monkeypatch.undo()
    _mujoco.mujoco_module.cache_clear()
  assert humanoid.mujoco_module().__name__ == "mujoco"


def test_convex_hull_of_contacts():
  pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.5, 0]])
  hull = tracking._convex_hull(pts)
  np.testing.assert_array_equal(hull, [[0, 0], [1, 0], [1, 1], [0, 1]])


def test_cli_has_the_humanoid_command():
  from frappe_jax import cli

  args = cli.build_parser().parse_args(["humanoid", "--workdir", "w"])
  assert args.fn is cli.cmd_humanoid and args.support_mode == "centroid"


def test_zmp_outside_support(model, betas):
  geometry = mat.centered_geometry(40, 30, 0.05)
  pressure = np.zeros((120,) + geometry.shape, np.float32)
  centers = np.asarray(mat.cell_centers(geometry))[..., :2]
  under = np.all(np.abs(centers) <= 0.15, axis=-1)  # a 30 cm square of loaded cells at the origin
  pressure[:, under] = 10.0
  still = _still(_arms_down)
  d = humanoid.zmp_outside_support(still, betas, pressure, geometry, model=model)
  assert d.shape == (120,) and np.all(d[1:-1] == 0.0)  # static: the ZMP is the CoM projection
  # Shaking sideways at 2 Hz by 5 cm: the ZMP swings by A (1 + z w^2 / g) ~ 0.7 m, far outside.
  t = np.arange(120) / 30
  shake = {**still, "transl": still["transl"] + 0.05 * np.sin(4 * np.pi * t)[:, None] * [1, 0, 0]}
  d = humanoid.zmp_outside_support(shake, betas, pressure, geometry, model=model)
  assert 0.45 < np.nanmax(d) < 0.75
  pressure[60] = 0.0  # a frame without support has no polygon
  assert np.isnan(humanoid.zmp_outside_support(still, betas, pressure, geometry)[60])
