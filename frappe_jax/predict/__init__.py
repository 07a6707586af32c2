"""Prediction with a trained run on recordings without ground truth (a top unit beside the apps).

``predict`` (``frappe-jax predict``) writes per sequence the release's SMPL fields, the joints and
the contact states (``pred_smpl.npz``) and optionally an animation; ``Streaming`` predicts live,
frame by frame; ``load_trained`` loads a work directory for either (no dataset needed: the run's
``config.json`` holds its initial pose, ``run.json`` its mat geometry, body model and image
input).
"""

from .offline import OUTPUT_FILE, RENDER_FORMATS, predict, predict_arrays
from .streaming import Streaming
from .trained import Trained, load_trained, smpl_outputs

__all__ = [
  "OUTPUT_FILE",
  "RENDER_FORMATS",
  "Streaming",
  "Trained",
  "load_trained",
  "predict",
  "predict_arrays",
  "smpl_outputs",
]
