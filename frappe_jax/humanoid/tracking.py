"""Tracking a motion with the simulated humanoid (MuJoCo), open loop: PD targets, a free root.

The motion's local joint rotations become hinge targets (``euler_angles`` in each joint's order
of ``JOINT_TABLE``, made continuous in time and clipped to the joint ranges), linearly
interpolated between the 30 fps frames at the simulator's rate, with the matching velocity
targets. Nothing acts on the pelvis: the humanoid stands, walks or falls by its joint torques and
the floor contacts alone. It starts in the motion's first frame, its lowest point on the floor,
with the motion's velocity at that frame.

The fall (documented criterion, relative to the tracked motion so that lying motions are not
falls): the first frame at which the pelvis height above the body's lowest joint drops below
``fall_height`` (default 0.5) times the tracked motion's (where that is above 0.2 m: a lying
body has no height to lose), or at which the simulated
pelvis-to-neck direction deviates from the tracked motion's by more than ``fall_tilt``
(default 60 deg). By default the simulation stops there (early termination); later frames are
NaN and invalid.
"""

import dataclasses
import time
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from frappe_jax import body

from ._mujoco import mujoco_module
from .model import FOOT_BODIES, NUM_JOINTS, Humanoid, build_humanoid

FPS = 30.0
NECK = 12
_PAD_VERTICES = 32  # support-polygon slots (the hull of the floor contacts)
_MIN_FALL_HEIGHT = 0.2  # m: below it the tracked body lies on the floor (only the tilt counts)


@dataclasses.dataclass(frozen=True)
class Track:
  """The simulated humanoid, one entry per motion frame (world frame, metres, z up).

  Attributes:
    joints: ``(T, 24, 3)`` body origins = the humanoid's SMPL joints, SMPL joint order.
    reference: ``(T, 24, 3)`` the tracked motion's joints (the body model's forward kinematics).
    com: ``(T, 3)`` whole-body centre of mass.
    cop: ``(T, 2)`` centre of pressure of the floor contact forces (NaN without contact).
    contact: ``(T, 2)`` bool, the left / right foot touches the floor.
    support_points: ``(T, K, 2)`` convex hull (counter-clockwise) of the loaded contact points.
    support_valid: ``(T, K)`` which hull slots are used (none in flight).
    valid: ``(T,)`` frames simulated before the fall.
    fall_frame: first frame of the fall, or None.
    seconds: wall time of the simulation.
  """

  joints: np.ndarray
  reference: np.ndarray
  com: np.ndarray
  cop: np.ndarray
  contact: np.ndarray
  support_points: np.ndarray
  support_valid: np.ndarray
  valid: np.ndarray
  fall_frame: int | None
  seconds: float

  @property
  def completed(self) -> int:
    """Frames before the fall."""
    return int(np.count_nonzero(self.valid))


def _euler_parity(order):
  return 1.0 if tuple(order) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0


def euler_angles(rotmat, orders):
  """Intrinsic Euler angles ``R = R_a(q1) R_b(q2) R_c(q3)`` with the middle one in [-pi/2, pi/2].

  Args:
    rotmat: ``(..., J, 3, 3)`` rotation matrices.
    orders: ``(J, 3)`` distinct axis indices per joint.

  Returns:
    ``(..., J, 3)`` angles, radians.
  """
  r = np.asarray(rotmat, np.float64)
  out = np.empty(r.shape[:-1])
  for j, (i, jj, k) in enumerate(np.asarray(orders)):
    e = _euler_parity((i, jj, k))
    m = r[..., j, :, :]
    out[..., j, 1] = np.arcsin(np.clip(e * m[..., i, k], -1.0, 1.0))
    out[..., j, 0] = np.arctan2(-e * m[..., jj, k], m[..., k, k])
    out[..., j, 2] = np.arctan2(-e * m[..., i, jj], m[..., i, i])
  return out


def continuous_angles(angles):
  """``(T, J, 3)`` Euler angles made continuous in time: per frame the one of the two equivalent
  triples ``(a, b, c)`` and ``(a + pi, pi - b, c + pi)`` (each up to 2 pi) nearest the previous
  frame's; the first frame keeps the principal triple."""
  a = np.asarray(angles, np.float64).copy()
  flip = np.array([np.pi, 0.0, np.pi])
  for t in range(1, a.shape[0]):
    prev = a[t - 1]
    cands = []
    for cand in (a[t], np.stack([a[t, :, 0], np.pi - a[t, :, 1], a[t, :, 2]], -1) + flip):
      cands.append(cand + 2 * np.pi * np.round((prev - cand) / (2 * np.pi)))
    dist = [np.sum((c - prev) ** 2, -1) for c in cands]
    a[t] = np.where((dist[1] < dist[0])[:, None], cands[1], cands[0])
  return a


def _rotations(pose, name):
  p = np.asarray(pose)
  if not np.issubdtype(p.dtype, np.number):
    raise ValueError(f"{name} must be numeric, got dtype {p.dtype}")
  p = p.astype(np.float64)
  if p.ndim == 2 and p.shape[1] == 72:
    p = p.reshape(-1, 24, 3)
  if p.ndim == 3 and p.shape[1:] == (24, 3):
    p = np.asarray(body.axis_angle_to_matrix(jnp.asarray(p, jnp.float32)), np.float64)
  elif not (p.ndim == 4 and p.shape[1:] == (24, 3, 3)):
    raise ValueError(
      f"{name} must be (T, 24, 3) axis-angle, (T, 72) or (T, 24, 3, 3) rotation matrices, "
      f"got shape {p.shape}"
    )
  if not np.all(np.isfinite(p)):
    raise ValueError(f"{name} contains NaN or inf")
  return p


def motion_arrays(motion, where="motion"):
  """``(rotmat (T, 24, 3, 3), transl (T, 3))`` float64 from a motion mapping, validated.

  ``motion`` has ``pose`` (or ``theta`` / ``rotmat``): ``(T, 24, 3)`` axis-angle, ``(T, 72)`` or
  ``(T, 24, 3, 3)``, and ``transl (T, 3)`` metres, world frame, 30 fps; at least 2 frames.
  """
  if not isinstance(motion, Mapping):
    raise TypeError(f"{where} must be a mapping with 'pose' and 'transl', got {type(motion)}")
  key = next((k for k in ("pose", "theta", "rotmat") if k in motion), None)
  if key is None or "transl" not in motion:
    raise ValueError(
      f"{where} needs 'pose' (or 'theta' / 'rotmat') and 'transl', got {sorted(motion)}"
    )
  rot = _rotations(motion[key], f"{where}['{key}']")
  transl = np.asarray(motion["transl"], np.float64)
  t = rot.shape[0]
  if transl.shape != (t, 3):
    raise ValueError(f"{where}['transl'] must be ({t}, 3), got {transl.shape}")
  if not np.all(np.isfinite(transl)):
    raise ValueError(f"{where}['transl'] contains NaN or inf")
  if t < 2:
    raise ValueError(f"{where} must have at least 2 frames, got {t}")
  return rot, transl


def _convex_hull(points):
  """Counter-clockwise hull of ``(N, 2)`` points (Andrew's monotone chain, collinear dropped)."""
  pts = sorted(set(map(tuple, np.round(points, 6))))
  if len(pts) <= 2:
    return np.array(pts).reshape(-1, 2)

  def half(seq):
    chain = []
    for p in seq:
      while len(chain) >= 2:
        (ax, ay), (bx, by) = chain[-2], chain[-1]
        if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > 0:
          break
        chain.pop()
      chain.append(p)
    return chain[:-1]

  return np.array(half(pts) + half(reversed(pts)))


class _Indices:
  """Addresses in the compiled model: the SMPL joints' bodies, hinge qpos and actuators, feet."""

  def __init__(self, mj, m, orders):
    names = body.SMPL_JOINT_NAMES
    self.bodies = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, n) for n in names])
    self.qpos = np.zeros((NUM_JOINTS - 1, 3), int)
    self.act = np.zeros((NUM_JOINTS - 1, 3), int)
    for j in range(1, NUM_JOINTS):
      for slot, axis in enumerate(orders[j - 1]):
        name = f"{names[j]}_{'xyz'[axis]}"
        self.qpos[j - 1, slot] = m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, name)]
        self.act[j - 1, slot] = mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, name)
    self.floor = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "floor")
    self.geom_body = np.asarray(m.geom_bodyid)
    self.foot_of_body = {
      self.bodies[b]: side for side, pair in enumerate(FOOT_BODIES) for b in pair
    }


def _qpos(m, idx, rot0, pelvis, hinge):
  q = np.zeros(m.nq)
  q[0:3] = pelvis
  q[3:7] = np.asarray(body.matrix_to_quaternion(jnp.asarray(rot0, jnp.float32)), np.float64)
  q[idx.qpos.ravel()] = hinge.ravel()
  return q


def _lowest_point(mj, m, d):
  """Lowest z of every collision geom (boxes, capsules, spheres) of the humanoid."""
  low = np.inf
  for g in range(m.ngeom):
    if g == 0 or m.geom_bodyid[g] == 0:
      continue
    pos, rot, size = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    kind = m.geom_type[g]
    if kind == mj.mjtGeom.mjGEOM_BOX:
      z = pos[2] - np.abs(rot[2]) @ size
    elif kind == mj.mjtGeom.mjGEOM_CAPSULE:
      z = pos[2] - abs(rot[2, 2]) * size[1] - size[0]
    else:
      z = pos[2] - size[0]
    low = min(low, float(z))
  return low


def _tilt(joints):
  v = joints[..., NECK, :] - joints[..., 0, :]
  return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _pelvis_height(joints):
  return joints[..., 0, 2] - joints[..., :, 2].min(-1)


def track(
  motion,
  betas,
  *,
  model: body.BodyModel | None = None,
  humanoid: Humanoid | None = None,
  mass=None,
  fps: float = FPS,
  fall_height: float = 0.5,
  fall_tilt: float = np.radians(60.0),
  stop_at_fall: bool = True,
  contact_force: float = 0.005,
  assist: float = 0.0,
) -> Track:
  """Drive the humanoid of ``model`` at ``betas`` with ``motion`` and record it per frame.

  Args:
    motion: mapping with ``pose`` (or ``theta``/``rotmat``) ``(T, 24, 3)`` axis-angle, ``(T, 72)``
      or ``(T, 24, 3, 3)``, and ``transl (T, 3)``; world frame (z up), metres, ``fps`` frames/s.
    betas: ``(L,)`` shape coefficients of the body.
    model: the body model (default: the built-in one).
    humanoid: a prebuilt ``build_humanoid(model, betas, ...)`` (default: built here with ``mass``).
    mass: body mass in kg (default: mesh volume times the body density).
    fps: the motion's frame rate; the simulator rate must be a multiple of it.
    fall_height, fall_tilt: the fall criterion of the module docstring (fraction, radians).
    stop_at_fall: end the simulation at the fall (later frames NaN and invalid).
    contact_force: a contact point counts for the support polygon and the foot contacts when its
      normal force exceeds this fraction of the body weight.
    assist: DEBUGGING ONLY, off (0) by default: a stiffness (N/m per kg of body mass, with
      critical damping) pulling the pelvis towards the motion's pelvis, i.e. an external force that
      no real humanoid has. Results obtained with it are not tracking results.

  Returns:
    ``Track``.

  Raises:
    ValueError: naming the argument, for NaN or mis-shaped motions or betas and bad options.
  """
  mj = mujoco_module()
  model = body.builtin_body_model() if model is None else model
  rot, transl = motion_arrays(motion)
  betas = np.asarray(betas, np.float64)
  if betas.shape != (model.num_betas,) or not np.all(np.isfinite(betas)):
    raise ValueError(f"betas must be ({model.num_betas},) finite values, got shape {betas.shape}")
  if not (0 < fall_height < 1):
    raise ValueError(f"fall_height must be in (0, 1), got {fall_height!r}")
  if not (0 < fall_tilt <= np.pi):
    raise ValueError(f"fall_tilt must be in (0, pi] radians, got {fall_tilt!r}")
  if not (np.isfinite(assist) and assist >= 0):
    raise ValueError(f"assist must be >= 0 (0: off), got {assist!r}")
  if humanoid is None:
    humanoid = build_humanoid(model, betas, mass=mass)
  sub = humanoid.rate / fps
  if abs(sub - round(sub)) > 1e-9 or round(sub) < 1:
    raise ValueError(
      f"the simulator rate ({humanoid.rate:g}/s) must be a multiple of fps ({fps:g})"
    )
  sub = int(round(sub))
  t0 = time.perf_counter()
  n = rot.shape[0]
  reference = np.asarray(
    body.joints_only(
      model,
      jnp.asarray(betas, jnp.float32),
      jnp.asarray(rot, jnp.float32),
      jnp.asarray(transl, jnp.float32),
    ),
    np.float64,
  )
  m = humanoid.compile()
  d = mj.MjData(m)
  idx = _Indices(mj, m, humanoid.orders)
  target = continuous_angles(euler_angles(rot[:, 1:], humanoid.orders))
  target = np.clip(target, humanoid.ranges[..., 0], humanoid.ranges[..., 1])
  velocity = np.diff(target, axis=0, append=target[-1:]) * fps
  kp, kd = humanoid.kp[:, None], humanoid.kd[:, None]
  act = idx.act.ravel()

  q0 = _qpos(m, idx, rot[0, 0], reference[0, 0], target[0])
  d.qpos[:] = q0
  mj.mj_kinematics(m, d)
  lift = -_lowest_point(mj, m, d)
  q0[2] += lift
  q1 = _qpos(m, idx, rot[1, 0], reference[1, 0] + [0, 0, lift], target[1])
  d.qpos[:] = q0
  mj.mj_differentiatePos(m, d.qvel, 1.0 / fps, q0, q1)
  weight = humanoid.mass * 9.81
  pelvis_body = idx.bodies[0]
  assist_k = assist * humanoid.mass
  assist_c = 2.0 * np.sqrt(assist_k * humanoid.mass)

  joints = np.full((n, NUM_JOINTS, 3), np.nan)
  com = np.full((n, 3), np.nan)
  cop = np.full((n, 2), np.nan)
  contact = np.zeros((n, 2), bool)
  support = np.zeros((n, _PAD_VERTICES, 2))
  support_valid = np.zeros((n, _PAD_VERTICES), bool)
  valid = np.zeros(n, bool)
  ref_up, ref_height = _tilt(reference), _pelvis_height(reference)
  fall = None
  force = np.zeros(6)
  for k in range(n):
    d.ctrl[act] = (kp * target[k] + kd * velocity[k]).ravel()
    mj.mj_forward(m, d)
    sim = d.xpos[idx.bodies]
    up_cos = float(np.dot(_tilt(sim), ref_up[k]))
    low = ref_height[k] > _MIN_FALL_HEIGHT and _pelvis_height(sim) < fall_height * ref_height[k]
    if fall is None and (low or up_cos < np.cos(fall_tilt)):
      fall = k
      if stop_at_fall:
        break
    joints[k], com[k], valid[k] = sim, d.subtree_com[pelvis_body], fall is None
    points, loads = [], []
    for i in range(d.ncon):
      c = d.contact[i]
      if idx.floor not in (c.geom1, c.geom2):
        continue
      mj.mj_contactForce(m, d, i, force)
      if force[0] <= 0:
        continue
      points.append(c.pos[:2].copy())
      loads.append(force[0])
      if force[0] > contact_force * weight:
        other = c.geom2 if c.geom1 == idx.floor else c.geom1
        side = idx.foot_of_body.get(idx.geom_body[other])
        if side is not None:
          contact[k, side] = True
    if loads:
      pts, w = np.array(points), np.array(loads)
      cop[k] = (w[:, None] * pts).sum(0) / w.sum()
      hull = _convex_hull(pts[w > contact_force * weight])
      hull = hull[:_PAD_VERTICES]
      support[k, : len(hull)] = hull
      support[k, len(hull) :] = hull[0] if len(hull) else 0.0
      support_valid[k, : len(hull)] = True
    if k == n - 1:
      break
    for s in range(sub):
      u = s / sub
      d.ctrl[act] = (kp * (target[k] + u * (target[k + 1] - target[k])) + kd * velocity[k]).ravel()
      if assist_k:
        goal = reference[k, 0] + u * (reference[k + 1, 0] - reference[k, 0]) + [0, 0, lift]
        vel = (reference[k + 1, 0] - reference[k, 0]) * fps
        d.xfrc_applied[pelvis_body, :3] = assist_k * (goal - d.qpos[:3]) + assist_c * (
          vel - d.qvel[:3]
        )
      mj.mj_step(m, d)
  return Track(
    joints=joints,
    reference=reference,
    com=com,
    cop=cop,
    contact=contact,
    support_points=support,
    support_valid=support_valid,
    valid=valid,
    fall_frame=fall,
    seconds=time.perf_counter() - t0,
  )
