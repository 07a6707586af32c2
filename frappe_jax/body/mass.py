"""Segment masses, volume and centre of mass of a body model (de Leva 1996 segments).

Works on any SMPL-layout model: a vertex belongs to the segment of the joint with its largest
skin weight, a face to the segment of the joint with the largest mean weight over its corners
(order-free, so mirror-image faces land in mirror-image segments). For the built-in model the segments follow
its parts; for a loaded SMPL file they follow SMPL's skinning.
"""

import jax
import jax.numpy as jnp
import numpy as np

from . import model as body_model

# kg/m^3: a body's mass is its mesh volume times this where no mass is recorded (the generator's
# subjects, prepared subjects without subject.json).
BODY_DENSITY = 1010.0

SEGMENT_NAMES = (
  "head",
  "upper_trunk",
  "middle_trunk",
  "lower_trunk",
  "left_upper_arm",
  "right_upper_arm",
  "left_forearm",
  "right_forearm",
  "left_hand",
  "right_hand",
  "left_thigh",
  "right_thigh",
  "left_shank",
  "right_shank",
  "left_foot",
  "right_foot",
)
# SMPL joint -> segment: the body part each joint's rotation moves.
JOINT_SEGMENT = np.array(
  [
    3,
    10,
    11,
    2,
    12,
    13,
    2,
    14,
    15,
    1,
    14,
    15,
    0,
    1,
    1,
    0,
    4,
    5,
    6,
    7,
    8,
    9,
    8,
    9,
  ],
  dtype=np.int32,
)
# de Leva (1996), adjusted Zatsiorsky-Seluyanov segment masses in % of body mass (male, female);
# the trunk in its upper, middle and lower parts; the head includes the neck.
_DE_LEVA = {
  "head": (6.94, 6.68),
  "upper_trunk": (15.96, 15.45),
  "middle_trunk": (16.33, 14.65),
  "lower_trunk": (11.17, 12.47),
  "upper_arm": (2.71, 2.55),
  "forearm": (1.62, 1.38),
  "hand": (0.61, 0.56),
  "thigh": (14.16, 14.78),
  "shank": (4.33, 4.81),
  "foot": (1.37, 1.29),
}


def de_leva_fractions(table: str = "neutral") -> np.ndarray:
  """``(16,)`` mass fractions in ``SEGMENT_NAMES`` order, summing to 1.

  ``table`` is ``"male"``, ``"female"`` or ``"neutral"`` (their mean).
  """
  col = {"male": [0], "female": [1], "neutral": [0, 1]}
  if table not in col:
    raise ValueError(f"table must be 'male', 'female' or 'neutral', got {table!r}")
  f = np.array(
    [
      np.mean([_DE_LEVA[n.removeprefix("left_").removeprefix("right_")][i] for i in col[table]])
      for n in SEGMENT_NAMES
    ]
  )
  return f / f.sum()


def _segments(model: body_model.BodyModel):
  to_segment = jnp.asarray(JOINT_SEGMENT)
  vertex_segment = to_segment[jnp.argmax(model.weights, axis=-1)]
  face_weights = jnp.mean(model.weights[model.faces], axis=1)
  return vertex_segment, to_segment[jnp.argmax(face_weights, axis=-1)]


def _segment_sum(x, ids):
  """``x (..., N, k)`` summed over the groups ``ids (N,)`` of axis -2: ``(..., S, k)``."""
  return jnp.moveaxis(jax.ops.segment_sum(jnp.moveaxis(x, -2, 0), ids, len(SEGMENT_NAMES)), 0, -2)


def _cone_volumes(vertices, faces, apex, face_segment):
  """Per-segment volume of the cones from each segment's apex to its faces, ``(..., S)``."""
  tri = vertices[..., faces, :]  # (..., F, 3, 3)
  rel = tri - apex[..., face_segment, None, :]
  vol = jnp.sum(rel[..., 0, :] * jnp.cross(rel[..., 1, :], rel[..., 2, :]), -1) / 6.0
  return _segment_sum(vol[..., None], face_segment)[..., 0], vol


def _rest_apexes(model, vertex_segment):
  counts = jax.ops.segment_sum(jnp.ones(model.num_vertices), vertex_segment, len(SEGMENT_NAMES))
  sums = jax.ops.segment_sum(model.v_template, vertex_segment, len(SEGMENT_NAMES))
  return sums / jnp.maximum(counts, 1.0)[:, None]


def mesh_volume(model: body_model.BodyModel, betas):
  """``(..., L) -> (...,)`` enclosed volume (m^3) of the shaped rest mesh, by the divergence theorem.

  On the built-in model (closed parts that overlap at the joints) this is the sum of the part
  volumes, so the overlaps count twice; the synthetic generator matches mass to this number.
  """
  v = body_model.shaped_vertices(model, betas)
  tri = v[..., model.faces, :]
  return jnp.sum(tri[..., 0, :] * jnp.cross(tri[..., 1, :], tri[..., 2, :]), (-1, -2)) / 6.0


def segment_masses(model: body_model.BodyModel, betas, mass, *, table: str = "neutral"):
  """Mass of each of the 16 segments (``SEGMENT_NAMES``), kilograms, ``(..., 16)``.

  de Leva's fractions hold at betas = 0; for other shapes each fraction is scaled by how much its
  segment's volume changed (volumes of cones from the segment's rest centroid to its faces), then
  all are renormalised to ``mass``.

  Args:
    model: the body model.
    betas: ``(..., L)`` shape coefficients.
    mass: ``(...)`` total body mass in kg, broadcast against betas' leading dims.
    table: de Leva's ``"male"``, ``"female"`` or ``"neutral"`` (mean) fractions.
  """
  betas = jnp.asarray(betas)
  vertex_segment, face_segment = _segments(model)
  apex = _rest_apexes(model, vertex_segment)
  rest, _ = _cone_volumes(model.v_template, model.faces, apex, face_segment)
  shaped, _ = _cone_volumes(
    body_model.shaped_vertices(model, betas), model.faces, apex, face_segment
  )
  ratio = jnp.where(rest > 0, shaped / jnp.where(rest > 0, rest, 1.0), 1.0)
  w = jnp.asarray(de_leva_fractions(table), dtype=ratio.dtype) * ratio
  return jnp.asarray(mass)[..., None] * w / jnp.sum(w, -1, keepdims=True)


def _cross_rows(u, v):
  # Cross product along axis 1 of (F, 3, C) arrays.
  return jnp.stack(
    [
      u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
      u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
      u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0],
    ],
    1,
  )


def segment_centroids(model: body_model.BodyModel, vertices):
  """``(..., V, 3) -> (..., 16, 3)``: centroid of each segment's solid from posed vertices.

  Two passes: the area-weighted centroid of the segment's faces is the apex of cones to those
  faces, and the volume-weighted cone centroids give the solid's centroid (exact for a closed
  segment, a close approximation for an open patch of a tube). Internally laid out
  ``(faces, xyz, frames)`` with one-hot segment sums, so gathers take whole rows and every
  product vectorises over frames (several times faster on CPU than frames-first).
  """
  lead = vertices.shape[:-2]
  _, face_segment = _segments(model)
  onehot = jax.nn.one_hot(face_segment, len(SEGMENT_NAMES), dtype=vertices.dtype)  # (F, S)

  def seg_sum(x):  # (F, ...) -> (S, ...)
    return jnp.tensordot(onehot, x, axes=(0, 0), precision=jax.lax.Precision.HIGHEST)

  vt = jnp.moveaxis(vertices.reshape((-1,) + vertices.shape[-2:]), 0, -1)  # (V, 3, C)
  a, b, c = (vt[model.faces[:, k]] for k in range(3))  # (F, 3, C)
  area = 0.5 * jnp.sqrt(jnp.sum(_cross_rows(b - a, c - a) ** 2, 1))  # (F, C)
  apex = seg_sum(area[:, None] * (a + b + c) / 3.0) / jnp.maximum(seg_sum(area), 1e-12)[:, None]
  apex_f = apex[face_segment]  # (F, 3, C)
  vol = jnp.sum((a - apex_f) * _cross_rows(b - apex_f, c - apex_f), 1) / 6.0  # (F, C)
  seg_vol = seg_sum(vol)  # (S, C)
  vol_num = seg_sum(vol[:, None] * (a + b + c + apex_f) / 4.0)  # (S, 3, C)
  ok = jnp.abs(seg_vol) > 1e-12  # a flat or empty segment keeps its surface centroid
  centroid = jnp.where(ok[:, None], vol_num / jnp.where(ok, seg_vol, 1.0)[:, None], apex)
  return jnp.moveaxis(centroid, -1, 0).reshape(lead + centroid.shape[:2])


def center_of_mass_from_vertices(model: body_model.BodyModel, vertices, masses):
  """``(..., V, 3)`` posed vertices and ``(..., 16)`` segment masses -> ``(..., 3)`` centre of mass."""
  masses = jnp.asarray(masses, vertices.dtype)
  c = segment_centroids(model, vertices)
  return jnp.sum(masses[..., None] * c, -2) / jnp.sum(masses, -1)[..., None]


def center_of_mass(
  model: body_model.BodyModel, betas, pose, transl=None, *, table: str = "neutral"
):
  """Whole-body centre of mass, ``(..., 3)`` metres, in the frame of ``forward``'s output.

  The mass-weighted mean of the segment centroids (``segment_centroids``) with the segment masses of
  ``segment_masses`` (the total mass cancels). Arguments as for ``forward``.
  """
  verts = body_model.forward(model, betas, pose, transl).vertices
  return center_of_mass_from_vertices(model, verts, segment_masses(model, betas, 1.0, table=table))
