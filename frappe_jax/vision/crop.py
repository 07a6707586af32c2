"""Person crops as CLIFF (and MotionPRO's ``gen_image_feature.py``) make them, jitted and batched.

The rule, for a box ``(x1, y1, x2, y2)`` in pixels and a ``256 x 192`` (rows x columns) crop:

- centre ``c = ((x1 + x2) / 2, (y1 + y2) / 2)``; scale ``s = max(w * 256/192, h) / 200 * 1.1``
  with ``w = x2 - x1``, ``h = y2 - y1`` (200 pixels is the scale unit SPIN and CLIFF use; 1.1
  loosens the box);
- the crop window is ``200 s`` pixels tall and ``200 s * 192/256`` wide about ``c``, its corners
  rounded to whole pixels: columns ``round(cx - W/2) <= x < round(cx + W/2)``, rows likewise
  (round half to even, as Python's ``round`` of a NumPy float);
- the window is cut from the frame, with zeros where it leaves the frame, and resized to
  ``256 x 192`` bilinearly the way OpenCV's ``cv2.resize(..., INTER_LINEAR)`` does: output pixel
  ``j`` samples the window at ``(j + 0.5) * size / 192 - 0.5`` clamped to ``[0, size - 1]``
  (the window's edge pixels repeat, and no antialiasing filter is applied when shrinking).

``normalize`` then scales to ``[0, 1]`` and applies the ImageNet mean and standard deviation.
The release computes the window corners in float64 through an inverted matrix; here they are
float32, so a corner exactly on a half pixel may round the other way (a one-pixel shift).
"""

import functools

import jax
import jax.numpy as jnp

CROP_SIZE = (256, 192)  # (rows, columns)
BOX_RESCALE = 1.1
SCALE_UNIT = 200.0  # pixels per unit of SPIN's / CLIFF's box scale
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def crop_windows(boxes, size=CROP_SIZE):
  """The release's crop windows of person boxes.

  Args:
    boxes: ``(..., 4)`` boxes ``(x1, y1, x2, y2)`` in pixels (finite).
    size: the crop's ``(rows, columns)``; its aspect ratio sets the window's.

  Returns:
    ``(..., 4)`` int32 windows ``(x0, y0, x1, y1)``: columns ``x0 <= x < x1``, rows
    ``y0 <= y < y1`` of the frame (possibly beyond its edges), at least one pixel each way.
  """
  boxes = jnp.asarray(boxes, jnp.float32)
  aspect = size[0] / size[1]
  x1, y1, x2, y2 = jnp.moveaxis(boxes, -1, 0)
  cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
  scale = jnp.maximum((x2 - x1) * aspect, y2 - y1) / SCALE_UNIT * BOX_RESCALE
  h = SCALE_UNIT * scale
  w = h / aspect
  x0, y0 = jnp.round(cx - w / 2), jnp.round(cy - h / 2)
  x1, y1 = jnp.maximum(jnp.round(cx + w / 2), x0 + 1), jnp.maximum(jnp.round(cy + h / 2), y0 + 1)
  return jnp.stack([x0, y0, x1, y1], axis=-1).astype(jnp.int32)


def _taps(start, stop, n_out, n_frame):
  """Frame indices and weights of a resize of pixels ``start <= i < stop`` to ``n_out``."""
  n_win = (stop - start).astype(jnp.float32)
  src = (jnp.arange(n_out, dtype=jnp.float32) + 0.5) * (n_win / n_out) - 0.5
  src = jnp.clip(src, 0.0, n_win - 1)
  lo = jnp.floor(src)
  frac = src - lo
  lo = lo.astype(jnp.int32)
  hi = jnp.minimum(lo + 1, stop - start - 1)
  taps = []
  for offset, weight in ((lo, 1 - frac), (hi, frac)):
    index = start + offset
    inside = (index >= 0) & (index < n_frame)  # outside the frame the window holds zeros
    taps.append((jnp.clip(index, 0, n_frame - 1), jnp.where(inside, weight, 0.0)))
  return taps


def _crop_one(frame, window, size):
  rows, cols = frame.shape[:2]
  x0, y0, x1, y1 = window
  # Columns first, then rows, as OpenCV's separable resize; gathering before the float cast keeps
  # a full frame from being copied in float32.
  image = sum(
    jnp.take(frame, i, axis=1).astype(jnp.float32) * w[:, None]
    for i, w in _taps(x0, x1, size[1], cols)
  )
  return sum(jnp.take(image, i, axis=0) * w[:, None, None] for i, w in _taps(y0, y1, size[0], rows))


@functools.partial(jax.jit, static_argnames="size")
def crop(frames, boxes, size=CROP_SIZE):
  """Crops of the person boxes, by the release's rule (see the module doc).

  Args:
    frames: ``(..., H, W, C)`` frames (uint8 RGB, or any numeric type).
    boxes: ``(..., 4)`` boxes ``(x1, y1, x2, y2)`` in pixels, one per frame (same leading
      shape); finite (fill missing ones first: ``fill_missing_boxes``).
    size: the crop's ``(rows, columns)`` (static).

  Returns:
    ``(..., rows, columns, C)`` float32 crops in the frames' value range (0..255 for uint8),
    zero where the window leaves the frame.
  """
  frames = jnp.asarray(frames)
  boxes = jnp.asarray(boxes)
  if frames.ndim < 3 or boxes.shape != (*frames.shape[:-3], 4):
    raise ValueError(
      f"frames (..., H, W, C) {frames.shape} and boxes (..., 4) {boxes.shape} must share the "
      "leading shape"
    )
  lead = frames.shape[:-3]
  flat = frames.reshape(-1, *frames.shape[-3:])
  windows = crop_windows(boxes.reshape(-1, 4), size)
  out = jax.vmap(lambda f, w: _crop_one(f, w, size))(flat, windows)
  return out.reshape(*lead, *size, frames.shape[-1])


def normalize(crops):
  """``(..., 3)`` RGB crops in 0..255 -> ImageNet-normalised float32 ``(x / 255 - mean) / std``."""
  crops = jnp.asarray(crops, jnp.float32) / 255.0
  return (crops - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
