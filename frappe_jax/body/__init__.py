"""Body model: rotations, alignment, kinematics, skinning, model I/O, centre of mass (a leaf).

Conventions (docs/conventions.md): metres; SMPL's canonical body frame (y-up, facing +z, left = +x)
until ``global_orient`` and ``transl`` place the body in the world; rotations act on column vectors;
6D is the interleaved layout; arrays take arbitrary leading dims.
"""

from .alignment import align, kabsch_rotation, similarity_transform
from .builtin import builtin_body_model
from .frames import map_frames
from .io import body_model_sha256, load_body_model, save_body_model
from .mass import (
  BODY_DENSITY,
  SEGMENT_NAMES,
  center_of_mass,
  center_of_mass_from_vertices,
  de_leva_fractions,
  mesh_volume,
  segment_centroids,
  segment_masses,
)
from .model import (
  CONTACT_JOINTS,
  EXTRA_JOINT_NAMES,
  LOWER_BODY_JOINTS,
  SMPL_JOINT_NAMES,
  SMPL_PARENTS,
  BodyModel,
  BodyOutput,
  forward,
  forward_kinematics,
  joints_only,
  make_body_model,
  pose_to_matrices,
  rest_joints,
  shaped_vertices,
)
from .rotations import (
  axis_angle_to_matrix,
  matrix_to_axis_angle,
  matrix_to_quaternion,
  matrix_to_rot6d,
  quaternion_to_axis_angle,
  quaternion_to_matrix,
  rot6d_to_matrix,
  rotation_about_axis,
)
