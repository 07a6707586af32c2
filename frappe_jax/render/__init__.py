"""Renderer and frozen image encoder for synthetic frames (a leaf: imports only JAX, Flax, NumPy).

``camera``: pinhole cameras (world -> camera ``x_c = R x_w + T``, OpenCV axes), projection,
``look_at``, ``camera.json`` I/O. ``rasterize``: a z-buffered triangle rasteriser of posed meshes to
``(..., H, W)`` uint8 grey-level frames and silhouettes. ``encoder``: a small CNN with fixed seeded
weights, ``frames (..., h, w) uint8 -> (..., F) float32`` features
(docs/design.md#frames-and-features).
"""

from .camera import (
  Camera,
  camera_from_json,
  camera_to_json,
  default_camera,
  intrinsics,
  look_at,
  project,
  to_camera_frame,
)
from .encoder import DEFAULT_FEATURES, encode, encoder_params
from .rasterize import render, required_window, silhouette

__all__ = [
  "DEFAULT_FEATURES",
  "Camera",
  "camera_from_json",
  "camera_to_json",
  "default_camera",
  "encode",
  "encoder_params",
  "intrinsics",
  "look_at",
  "project",
  "render",
  "required_window",
  "silhouette",
  "to_camera_frame",
]
