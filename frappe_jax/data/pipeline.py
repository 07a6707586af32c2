"""The input pipeline: windows of a prepared dataset as the batches of docs/data.md#the-batch
(Grain).

A prepared dataset (written by ``frappe_jax.data.prepare``, module ``data/convert.py``) is a directory of ``.npy`` arrays with
one row per frame (``pressure``, ``theta``, ``transl``, ``joints``, ``contact``, optional
``image_features`` and ``frames``) or per sequence (``betas``, ``mass``, ``cam_R``, ``cam_T``), and
an ``index.json`` saying which rows belong to which sequence. Everything is read through
``np.load(mmap_mode="r")``: only the rows of the windows asked for are ever read.

Windows: a sequence of ``L`` frames is cut into windows of ``window`` frames starting at
``0, stride, 2 stride, ...`` up to the first start whose window reaches the end of the sequence,
so the windows cover every frame and the last one (or the only one, when ``L < window``) may run
past the end: its missing frames are zero with ``mask`` False. With ``window = stride = 20`` these
are the published non-overlapping windows; evaluation uses ``stride = 10`` (docs/data.md#windows).

A window is a dict of NumPy arrays with the shapes of docs/data.md#the-batch less the batch axis,
``T = window``: ``pressure`` uint8 ``(T, H, W)`` in raw sensor units (it stays uint8 until the
device), ``image_features`` float32 ``(T, F)`` and ``frames`` uint8 ``(T, h, w)`` when the dataset
has them, ``theta`` float32 ``(T, 24, 3)`` axis-angle, ``transl`` float32 ``(T, 3)`` metres,
``joints`` float32 ``(T, 24, 3)`` metres, ``contact`` float32 ``(T, 10)`` 0/1, ``betas`` float32
``(10,)``, ``mass`` float32 ``()`` kg, ``cam_R`` float32 ``(3, 3)``, ``cam_T`` float32 ``(3,)``,
``mask`` bool ``(T,)``, ``seq_id`` int32 ``()`` (the sequence's position in
``PreparedDataset.sequences``) and ``start`` int32 ``()`` (its first frame within the sequence). A
batch (``WindowSource.read``, the pipelines) stacks windows along a leading ``B``.
"""

import copy
import dataclasses
import functools
import os

import grain
import jax
import numpy as np

from frappe_jax._pickle import NpzArchive, read_json
from frappe_jax.mat import MatGeometry, get_geometry, validate_frames
from frappe_jax.render.camera import default_camera

FORMAT = "frappe_prepared"
VERSION = 1
SPLITS = ("train", "val")
NUM_JOINTS = 24
NUM_CONTACT = 10
NUM_BETAS = 10
# The filler windows that complete the last evaluation batch belong to no sequence.
FILLER_SEQ_ID = -1

# Per-frame arrays always present: name -> (dtype on disk, shape after the frame axis).
_FRAME_ARRAYS = {
  "theta": (np.float32, (NUM_JOINTS, 3)),
  "transl": (np.float32, (3,)),
  "joints": (np.float32, (NUM_JOINTS, 3)),
  "contact": (np.uint8, (NUM_CONTACT,)),
}
# Per-sequence arrays: name -> (dtype on disk, shape after the sequence axis).
_SEQUENCE_ARRAYS = {
  "betas": (np.float32, (NUM_BETAS,)),
  "mass": (np.float32, ()),
  "cam_R": (np.float32, (3, 3)),
  "cam_T": (np.float32, (3,)),
}


@dataclasses.dataclass(frozen=True)
class SequenceInfo:
  """One sequence of a prepared dataset: frames ``offset .. offset + length - 1`` of its arrays."""

  name: str
  subject: str
  motion: str
  split: str
  offset: int
  length: int


def _is_int(value) -> bool:
  return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _check_int(value, name, minimum, where) -> int:
  if not _is_int(value) or value < minimum:
    raise ValueError(f"{where}: {name} must be an int >= {minimum}, got {value!r}")
  return int(value)


class PreparedDataset:
  """A prepared dataset directory, validated on opening, its arrays memory-mapped.

  Opening reads ``index.json`` and the ``.npy`` headers only. Pickling (Grain worker processes)
  carries the path and the parsed index but no array: each process maps the files again, where
  pickling a ``np.memmap`` would copy the whole array.

  Args:
    path: the directory holding ``index.json`` and the arrays.

  Raises:
    FileNotFoundError: the directory, ``index.json`` or a required array is missing.
    ValueError: a field of the index, or an array's shape or dtype, is not what the format says;
      the message names the file and the field.
  """

  def __init__(self, path):
    self._path = os.fspath(path)
    index_path = os.path.join(self._path, "index.json")
    if not os.path.isfile(index_path):
      raise FileNotFoundError(f"prepared dataset {self._path!r}: no index.json")
    index = read_json(index_path)
    self._index = index
    self._parse_index(index, index_path)
    self._arrays = {}
    for name in self.frame_array_names + tuple(_SEQUENCE_ARRAYS):
      self.array(name)  # validates every header now, not at the first batch

  def _parse_index(self, index, where) -> None:
    if not isinstance(index, dict):
      raise ValueError(f"{where}: expected a JSON object, got {type(index).__name__}")
    if index.get("format") != FORMAT:
      raise ValueError(f"{where}: format must be {FORMAT!r}, got {index.get('format')!r}")
    if index.get("version") != VERSION:
      raise ValueError(f"{where}: version must be {VERSION}, got {index.get('version')!r}")
    self._num_frames = _check_int(index.get("num_frames"), "num_frames", 1, where)
    sequences = index.get("sequences")
    if not isinstance(sequences, list) or not sequences:
      raise ValueError(f"{where}: sequences must be a non-empty list, got {sequences!r}")
    parsed = []
    for i, seq in enumerate(sequences):
      field = f"sequences[{i}]"
      if not isinstance(seq, dict):
        raise ValueError(f"{where}: {field} must be an object, got {seq!r}")
      for key in ("name", "subject", "motion"):
        if not isinstance(seq.get(key), str):
          raise ValueError(f"{where}: {field}.{key} must be a string, got {seq.get(key)!r}")
      if seq.get("split") not in SPLITS:
        raise ValueError(
          f"{where}: {field}.split must be one of {SPLITS}, got {seq.get('split')!r}"
        )
      offset = _check_int(seq.get("offset"), f"{field}.offset", 0, where)
      length = _check_int(seq.get("length"), f"{field}.length", 1, where)
      if offset + length > self._num_frames:
        raise ValueError(
          f"{where}: {field} (offset {offset}, length {length}) runs past "
          f"num_frames = {self._num_frames}"
        )
      parsed.append(
        SequenceInfo(seq["name"], seq["subject"], seq["motion"], seq["split"], offset, length)
      )
    self._sequences = tuple(parsed)
    try:
      self._geometry = get_geometry(index.get("geometry"))
    except (TypeError, ValueError) as e:
      raise ValueError(f"{where}: geometry: {e}") from None
    feature_dim = index.get("feature_dim")
    self._feature_dim = (
      None if feature_dim is None else _check_int(feature_dim, "feature_dim", 1, where)
    )
    frame_shape = index.get("frame_shape")
    if frame_shape is not None:
      if (
        not isinstance(frame_shape, list)
        or len(frame_shape) != 2
        or not all(_is_int(v) and v > 0 for v in frame_shape)
      ):
        raise ValueError(
          f"{where}: frame_shape must be null or [h, w] of positive ints, got {frame_shape!r}"
        )
      frame_shape = tuple(int(v) for v in frame_shape)
    self._frame_shape = frame_shape
    body_model = index.get("body_model")
    if not isinstance(body_model, dict) or not isinstance(body_model.get("name"), str):
      raise ValueError(
        f"{where}: body_model must be an object with a string name, got {body_model!r}"
      )
    for key in ("synthetic", "model_mismatch"):
      if not isinstance(index.get(key), bool):
        raise ValueError(f"{where}: {key} must be true or false, got {index.get(key)!r}")

  def __getstate__(self):
    state = dict(self.__dict__)
    state["_arrays"] = {}
    return state

  @property
  def path(self) -> str:
    return self._path

  @property
  def index(self) -> dict:
    """The parsed ``index.json`` (a copy)."""
    return copy.deepcopy(self._index)

  @property
  def num_frames(self) -> int:
    return self._num_frames

  @property
  def sequences(self) -> tuple[SequenceInfo, ...]:
    return self._sequences

  @property
  def geometry(self) -> MatGeometry:
    return self._geometry

  @property
  def feature_dim(self) -> int | None:
    """``F`` of ``image_features``, or None when the dataset has no features."""
    return self._feature_dim

  @property
  def frame_shape(self) -> tuple[int, int] | None:
    """``(h, w)`` of ``frames``, or None when the dataset has no frames."""
    return self._frame_shape

  @property
  def synthetic(self) -> bool:
    """Generated data (results on it are labelled SYNTHETIC)."""
    return self._index["synthetic"]

  @property
  def body_model(self) -> dict:
    """``{"name", "sha256"}`` of the body model the ``joints`` were computed with."""
    return dict(self._index["body_model"])

  @property
  def frame_array_names(self) -> tuple[str, ...]:
    """The per-frame arrays this dataset has, in batch order."""
    names = ["pressure"]
    if self._feature_dim is not None:
      names.append("image_features")
    if self._frame_shape is not None:
      names.append("frames")
    return tuple(names) + tuple(_FRAME_ARRAYS)

  def split(self, name) -> tuple[int, ...]:
    """Positions in ``sequences`` of the sequences of split ``name`` ("train" or "val")."""
    if name not in SPLITS:
      raise ValueError(f"split must be one of {SPLITS}, got {name!r}")
    return tuple(i for i, s in enumerate(self._sequences) if s.split == name)

  def _spec(self, name):
    """``(dtype, full shape)`` the format prescribes for array ``name``."""
    num_seq = len(self._sequences)
    if name == "pressure":
      return np.uint8, (self._num_frames, *self._geometry.shape)
    if name == "image_features" and self._feature_dim is not None:
      return np.float32, (self._num_frames, self._feature_dim)
    if name == "frames" and self._frame_shape is not None:
      return np.uint8, (self._num_frames, *self._frame_shape)
    if name in _FRAME_ARRAYS:
      dtype, tail = _FRAME_ARRAYS[name]
      return dtype, (self._num_frames, *tail)
    if name in _SEQUENCE_ARRAYS:
      dtype, tail = _SEQUENCE_ARRAYS[name]
      return dtype, (num_seq, *tail)
    raise ValueError(
      f"prepared dataset {self._path!r} has no array {name!r}; it has "
      f"{list(self.frame_array_names + tuple(_SEQUENCE_ARRAYS))}"
    )

  def array(self, name) -> np.ndarray:
    """The read-only memory map of ``<path>/<name>.npy``, opened (and checked) on first use."""
    mm = self._arrays.get(name)
    if mm is None:
      dtype, shape = self._spec(name)
      file = os.path.join(self._path, f"{name}.npy")
      if not os.path.isfile(file):
        raise FileNotFoundError(f"prepared dataset {self._path!r}: missing {name}.npy")
      try:
        mm = np.load(file, mmap_mode="r", allow_pickle=False)
      except ValueError as e:
        raise ValueError(f"{file}: not a plain .npy array ({e})") from None
      if mm.dtype != dtype or mm.shape != shape:
        raise ValueError(
          f"{file}: expected {np.dtype(dtype).name} {shape}, got {mm.dtype.name} {mm.shape}"
        )
      self._arrays[name] = mm
    return mm

  def mean_pose(self) -> dict:
    """``mean_pose.npz``: ``pose6d`` float32 ``(24, 6)`` and ``transl`` float32 ``(3,)`` metres,
    the training split's mean pose (6D, interleaved) and mean translation."""
    file = os.path.join(self._path, "mean_pose.npz")
    if not os.path.isfile(file):
      raise FileNotFoundError(f"prepared dataset {self._path!r}: missing mean_pose.npz")
    with NpzArchive(file) as npz:  # np.load would allocate what a member's header claims
      out = {}
      for key, shape in (("pose6d", (NUM_JOINTS, 6)), ("transl", (3,))):
        value = npz[key] if key in npz.files else None
        if value is None or value.shape != shape or value.dtype != np.float32:
          got = "nothing" if value is None else f"{value.dtype.name} {value.shape}"
          raise ValueError(f"{file}: {key} must be float32 {shape}, got {got}")
        out[key] = value
    return out


class InMemoryDataset:
  """Recordings held in memory with the reading interface of a ``PreparedDataset``, so that
  ``WindowSource`` and the evaluation windows run on them: prediction on data without ground
  truth. The per-frame arrays are the ones given (``frame_array_names``: model inputs, or their
  per-frame features); per sequence it holds ``betas``, ``cam_R`` / ``cam_T`` and ``mass`` (NaN:
  unknown).

  Read it with ``split=None`` (recordings have no split).

  Args:
    sequences: one mapping per recording: per-frame arrays ``(L, ...)`` under any names (every
      recording the same names, e.g. ``pressure`` uint8 ``(L, H, W)``), plus optionally
      ``betas`` ``(10,)`` (default zeros), ``cam_R`` ``(3, 3)`` / ``cam_T`` ``(3,)`` (default: the
      frontal camera) and ``name`` (default ``"0"``, ``"1"``, ...).
    geometry: the mat geometry (``pressure`` frames, when given, must fit it); None: none.
    path: a label for messages.
  """

  _PER_SEQUENCE = ("betas", "cam_R", "cam_T", "name")

  def __init__(self, sequences, geometry=None, *, path="<in memory>"):
    sequences = list(sequences)
    if not sequences:
      raise ValueError(f"{path}: InMemoryDataset needs at least one sequence")
    self._path = str(path)
    self._geometry = None if geometry is None else get_geometry(geometry)
    names = tuple(k for k in sequences[0] if k not in self._PER_SEQUENCE)
    if not names or any(
      tuple(k for k in s if k not in self._PER_SEQUENCE) != names for s in sequences
    ):
      raise ValueError(f"{path}: every sequence must carry the same per-frame arrays ({names})")
    self.frame_array_names = names
    frames = {k: [np.asarray(s[k]) for s in sequences] for k in names}
    lengths = [a.shape[0] if a.ndim else 0 for a in frames[names[0]]]
    for k, arrays in frames.items():
      if [a.shape[0] if a.ndim else 0 for a in arrays] != lengths or 0 in lengths:
        raise ValueError(f"{path}: {k} must have one row per frame, as many as {names[0]}")
    self._arrays = {k: np.concatenate(v) for k, v in frames.items()}
    if self._geometry is not None and "pressure" in self._arrays:
      validate_frames(self._geometry, self._arrays["pressure"].shape, source=self._path)
    camera = default_camera()
    per_seq = {
      "betas": [s.get("betas", np.zeros(NUM_BETAS)) for s in sequences],
      "mass": [np.nan] * len(sequences),
      "cam_R": [s.get("cam_R", camera.R) for s in sequences],
      "cam_T": [s.get("cam_T", camera.T) for s in sequences],
    }
    for k, (_, tail) in _SEQUENCE_ARRAYS.items():
      self._arrays[k] = np.asarray(per_seq[k], np.float32).reshape(len(sequences), *tail)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    self._sequences = tuple(
      SequenceInfo(str(s.get("name", i)), "", "", "val", int(o), int(n))
      for i, (s, o, n) in enumerate(zip(sequences, offsets, lengths))
    )

  path = property(lambda self: self._path)
  sequences = property(lambda self: self._sequences)
  geometry = property(lambda self: self._geometry)
  num_frames = property(lambda self: int(sum(s.length for s in self._sequences)))

  @property
  def feature_dim(self) -> int | None:
    a = self._arrays.get("image_features")
    return None if a is None else int(a.shape[1])

  @property
  def frame_shape(self) -> tuple[int, int] | None:
    a = self._arrays.get("frames")
    return None if a is None else tuple(a.shape[1:])

  def array(self, name) -> np.ndarray:
    if name not in self._arrays:
      raise ValueError(f"{self._path} holds no {name!r} (it has {sorted(self._arrays)})")
    return self._arrays[name]


def window_starts(length, window, stride) -> np.ndarray:
  """Starts (frames) of the windows covering a sequence of ``length`` frames; int64 ``(n,)``.

  ``0, stride, ...`` up to the first start whose window reaches the last frame, e.g. lengths
  45, 20, 7 with ``window = stride = 20`` give ``[0, 20, 40]``, ``[0]``, ``[0]``.
  """
  extra = max(0, -(-(length - window) // stride))  # ceil((length - window) / stride), >= 0
  return np.arange(extra + 1, dtype=np.int64) * stride


class WindowSource(grain.sources.RandomAccessDataSource):
  """The windows of one split as a random-access Grain source: index -> window dict.

  Windows are ordered by sequence (in ``dataset.sequences`` order), then by start. ``read``
  gathers a whole batch of windows at once (one NumPy gather per array, no per-window copies);
  ``source[i]`` is ``read([i])`` without the batch axis.

  Args:
    dataset: a ``PreparedDataset``, the path of one, or an ``InMemoryDataset``.
    split: "train", "val", or None for every sequence.
    window: ``T``, frames per window.
    stride: frames between window starts, ``1 <= stride <= window`` (larger would skip frames).

  Attributes:
    windows: int64 ``(num_windows, 2)``: ``(seq_id, start)`` of each window.
  """

  def __init__(self, dataset, split="train", window=20, stride=20):
    if isinstance(dataset, (str, os.PathLike)):
      dataset = PreparedDataset(dataset)
    self.dataset = dataset
    self.window = _check_int(window, "window", 1, "WindowSource")
    self.stride = _check_int(stride, "stride", 1, "WindowSource")
    if self.stride > self.window:
      raise ValueError(
        f"WindowSource: stride ({stride}) must not exceed window ({window}), or "
        f"frames between windows would never be seen"
      )
    seq_ids = tuple(range(len(dataset.sequences))) if split is None else dataset.split(split)
    if not seq_ids:
      raise ValueError(f"prepared dataset {dataset.path!r} has no {split!r} sequences")
    self.split = split
    rows = [
      np.stack([np.full_like(s, i), s], axis=1)
      for i in seq_ids
      for s in [window_starts(dataset.sequences[i].length, self.window, self.stride)]
    ]
    self.windows = np.concatenate(rows)
    self._offsets = np.array([s.offset for s in dataset.sequences], np.int64)
    self._lengths = np.array([s.length for s in dataset.sequences], np.int64)

  def __len__(self) -> int:
    return len(self.windows)

  def __repr__(self) -> str:
    return (
      f"WindowSource({self.dataset.path!r}, split={self.split!r}, window={self.window}, "
      f"stride={self.stride}, {len(self)} windows)"
    )

  def __getitem__(self, index) -> dict:
    if not 0 <= index < len(self):
      raise IndexError(f"window index {index} out of range for {len(self)} windows")
    return {k: v[0] for k, v in self.read(np.array([index])).items()}

  def read(self, indices) -> dict:
    """The batch of windows ``indices`` (``(B,)`` ints; a negative one gives a filler window).

    A filler window (evaluation's last batch) has zero arrays, ``mask`` all False and ``seq_id``
    ``FILLER_SEQ_ID``.

    Returns:
      The batch (docs/data.md#the-batch): a dict of NumPy arrays with leading axis ``B``.
    """
    indices = np.asarray(indices, np.int64)
    filler = indices < 0
    seq_id, start = self.windows[np.where(filler, 0, indices)].T
    frame = start[:, None] + np.arange(self.window)  # (B, T) within the sequence
    length = self._lengths[seq_id][:, None]
    mask = (frame < length) & ~filler[:, None]
    # Frames past the end read the sequence's last frame and are then zeroed: one gather per
    # array, never a row outside the sequence.
    rows = self._offsets[seq_id][:, None] + np.minimum(frame, length - 1)
    out = {}
    for name in self.dataset.frame_array_names:
      value = self.dataset.array(name)[rows]
      value[~mask] = 0
      # contact is stored as uint8 0/1; pressure and frames stay uint8 until the device.
      out[name] = value.astype(np.float32) if name == "contact" else value
    for name in _SEQUENCE_ARRAYS:
      value = self.dataset.array(name)[seq_id]
      value[filler] = 0
      out[name] = value
    out["mask"] = mask
    out["seq_id"] = np.where(filler, FILLER_SEQ_ID, seq_id).astype(np.int32)
    out["start"] = np.where(filler, 0, start).astype(np.int32)
    return out


def _shard(shard_index, shard_count) -> tuple[int, int]:
  if shard_index is None and shard_count is None:
    return jax.process_index(), jax.process_count()
  if shard_index is None or shard_count is None:
    raise ValueError(
      "give both shard_index and shard_count, or neither (then the JAX process "
      f"index and count are used); got {shard_index!r} and {shard_count!r}"
    )
  count = _check_int(shard_count, "shard_count", 1, "make_train_dataset")
  index = _check_int(shard_index, "shard_index", 0, "make_train_dataset")
  if index >= count:
    raise ValueError(
      f"make_train_dataset: shard_index must be < shard_count = {count}, got {index}"
    )
  return index, count


def _read_rows(source, rows, indices) -> dict:
  # A module-level function, not a lambda: Grain's worker processes pickle the pipeline.
  return source.read(indices[rows])


def make_train_dataset(
  dataset,
  *,
  batch_size=64,
  window=20,
  stride=20,
  seed=0,
  shuffle=True,
  num_epochs=None,
  worker_count=0,
  shard_index=None,
  shard_count=None,
  drop_remainder=True,
  read_threads=4,
  read_buffer=8,
  split="train",
  worker_buffer=2,
) -> grain.IterDataset:
  """The training windows as a Grain ``IterDataset`` of batches (docs/data.md#the-batch).

  Every process shuffles the split's whole window list with ``seed`` (a new permutation each
  epoch, the same on every run and every process) and batches ``batch_size`` consecutive windows
  of that stream, across epoch boundaries: the global batches. This process then reads its rows
  of each, ``shard_index * b`` to ``(shard_index + 1) * b`` with ``b = batch_size / shard_count``,
  so the sequence of global batches, and the training run, do not depend on the process count.
  The shuffle and the batching act on window indices; each process's rows are read in one gather.

  Args:
    dataset: a ``PreparedDataset`` or its path.
    batch_size: windows per global batch, ``B`` (a multiple of ``shard_count``); this process
      yields ``B / shard_count`` of them.
    window, stride: as in ``WindowSource``.
    seed: the shuffle seed, ``0 <= seed < 2**32``. Grain seeds epoch ``e`` with ``base + e``, so
      ``base`` is a hash of ``seed``: runs with seeds 0 and 1 do not share shifted epoch orders.
    shuffle: False keeps the window order (sequence, then start).
    num_epochs: passes over the windows, or None for an endless stream.
    worker_count: Grain worker processes (``mp_prefetch``); 0 reads in this process, which on a
      2-core machine is the fastest (docs/design.md#speed-settings).
    shard_index, shard_count: this process's rows of each global batch; both None means
      ``jax.process_index()`` of ``jax.process_count()``. The global batch's rows lie on the
      devices in process order (``shard_batch``), as on JAX's default mesh.
    drop_remainder: drop a last, incomplete batch (only reached with ``num_epochs``; with
      several shards it must be True, as an incomplete global batch has no even split).
    read_threads, read_buffer: threads reading batches in each process and the batches they
      read ahead (``grain.ReadOptions``).
    split: the split to read.
    worker_buffer: batches each worker process prepares ahead.

  Returns:
    An ``IterDataset``; ``iter()`` of it gives a checkpointable iterator (``get_state`` /
    ``set_state``, ``grain.checkpoint.CheckpointSave`` / ``CheckpointRestore``). A state resumes
    only a pipeline built with the same arguments, ``worker_count`` included (its layout holds
    one entry per worker).
  """
  source = WindowSource(dataset, split=split, window=window, stride=stride)
  index, count = _shard(shard_index, shard_count)
  batch_size = _check_int(batch_size, "batch_size", 1, "make_train_dataset")
  worker_count = _check_int(worker_count, "worker_count", 0, "make_train_dataset")
  if num_epochs is not None:
    num_epochs = _check_int(num_epochs, "num_epochs", 1, "make_train_dataset")
  if batch_size % count:
    raise ValueError(
      f"make_train_dataset: batch_size ({batch_size}, the global batch) must divide by "
      f"shard_count ({count})"
    )
  if count > 1 and num_epochs is not None and not drop_remainder:
    raise ValueError(
      f"make_train_dataset: drop_remainder=False with shard_count {count}: a last, incomplete "
      f"global batch cannot be split evenly between the shards; pass drop_remainder=True"
    )
  ds = grain.MapDataset.range(len(source))
  if shuffle:
    ds = ds.shuffle(seed=int(np.random.SeedSequence(seed).generate_state(1)[0] >> 1))
  rows = slice(index * (batch_size // count), (index + 1) * (batch_size // count))
  ds = ds.repeat(num_epochs).batch(batch_size, drop_remainder=drop_remainder)
  ds = ds.map(functools.partial(_read_rows, source, rows))
  it_ds = ds.to_iter_dataset(
    grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=read_buffer)
  )
  if worker_count > 0:
    it_ds = it_ds.mp_prefetch(
      grain.MultiprocessingOptions(num_workers=worker_count, per_worker_buffer_size=worker_buffer)
    )
  return it_ds


def make_train_iterator(dataset, **kwargs) -> grain.DatasetIterator:
  """``iter(make_train_dataset(dataset, **kwargs))``: the checkpointable batch iterator.

  Resuming: build a new iterator with the same arguments and ``set_state(old.get_state())``
  (or restore it through ``grain.checkpoint.CheckpointRestore``); it yields exactly the batches
  the old one would have yielded next.
  """
  return iter(make_train_dataset(dataset, **kwargs))


def make_eval_windows(
  dataset, split="val", window=20, stride=10, batch_size=64
) -> grain.MapDataset:
  """Every window of ``split`` in order (sequence, then start), batched, none dropped.

  The last batch is completed with filler windows (``mask`` all False, arrays zero, ``seq_id``
  ``FILLER_SEQ_ID``), so every batch has ``batch_size`` windows and one compiled shape.

  Returns:
    A ``grain.MapDataset`` of batches: ``len()`` of it is the number of batches, ``ds[i]`` is
    batch ``i``, and iterating it (or ``ds.to_iter_dataset(grain.ReadOptions(...))``) reads
    ahead in threads.
  """
  source = WindowSource(dataset, split=split, window=window, stride=stride)
  batch_size = _check_int(batch_size, "batch_size", 1, "make_eval_windows")
  padded = -(-len(source) // batch_size) * batch_size
  indices = np.where(np.arange(padded) < len(source), np.arange(padded), -1)
  return grain.MapDataset.source(indices).batch(batch_size).map(source.read)


# World -> camera rotation of the default frontal camera (docs/conventions.md#cameras):
# x -> x, z -> -y, y -> z.
_FRONTAL_R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)


def random_batch(
  batch_size, window, frame_shape, *, feature_dim=None, lengths=None, seed=0
) -> dict:
  """A random batch of the docs/data.md#the-batch layout, for shapes, benchmarks and tests.

  Values are noise of plausible scale, not motion: pressure uniform uint8, poses ~N(0, 0.3) rad,
  translations ~N(0, 0.3) m, a third of the contact labels set, betas ~N(0, 0.5), the default
  frontal camera. Padded frames are zero with ``mask`` False.

  Args:
    batch_size, window: ``B`` and ``T``.
    frame_shape: ``(H, W)`` of the pressure frames.
    feature_dim: adds ``image_features`` ``(B, T, F)`` when given.
    lengths: ``(B,)`` valid frames per window (default: all ``T``, the last window half).
    seed: the NumPy seed.

  Returns:
    A dict of NumPy arrays.
  """
  rng = np.random.default_rng(seed)
  b, t = int(batch_size), int(window)
  if lengths is None:
    lengths = np.full(b, t)
    lengths[-1] = t // 2
  lengths = np.asarray(lengths)
  if lengths.shape != (b,):
    raise ValueError(f"lengths must have shape ({b},), got {lengths.shape}")
  mask = np.arange(t)[None] < lengths[:, None]

  def per_frame(x):  # zero on padded frames
    return x * mask.reshape(mask.shape + (1,) * (x.ndim - 2))

  batch = {
    "pressure": per_frame(rng.integers(0, 256, (b, t, *frame_shape))).astype(np.uint8),
    "theta": per_frame(rng.normal(scale=0.3, size=(b, t, NUM_JOINTS, 3))).astype(np.float32),
    "transl": per_frame(rng.normal(scale=0.3, size=(b, t, 3))).astype(np.float32),
    "contact": per_frame(rng.random((b, t, NUM_CONTACT)) < 0.3).astype(np.float32),
    "betas": rng.normal(scale=0.5, size=(b, NUM_BETAS)).astype(np.float32),
    "cam_R": np.broadcast_to(_FRONTAL_R, (b, 3, 3)).copy(),
    "mask": mask,
    "seq_id": np.arange(b, dtype=np.int32),
    "start": np.zeros(b, np.int32),
  }
  if feature_dim is not None:
    features = rng.normal(size=(b, t, int(feature_dim)))
    batch["image_features"] = per_frame(features).astype(np.float32)
  return batch
