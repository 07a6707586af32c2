"""Humanoid actuation in simulation (paper Table 6): a MuJoCo humanoid built from the body model.

A top-layer unit beside ``train``: ``model`` generates the MJCF humanoid of a body model and betas,
``track`` drives it open loop with a motion (joint rotations as PD targets, the root free) and
records joints, centre of mass, centre of pressure, contacts and the fall; ``report`` turns tracks
into the humanoid table of ``metrics.TABLES``. Needs the optional extra ``[humanoid]`` (MuJoCo),
imported on first use.
"""

from ._mujoco import mujoco_module
from .model import JOINT_TABLE, Humanoid, build_humanoid, joint_axes
from .report import HumanoidReport, humanoid_workdir, report, zmp_outside_support
from .tracking import Track, continuous_angles, euler_angles, motion_arrays, track
