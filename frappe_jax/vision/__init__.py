"""Image features from video: CLIFF's HRNet-W48 backbone in Flax, its weights, its person crops
(a leaf: imports only JAX, Flax, NumPy, Pillow, and PyAV for video files).

FRAPPE's image branch reads per-frame 2048-d features that MotionPRO's release computed with
CLIFF's HRNet-W48 on 256 x 192 person crops. This package makes them from a recording:

- ``hrnet``: ``HRNet``, the image-classification network without its classifier (``width``
  18, 32, 48, ...);
- ``weights``: ``import_hrnet(path)`` reads CLIFF's checkpoint (or a bare HRNet state dict)
  without torch, ``hrnet_variables`` one already loaded;
- ``crop``: ``crop(frames, boxes)``, the release's crop rule (jitted, batched), and
  ``normalize`` (ImageNet mean and std);
- ``frames``: ``open_frames`` (an image folder or a video file, decoded lazily) and
  ``read_boxes`` (``(T, 4)`` boxes, missing ones repeated);
- ``features``: ``extract_features`` (batched crops -> features) and ``save_features``.

``frappe-jax features --video V --boxes B --weights CKPT --out feature_hrnet.npy`` runs it all.
"""

from .crop import CROP_SIZE, IMAGENET_MEAN, IMAGENET_STD, crop, crop_windows, normalize
from .features import extract_features, save_features
from .frames import Frames, fill_missing_boxes, open_frames, read_boxes
from .hrnet import HRNet
from .weights import hrnet_variables, import_hrnet, infer_config, torch_layout

__all__ = [
  "CROP_SIZE",
  "IMAGENET_MEAN",
  "IMAGENET_STD",
  "Frames",
  "HRNet",
  "crop",
  "crop_windows",
  "extract_features",
  "fill_missing_boxes",
  "hrnet_variables",
  "import_hrnet",
  "infer_config",
  "normalize",
  "open_frames",
  "read_boxes",
  "save_features",
  "torch_layout",
]
