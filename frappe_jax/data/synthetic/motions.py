"""The synthetic motion library (docs/design.md#motions): joint-angle trajectories, smooth in time.

A motion maps frame times and sampled parameters to local joint rotations in SMPL's canonical
frame (y-up, facing +z, body left = +x) for a body with rest joints ``J``: the root rotation is the
body's world orientation (``Rz(heading) Rx(+90 deg)`` standing, ``Rz(heading)`` lying on the back,
``Rz(heading) Ry(180 deg)`` lying on the front), every other joint is relative to its parent. The
generator (``generate.py``) places the body: the root height puts the lowest vertex on the floor
(or follows ballistic flight) and the horizontal root motion keeps the planted foot (``stance``)
fixed, or follows ``root_xy`` when no foot is planted (lying).

Legs on the floor come from analytic two-link inverse kinematics (``leg_ik``): an ankle target per
frame, relative to the pelvis, gives the hip and knee rotations, and the ankle keeps the foot flat
(its orientation a pure yaw relative to the pelvis). Planted feet with fixed targets therefore stay
fixed on the floor however the pelvis moves; walking places footprints along a circle and swings
each foot between them.

Each motion is a ``build`` function registered with ``@motion(name, category, **ranges)``: its
continuous parameters (at least three) sit next to its code and are sampled per sequence uniformly
in ``[low, high]`` (``Motion.sample``).
"""

import dataclasses
from collections.abc import Callable

import numpy as np

LEFT, RIGHT, FREE = 0, 1, -1
_HIP, _KNEE, _ANKLE = (1, 2), (4, 5), (7, 8)
_SHOULDER, _ELBOW = (16, 17), (18, 19)
_SPINE = (3, 6, 9)


# --------------------------------------------------------------------------- rotations (NumPy)


def _axis_rot(axis, angle):
  """``(T,)`` angles (rad) about a canonical axis 0/1/2 -> ``(T, 3, 3)``."""
  angle = np.asarray(angle, np.float64)
  c, s = np.cos(angle), np.sin(angle)
  i, j = [(1, 2), (2, 0), (0, 1)][axis]
  r = np.zeros(angle.shape + (3, 3))
  r[..., axis, axis] = 1.0
  r[..., i, i], r[..., i, j], r[..., j, i], r[..., j, j] = c, -s, s, c
  return r


def rx(a):
  return _axis_rot(0, a)


def ry(a):
  return _axis_rot(1, a)


def rz(a):
  return _axis_rot(2, a)


def _align(a, b):
  """Minimal rotations taking directions ``a (T, 3)`` onto ``b (T, 3)`` (Rodrigues)."""
  a = a / np.linalg.norm(a, axis=-1, keepdims=True)
  b = b / np.linalg.norm(b, axis=-1, keepdims=True)
  axis = np.cross(a, b)
  s = np.linalg.norm(axis, axis=-1)
  c = np.sum(a * b, -1)
  k = axis / np.maximum(s, 1e-12)[:, None]
  kx = np.zeros(a.shape[:-1] + (3, 3))
  kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
  kx = kx - np.swapaxes(kx, -1, -2)
  return np.eye(3) + s[:, None, None] * kx + (1 - c)[:, None, None] * (kx @ kx)


# --------------------------------------------------------------------------- profiles


def smoothstep(u):
  """Quintic ease ``[0, 1] -> [0, 1]`` with zero velocity and acceleration at both ends."""
  u = np.clip(u, 0.0, 1.0)
  return u * u * u * (10 - 15 * u + 6 * u * u)


def _cosine(u):
  """``(1 - cos(pi u)) / 2`` on ``[0, 1]``, clipped outside."""
  return 0.5 * (1 - np.cos(np.pi * np.clip(u, 0.0, 1.0)))


def _piecewise(t, knots, values, ease=smoothstep):
  """Eased interpolation through ``values`` at times ``knots`` (constant outside)."""
  out = np.full_like(t, values[0], dtype=np.float64)
  for k in range(len(knots) - 1):
    u = (t - knots[k]) / (knots[k + 1] - knots[k])
    seg = (t >= knots[k]) & (t <= knots[k + 1])
    out = np.where(seg, values[k] + (values[k + 1] - values[k]) * ease(u), out)
  return np.where(t > knots[-1], values[-1], out)


# --------------------------------------------------------------------------- inverse kinematics


def leg_ik(J, side, target, foot_yaw=0.0):
  """Hip, knee and ankle rotations that put the ankle at ``target`` with the foot flat.

  Args:
    J: ``(24, 3)`` rest joints (canonical frame, metres).
    side: ``LEFT`` or ``RIGHT``.
    target: ``(T, 3)`` ankle targets in the canonical frame of the unrotated root (same frame as
      ``J``); unreachable targets are pulled to the nearest reachable distance.
    foot_yaw: ``(T,)`` or scalar yaw (rad, about canonical y) of the foot relative to the pelvis.

  Returns:
    ``(R_hip, R_knee, R_ankle)``, each ``(T, 3, 3)`` local rotations.
  """
  hip, knee, ankle = J[_HIP[side]], J[_KNEE[side]], J[_ANKLE[side]]
  thigh, shank = knee - hip, ankle - knee
  l1, l2 = np.linalg.norm(thigh), np.linalg.norm(shank)
  d = np.asarray(target, np.float64) - hip
  r = np.clip(np.linalg.norm(d, axis=-1), 0.35 * (l1 + l2), (l1 + l2) * (1 - 1e-6))
  cos_inner = np.clip((l1 * l1 + l2 * l2 - r * r) / (2 * l1 * l2), -1.0, 1.0)
  flex = np.pi - np.arccos(cos_inner)  # 0 = straight leg
  r_knee = rx(flex)
  leg = thigh + np.einsum("tij,j->ti", r_knee, shank)
  r_hip = _align(leg, d)
  yaw = np.broadcast_to(np.asarray(foot_yaw, np.float64), flex.shape)
  r_ankle = np.swapaxes(r_hip @ r_knee, -1, -2) @ ry(yaw)
  return r_hip, r_knee, r_ankle


# --------------------------------------------------------------------------- motion container


@dataclasses.dataclass(frozen=True)
class Motion:
  """One motion type.

  Attributes:
    name: registry key and folder name.
    category: the paper's category (daily, robot, flexibility, aerobic, traditional).
    params: name -> ``(low, high)`` of each continuous parameter sampled per sequence.
    build: ``(t (T,), params dict, J (24, 3)) -> dict(rot (T, 24, 3, 3), stance (T,) int,
      root_xy (T, 2))``.
    lying: the body lies on the floor (pelvis below 0.2 m, torso carries the load).
    jumping: the motion has flight phases.
    locomotion: the body travels (walking).
  """

  name: str
  category: str
  params: dict
  build: Callable
  lying: bool = False
  jumping: bool = False
  locomotion: bool = False

  def sample(self, rng: np.random.Generator) -> dict:
    """Draw every parameter uniformly from its range."""
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in self.params.items()}


def _pose(t):
  rot = np.broadcast_to(np.eye(3), (len(t), 24, 3, 3)).copy()
  return rot


def _out(rot, stance, root_xy=None):
  t = rot.shape[0]
  stance = np.broadcast_to(np.asarray(stance, np.int8), (t,)).copy()
  root_xy = np.zeros((t, 2)) if root_xy is None else root_xy
  return {"rot": rot, "stance": stance, "root_xy": root_xy}


_STAND_ROOT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Rx(+90 deg)


def _standing_root(heading):
  return rz(heading) @ _STAND_ROOT


def _arms(rot, down=1.35, swing=0.0, raise_=0.0, elbow=0.15):
  """Arms lowered by ``down`` rad from the T-pose, forward ``swing`` (per side, (T,) or (2, T))
  and sideways ``raise_``; elbows flexed by ``elbow``."""
  t = rot.shape[0]
  swing = np.broadcast_to(np.asarray(swing, np.float64), (2, t))
  raise_ = np.broadcast_to(np.asarray(raise_, np.float64), (t,))
  elbow = np.broadcast_to(np.asarray(elbow, np.float64), (t,))
  for side, sign in ((0, 1.0), (1, -1.0)):
    rot[:, _SHOULDER[side]] = rx(-swing[side]) @ rz(-sign * (down - raise_))
    rot[:, _ELBOW[side]] = ry(-sign * elbow)  # forearm forward
  return rot


def _planted_legs(rot, J, pelvis, width, lift=None):
  """Both legs by IK: feet ``width`` apart beyond the hips, the pelvis displaced by ``pelvis
  (T, 3)`` (canonical x left, y up, z forward) from its rest place over the feet; ``lift``
  ``(2, T, 3)`` moves a foot target (a raised foot)."""
  for side, sign in ((LEFT, 1.0), (RIGHT, -1.0)):
    target = J[_ANKLE[side]] + np.array([sign * width / 2, 0, 0]) - pelvis
    if lift is not None:
      target = target + lift[side]
    r_hip, r_knee, r_ankle = leg_ik(J, side, target)
    rot[:, _HIP[side]], rot[:, _KNEE[side]], rot[:, _ANKLE[side]] = r_hip, r_knee, r_ankle
  return rot


def _spine(rot, flex=0.0, yaw=0.0, lean=0.0):
  """Distribute a forward flexion, a twist and a side lean over the three spine joints."""
  t = rot.shape[0]
  f, y, s = (np.broadcast_to(np.asarray(v, np.float64), (t,)) / 3 for v in (flex, yaw, lean))
  for j in _SPINE:
    rot[:, j] = ry(y) @ rx(f) @ rz(-s)
  return rot


def _vec(x=0.0, y=0.0, z=0.0, n=1):
  return np.stack([np.broadcast_to(np.asarray(v, np.float64), (n,)) for v in (x, y, z)], -1)


def _half_gap(J, width):
  """Lateral distance from the body's midline to a foot centre (m)."""
  return abs(J[_ANKLE[LEFT], 0]) + width / 2


_DROP = 0.012  # standing pelvis drop (m) so the knees are never exactly straight


# --------------------------------------------------------------------------- the registry

MOTIONS: dict[str, Motion] = {}


def motion(name: str, category: str, *, lying=False, jumping=False, locomotion=False, **params):
  """Register the decorated ``build`` function as the motion ``name``.

  ``params`` give each continuous parameter's ``(low, high)`` range, next to the code that uses
  them; ``MOTIONS`` keeps the registration order (the generator's order of motion types).
  """

  def register(build):
    if name in MOTIONS:
      raise ValueError(f"motion {name!r} is registered twice")
    MOTIONS[name] = Motion(name, category, params, build, lying, jumping, locomotion)
    return build

  return register


_HEADING = (-np.pi, np.pi)
_LYING_HEADING = (-0.2, 0.2)  # a lying body is 1.7 m long: it fits the mat along its 2 m side
# Arms spread sideways span up to 1.9 m: those bodies face +-x so the span lies along the 2 m side.
_SIDEWAYS_HEADING = (np.pi / 2 - 0.35, np.pi / 2 + 0.35)


@motion(
  "stand",
  "daily",
  period=(3.0, 6.0),
  amplitude=(0.005, 0.02),
  heading=_HEADING,
  stance_width=(0.0, 0.08),
)
def _stand(t, p, J):
  rot = _pose(t)
  w = 2 * np.pi * t / p["period"]
  pelvis = _vec(
    p["amplitude"] * np.sin(w), -_DROP - 0.004 * np.sin(2 * w), 0.004 * np.sin(0.5 * w), n=len(t)
  )
  rot[:, 0] = _standing_root(np.full(len(t), p["heading"]))
  _planted_legs(rot, J, pelvis, p["stance_width"])
  _arms(rot, swing=0.05 * np.sin(0.7 * w))
  return _out(rot, LEFT)


@motion(
  "weight_shift",
  "daily",
  period=(4.0, 7.0),
  amplitude=(0.4, 0.7),
  heading=_HEADING,
  stance_width=(0.08, 0.2),
)
def _weight_shift(t, p, J):
  rot = _pose(t)
  gap = _half_gap(J, p["stance_width"])
  w = 2 * np.pi * t / p["period"]
  pelvis = _vec(
    p["amplitude"] * gap * np.sin(w), -_DROP - 0.01 * (1 - np.cos(2 * w)) / 2, 0.0, n=len(t)
  )
  rot[:, 0] = _standing_root(np.full(len(t), p["heading"]))
  _planted_legs(rot, J, pelvis, p["stance_width"])
  _arms(rot)
  return _out(rot, LEFT)


@motion(
  "walk",
  "daily",
  step_time=(0.5, 0.65),
  speed=(0.35, 0.5),
  radius=(0.3, 0.36),
  heading=_HEADING,
  turn=(-1.0, 1.0),
  lift=(0.04, 0.07),
  locomotion=True,
)
def _walk(t, p, J):
  """Walking on a circle of radius ``radius``: footprints on both sides of the pelvis path, each
  foot swinging between consecutive footprints (quintic ease, lifted by ``lift``)."""
  rot = _pose(t)
  step = p["step_time"]
  radius = p["radius"]
  sgn = 1.0 if p["turn"] >= 0 else -1.0
  speed = p["speed"]
  omega = speed / radius
  gap = _half_gap(J, 0.04)
  legs = J[0, 1] - J[_ANKLE[LEFT], 1]
  stance_time = 1.15 * step
  reach = 0.5 * speed * stance_time + 0.02
  drop = max(0.02, reach * reach / (1.6 * legs))

  def path(time):
    theta = p["heading"] + sgn * omega * time
    pos = radius * np.stack([np.cos(theta), np.sin(theta)], -1)
    yaw = theta + (np.pi if sgn > 0 else 0.0)
    return pos, yaw

  pos, yaw = path(t)
  # Sway towards the stance foot: a CoM swaying as A cos(pi t / step) at height h has its zero
  # moment point at A (1 + h (pi / step)^2 / g), which this puts near the stance foot's centre.
  omega_sway = np.pi / step
  sway = gap / (1 + legs * omega_sway**2 / 9.81) * np.cos(omega_sway * (t - stance_time / 2))
  pos = pos + sway[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
  n_steps = int(np.ceil(t[-1] / step)) + 4 if len(t) else 4
  land = (np.arange(n_steps) - 2) * step  # step i: side i % 2, lands at land[i]
  mid_pos, mid_yaw = path(land + stance_time / 2)
  left_dir = np.stack([np.cos(mid_yaw), np.sin(mid_yaw)], -1)
  side_sign = np.where(np.arange(n_steps) % 2 == 0, 1.0, -1.0)
  prints = mid_pos + (side_sign * gap)[:, None] * left_dir

  stance = np.full(len(t), LEFT, np.int8)
  earliest = np.full(len(t), np.inf)
  swing_time = 2 * step - stance_time
  for side in (LEFT, RIGHT):
    idx = np.arange(side, n_steps, 2)
    # The latest landing of this side at or before t.
    k = np.clip(np.searchsorted(land[idx], t, side="right") - 1, 0, len(idx) - 2)
    i, nxt = idx[k], idx[k + 1]
    u = (t - land[i] - stance_time) / swing_time
    planted = u <= 0
    e = smoothstep(u)
    foot = prints[i] + e[:, None] * (prints[nxt] - prints[i])
    foot_yaw = mid_yaw[i] + e * (mid_yaw[nxt] - mid_yaw[i])
    height = np.where(planted, 0.0, p["lift"] * np.sin(np.pi * np.clip(u, 0, 1)))
    rel = np.concatenate([foot - pos, (J[_ANKLE[side], 1] - J[0, 1] + drop + height)[:, None]], -1)
    c, s = np.cos(-yaw), np.sin(-yaw)
    body = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], -1)
    # World-aligned body coordinates (x left... ) -> canonical: (w_x, w_z, -w_y).
    target = J[0] + np.stack([body[:, 0], body[:, 2], -body[:, 1]], -1)
    r_hip, r_knee, r_ankle = leg_ik(J, side, target, foot_yaw - yaw)
    rot[:, _HIP[side]], rot[:, _KNEE[side]], rot[:, _ANKLE[side]] = r_hip, r_knee, r_ankle
    first = planted & (land[i] < earliest)
    stance = np.where(first, side, stance)
    earliest = np.where(first, land[i], earliest)
  rot[:, 0] = _standing_root(yaw)
  phase = np.pi * t / step
  _arms(rot, swing=np.stack([-0.25 * np.sin(phase), 0.25 * np.sin(phase)]))
  return _out(rot, stance)


@motion(
  "squat",
  "daily",
  period=(2.5, 4.0),
  depth=(0.12, 0.3),
  heading=_HEADING,
  stance_width=(0.05, 0.15),
)
def _squat(t, p, J):
  rot = _pose(t)
  u = 0.5 * (1 - np.cos(2 * np.pi * t / p["period"]))
  depth = p["depth"] * u
  pelvis = _vec(0.0, -_DROP - depth, -0.55 * depth, n=len(t))
  rot[:, 0] = _standing_root(np.full(len(t), p["heading"]))
  _planted_legs(rot, J, pelvis, p["stance_width"])
  _spine(rot, flex=1.6 * depth)
  _arms(rot, swing=np.stack([2.8 * depth] * 2), down=1.35)
  return _out(rot, LEFT)


@motion(
  "march", "robot", period=(1.2, 2.0), lift=(0.08, 0.15), heading=_HEADING, stance_width=(0.02, 0.1)
)
def _march(t, p, J):
  """Mechanical marching in place: shift over one foot, raise the other, hold, lower, switch."""
  rot = _pose(t)
  period = p["period"]
  gap = _half_gap(J, p["stance_width"])
  ph = (t % period) / period
  cycle = (t // period).astype(int)
  lifted = np.where(cycle % 2 == 0, RIGHT, LEFT)
  shift = _piecewise(ph, [0.0, 0.2, 0.8, 1.0], [0.0, 1.0, 1.0, 0.0])
  raise_ = _piecewise(ph, [0.25, 0.4, 0.6, 0.75], [0.0, 1.0, 1.0, 0.0])
  sway = np.where(lifted == RIGHT, 1.0, -1.0) * shift * gap
  pelvis = _vec(sway, -_DROP, 0.0, n=len(t))
  lift = np.zeros((2, len(t), 3))
  for side in (LEFT, RIGHT):
    on = lifted == side
    lift[side, :, 1] = np.where(on, p["lift"] * raise_, 0.0)
    lift[side, :, 2] = np.where(on, 0.6 * p["lift"] * raise_, 0.0)
  rot[:, 0] = _standing_root(np.full(len(t), p["heading"]))
  _planted_legs(rot, J, pelvis, p["stance_width"], lift)
  arm = np.stack([np.where(lifted == RIGHT, 1, -1) * 0.6 * raise_] * 2) * np.array([[1], [-1]])
  _arms(rot, swing=arm, elbow=1.2 * raise_ + 0.1)
  return _out(rot, np.where(lifted == RIGHT, LEFT, RIGHT))


@motion(
  "robot_arms",
  "robot",
  period=(2.0, 4.0),
  amplitude=(0.8, 1.4),
  heading=_SIDEWAYS_HEADING,
  stance_width=(0.0, 0.1),
)
def _robot_arms(t, p, J):
  """Standing still, the arms snapping through fixed poses (eased holds), a little torso twist."""
  rot = _pose(t)
  n = len(t)
  period = p["period"]
  ph = (t % period) / period
  a = p["amplitude"]
  raise_ = _piecewise(ph, [0, 0.15, 0.35, 0.5, 0.65, 0.85, 1.0], [0, a, a, 0, 0.4 * a, 0.4 * a, 0])
  fwd = _piecewise(ph, [0, 0.15, 0.35, 0.5, 0.65, 0.85, 1.0], [0, 0, 0, 0, a, a, 0])
  elbow = _piecewise(ph, [0, 0.15, 0.35, 0.5, 0.65, 0.85, 1.0], [0.1, 1.4, 1.4, 0.1, 0.1, 0.1, 0.1])
  rot[:, 0] = _standing_root(np.full(n, p["heading"]))
  _planted_legs(rot, J, _vec(0.0, -_DROP, 0.0, n=n), p["stance_width"])
  _spine(rot, yaw=0.3 * a * np.sin(2 * np.pi * ph))
  _arms(rot, raise_=raise_, swing=np.stack([fwd, fwd]), elbow=elbow)
  return _out(rot, LEFT)


@motion(
  "forward_bend",
  "flexibility",
  period=(4.0, 7.0),
  amplitude=(0.5, 1.1),
  heading=_HEADING,
  stance_width=(0.0, 0.1),
)
def _forward_bend(t, p, J):
  rot = _pose(t)
  n = len(t)
  u = _cosine(((t % p["period"]) / p["period"]) * 2) - _cosine(
    ((t % p["period"]) / p["period"]) * 2 - 1
  )
  bend = p["amplitude"] * u
  rot[:, 0] = _standing_root(np.full(n, p["heading"]))
  _planted_legs(rot, J, _vec(0.0, -_DROP - 0.02 * u, -0.12 * bend, n=n), p["stance_width"])
  _spine(rot, flex=bend)
  _arms(rot, swing=np.stack([0.8 * bend] * 2))
  return _out(rot, LEFT)


@motion(
  "leg_raise",
  "flexibility",
  period=(2.5, 4.5),
  amplitude=(0.5, 1.3),
  heading=_LYING_HEADING,
  arm_spread=(0.15, 0.35),
  lying=True,
)
def _leg_raise(t, p, J):
  """Lying on the back, alternating straight-leg raises."""
  rot = _pose(t)
  n = len(t)
  w = 2 * np.pi * t / p["period"]
  rot[:, 0] = rz(np.full(n, p["heading"]))
  for side, phase in ((LEFT, 0.0), (RIGHT, np.pi)):
    rot[:, _HIP[side]] = rx(-p["amplitude"] * 0.5 * (1 - np.cos(w + phase)))
  for side, sign in ((0, 1.0), (1, -1.0)):
    rot[:, _SHOULDER[side]] = rz(-sign * (np.pi / 2 - p["arm_spread"]))
  return _out(rot, FREE)


@motion(
  "prone_swim",
  "flexibility",
  period=(2.0, 3.5),
  amplitude=(0.2, 0.45),
  heading=_LYING_HEADING,
  arm_spread=(0.15, 0.35),
  lying=True,
)
def _prone_swim(t, p, J):
  """Lying on the front, lifting opposite arm and leg in turn."""
  rot = _pose(t)
  n = len(t)
  w = 2 * np.pi * t / p["period"]
  rot[:, 0] = rz(np.full(n, p["heading"])) @ ry(np.full(n, np.pi))
  for side, phase in ((LEFT, 0.0), (RIGHT, np.pi)):
    lift = p["amplitude"] * np.maximum(np.sin(w + phase), 0.0) ** 2
    rot[:, _HIP[side]] = rx(lift)
    rot[:, _ANKLE[side]] = rx(np.full(n, 1.4))  # toes pointed along the leg, not into the floor
    other = 1 - side
    sign = 1.0 if other == 0 else -1.0
    rot[:, _SHOULDER[other]] = rx(0.8 * lift) @ rz(-sign * (np.pi / 2 - p["arm_spread"]))
  return _out(rot, FREE)


def _jump_profile(t, p):
  """Pelvis height offset of repeated vertical jumps: crouch, fast extension (take-off comes from
  its deceleration exceeding g), legs straight in the air, absorb on landing, recover."""
  period, depth, push = p["period"], p["depth"], p["push_time"]
  ph = t % period
  knots = [0.2, 0.6, 0.6 + push, 0.6 + push + 0.3, 0.6 + push + 0.8, 0.6 + push + 1.2]
  # The extension (quintic: no jump in acceleration, so no force spike at its start) ends at
  # exactly straight legs with zero velocity: take-off comes from its deceleration passing g.
  values = [-_DROP, -depth, 0.0, 0.0, -0.4 * depth, -_DROP]
  eases = [smoothstep, smoothstep, lambda u: np.clip(u, 0, 1) * 0, smoothstep, smoothstep]
  out = np.full_like(t, -_DROP)
  for k in range(len(knots) - 1):
    u = (ph - knots[k]) / (knots[k + 1] - knots[k])
    seg = (ph >= knots[k]) & (ph <= knots[k + 1])
    out = np.where(seg, values[k] + (values[k + 1] - values[k]) * eases[k](u), out)
  # Horizontal pose terms (trunk lean, hips back, arm swing) scale with this: it rises slowly
  # during the crouch and holds through extension, flight and landing, so the centre of mass takes
  # off and lands with no horizontal acceleration or velocity relative to the feet (no sliding,
  # and a zero moment point inside the feet: the tilt never piles the load onto a few cells).
  lean = _piecewise(ph, [0.0, 0.6, 0.6 + push + 0.5, 0.6 + push + 1.2], [0.0, 0.4, 0.4, 0.0])
  return out, lean, (ph - (0.6 + push)), (t // period).astype(int)


@motion(
  "jump",
  "aerobic",
  period=(2.1, 2.6),
  depth=(0.26, 0.3),
  push_time=(0.22, 0.26),
  heading=_HEADING,
  stance_width=(0.0, 0.1),
  jumping=True,
)
def _jump(t, p, J):
  rot = _pose(t)
  n = len(t)
  y, crouch, _, _ = _jump_profile(t, p)
  rot[:, 0] = _standing_root(np.full(n, p["heading"]))
  _planted_legs(rot, J, _vec(0.0, y, -0.3 * crouch * p["depth"], n=n), p["stance_width"])
  _spine(rot, flex=0.5 * crouch)
  _arms(rot, swing=np.stack([-0.6 * crouch] * 2) + 0.3)
  return _out(rot, LEFT)


@motion(
  "jumping_jack",
  "aerobic",
  period=(2.1, 2.6),
  depth=(0.26, 0.3),
  push_time=(0.22, 0.26),
  heading=_SIDEWAYS_HEADING,
  stance_width=(0.0, 0.05),
  spread=(0.2, 0.35),
  jumping=True,
)
def _jumping_jack(t, p, J):
  """Jumps whose feet spread and close while airborne, arms rising and falling with them."""
  rot = _pose(t)
  n = len(t)
  y, crouch, since_push, cycle = _jump_profile(t, p)
  # The feet spread or close only early in the flight (from 0.04 s to 0.12 s after the legs
  # straighten; take-off is a little before that, landing at least 0.2 s after it). The arms
  # rise or fall on the floor, during the crouch and extension: arms moving in the air would
  # shift the body against its ballistic centre of mass and shorten the flight.
  u = smoothstep((since_push - 0.04) / 0.08)
  spread_now = np.where(cycle % 2 == 0, u, 1 - u)
  width = p["stance_width"] + p["spread"] * spread_now
  ph = t % p["period"]
  arm_u = _piecewise(ph, [0.2, 0.6 + p["push_time"]], [0.0, 1.0])
  arms_up = np.where(cycle % 2 == 0, arm_u, 1 - arm_u)
  # Spread feet need a slightly bent leg to reach the floor: lower the whole height profile by
  # what the stance width costs, so the ankle target is always reachable (an unreachable one
  # would drag a planted foot later). The width only changes in the air, so on the floor the
  # shift is constant and the profile stays smooth.
  leg = np.linalg.norm(J[_ANKLE[LEFT]] - J[_HIP[LEFT]])
  side_reach = np.abs(J[_ANKLE[LEFT], 0] - J[_HIP[LEFT], 0]) + width / 2
  y = y - (leg - np.sqrt(leg**2 - side_reach**2)) - 0.003
  rot[:, 0] = _standing_root(np.full(n, p["heading"]))
  pelvis = _vec(0.0, y, -0.3 * crouch * p["depth"], n=n)
  for side, sign in ((LEFT, 1.0), (RIGHT, -1.0)):
    target = J[_ANKLE[side]] - pelvis + np.stack([sign * width / 2, 0 * width, 0 * width], -1)
    r_hip, r_knee, r_ankle = leg_ik(J, side, target)
    rot[:, _HIP[side]], rot[:, _KNEE[side]], rot[:, _ANKLE[side]] = r_hip, r_knee, r_ankle
  _spine(rot, flex=0.4 * crouch)
  _arms(rot, raise_=2.3 * arms_up, elbow=0.1)
  return _out(rot, LEFT)


@motion(
  "crane",
  "traditional",
  period=(6.0, 9.0),
  lift=(0.2, 0.32),
  heading=_HEADING,
  stance_width=(0.0, 0.08),
)
def _crane(t, p, J):
  """Slow single-leg balance: shift over one foot, raise the other knee, hold, lower, shift back;
  the sides alternate."""
  rot = _pose(t)
  n = len(t)
  period = p["period"]
  gap = _half_gap(J, p["stance_width"])
  ph = (t % period) / period
  cycle = (t // period).astype(int)
  lifted = np.where(cycle % 2 == 0, RIGHT, LEFT)
  shift = _piecewise(ph, [0.0, 0.25, 0.75, 1.0], [0.0, 0.97, 0.97, 0.0])
  raise_ = _piecewise(ph, [0.3, 0.45, 0.55, 0.7], [0.0, 1.0, 1.0, 0.0])
  sign = np.where(lifted == RIGHT, 1.0, -1.0)
  pelvis = _vec(sign * shift * gap, -_DROP - 0.03 * shift, 0.0, n=n)
  lift = np.zeros((2, n, 3))
  for side in (LEFT, RIGHT):
    on = lifted == side
    lift[side, :, 1] = np.where(on, p["lift"] * raise_, 0.0)
    lift[side, :, 2] = np.where(on, 0.5 * p["lift"] * raise_, 0.0)
  rot[:, 0] = _standing_root(np.full(n, p["heading"]))
  _planted_legs(rot, J, pelvis, p["stance_width"], lift)
  _arms(rot, raise_=0.8 * raise_, swing=np.stack([0.5 * raise_] * 2), elbow=0.4)
  return _out(rot, np.where(lifted == RIGHT, LEFT, RIGHT))


@motion(
  "taiji_sway",
  "traditional",
  period=(4.0, 7.0),
  amplitude=(0.3, 0.6),
  depth=(0.04, 0.1),
  heading=_HEADING,
  stance_width=(0.15, 0.3),
)
def _taiji_sway(t, p, J):
  """Wide, bent-knee stance; the weight flows from side to side while the arms circle."""
  rot = _pose(t)
  n = len(t)
  gap = _half_gap(J, p["stance_width"])
  w = 2 * np.pi * t / p["period"]
  pelvis = _vec(p["amplitude"] * gap * np.sin(w), -_DROP - p["depth"], -0.3 * p["depth"], n=n)
  rot[:, 0] = _standing_root(np.full(n, p["heading"]))
  _planted_legs(rot, J, pelvis, p["stance_width"])
  _spine(rot, yaw=0.25 * np.sin(w), flex=0.1)
  _arms(
    rot,
    down=1.1 + 0.3 * np.cos(w),
    swing=np.stack([0.7 + 0.4 * np.sin(w)] * 2),
    elbow=0.5 + 0.3 * np.cos(w),
  )
  return _out(rot, LEFT)
