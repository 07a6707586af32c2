"""The SMPL body model as a pytree, with smplx's forward semantics and a joints-only fast path.

Shapes: ``V`` vertices, ``L`` shape coefficients (betas), 24 joints. Units are metres. Everything
is in SMPL's canonical body frame (y-up, facing +z, body left = +x) until ``global_orient`` (the
root rotation, joint 0 of ``pose``) and ``transl`` place it in the world (z-up for MotionPRO).

The model arrays travel as a pytree argument of jitted functions (``flax.struct.dataclass``), so a
17 MB ``posedirs`` is never baked into a compiled program as a constant; the kinematic tree and the
landmark vertex ids are static fields.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import rotations

NUM_JOINTS = 24
NUM_POSE_FEATURES = 9 * (NUM_JOINTS - 1)
_SKIN_CHUNK = 64  # frames per skinning step of forward()

SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
SMPL_JOINT_NAMES = (
  "pelvis",
  "left_hip",
  "right_hip",
  "spine1",
  "left_knee",
  "right_knee",
  "spine2",
  "left_ankle",
  "right_ankle",
  "spine3",
  "left_foot",
  "right_foot",
  "neck",
  "left_collar",
  "right_collar",
  "head",
  "left_shoulder",
  "right_shoulder",
  "left_elbow",
  "right_elbow",
  "left_wrist",
  "right_wrist",
  "left_hand",
  "right_hand",
)
# Joint subsets (docs/conventions.md#joints): the 10 contact joints (left/right hip, knee, ankle,
# foot, wrist; the column order of contact labels) and the lower body (pelvis, hips, knees, ankles,
# feet).
CONTACT_JOINTS = (1, 2, 4, 5, 7, 8, 10, 11, 20, 21)
LOWER_BODY_JOINTS = (0, 1, 2, 4, 5, 7, 8, 10, 11)
# smplx's 21 vertex joints appended after the 24 (joints 24..44 of its 45-joint output).
EXTRA_JOINT_NAMES = (
  "nose",
  "right_eye",
  "left_eye",
  "right_ear",
  "left_ear",
  "left_big_toe",
  "left_small_toe",
  "left_heel",
  "right_big_toe",
  "right_small_toe",
  "right_heel",
  "left_thumb",
  "left_index",
  "left_middle",
  "left_ring",
  "left_pinky",
  "right_thumb",
  "right_index",
  "right_middle",
  "right_ring",
  "right_pinky",
)
# The same landmarks on the SMPL mesh (smplx vertex_ids["smplh"]), and the 4 foot vertices of
# WHAM's foot-sliding metric (left toe, left heel, right toe, right heel).
SMPL_LANDMARK_IDS = (
  332,
  6260,
  2800,
  4071,
  583,
  3216,
  3226,
  3387,
  6617,
  6624,
  6787,
  2746,
  2319,
  2445,
  2556,
  2673,
  6191,
  5782,
  5905,
  6016,
  6133,
)
SMPL_FOOT_IDS = (3216, 3387, 6617, 6787)
SMPL_NUM_VERTICES = 6890


class BodyOutput(NamedTuple):
  """Posed body: ``vertices (..., V, 3)`` and ``joints (..., 24 or 45, 3)``, world frame, metres."""

  vertices: jax.Array
  joints: jax.Array


@struct.dataclass
class BodyModel:
  """SMPL-layout body model arrays (float32) plus the kinematic tree.

  Attributes:
    v_template: ``(V, 3)`` rest (T-pose) vertices at betas = 0.
    shapedirs: ``(V, 3, L)`` linear shape directions.
    posedirs: ``(V, 3, 207)`` pose-corrective directions, indexed by ``(R_j - I)`` of joints 1..23
      flattened joint-major then row-major (smplx's layout).
    J_regressor: ``(24, V)`` dense rest-joint regressor.
    weights: ``(V, 24)`` linear-blend-skinning weights.
    faces: ``(F, 3)`` int32 triangles, counter-clockwise seen from outside.
    J_template: ``(24, 3)`` = ``J_regressor @ v_template`` (precomputed: joints never need vertices).
    J_shapedirs: ``(24, 3, L)`` = ``J_regressor`` applied to ``shapedirs``.
    parents: static parent index per joint, root = -1.
    name: static human-readable identifier (``"builtin-v1"``, a file name, ...).
    has_posedirs: static; False when ``posedirs`` is all zero, so ``forward`` skips that product.
    landmark_ids: static ids of the 21 extra-joint vertices, or None when unknown.
    foot_ids: static ids of the 4 foot-sliding vertices, or None when unknown.
  """

  v_template: jax.Array
  shapedirs: jax.Array
  posedirs: jax.Array
  J_regressor: jax.Array
  weights: jax.Array
  faces: jax.Array
  J_template: jax.Array
  J_shapedirs: jax.Array
  parents: tuple = struct.field(pytree_node=False, default=SMPL_PARENTS)
  name: str = struct.field(pytree_node=False, default="body")
  has_posedirs: bool = struct.field(pytree_node=False, default=True)
  landmark_ids: tuple | None = struct.field(pytree_node=False, default=None)
  foot_ids: tuple | None = struct.field(pytree_node=False, default=None)

  @property
  def num_vertices(self) -> int:
    return self.v_template.shape[0]

  @property
  def num_betas(self) -> int:
    return self.shapedirs.shape[-1]


def make_body_model(
  v_template,
  shapedirs,
  posedirs,
  J_regressor,
  weights,
  faces,
  parents=SMPL_PARENTS,
  *,
  name: str = "body",
  landmark_ids=None,
  foot_ids=None,
  source: str | None = None,
) -> BodyModel:
  """Validate SMPL-layout arrays and build a ``BodyModel`` (float32, faces int32).

  ``source`` names the file the arrays came from, for error messages. ``posedirs`` may also be given
  in smplx's flattened ``(207, V * 3)`` layout. On a 6890-vertex mesh the SMPL landmark and foot
  vertex ids are the defaults.

  Raises:
    ValueError: naming ``source`` and the offending key when a shape or value is wrong.
  """
  where = f"{source}: " if source else ""

  def arr(key, value, dtype=np.float32):
    a = np.asarray(value)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
      raise ValueError(f"{where}key {key!r} must be numeric, got dtype {a.dtype}")
    a = a.astype(dtype)
    if np.issubdtype(dtype, np.floating) and not np.all(np.isfinite(a)):
      raise ValueError(f"{where}key {key!r} contains NaN or inf")
    return a

  def expect(key, a, shape):
    ok = a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))
    if not ok:
      want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
      raise ValueError(f"{where}key {key!r} has shape {a.shape}, expected {want}")

  v_template = arr("v_template", v_template)
  expect("v_template", v_template, (None, 3))
  n = v_template.shape[0]
  shapedirs = arr("shapedirs", shapedirs)
  expect("shapedirs", shapedirs, (n, 3, None))
  posedirs = arr("posedirs", posedirs)
  if posedirs.shape == (NUM_POSE_FEATURES, n * 3):
    posedirs = posedirs.T.reshape(n, 3, NUM_POSE_FEATURES)
  expect("posedirs", posedirs, (n, 3, NUM_POSE_FEATURES))
  J_regressor = arr("J_regressor", J_regressor)
  if J_regressor.ndim == 2 and J_regressor.shape[0] != NUM_JOINTS:
    raise ValueError(
      f"{where}key 'J_regressor' has {J_regressor.shape[0]} joints; only SMPL's 24-joint "
      "skeleton is supported (SMPL+H and SMPL-X files are not)"
    )
  expect("J_regressor", J_regressor, (NUM_JOINTS, n))
  weights = arr("weights", weights)
  expect("weights", weights, (n, NUM_JOINTS))
  faces = arr("faces", faces, np.int64)
  expect("faces", faces, (None, 3))
  if faces.size and (faces.min() < 0 or faces.max() >= n):
    raise ValueError(f"{where}key 'faces' indexes vertices outside [0, {n})")
  parents = tuple(int(p) for p in np.asarray(parents).reshape(-1))
  if len(parents) != NUM_JOINTS:
    raise ValueError(f"{where}key 'kintree_table' gives {len(parents)} parents, expected 24")
  parents = (-1,) + parents[1:]  # the root's entry is a sentinel in SMPL files (often 2**32 - 1)
  if any(not 0 <= p < j for j, p in enumerate(parents) if j):
    raise ValueError(f"{where}key 'kintree_table' is not a tree with parents before children")
  if landmark_ids is None and n == SMPL_NUM_VERTICES:
    landmark_ids = SMPL_LANDMARK_IDS
  if foot_ids is None and n == SMPL_NUM_VERTICES:
    foot_ids = SMPL_FOOT_IDS
  for key, ids, count in (("landmark_ids", landmark_ids, 21), ("foot_ids", foot_ids, 4)):
    if ids is not None:
      ids = tuple(int(i) for i in np.asarray(ids).reshape(-1))
      if len(ids) != count or not all(0 <= i < n for i in ids):
        raise ValueError(f"{where}key {key!r} must hold {count} vertex ids in [0, {n})")
  landmark_ids = None if landmark_ids is None else tuple(int(i) for i in np.ravel(landmark_ids))
  foot_ids = None if foot_ids is None else tuple(int(i) for i in np.ravel(foot_ids))

  # float64 products, so the precomputed joints equal J_regressor @ v_shaped to float32 rounding.
  J_template = (J_regressor.astype(np.float64) @ v_template).astype(np.float32)
  J_shapedirs = np.einsum("jv,vcl->jcl", J_regressor.astype(np.float64), shapedirs)
  return BodyModel(
    v_template=jnp.asarray(v_template),
    shapedirs=jnp.asarray(shapedirs),
    posedirs=jnp.asarray(posedirs),
    J_regressor=jnp.asarray(J_regressor),
    weights=jnp.asarray(weights),
    faces=jnp.asarray(faces.astype(np.int32)),
    J_template=jnp.asarray(J_template),
    J_shapedirs=jnp.asarray(J_shapedirs.astype(np.float32)),
    parents=parents,
    name=name,
    has_posedirs=bool(np.any(posedirs)),
    landmark_ids=landmark_ids,
    foot_ids=foot_ids,
  )


# --------------------------------------------------------------------------- input checks


def _float_array(name, x):
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    raise TypeError(f"{name} must be a floating-point array, got dtype {x.dtype}")
  return x


def pose_to_matrices(pose):
  """``pose`` as axis-angle ``(..., 24, 3)`` or matrices ``(..., 24, 3, 3)`` -> ``(..., 24, 3, 3)``.

  The two layouts cannot be confused: a matrix pose ends in ``(24, 3, 3)``, an axis-angle pose in
  ``(24, 3)``.
  """
  pose = _float_array("pose", pose)
  if pose.ndim >= 3 and pose.shape[-3:] == (NUM_JOINTS, 3, 3):
    return pose
  if pose.ndim >= 2 and pose.shape[-2:] == (NUM_JOINTS, 3):
    return rotations.axis_angle_to_matrix(pose)
  raise ValueError(
    f"pose must have shape (..., 24, 3) (axis-angle) or (..., 24, 3, 3) (rotation matrices), "
    f"got {pose.shape}"
  )


def _inputs(model: BodyModel, betas, pose, transl):
  rot = pose_to_matrices(pose)
  betas = _float_array("betas", betas)
  if betas.ndim < 1 or betas.shape[-1] != model.num_betas:
    raise ValueError(f"betas must have shape (..., {model.num_betas}), got {betas.shape}")
  lead = rot.shape[:-3]
  if transl is not None:
    transl = _float_array("transl", transl)
    if transl.ndim < 1 or transl.shape[-1] != 3:
      raise ValueError(f"transl must have shape (..., 3), got {transl.shape}")
  try:
    lead = jnp.broadcast_shapes(
      lead, betas.shape[:-1], *([] if transl is None else [transl.shape[:-1]])
    )
  except ValueError:
    raise ValueError(
      f"leading dims do not broadcast: pose {rot.shape[:-3]}, betas {betas.shape[:-1]}"
      + ("" if transl is None else f", transl {transl.shape[:-1]}")
    ) from None
  return rot, betas, transl, lead


# --------------------------------------------------------------------------- kinematics


def _levels(parents: tuple) -> list[tuple[np.ndarray, np.ndarray]]:
  """Joints grouped by tree depth, as ``(joints, parents)`` index arrays, root level first."""
  depth = [0] * len(parents)
  for j, p in enumerate(parents):
    if p >= 0:
      depth[j] = depth[p] + 1
  out = []
  for d in range(max(depth) + 1):
    js = np.array([j for j in range(len(parents)) if depth[j] == d], dtype=np.int32)
    out.append((js, np.array([parents[j] for j in js], dtype=np.int32)))
  return out


def _matmul3(a, b):
  """``(..., 3, 3) @ (..., 3, 3)``, equal leading dims.

  A batched dot over one flattened batch dim: 4x faster on CPU than broadcast products and a sum,
  and dots with several batch dims trip an XLA layout bug (jax 0.10.2, CPU).
  """
  shape = a.shape
  return jnp.einsum("nij,njk->nik", a.reshape(-1, 3, 3), b.reshape(-1, 3, 3)).reshape(shape)


def _matvec3(a, v):
  """``(..., 3, 3) @ (..., 3)``, equal leading dims (see ``_matmul3``)."""
  return jnp.einsum("nij,nj->ni", a.reshape(-1, 3, 3), v.reshape(-1, 3)).reshape(v.shape)


def forward_kinematics(rot, rest_joints, parents=SMPL_PARENTS):
  """Global joint rotations and positions from local rotations and rest joints.

  Runs level by level over the tree (8 levels for SMPL) instead of joint by joint.

  Args:
    rot: ``(..., J, 3, 3)`` local rotation of each joint relative to its parent.
    rest_joints: ``(..., J, 3)`` rest (T-pose) joint positions; broadcast against ``rot``.
    parents: static parent index per joint (root -1), parents before children.

  Returns:
    ``(G_R, G_t)``: ``(..., J, 3, 3)`` global rotations and ``(..., J, 3)`` posed joint positions,
    with the root rotating about its rest position (smplx: ``x -> R_0 (x - J_0) + J_0``).
  """
  lead = jnp.broadcast_shapes(rot.shape[:-3], rest_joints.shape[:-2])
  rot = jnp.broadcast_to(rot, lead + rot.shape[-3:])
  rest_joints = jnp.broadcast_to(rest_joints, lead + rest_joints.shape[-2:])
  levels = _levels(tuple(parents))
  order = np.concatenate([js for js, _ in levels])
  pos = {int(j): i for level in levels for i, j in enumerate(level[0])}
  gr = [rot[..., levels[0][0], :, :]]
  gt = [rest_joints[..., levels[0][0], :]]
  for js, ps in levels[1:]:
    prev_r, prev_t = gr[-1], gt[-1]
    idx = np.array([pos[int(p)] for p in ps])  # parents all sit in the previous level
    pr, pt = prev_r[..., idx, :, :], prev_t[..., idx, :]
    bone = rest_joints[..., js, :] - rest_joints[..., ps, :]
    gr.append(_matmul3(pr, rot[..., js, :, :]))
    gt.append(_matvec3(pr, bone) + pt)
  g_r, g_t = jnp.concatenate(gr, axis=-3), jnp.concatenate(gt, axis=-2)
  if not np.array_equal(order, np.arange(len(order))):
    inv = np.argsort(order)
    g_r, g_t = g_r[..., inv, :, :], g_t[..., inv, :]
  return g_r, g_t


def rest_joints(model: BodyModel, betas):
  """``(..., L) -> (..., 24, 3)``: rest joints ``J_regressor @ v_shaped``, without the vertices."""
  betas = _float_array("betas", betas)
  return model.J_template + jnp.einsum("...l,jcl->...jc", betas, model.J_shapedirs)


def shaped_vertices(model: BodyModel, betas):
  """``(..., L) -> (..., V, 3)``: rest vertices ``v_template + shapedirs @ betas`` (canonical frame)."""
  betas = _float_array("betas", betas)
  return model.v_template + jnp.einsum("...l,vcl->...vc", betas, model.shapedirs)


def joints_only(model: BodyModel, betas, pose, transl=None):
  """The 24 posed joints, equal to ``forward(...).joints``, by forward kinematics alone.

  Costs ``O(24)`` per frame instead of ``O(V)``: joints depend on shape through the rest joints
  only, never on pose blend shapes or skinning.

  Args:
    model: the body model.
    betas: ``(..., L)`` shape coefficients, broadcast against the pose's leading dims.
    pose: ``(..., 24, 3)`` axis-angle or ``(..., 24, 3, 3)`` local rotation matrices; joint 0 is
      ``global_orient``.
    transl: optional ``(..., 3)`` translation in metres (world pelvis = ``J_0(betas) + transl``).

  Returns:
    ``(..., 24, 3)`` joint positions in metres.
  """
  rot, betas, transl, lead = _inputs(model, betas, pose, transl)
  _, g_t = forward_kinematics(rot, rest_joints(model, betas), model.parents)
  g_t = jnp.broadcast_to(g_t, lead + g_t.shape[-2:])
  return g_t if transl is None else g_t + transl[..., None, :]


def forward(model: BodyModel, betas, pose, transl=None, *, num_joints: int = 24) -> BodyOutput:
  """Posed mesh and joints with smplx's ``SMPL.forward`` semantics (docs/body.md#forward-pass).

  1. shape: ``v_shaped = v_template + shapedirs @ betas``, rest joints ``J = J_regressor @ v_shaped``;
  2. pose correctives: ``v_posed = v_shaped + posedirs @ vec(R_1..23 - I)`` (skipped when zero);
  3. forward kinematics of ``J``, the root rotating about ``J_0``;
  4. skinning with one blended 3x4 transform per vertex (no 4x4 per vertex is materialised);
  5. ``+ transl``. With ``num_joints=45`` smplx's 21 landmark vertices are appended.

  Args:
    model: the body model.
    betas: ``(..., L)`` shape coefficients, broadcast against the pose's leading dims.
    pose: ``(..., 24, 3)`` axis-angle or ``(..., 24, 3, 3)`` rotation matrices (joint 0 = root).
    transl: optional ``(..., 3)`` translation in metres.
    num_joints: 24 (the kinematic joints) or 45 (plus the landmark vertices).

  Returns:
    ``BodyOutput(vertices (..., V, 3), joints (..., num_joints, 3))`` in metres.
  """
  if num_joints not in (24, 45):
    raise ValueError(f"num_joints must be 24 or 45, got {num_joints}")
  if num_joints == 45 and model.landmark_ids is None:
    raise ValueError(f"model {model.name!r} has no landmark_ids, so num_joints=45 is unavailable")
  rot, betas, transl, lead = _inputs(model, betas, pose, transl)
  n, n_betas = model.num_vertices, model.num_betas
  frames = int(np.prod(lead, dtype=np.int64))
  j_rest = rest_joints(model, betas)
  g_r, g_t = forward_kinematics(rot, j_rest, model.parents)
  # A_j = [G_R | G_t - G_R J_rest]: the transform that takes rest-pose points to posed points.
  a_t = g_t - _matvec3(g_r, jnp.broadcast_to(j_rest, g_t.shape))
  a = jnp.concatenate([g_r, a_t[..., None]], axis=-1)
  a = jnp.swapaxes(a.reshape(a.shape[:-3] + (NUM_JOINTS, 12)), -1, -2)
  a = jnp.broadcast_to(a, lead + a.shape[-2:]).reshape(frames, 12, NUM_JOINTS)
  # Shape and pose blend shapes in one product; vertex arrays run "vertex-minor", (N, 3, V), so
  # every per-vertex product vectorises along V, where a trailing axis of 3 would not.
  coef = [jnp.broadcast_to(betas, lead + betas.shape[-1:]).reshape(frames, n_betas)]
  dirs = [jnp.transpose(model.shapedirs, (2, 1, 0)).reshape(n_betas, 3 * n)]
  if model.has_posedirs:
    feature = (rot[..., 1:, :, :] - jnp.eye(3, dtype=rot.dtype)).reshape(
      rot.shape[:-3] + (NUM_POSE_FEATURES,)
    )
    coef.append(
      jnp.broadcast_to(feature, lead + feature.shape[-1:]).reshape(frames, NUM_POSE_FEATURES)
    )
    dirs.append(jnp.transpose(model.posedirs, (2, 1, 0)).reshape(NUM_POSE_FEATURES, 3 * n))
  v_posed = model.v_template.T.reshape(3 * n) + jnp.concatenate(coef, -1) @ jnp.concatenate(dirs, 0)
  v_posed = v_posed.reshape(frames, 3, n)
  weights_t = model.weights.T

  # Skinning in chunks of frames, recomputed in the backward pass: the (N, 12, V) blended
  # transforms (423 MB at 1280 frames) never exist at once, which saves more in page faults and
  # memory traffic than the recomputation costs.
  @jax.checkpoint
  def skin(v, a):
    blended = (a @ weights_t).reshape(a.shape[:-2] + (3, 4, n))
    out = blended[..., 3, :] + sum(blended[..., k, :] * v[..., None, k, :] for k in range(3))
    return jnp.swapaxes(out, -1, -2)

  verts = jax.lax.map(
    lambda va: skin(*va), (v_posed, a), batch_size=max(1, min(frames, _SKIN_CHUNK))
  )
  verts = verts.reshape(lead + (n, 3))
  joints = jnp.broadcast_to(g_t, lead + g_t.shape[-2:])
  if num_joints == 45:
    joints = jnp.concatenate([joints, verts[..., np.asarray(model.landmark_ids), :]], axis=-2)
  if transl is not None:
    verts = verts + transl[..., None, :]
    joints = joints + transl[..., None, :]
  return BodyOutput(verts, joints)
