"""Per-frame image features of a recording: crop, normalise, HRNet, batched (MotionPRO's
``gen_image_feature.py`` without torch)."""

import functools
import io
import os
import warnings
from collections.abc import Callable, Iterable

import jax
import numpy as np

from frappe_jax import _checks
from frappe_jax._files import atomic_write_bytes

from .crop import crop, normalize
from .hrnet import HRNet


@functools.partial(jax.jit, static_argnums=0)
def _step(model, variables, frames, boxes):
  return model.apply(variables, normalize(crop(frames, boxes)))


def extract_features(
  frames: Iterable[np.ndarray],
  boxes: np.ndarray,
  model: HRNet,
  variables: dict,
  *,
  batch_size: int = 16,
  progress: Callable[[int], None] | None = None,
  source: str = "frames",
) -> np.ndarray:
  """Features of every frame's person crop.

  Batches are padded to ``batch_size`` (repeating the last frame), so a recording compiles one
  program per frame size; decoding the next batch overlaps the network on the current one.

  Args:
    frames: ``(H, W, 3)`` uint8 RGB frames, all of one size (e.g. ``open_frames(path)``).
    boxes: ``(T, 4)`` finite boxes ``(x1, y1, x2, y2)`` in pixels, one per frame
      (``read_boxes`` / ``fill_missing_boxes``).
    model, variables: the backbone (``import_hrnet``).
    batch_size: frames per network call.
    progress: called with the number of frames done after each batch.
    source: the frames' name for errors.

  Returns:
    ``(T, F)`` float32 features (``F = model.feature_dim``, 2048 for CLIFF's HRNet-W48).

  Raises:
    ValueError: naming ``source``: a frame that is not ``(H, W, 3)`` uint8 or differs in size
      from the first, a frame count other than ``T``, or every box entirely outside the frame.

  Warns:
    UserWarning: naming ``source``, how many frames and the first of them: some boxes lie
      entirely outside the frame (their features are those of a black crop).
  """
  boxes = np.asarray(boxes, np.float32)
  if boxes.ndim != 2 or boxes.shape[1] != 4 or not np.isfinite(boxes).all():
    raise ValueError(f"boxes must be finite (T, 4) x1, y1, x2, y2, got shape {boxes.shape}")
  _checks.integer(batch_size, "batch_size")
  total = len(boxes)
  outputs, batch, done, shape = [], [], 0, None

  def run(batch, done):
    n = len(batch)
    pad = [batch[-1]] * (batch_size - n)
    index = np.minimum(np.arange(done, done + batch_size), done + n - 1)
    out = _step(model, variables, np.stack(batch + pad), boxes[index])
    outputs.append(out[:n])
    if progress is not None:
      progress(done + n)

  for t, frame in enumerate(frames):
    frame = np.asarray(frame)
    if shape is None:
      shape = frame.shape
      if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
        raise ValueError(
          f"{source}: frame 0 is {frame.shape} {frame.dtype}, expected (H, W, 3) uint8 RGB"
        )
      _check_visible(boxes, frame.shape[:2], source)
    elif frame.shape != shape or frame.dtype != np.uint8:
      raise ValueError(
        f"{source}: frame {t} is {frame.shape} {frame.dtype}, but frame 0 is {shape} uint8"
      )
    if t >= total:
      raise ValueError(f"{source}: more frames than the {total} boxes")
    batch.append(frame)
    if len(batch) == batch_size:
      run(batch, done)
      done, batch = done + batch_size, []
  if batch:
    run(batch, done)
    done += len(batch)
  if done != total:
    raise ValueError(f"{source}: {done} frames, but {total} boxes (one box per frame)")
  return np.concatenate([np.asarray(o) for o in outputs]).astype(np.float32)


def _check_visible(boxes: np.ndarray, size: tuple[int, int], source: str) -> None:
  """Refuse boxes that all miss the frame; warn, with the count, when some do.

  A box wholly outside the frame crops nothing but the zero padding: its feature describes a black
  image, not the person, and a model fed it is silently blind on those frames (issue 28).
  """
  rows, cols = size
  x1, y1, x2, y2 = boxes.T
  outside = (x2 <= 0) | (y2 <= 0) | (x1 >= cols) | (y1 >= rows)
  if not outside.any():
    return
  first = np.flatnonzero(outside)[:5].tolist()
  where = f"boxes entirely outside the {cols} x {rows} (width x height) frames"
  if outside.all():
    raise ValueError(
      f"{source}: all {len(boxes)} {where} (box 0 is {boxes[0].tolist()}): boxes of another "
      "video, or of another resolution?"
    )
  warnings.warn(
    f"{source}: {int(outside.sum())} of {len(boxes)} frames have {where} (frames {first}"
    f"{', ...' if outside.sum() > len(first) else ''}): their features describe black crops",
    stacklevel=3,
  )


def save_features(path, features, *, inside=None) -> None:
  """Write ``(T, F)`` features as a float32 ``.npy`` atomically (``prepare`` reads
  ``feature_hrnet.npy`` in a sequence folder as the release's ``feature_hrnet.pth``).

  The file stays inside ``inside`` (default: the folder ``path`` names it in): a symlink on the
  way, or ``path`` itself being one, that leads out of that folder is refused rather than
  replaced or written through (``_files.check_inside``), nothing written.

  Raises:
    ValueError: features not ``(T, F)``.
    OutsideFolderError: (a ``ValueError``) naming ``path``, the link and the folder.
  """
  features = np.asarray(features, np.float32)
  if features.ndim != 2:
    raise ValueError(f"features must have shape (T, F), got {features.shape}")
  buffer = io.BytesIO()
  np.save(buffer, features)
  folder = os.path.dirname(os.path.abspath(path)) if inside is None else inside
  atomic_write_bytes(path, buffer.getvalue(), inside=folder)
