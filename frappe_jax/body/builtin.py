"""The built-in body model (docs/body.md#the-built-in-model): SMPL's layout and skeleton, generated
in code.

What it is: a deterministic, closed-surface human stand-in with SMPL's 24-joint tree, joint names,
array shapes and conventions (canonical frame y-up, facing +z, body left = +x, zero pose = T-pose),
so every code path of the project runs without the licensed SMPL file. Its proportions come from
anthropometric length fractions of stature (after Drillis & Contini's segment table, with the arm
shortened so the arm span is about 1.04 x stature); no number is derived from SMPL.

What it is not: SMPL. Its mesh is 14 closed, watertight parts (one per body segment: torso,
head with neck, and per side upper arm, forearm, hand, thigh, shank, foot) that overlap at the
joints instead of one skin; it has no pose blend shapes (``posedirs`` is zero) and only 8 shape
directions (betas 8 and 9 are zero). Numbers obtained with it are not comparable with SMPL's.

Construction:
* each part is a tube of superelliptic rings around a straight axis between two joints, closed by
  elliptic caps with a pole vertex; the feet are box-like with a flat sole;
* every joint is the centroid of one or two rings centred on it (the collars: a fixed convex
  combination of the neck and shoulder rings), so ``J_regressor`` (uniform weights over those rings)
  reproduces the anthropometric joints exactly for every beta;
* shape directions are displacement fields that move each ring as a whole and scale it about its
  centre, which keeps the ring centroids (the joints) linear in beta:
  beta0 stature (+-1 = +-7 cm), beta1 girth (+-1 ~ +-15 % volume, stature fixed), beta2 leg length
  (legs +2.5 %, torso absorbs it), beta3 torso length (+3 %, legs and neck absorb it), beta4 arm length
  (+3 %), beta5 shoulder width (+3 %), beta6 hip width (+5 %), beta7 thigh-to-shank proportion (thigh
  +3 %); betas 2-7 keep the stature within a fraction of a millimetre;
* skin weights blend each part's own joint with its parent's and child's over a short zone around
  each joint (piecewise linear in the axial coordinate, so smooth; at most 4 influences).
"""

import dataclasses
import functools

import numpy as np

from .model import BodyModel, make_body_model

STATURE = 1.70  # metres at beta = 0
NAME = "builtin-v1"
NUM_BETAS = 10

# Heights above the floor, lateral offsets (+x = body left) and depths (+z = front), as fractions
# of stature, of SMPL's 24 joints in the T-pose.
_H_PELVIS = 0.545
_H_HIP, _X_HIP = 0.500, 0.052
_H_KNEE, _H_ANKLE = 0.285, 0.039
_H_SPINE = (0.610, 0.680, 0.745)  # spine1, spine2, spine3
_H_NECK, _H_HEAD, _Z_HEAD = 0.850, 0.905, 0.008
_H_SHOULDER, _X_SHOULDER = 0.818, 0.100
_L_UPPER_ARM, _L_FOREARM, _L_HAND, _KNUCKLE = (
  0.172,
  0.150,
  0.100,
  0.45,
)  # knuckles: fraction of hand
_X_FOOT, _Z_HEEL, _Z_TOE, _Z_BALL, _H_BALL = 0.056, -0.035, 0.117, 0.085, 0.014
_COLLAR_NECK_SHARE = 0.6  # collar = 0.6 neck + 0.4 shoulder


def anthropometric_joints() -> np.ndarray:
  """``(24, 3)`` rest joints at beta = 0 in the canonical frame (metres, pelvis at the origin)."""
  H = STATURE

  def p(x, h, z=0.0):
    return np.array([x, h - _H_PELVIS, z]) * H

  x_elbow = _X_SHOULDER + _L_UPPER_ARM
  x_wrist = x_elbow + _L_FOREARM
  x_hand = x_wrist + _KNUCKLE * _L_HAND
  left = {
    "hip": p(_X_HIP, _H_HIP),
    "knee": p(_X_HIP, _H_KNEE),
    "ankle": p(_X_HIP, _H_ANKLE),
    "foot": p(_X_FOOT, _H_BALL, _Z_BALL),
    "shoulder": p(_X_SHOULDER, _H_SHOULDER),
    "elbow": p(x_elbow, _H_SHOULDER),
    "wrist": p(x_wrist, _H_SHOULDER),
    "hand": p(x_hand, _H_SHOULDER),
  }
  right = {k: v * np.array([-1.0, 1.0, 1.0]) for k, v in left.items()}
  neck = p(0, _H_NECK)
  collar = {
    s: _COLLAR_NECK_SHARE * neck + (1 - _COLLAR_NECK_SHARE) * d["shoulder"]
    for s, d in (("l", left), ("r", right))
  }
  j = [
    p(0, _H_PELVIS),
    left["hip"],
    right["hip"],
    p(0, _H_SPINE[0]),
    left["knee"],
    right["knee"],
    p(0, _H_SPINE[1]),
    left["ankle"],
    right["ankle"],
    p(0, _H_SPINE[2]),
    left["foot"],
    right["foot"],
    neck,
    collar["l"],
    collar["r"],
    p(0, _H_HEAD, _Z_HEAD),
    left["shoulder"],
    right["shoulder"],
    left["elbow"],
    right["elbow"],
    left["wrist"],
    right["wrist"],
    left["hand"],
    right["hand"],
  ]
  return np.stack(j)


# --------------------------------------------------------------------------- geometry


@dataclasses.dataclass(frozen=True)
class _Part:
  """A closed tube around the axis ``origin + u * length * axis``.

  ``keys`` are profile stations ``(u, a, b, c1, c2)``: half-extents ``a`` along ``e1`` and ``b``
  along ``e2`` and the ring centre offset ``(c1, c2)``, all in stature fractions; between keys the
  profile is linear. ``caps`` are the axial lengths (stature fractions) of the end caps.
  """

  name: str
  joint: int  # the joint whose rotation moves this part
  parent: int  # blended in around the part's start
  child: int  # blended in around the part's end (-1: none)
  origin: tuple
  axis: tuple
  e1: tuple
  e2: tuple
  length: float
  keys: tuple
  caps: tuple
  ring: int
  between: int  # rings inserted between consecutive keys
  exponent: float = 2.0
  blend: float = 0.06  # half-width of the skinning blend zones, stature fractions
  blend_at: tuple = (0.0, 1.0)  # axial positions of the parent and child blends (None: no blend)
  joint_keys: tuple = ()  # key indices whose rings define joints: ((key, joint, weight), ...)
  cap_rings: int = 3
  side: int = 0  # +1 left, -1 right, 0 centre


def _left_parts() -> list[_Part]:
  x_elbow = _X_SHOULDER + _L_UPPER_ARM
  x_wrist = x_elbow + _L_FOREARM
  X, Y, Z, mY = (1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0), (0, -1.0, 0)
  torso_keys = (
    (_H_HIP, 0.098, 0.062, 0, 0),
    (_H_PELVIS, 0.092, 0.060, 0, 0),
    (_H_SPINE[0], 0.078, 0.054, 0, 0),
    (_H_SPINE[1], 0.085, 0.058, 0, 0),
    (_H_SPINE[2], 0.092, 0.062, 0, 0),
    (0.800, 0.098, 0.056, 0, 0),
  )
  head_keys = (
    (0.800, 0.034, 0.034, 0, 0),
    (_H_NECK, 0.034, 0.036, 0, 0),
    (0.875, 0.040, 0.048, 0, 0.004),
    (_H_HEAD, 0.046, 0.056, 0, _Z_HEAD),
    (0.940, 0.048, 0.058, 0, _Z_HEAD),
    (0.970, 0.041, 0.050, 0, 0.006),
  )
  h_top = 0.970
  foot_len = _Z_TOE - _Z_HEEL
  fu = lambda z: (z - _Z_HEEL) / foot_len  # noqa: E731
  foot_keys = (
    (fu(-0.030), 0.022, 0.020, 0.022, 0),
    (fu(0.0), 0.036, 0.024, 0.036, 0),
    (fu(0.040), 0.026, 0.028, 0.026, 0),
    (fu(_Z_BALL), _H_BALL, 0.030, _H_BALL, 0),
    (fu(0.105), 0.009, 0.027, 0.009, 0),
  )
  torso_len = 0.800 - _H_HIP
  head_len = h_top - 0.800
  return [
    _Part(
      "torso",
      0,
      0,
      -1,
      (0, _H_HIP, 0),
      Y,
      X,
      Z,
      torso_len,
      tuple(((k[0] - _H_HIP) / torso_len,) + k[1:] for k in torso_keys),
      (0.045, 0.045),
      36,
      4,
      exponent=2.4,
      cap_rings=6,
      joint_keys=((1, 0, 1.0), (2, 3, 1.0), (3, 6, 1.0), (4, 9, 1.0)),
    ),
    _Part(
      "head",
      12,
      9,
      15,
      (0, 0.800, 0),
      Y,
      X,
      Z,
      head_len,
      tuple(((k[0] - 0.800) / head_len,) + k[1:] for k in head_keys),
      (0.02, 0.030),
      32,
      3,
      blend=0.03,
      joint_keys=((1, 12, 1.0), (3, 15, 1.0)),
      blend_at=((_H_NECK - 0.800) / head_len, (_H_HEAD - 0.800) / head_len),
    ),
    _Part(
      "upper_arm",
      16,
      13,
      18,
      (_X_SHOULDER, _H_SHOULDER, 0),
      X,
      Y,
      Z,
      _L_UPPER_ARM,
      ((0.0, 0.027, 0.029, 0, 0), (0.5, 0.024, 0.025, 0, 0), (1.0, 0.019, 0.021, 0, 0)),
      (0.027, 0.019),
      20,
      3,
      joint_keys=((0, 16, 1.0), (2, 18, 0.5)),
      side=1,
    ),
    _Part(
      "forearm",
      18,
      16,
      20,
      (x_elbow, _H_SHOULDER, 0),
      X,
      Y,
      Z,
      _L_FOREARM,
      ((0.0, 0.019, 0.021, 0, 0), (0.35, 0.019, 0.022, 0, 0), (1.0, 0.011, 0.016, 0, 0)),
      (0.019, 0.011),
      20,
      3,
      joint_keys=((0, 18, 0.5), (2, 20, 0.5)),
      side=1,
    ),
    _Part(
      "hand",
      20,
      18,
      22,
      (x_wrist, _H_SHOULDER, 0),
      X,
      Y,
      Z,
      _L_HAND,
      ((0.0, 0.011, 0.016, 0, 0), (_KNUCKLE, 0.009, 0.025, 0, 0), (0.8, 0.007, 0.022, 0, 0)),
      (0.0, 0.02),
      20,
      2,
      blend=0.035,
      joint_keys=((0, 20, 0.5), (1, 22, 1.0)),
      side=1,
      blend_at=(0.0, _KNUCKLE),
    ),
    _Part(
      "thigh",
      1,
      0,
      4,
      (_X_HIP, _H_HIP, 0),
      mY,
      X,
      Z,
      _H_HIP - _H_KNEE,
      ((0.0, 0.051, 0.052, 0, 0), (0.45, 0.045, 0.046, 0, 0), (1.0, 0.034, 0.035, 0, 0)),
      (0.045, 0.030),
      24,
      4,
      joint_keys=((0, 1, 1.0), (2, 4, 0.5)),
      side=1,
    ),
    _Part(
      "shank",
      4,
      1,
      7,
      (_X_HIP, _H_KNEE, 0),
      mY,
      X,
      Z,
      _H_KNEE - _H_ANKLE,
      (
        (0.0, 0.034, 0.035, 0, 0),
        (0.3, 0.034, 0.036, 0, 0),
        (0.7, 0.026, 0.027, 0, 0),
        (1.0, 0.021, 0.022, 0, 0),
      ),
      (0.030, 0.018),
      24,
      4,
      joint_keys=((0, 4, 0.5), (3, 7, 1.0)),
      side=1,
    ),
    _Part(
      "foot",
      7,
      4,
      10,
      (_X_FOOT, 0, _Z_HEEL),
      Z,
      Y,
      X,
      foot_len,
      foot_keys,
      (0.004, 0.010),
      28,
      2,
      exponent=6.0,
      blend=0.03,
      joint_keys=((3, 10, 1.0),),
      side=1,
      blend_at=(None, fu(_Z_BALL)),
    ),
  ]


def _mirror(part: _Part) -> _Part:
  flip = lambda v: (-v[0], v[1], v[2])  # noqa: E731
  swap = {1: 2, 4: 5, 7: 8, 10: 11, 13: 14, 16: 17, 18: 19, 20: 21, 22: 23}
  jm = lambda j: swap.get(j, j)  # noqa: E731
  return dataclasses.replace(
    part,
    origin=flip(part.origin),
    axis=flip(part.axis),
    e1=flip(part.e1),
    e2=flip(part.e2),
    joint=jm(part.joint),
    parent=jm(part.parent),
    child=jm(part.child),
    side=-part.side,
    joint_keys=tuple((k, jm(j), w) for k, j, w in part.joint_keys),
  )


def _parts() -> list[_Part]:
  left = _left_parts()
  sided = [p for p in left if p.side]
  return [p for p in left if not p.side] + sided + [_mirror(p) for p in sided]


@dataclasses.dataclass
class _Mesh:
  vertices: np.ndarray  # (V, 3) metres
  faces: np.ndarray  # (F, 3)
  part: np.ndarray  # (V,) part index
  u: np.ndarray  # (V,) axial coordinate (unclamped; caps extend past [0, 1])
  centre: np.ndarray  # (V, 3) centre of the vertex's ring
  rings: dict  # (part index, key index) -> vertex ids of that key ring


def _superellipse(n: int, exponent: float):
  phi = 2 * np.pi * np.arange(n) / n
  g = lambda t: np.sign(t) * np.abs(t) ** (2.0 / exponent)  # noqa: E731
  return g(np.cos(phi)), g(np.sin(phi))


def _profile(part: _Part):
  """Rings ``(u, a, b, c1, c2, key index or -1)`` from the start pole to the end pole."""
  keys = np.array(part.keys, dtype=float)
  rows = []
  m = part.cap_rings
  cap0, cap1 = part.caps[0] / part.length, part.caps[1] / part.length
  first, last = keys[0], keys[-1]
  for k in range(m, 0, -1):
    t = k * np.pi / 2 / (m + 1)
    rows.append(
      (
        first[0] - cap0 * np.sin(t),
        first[1] * np.cos(t),
        first[2] * np.cos(t),
        first[3],
        first[4],
        -1,
      )
    )
  for i in range(len(keys)):
    rows.append(tuple(keys[i]) + (i,))
    if i + 1 < len(keys):
      for s in range(1, part.between + 1):
        f = s / (part.between + 1)
        rows.append(tuple((1 - f) * keys[i] + f * keys[i + 1]) + (-1,))
  for k in range(1, m + 1):
    t = k * np.pi / 2 / (m + 1)
    rows.append(
      (last[0] + cap1 * np.sin(t), last[1] * np.cos(t), last[2] * np.cos(t), last[3], last[4], -1)
    )
  start_pole = (first[0] - cap0, first[3], first[4])
  end_pole = (last[0] + cap1, last[3], last[4])
  return rows, start_pole, end_pole


def _build_mesh(parts: list[_Part]) -> _Mesh:
  H = STATURE
  verts, faces, part_ids, us, centres, rings = [], [], [], [], [], {}
  count = 0
  for pi, part in enumerate(parts):
    origin = (np.array(part.origin) - np.array([0, _H_PELVIS, 0])) * H
    axis, e1, e2 = (np.array(v, dtype=float) for v in (part.axis, part.e1, part.e2))
    cx, sx = _superellipse(part.ring, part.exponent)
    rows, p0, p1 = _profile(part)

    def centre_of(u, c1, c2):
      return origin + (u * part.length * axis + c1 * e1 + c2 * e2) * H  # noqa: B023

    pv, pu, pc = [], [], []
    for u, c1, c2 in (p0,):
      pv.append(centre_of(u, c1, c2)[None])
      pu.append([u])
      pc.append(centre_of(u, c1, c2)[None])
    for u, a, b, c1, c2, key in rows:
      c = centre_of(u, c1, c2)
      ring = c + (a * cx[:, None] * e1 + b * sx[:, None] * e2) * H
      if key >= 0:
        rings[(pi, int(key))] = count + sum(len(x) for x in pv) + np.arange(part.ring)
      pv.append(ring)
      pu.append(np.full(part.ring, u))
      pc.append(np.repeat(c[None], part.ring, 0))
    u, c1, c2 = p1
    pv.append(centre_of(u, c1, c2)[None])
    pu.append([u])
    pc.append(centre_of(u, c1, c2)[None])
    v = np.concatenate(pv)
    n_rings, n = len(rows), part.ring
    f = []
    ring_start = lambda r, n=n: 1 + r * n  # noqa: E731
    for i in range(n):  # start fan
      f.append((0, ring_start(0) + (i + 1) % n, ring_start(0) + i))
    for r in range(n_rings - 1):
      a0, a1 = ring_start(r), ring_start(r + 1)
      for i in range(n):
        j = (i + 1) % n
        f.append((a0 + i, a0 + j, a1 + j))
        f.append((a0 + i, a1 + j, a1 + i))
    last = len(v) - 1
    for i in range(n):  # end fan
      f.append((last, ring_start(n_rings - 1) + i, ring_start(n_rings - 1) + (i + 1) % n))
    f = np.array(f)
    if _signed_volume(v, f) < 0:
      f = f[:, ::-1]
    verts.append(v)
    faces.append(f + count)
    part_ids.append(np.full(len(v), pi))
    us.append(np.concatenate(pu))
    centres.append(np.concatenate(pc))
    count += len(v)
  return _Mesh(
    np.concatenate(verts),
    np.concatenate(faces),
    np.concatenate(part_ids),
    np.concatenate(us),
    np.concatenate(centres),
    rings,
  )


def _signed_volume(v, f):
  a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
  return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


# --------------------------------------------------------------------------- regressor, weights


def _regressor(parts, mesh) -> np.ndarray:
  reg = np.zeros((24, len(mesh.vertices)))
  for pi, part in enumerate(parts):
    for key, joint, weight in part.joint_keys:
      ids = mesh.rings[(pi, key)]
      reg[joint, ids] += weight / len(ids)
  neck_row = reg[12].copy()
  for collar, shoulder in ((13, 16), (14, 17)):
    reg[collar] = _COLLAR_NECK_SHARE * neck_row + (1 - _COLLAR_NECK_SHARE) * reg[shoulder]
  return reg


def _ramp(t, lo, hi):
  return np.clip((t - lo) / (hi - lo), 0.0, 1.0)


def _skin_weights(parts, mesh) -> np.ndarray:
  """Piecewise-linear blends along each part's axis; the torso by height and side."""
  H = STATURE
  w = np.zeros((len(mesh.vertices), 24))
  for pi, part in enumerate(parts):
    sel = mesh.part == pi
    u = mesh.u[sel]
    if part.name == "torso":
      h = mesh.centre[sel, 1] / H + _H_PELVIS
      x = mesh.vertices[sel, 0] / H
      spine = np.array([_H_PELVIS, *_H_SPINE])
      hats = np.stack([np.interp(h, spine, np.eye(4)[i]) for i in range(4)], -1)
      # The shoulder region follows the collar of its side; the hip region its hip.
      collar = _ramp(np.abs(x), 0.01, 0.10) * _ramp(h, 0.72, 0.80)
      hip = 0.5 * _ramp(-h, -0.53, -_H_HIP + 0.02) * _ramp(np.abs(x), 0.0, 0.08)
      ww = np.zeros((sel.sum(), 24))
      ww[:, [0, 3, 6, 9]] = hats * (1 - collar - hip)[:, None]
      left = x >= 0
      ww[left, 13] += collar[left]
      ww[~left, 14] += collar[~left]
      ww[left, 1] += hip[left]
      ww[~left, 2] += hip[~left]
    else:
      # The foot's own joint is the ankle but its axis runs heel to toe: it only blends into the
      # toes (the foot joint) around the ball.
      zone = part.blend / part.length
      start, end = part.blend_at
      t0 = 0 * u if start is None else np.clip(0.5 - (u - start) / (2 * zone), 0.0, 1.0)
      t1 = 0 * u if part.child < 0 else np.clip(0.5 + (u - end) / (2 * zone), 0.0, 1.0)
      ww = np.zeros((sel.sum(), 24))
      ww[:, part.parent] += t0
      ww[:, part.joint] += 1 - t0 - t1
      if part.child >= 0:
        ww[:, part.child] += t1
    w[sel] = ww
  return w


# --------------------------------------------------------------------------- shape directions


def _shape_directions(parts, mesh) -> np.ndarray:
  """``(V, 3, 10)`` displacement per unit beta (metres)."""
  H = STATURE
  v, c = mesh.vertices, mesh.centre
  radial = v - c
  dirs = np.zeros(v.shape + (NUM_BETAS,))
  names = np.array([p.name for p in parts])[mesh.part]
  side = np.array([p.side for p in parts], dtype=float)[mesh.part]
  h = c[:, 1] / H + _H_PELVIS  # ring-centre height above the floor, stature fractions
  x_out = np.abs(c[:, 0]) / H  # ring-centre lateral distance
  torso, head = names == "torso", names == "head"
  legs = np.isin(names, ("thigh", "shank", "foot"))
  arms = np.isin(names, ("upper_arm", "forearm", "hand"))
  up, lateral = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])

  # beta0 stature: uniform scaling about the pelvis, 7 cm per unit.
  dirs[..., 0] = v * (0.07 / STATURE)

  # beta1 girth: rings scale about their centres (the feet only sideways, so soles stay put).
  k = 0.072
  g = radial * k
  g[names == "foot"] *= lateral
  dirs[..., 1] = g

  def vertical(field):
    return field[:, None] * up * H

  # beta2 leg length: hips rise by 2.5 % of the leg, knees proportionally, feet stay; the torso
  # compresses so that everything from the shoulders up stays.
  leg = _H_HIP - _H_ANKLE
  d = 0.025 * leg
  leg_field = d * _ramp(h, _H_ANKLE, _H_HIP)
  torso_field = d * (1 - _ramp(h, _H_HIP, _H_SHOULDER))
  dirs[..., 2] = vertical(np.where(legs, leg_field, 0) + np.where(torso, torso_field, 0))

  # beta3 torso length: pelvis-to-neck +3 %; half comes out of the legs, half out of the neck.
  d = 0.03 * (_H_NECK - _H_PELVIS)
  leg_field = -d / 2 * _ramp(h, _H_ANKLE, _H_HIP)
  torso_field = -d / 2 + d * _ramp(h, _H_PELVIS, _H_SHOULDER)
  head_field = d / 2 * (1 - _ramp(h, _H_NECK, _H_HEAD))
  dirs[..., 3] = vertical(
    np.where(legs, leg_field, 0)
    + np.where(torso, torso_field, 0)
    + np.where(head, head_field, 0)
    + np.where(arms, d / 2, 0)
  )

  # beta4 arm length: upper arm and forearm +3 %, the hand follows.
  x_elbow = _X_SHOULDER + _L_UPPER_ARM
  x_wrist = x_elbow + _L_FOREARM
  arm_field = np.interp(
    x_out,
    [_X_SHOULDER, x_elbow, x_wrist],
    [0, 0.03 * _L_UPPER_ARM, 0.03 * (_L_UPPER_ARM + _L_FOREARM)],
  )
  dirs[..., 4] = np.where(arms, arm_field * side, 0)[:, None] * lateral * H

  # beta5 shoulder width (+3 %): arms shift out, the upper torso widens towards the shoulders.
  d = 0.03 * _X_SHOULDER
  widen = d * _ramp(h, 0.70, 0.80) / np.interp(h, [_H_SPINE[1], 0.800], [0.085, 0.098])
  dirs[..., 5] = (
    np.where(arms, d * side, 0)[:, None] * lateral * H
    + np.where(torso, widen, 0)[:, None] * radial * lateral
  )

  # beta6 hip width (+5 %): legs shift out, the lower torso widens.
  d = 0.05 * _X_HIP
  widen = d * (1 - _ramp(h, _H_HIP, 0.60)) / 0.098
  dirs[..., 6] = (
    np.where(legs, d * side, 0)[:, None] * lateral * H
    + np.where(torso, widen, 0)[:, None] * radial * lateral
  )

  # beta7 thigh-to-shank proportion: the knee drops by 3 % of the thigh, hip and ankle stay.
  d = 0.03 * (_H_HIP - _H_KNEE)
  knee_field = -d * np.interp(h, [_H_ANKLE, _H_KNEE, _H_HIP], [0, 1, 0])
  dirs[..., 7] = vertical(np.where(np.isin(names, ("thigh", "shank")), knee_field, 0))
  return dirs


# --------------------------------------------------------------------------- landmarks


def _landmarks(mesh, parts) -> tuple[tuple, tuple]:
  """Nearest vertices (on the right part) to smplx's 21 landmark positions, and the 4 foot ids."""
  H = STATURE
  names = [p.name for p in parts]
  side_of = [p.side for p in parts]

  def nearest(part_name, side, target_frac):
    pi = next(i for i, (n, s) in enumerate(zip(names, side_of)) if n == part_name and s == side)
    ids = np.flatnonzero(mesh.part == pi)
    t = (np.array(target_frac) - np.array([0, _H_PELVIS, 0])) * H
    return int(ids[np.argmin(np.linalg.norm(mesh.vertices[ids] - t, axis=1))])

  x_tip = _X_SHOULDER + _L_UPPER_ARM + _L_FOREARM + _L_HAND
  face = (
    (0, 0.915, 0.09),
    (-0.018, 0.935, 0.08),
    (0.018, 0.935, 0.08),  # nose, right/left eye
    (-0.06, 0.925, _Z_HEAD),
    (0.06, 0.925, _Z_HEAD),
  )  # right/left ear
  out = [nearest("head", 0, target) for target in face]
  for s in (1, -1):  # left foot, then right foot
    x = s * _X_FOOT
    out.append(nearest("foot", s, (x - s * 0.015, 0, _Z_TOE)))  # big toe: medial front
    out.append(nearest("foot", s, (x + s * 0.02, 0, _Z_TOE - 0.015)))  # small toe: lateral front
    out.append(nearest("foot", s, (x, 0, _Z_HEEL)))  # heel
  for s in (1, -1):  # left hand, then right hand; palms down, thumbs forward (+z)
    out.append(nearest("hand", s, (s * (x_tip - 0.05), _H_SHOULDER, 0.03)))  # thumb
    for z in (0.015, 0.005, -0.005, -0.015):  # index, middle, ring, pinky
      out.append(nearest("hand", s, (s * (x_tip - 0.005), _H_SHOULDER, z)))
  landmark_ids = tuple(out)
  foot_ids = (landmark_ids[5], landmark_ids[7], landmark_ids[8], landmark_ids[10])
  return landmark_ids, foot_ids


# --------------------------------------------------------------------------- assembly


@functools.cache
def _build():
  parts = _parts()
  mesh = _build_mesh(parts)
  landmark_ids, foot_ids = _landmarks(mesh, parts)
  return (
    parts,
    mesh,
    _regressor(parts, mesh),
    _skin_weights(parts, mesh),
    _shape_directions(parts, mesh),
    landmark_ids,
    foot_ids,
  )


def builtin_body_model() -> BodyModel:
  """The built-in body model (see the module docstring): deterministic, about 5,000 vertices."""
  parts, mesh, reg, weights, dirs, landmark_ids, foot_ids = _build()
  v = mesh.vertices.shape[0]
  return make_body_model(
    mesh.vertices,
    dirs,
    np.zeros((v, 3, 207)),
    reg,
    weights,
    mesh.faces,
    name=NAME,
    landmark_ids=landmark_ids,
    foot_ids=foot_ids,
  )


def part_of_vertex() -> tuple[np.ndarray, tuple[str, ...]]:
  """``(V,)`` part index of each built-in vertex and the part names (left, then right, sides)."""
  parts, mesh, *_ = _build()
  names = tuple(
    p.name if not p.side else f"{'left' if p.side > 0 else 'right'}_{p.name}" for p in parts
  )
  return mesh.part.copy(), names
