"""RGB frames from a folder of images or a video file, one at a time (a recording never has to fit
in memory), and the per-frame person boxes.

Images are read with Pillow, videos with PyAV
(``pip install 'frappe_jax[video]'``), imported only when a video is opened. A folder's frames
are its ``.png`` / ``.jpg`` / ``.jpeg`` files sorted by name, as the release sorts
``color/*.png`` (so frame numbers must be zero-padded).
"""

import os
import pathlib
from collections.abc import Iterator

import numpy as np

from frappe_jax._pickle import load_npy

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# The release's bbox.npy rows: [frame, x1, y1, x2, y2, score, 0.99, 0] (its gen_bbox.py).
RELEASE_BOX_COLUMNS = 8


class Frames:
  """The frames of a recording, decoded lazily: iterate for ``(H, W, 3)`` uint8 RGB arrays.

  Attributes:
    source: the folder or video file.
    count: the number of frames, or None when a video's header does not say.
  """

  def __init__(self, source: str, count: int | None, reader):
    self.source, self.count, self._reader = source, count, reader

  def __iter__(self) -> Iterator[np.ndarray]:
    return self._reader()


def open_frames(path) -> Frames:
  """The frames of an image folder or a video file.

  Raises:
    FileNotFoundError: when ``path`` does not exist.
    ValueError: naming the path: a folder without images, a file that is not a decodable video
      (also raised while iterating, naming the frame), an image that cannot be read.
    ImportError: a video without PyAV installed (the message says how to install it).
  """
  path = pathlib.Path(path)
  if path.is_dir():
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
      raise ValueError(f"{path}: no {'/'.join(IMAGE_SUFFIXES)} images in the folder")
    return Frames(str(path), len(files), lambda: (_read_image(f) for f in files))
  if not path.exists():
    raise FileNotFoundError(f"{path}: no such video file or image folder")
  return _open_video(path)


def _read_image(path: pathlib.Path) -> np.ndarray:
  from PIL import Image

  try:
    with Image.open(path) as image:
      return np.asarray(image.convert("RGB"))
  except (OSError, ValueError) as e:
    raise ValueError(f"{path}: cannot read the image ({e})") from e


def _open_video(path: pathlib.Path) -> Frames:
  try:
    import av
  except ImportError as e:
    raise ImportError(
      f"{path}: reading a video file needs PyAV: pip install 'frappe_jax[video]' (or pass a "
      "folder of images)"
    ) from e
  source = os.fspath(path)
  try:
    with av.open(source) as container:
      if not container.streams.video:
        raise ValueError(f"{source}: the file has no video stream")
      count = container.streams.video[0].frames or None
  except av.error.FFmpegError as e:
    raise ValueError(f"{source}: not a video file that can be decoded ({e})") from e

  def frames():
    index = 0
    try:
      with av.open(source) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
          yield frame.to_ndarray(format="rgb24")
          index += 1
    except av.error.FFmpegError as e:
      raise ValueError(f"{source}: decoding failed at frame {index} ({e})") from e

  return Frames(source, count, frames)


def read_boxes(path) -> np.ndarray:
  """Per-frame person boxes from a ``.npy`` file, missing ones filled (``fill_missing_boxes``).

  Args:
    path: ``(T, 4)`` boxes ``(x1, y1, x2, y2)`` in pixels, all-NaN rows for frames without a
      box; or the release's ``bbox.npy``, ``(T, 8)`` rows ``[frame, x1, y1, x2, y2, score, ...]``
      with ``frame = 0 .. T-1``.

  Returns:
    ``(T, 4)`` float32 boxes.

  Raises:
    ValueError: naming the file and field: not a numeric ``.npy``, the wrong shape, and what
      ``fill_missing_boxes`` refuses.
  """
  source = os.fspath(path)
  boxes = load_npy(source, field="boxes")
  if not (np.issubdtype(boxes.dtype, np.floating) or np.issubdtype(boxes.dtype, np.integer)):
    raise ValueError(f"{source}: field 'boxes' has dtype {boxes.dtype}, expected numbers")
  if boxes.ndim == 2 and boxes.shape[1] == RELEASE_BOX_COLUMNS:
    if not np.array_equal(boxes[:, 0], np.arange(len(boxes))):
      raise ValueError(
        f"{source}: field 'boxes' has {RELEASE_BOX_COLUMNS} columns, but column 0 is not the "
        "frame index 0 .. T-1 of the release's bbox.npy rows"
      )
    boxes = boxes[:, 1:5]
  if boxes.ndim != 2 or boxes.shape[1] != 4 or len(boxes) == 0:
    raise ValueError(
      f"{source}: field 'boxes' has shape {boxes.shape}, expected (T, 4) rows x1, y1, x2, y2 "
      f"(or the release's (T, {RELEASE_BOX_COLUMNS}) bbox.npy)"
    )
  return fill_missing_boxes(boxes, source)


def fill_missing_boxes(boxes, source: str = "boxes") -> np.ndarray:
  """Boxes with each missing (all-NaN) row replaced by the last box before it.

  The release's detector step does the same (``gen_bbox.py``); frames before the first box take
  the first box (the release gives them a zero box, which its crop cannot use).

  Args:
    boxes: ``(T, 4)`` ``(x1, y1, x2, y2)`` in pixels.
    source: the file name for errors.

  Returns:
    ``(T, 4)`` float32 boxes.

  Raises:
    ValueError: naming ``source``: not ``(T, 4)``, every row missing, a row partly NaN or
      infinite, or a box with ``x2 <= x1`` or ``y2 <= y1``.
  """
  boxes = np.asarray(boxes, np.float64)
  if boxes.ndim != 2 or boxes.shape[1] != 4:
    raise ValueError(f"{source}: field 'boxes' has shape {boxes.shape}, expected (T, 4)")
  missing = np.isnan(boxes).all(axis=1)
  if missing.all():
    raise ValueError(f"{source}: field 'boxes' has no box at all (every row is NaN)")
  bad = ~missing & ~np.isfinite(boxes).all(axis=1)
  if bad.any():
    t = int(np.argmax(bad))
    raise ValueError(
      f"{source}: field 'boxes' row {t} is {boxes[t].tolist()}: a box is four finite numbers, "
      "a frame without one a row of NaN"
    )
  empty = ~missing & ((boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1]))
  if empty.any():
    t = int(np.argmax(empty))
    raise ValueError(
      f"{source}: field 'boxes' row {t} is {boxes[t].tolist()}: expected x1 < x2 and y1 < y2"
    )
  present = np.flatnonzero(~missing)
  # For each frame the latest present row at or before it, or the first present row.
  last = np.maximum.accumulate(np.where(missing, -1, np.arange(len(boxes))))
  return boxes[np.where(last < 0, present[0], last)].astype(np.float32)
