"""Models (a middle layer): the pressure encoder, LSAM, FCAM, the regressor, PressureNet and FRAPPE.

Flax Linen modules used as pure functions through ``init`` / ``apply`` (DESIGN.md §4).
"""

from .attention import FCAM, LSAM
from .encoders import BasicBlock, PressureEncoder
from .nets import (
  FRAPPE,
  SIZES,
  PressureNet,
  abstract_variables,
  batch_inputs,
  build_model,
  fallback_init,
  load_mean_pose,
  model_config,
  param_counts,
  param_table,
)
from .regressor import Regressor

__all__ = [
  "FCAM",
  "FRAPPE",
  "LSAM",
  "SIZES",
  "BasicBlock",
  "PressureEncoder",
  "PressureNet",
  "Regressor",
  "abstract_variables",
  "batch_inputs",
  "build_model",
  "fallback_init",
  "load_mean_pose",
  "model_config",
  "param_counts",
  "param_table",
]
