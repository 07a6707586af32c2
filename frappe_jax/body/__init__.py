"""Body model: rotations, alignment, kinematics, skinning, model I/O, centre of mass (a leaf)."""

from .model import (
  EXTRA_JOINT_NAMES,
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
