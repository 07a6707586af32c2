"""A MuJoCo humanoid generated from a body model and betas (MJCF text, deterministic).

Bodies: one rigid body per SMPL joint (24), each carrying the part of the mesh its joint
dominates (largest skin weight); the body frames sit at the rest joints with the axes of the
canonical body frame, so the kinematic chain is exactly the body model's forward kinematics.

Mass and inertia: the 16 de Leva segment masses of ``body.segment_masses`` are split among the
joints of each segment (the head segment is neck + head, the upper trunk spine3 + collars, the
middle trunk spine1 + spine2, a hand wrist + hand, a foot ankle + toes) in proportion to the
volume of each joint's part, and each body's centre of mass and inertia tensor are those of its
part as a uniform solid (signed tetrahedra from the part's centroid to its faces; exact for a
closed part, a close approximation for a patch of a tube). The total mass is the body mass.

Joints: the pelvis is free; every other SMPL joint is three hinges about canonical axes in the
order of ``JOINT_TABLE`` (an intrinsic Euler sequence, so a local rotation ``R = R_a(q1) R_b(q2)
R_c(q3)``), each limited to a human range of motion. The orders put the axis that stays small in
everyday motion in the middle, away from the sequence's singularity at +-90 deg. Ranges are for the
left side and the midline in degrees (canonical frame: x = body left, y = up, z = forward); the
right side mirrors them (x ranges equal, y and z ranges negated).

Actuators: one PD servo per hinge (a MuJoCo ``general`` actuator, torque ``kp (q* - q) + kd (v* -
v)``, with the velocity target ``v*`` fed forward through the control ``kp q* + kd v*``; the
``kd`` term is integrated implicitly). Gains scale with the mass each joint carries:
``kp = m g l / sag`` is the stiffness that holds the carried mass ``m`` (centre of mass at ``l``
from the joint, rest pose) against gravity with a deflection of ``sag`` rad; a leg joint (hip,
knee, ankle, toes) carries the rest of the body in stance, every other joint its subtree. For a
stance leg that is ``1 / sag`` times the toppling stiffness ``m g l`` of the inverted pendulum it
holds up. ``kd = 2 zeta sqrt(kp I)`` with ``I = m l^2`` (critical damping of that pendulum for
``zeta = 1``). No torque limits: falls come from balance, not strength. Each hinge has the
armature (reflected rotor inertia) ``kp / w^2`` with ``w = rate / 4``: without it the stiffest
servos on the lightest bodies (toes, hands) ring at frequencies the explicit stiffness term of
the integrator cannot follow, and the standing body rocks on its feet.

Contact: the feet are flat boxes (heel to toe joint on the ankle body, toe joint to the tip on
the toe body) whose soles lie in one plane at the rest mesh's lowest point; the other bodies are
capsules along the principal axis of their part (boxes for the trunk), colliding with the floor
only (no self-collision).
"""

import dataclasses

import jax.numpy as jnp
import numpy as np

from frappe_jax import body
from frappe_jax.body.mass import JOINT_SEGMENT

from ._mujoco import mujoco_module

NUM_JOINTS = 24
FOOT_BODIES = ((7, 10), (8, 11))  # (ankle, toes) of the left and the right foot
TRUNK = (0, 3, 6, 9)  # boxes, not capsules
_MIRROR = {2: 1, 5: 4, 8: 7, 11: 10, 14: 13, 17: 16, 19: 18, 21: 20, 23: 22}
_LEG_JOINTS = frozenset((1, 2, 4, 5, 7, 8, 10, 11))
# Segment name -> its SMPL joints, among which the segment's mass is split.
_SEGMENT_JOINTS = {
  name: tuple(int(j) for j in np.flatnonzero(JOINT_SEGMENT == s))
  for s, name in enumerate(body.SEGMENT_NAMES)
}

# SMPL joint (left side and midline) -> hinge axes in order and their ranges (degrees), each
# ``(axis, low, high)``; x = body left, y = up, z = forward, positive angles right-handed.
# Sign guide (left side): hip x < 0 flexes the thigh forward, z > 0 abducts; knee x > 0 flexes;
# ankle x > 0 points the toes down; spine / neck x > 0 bends forward; shoulder z < 0 lowers the
# arm from the T-pose, x < 0 swings it forward; elbow y < 0 flexes the forearm forward.
JOINT_TABLE = {
  1: (("x", -130, 40), ("z", -40, 70), ("y", -50, 50)),  # hip
  3: (("x", -30, 60), ("z", -35, 35), ("y", -40, 40)),  # spine1
  4: (("x", -5, 155), ("z", -15, 15), ("y", -40, 40)),  # knee
  6: (("x", -30, 60), ("z", -35, 35), ("y", -40, 40)),  # spine2
  7: (("x", -50, 90), ("z", -40, 40), ("y", -50, 50)),  # ankle
  9: (("x", -30, 60), ("z", -35, 35), ("y", -40, 40)),  # spine3
  10: (("x", -60, 40), ("z", -15, 15), ("y", -15, 15)),  # toes
  12: (("x", -50, 70), ("z", -45, 45), ("y", -70, 70)),  # neck
  13: (("y", -30, 30), ("z", -20, 45), ("x", -30, 30)),  # collar
  15: (("x", -40, 50), ("z", -35, 35), ("y", -60, 60)),  # head
  16: (("x", -170, 90), ("y", -90, 90), ("z", -110, 130)),  # shoulder
  18: (("y", -155, 10), ("z", -20, 20), ("x", -90, 90)),  # elbow
  20: (("z", -80, 80), ("y", -40, 40), ("x", -60, 60)),  # wrist
  22: (("z", -40, 40), ("y", -30, 30), ("x", -30, 30)),  # hand
}
_AXIS = {"x": 0, "y": 1, "z": 2}
GRAVITY = 9.81


def joint_axes(joint: int) -> tuple[tuple[int, float, float], ...]:
  """The three hinges of SMPL joint ``joint`` (1..23): ``(axis index, low, high)``, radians."""
  if joint in _MIRROR:
    out = []
    for axis, lo, hi in JOINT_TABLE[_MIRROR[joint]]:
      if axis != "x":
        lo, hi = -hi, -lo
      out.append((_AXIS[axis], np.radians(lo), np.radians(hi)))
    return tuple(out)
  return tuple((_AXIS[a], np.radians(lo), np.radians(hi)) for a, lo, hi in JOINT_TABLE[joint])


@dataclasses.dataclass(frozen=True)
class Humanoid:
  """A generated humanoid: its MJCF text and what the tracker needs to drive it.

  Attributes:
    xml: the MJCF document (deterministic: the same inputs give the same bytes).
    mass: total mass, kg (the sum of ``body_masses``).
    body_masses: ``(24,)`` kg per SMPL joint's body.
    rest_joints: ``(24, 3)`` rest joints of the shaped body, canonical frame, metres.
    orders: ``(23, 3)`` hinge axis indices of joints 1..23.
    ranges: ``(23, 3, 2)`` hinge ranges, radians.
    kp: ``(23,)`` stiffness of each joint's hinges, N m / rad.
    kd: ``(23,)`` damping, N m s / rad.
    standing_pelvis_height: pelvis height above the soles in the rest pose, metres.
    rate: simulator steps per second.
  """

  xml: str
  mass: float
  body_masses: np.ndarray
  rest_joints: np.ndarray
  orders: np.ndarray
  ranges: np.ndarray
  kp: np.ndarray
  kd: np.ndarray
  standing_pelvis_height: float
  rate: float

  def compile(self):
    """The ``mujoco.MjModel`` of ``xml``."""
    return mujoco_module().MjModel.from_xml_string(self.xml)


def _num(x) -> str:
  """Fixed formatting: 7 significant digits, no negative zero (byte-stable XML)."""
  v = float(np.round(float(x), 9)) + 0.0
  return format(v, ".7g")


def _vec(xs) -> str:
  return " ".join(_num(x) for x in xs)


def _part_faces(model):
  """Per-joint faces: a face belongs to the joint with the largest mean weight of its corners."""
  weights = np.asarray(model.weights, np.float64)
  faces = np.asarray(model.faces)
  return np.argmax(weights[faces].mean(1), axis=-1)


def _solid(vertices, faces):
  """Volume, centroid and second moment about the centroid of the cones from the patch's vertex
  centroid to ``faces`` (a uniform solid, unit density)."""
  apex = vertices[np.unique(faces)].mean(0)
  tri = vertices[faces] - apex  # (F, 3, 3): the fourth corner is the apex, at 0
  vol = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
  total = vol.sum()
  if not total > 0:
    return 0.0, apex, np.zeros((3, 3))
  s = tri.sum(1)  # sum of the 4 corners (the apex is 0)
  centroid = (vol[:, None] * s / 4.0).sum(0) / total
  # Second moment of a tetrahedron: V / 20 (sum_i q_i q_i^T + (sum_i q_i)(sum_i q_i)^T).
  outer = np.einsum("fki,fkj->fij", tri, tri) + np.einsum("fi,fj->fij", s, s)
  second = (vol[:, None, None] * outer).sum(0) / 20.0
  second -= total * np.outer(centroid, centroid)
  return float(total), apex + centroid, second


def _capsule(points):
  """A capsule around ``points (N, 3)``: the principal axis through the centroid, the mean radial
  distance as the radius, the axial extent as its length. Returns ``(from, to, radius)``."""
  c = points.mean(0)
  w, v = np.linalg.eigh(np.cov((points - c).T))
  axis = v[:, np.argmax(w)]
  axis = axis * np.sign(axis[np.argmax(np.abs(axis))])  # a fixed sign: deterministic output
  s = (points - c) @ axis
  radial = np.linalg.norm(points - c - s[:, None] * axis, axis=1)
  radius = float(np.mean(radial))
  half = max((s.max() - s.min()) / 2 - radius, 0.0)
  mid = c + (s.max() + s.min()) / 2 * axis
  return mid - half * axis, mid + half * axis, radius


def check_body_masses(masses, name="masses") -> np.ndarray:
  """``(16,)`` positive finite segment masses in ``body.SEGMENT_NAMES`` order, else ValueError."""
  m = np.asarray(masses, np.float64)
  if m.shape != (len(body.SEGMENT_NAMES),) or not np.all(np.isfinite(m)) or np.any(m <= 0):
    raise ValueError(
      f"{name} must be {len(body.SEGMENT_NAMES)} positive finite segment masses (kg, in "
      f"body.SEGMENT_NAMES order), got shape {m.shape}"
    )
  return m


def build_humanoid(
  model: body.BodyModel,
  betas,
  *,
  mass=None,
  segment_masses=None,
  sag: float = 0.02,
  damping_ratio: float = 1.0,
  friction: float = 1.0,
  rate: float = 600.0,
) -> Humanoid:
  """Generate the MJCF humanoid of ``model`` at ``betas``.

  Args:
    model: the body model (SMPL layout, 24 joints).
    betas: ``(L,)`` shape coefficients.
    mass: body mass in kg; default the rest mesh volume times ``body.BODY_DENSITY``.
    segment_masses: optional ``(16,)`` segment masses (kg) replacing ``body.segment_masses``.
    sag: gravity deflection (rad) that sets each joint's stiffness (see the module docstring).
    damping_ratio: ``zeta`` of the damping rule.
    friction: sliding friction coefficient of every contact.
    rate: simulator steps per second (the timestep is ``1 / rate``).

  Raises:
    ValueError: naming the argument, for bad betas, mass, segment masses or gains, and naming
      ``model`` when one of its segments has no mesh part (no vertex is skinned mostly to its
      joints), so its mass and inertia are undefined.
  """
  betas = np.asarray(betas, np.float32)
  if betas.shape != (model.num_betas,) or not np.all(np.isfinite(betas)):
    raise ValueError(f"betas must be ({model.num_betas},) finite values, got shape {betas.shape}")
  if model.J_template.shape[0] != NUM_JOINTS or tuple(model.parents) != body.SMPL_PARENTS:
    raise ValueError(f"model {model.name!r} must have SMPL's 24-joint tree")
  for name, value in (("sag", sag), ("damping_ratio", damping_ratio), ("friction", friction)):
    if not (np.isfinite(value) and value > 0):
      raise ValueError(f"{name} must be a positive number, got {value!r}")
  if not (np.isfinite(rate) and rate >= 30):
    raise ValueError(f"rate must be at least 30 steps per second, got {rate!r}")
  vertices = np.asarray(body.shaped_vertices(model, jnp.asarray(betas)), np.float64)
  faces = np.asarray(model.faces)
  face_joint = _part_faces(model)
  vertex_joint = np.argmax(np.asarray(model.weights), axis=-1)
  empty = [
    seg
    for seg, joints in _SEGMENT_JOINTS.items()
    if not np.isin(face_joint, joints).any() or not np.isin(vertex_joint, joints).any()
  ]
  if empty:
    raise ValueError(
      f"model {model.name!r} has no mesh part for segments {empty} (no face is skinned mostly "
      f"to their joints), so their segment masses and inertias are undefined"
    )
  if mass is None:
    mass = body.BODY_DENSITY * float(body.mesh_volume(model, jnp.asarray(betas)))
  mass = float(mass)
  if not (np.isfinite(mass) and mass > 0):
    raise ValueError(f"mass must be a positive number of kg, got {mass!r}")
  if segment_masses is None:
    seg_mass = np.asarray(body.segment_masses(model, jnp.asarray(betas), mass), np.float64)
    seg_mass *= mass / seg_mass.sum()  # float32 rounding off: the total is the body mass
  else:
    seg_mass = check_body_masses(segment_masses, "segment_masses")
  joints = np.asarray(body.rest_joints(model, jnp.asarray(betas)), np.float64)

  volume = np.zeros(NUM_JOINTS)
  com = np.zeros((NUM_JOINTS, 3))
  second = np.zeros((NUM_JOINTS, 3, 3))
  for j in range(NUM_JOINTS):
    volume[j], com[j], second[j] = _solid(vertices, faces[face_joint == j])
  masses = np.zeros(NUM_JOINTS)
  for s, seg in enumerate(body.SEGMENT_NAMES):
    ids = list(_SEGMENT_JOINTS[seg])
    share = np.maximum(volume[ids], 1e-9)
    masses[ids] = seg_mass[s] * share / share.sum()
  inertia = np.zeros((NUM_JOINTS, 3, 3))
  for j in range(NUM_JOINTS):
    if volume[j] > 0:
      c = second[j] * masses[j] / volume[j]
    else:  # a degenerate part: a 2 cm ball
      c = np.eye(3) * masses[j] * 0.02**2 / 5
    inertia[j] = np.trace(c) * np.eye(3) - c
  sole = vertices[np.isin(vertex_joint, sum(FOOT_BODIES, ()))][:, 1].min()

  kp, kd = _gains(joints, masses, com, sag, damping_ratio)
  armature = kp / (rate / 4.0) ** 2
  orders = np.array([[a for a, _, _ in joint_axes(j)] for j in range(1, NUM_JOINTS)])
  ranges = np.array([[(lo, hi) for _, lo, hi in joint_axes(j)] for j in range(1, NUM_JOINTS)])
  geoms = {
    j: _geoms(j, vertices[vertex_joint == j], joints, vertices, vertex_joint, sole)
    for j in range(NUM_JOINTS)
  }

  lines = [
    f'<mujoco model="frappe_jax humanoid ({model.name})">',
    '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
    f'  <option timestep="{_num(1.0 / rate)}" integrator="implicitfast" '
    f'gravity="0 0 {_num(-GRAVITY)}"/>',
    "  <default>",
    f'    <geom contype="2" conaffinity="1" condim="3" friction="{_num(friction)} 0.005 0.0001" '
    'rgba="0.8 0.6 0.5 1"/>',
    '    <general gaintype="fixed" biastype="affine" gainprm="1"/>',
    "  </default>",
    "  <worldbody>",
    '    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="2" '
    'rgba="0.5 0.5 0.5 1"/>',
  ]
  children = {j: [k for k in range(NUM_JOINTS) if model.parents[k] == j] for j in range(NUM_JOINTS)}
  names = body.SMPL_JOINT_NAMES

  def emit(j, depth):
    pad = "  " * depth
    parent = model.parents[j]
    pos = joints[j] - (joints[parent] if parent >= 0 else 0.0)
    lines.append(f'{pad}<body name="{names[j]}" pos="{_vec(pos)}">')
    if parent < 0:
      lines.append(f'{pad}  <freejoint name="root"/>')
    else:
      for axis, lo, hi in joint_axes(j):
        unit = np.eye(3)[axis]
        lines.append(
          f'{pad}  <joint name="{names[j]}_{"xyz"[axis]}" type="hinge" axis="{_vec(unit)}" '
          f'range="{_num(lo)} {_num(hi)}" armature="{_num(armature[j - 1])}"/>'
        )
    i = inertia[j]
    full = (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2])
    lines.append(
      f'{pad}  <inertial pos="{_vec(com[j] - joints[j])}" mass="{_num(masses[j])}" '
      f'fullinertia="{_vec(full)}"/>'
    )
    for g, text in enumerate(geoms[j]):
      lines.append(f'{pad}  <geom name="{names[j]}_{g}" {text}/>')
    for k in children[j]:
      emit(k, depth + 1)
    lines.append(f"{pad}</body>")

  emit(0, 2)
  lines += ["  </worldbody>", "  <actuator>"]
  for j in range(1, NUM_JOINTS):
    for axis, _, _ in joint_axes(j):
      name = f"{names[j]}_{'xyz'[axis]}"
      lines.append(
        f'    <general name="{name}" joint="{name}" '
        f'biasprm="0 {_num(-kp[j - 1])} {_num(-kd[j - 1])}"/>'
      )
  lines += ["  </actuator>", "</mujoco>", ""]
  return Humanoid(
    xml="\n".join(lines),
    mass=float(masses.sum()),
    body_masses=masses,
    rest_joints=joints,
    orders=orders,
    ranges=ranges,
    kp=kp,
    kd=kd,
    standing_pelvis_height=float(joints[0, 1] - sole),
    rate=float(rate),
  )


def _subtrees():
  sub = [{j} for j in range(NUM_JOINTS)]
  for j in reversed(range(1, NUM_JOINTS)):
    sub[body.SMPL_PARENTS[j]] |= sub[j]
  return sub


def _gains(joints, masses, com, sag, zeta):
  """``kp, kd (23,)``: the carried-mass rule of the module docstring."""
  sub = _subtrees()
  kp, kd = np.zeros(NUM_JOINTS - 1), np.zeros(NUM_JOINTS - 1)
  for j in range(1, NUM_JOINTS):
    carried = sorted(set(range(NUM_JOINTS)) - sub[j]) if j in _LEG_JOINTS else sorted(sub[j])
    m = masses[carried].sum()
    c = (masses[carried, None] * com[carried]).sum(0) / m
    lever = max(float(np.linalg.norm(c - joints[j])), 0.02)
    kp[j - 1] = m * GRAVITY * lever / sag
    kd[j - 1] = 2 * zeta * np.sqrt(kp[j - 1] * m * lever**2)
  return kp, kd


def _geoms(j, points, joints, vertices, vertex_joint, sole):
  """The collision geoms of joint ``j``'s body (attribute text, body-frame coordinates)."""
  origin = joints[j]
  for ankle, toe in FOOT_BODIES:
    if j not in (ankle, toe):
      continue
    foot = vertices[np.isin(vertex_joint, (ankle, toe))]
    own = vertices[vertex_joint == j]
    split = joints[toe, 2]
    if j == ankle:
      z0, z1 = own[:, 2].min(), split
      top = joints[ankle, 1]
    else:
      z0, z1 = split, own[:, 2].max()
      top = min(own[:, 1].max(), sole + 0.5 * (joints[ankle, 1] - sole))
    x0, x1 = foot[:, 0].min(), foot[:, 0].max()
    lo, hi = np.array([x0, sole, z0]), np.array([x1, top, z1])
    return [f'type="box" pos="{_vec((lo + hi) / 2 - origin)}" size="{_vec((hi - lo) / 2)}"']
  if j in TRUNK:
    lo, hi = points.min(0), points.max(0)
    return [f'type="box" pos="{_vec((lo + hi) / 2 - origin)}" size="{_vec((hi - lo) / 2)}"']
  a, b, r = _capsule(points)
  if np.linalg.norm(b - a) < 1e-3:
    return [f'type="sphere" pos="{_vec((a + b) / 2 - origin)}" size="{_num(r)}"']
  return [f'type="capsule" fromto="{_vec(a - origin)} {_vec(b - origin)}" size="{_num(r)}"']
