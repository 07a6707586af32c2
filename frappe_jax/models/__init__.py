"""Models (a middle layer): the pressure encoder, LSAM, FCAM, the regressor, PressureNet, ImageNet
and FRAPPE.

Flax Linen modules used as pure functions through ``init`` / ``apply`` (docs/design.md#models); the
release's temporal encoder (``temporal``) and the torch-free import of the authors' weights and
of torchvision's ResNet-18 (``torch_import``).
"""

from .attention import FCAM, LSAM
from .encoders import BasicBlock, PressureEncoder
from .nets import (
  FRAPPE,
  SIZES,
  ImageNet,
  PressureNet,
  abstract_variables,
  batch_inputs,
  build_model,
  fallback_init,
  load_mean_pose,
  model_config,
  model_variables,
  param_counts,
  param_table,
)
from .regressor import CONSTANTS, Regressor
from .temporal import TemporalEncoder, TorchGRUCell
from .torch_import import encoder_from_torchvision, import_torch_state_dict, torch_layout

__all__ = [
  "CONSTANTS",
  "FCAM",
  "FRAPPE",
  "ImageNet",
  "LSAM",
  "SIZES",
  "BasicBlock",
  "PressureEncoder",
  "PressureNet",
  "Regressor",
  "TemporalEncoder",
  "TorchGRUCell",
  "abstract_variables",
  "batch_inputs",
  "build_model",
  "encoder_from_torchvision",
  "fallback_init",
  "import_torch_state_dict",
  "load_mean_pose",
  "model_config",
  "model_variables",
  "param_counts",
  "param_table",
  "torch_layout",
]
