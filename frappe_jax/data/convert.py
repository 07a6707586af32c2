"""``prepare`` (``frappe-jax prepare``): convert a raw dataset once into memory-mappable arrays with an index.

The prepared form (docs/data.md#the-prepared-form) holds per-frame arrays (``pressure.npy``,
``theta.npy``, ``transl.npy``, ``joints.npy``, ``contact.npy``, optional ``image_features.npy`` and
``frames.npy``) in which each sequence is a contiguous block of rows, per-sequence arrays
(``betas.npy``, ``mass.npy``, ``cam_R.npy``, ``cam_T.npy``), ``mean_pose.npz`` and ``index.json``.
Training memory-maps the arrays and never loads whole sequences per epoch.

Conversion streams sequence by sequence: per-frame rows are appended to ``.npy`` files whose
header (a fixed 128 bytes) is completed once the row count is known, so no more than one raw
sequence is ever in memory. Ground-truth joints are recomputed with ``joints_only`` of the body
model in use (docs/data.md), jitted once and run in fixed-size chunks so sequence lengths never
recompile; the largest deviation from ``keypoints.npy`` is reported where a folder has one. A
folder without ``contact.npy`` gets the paper's contact rule (``mat.contact_labels``) on its
pressure and those joints (``derive_contact``); ``prepare`` says per sequence what it derived.

Model-mismatch rule (docs/data.md): the data's body model is the one ``frappe_synthetic.json``
records (name and ``body_model_sha256``). A recorded model other than the one in use, or the built-in
model on data that records none (the real release: its joints come from SMPL), is refused unless
``allow_model_mismatch=True``, and then ``index.json`` says ``"model_mismatch": true``.

Every file is written to a temporary directory inside the output, flushed to disk, then renamed
into place. A failure before that leaves an earlier prepared dataset in the directory untouched;
its ``index.json`` is removed just before the first rename and the new one is written last, so
an index never describes other arrays than its own. The temporary directory (``.prepare-<pid>-*``)
goes whatever happens, and one left by a killed run is removed by the next ``prepare`` into the
same output.
"""

import contextlib
import functools
import json
import os
import pathlib
import shutil
import struct
import tempfile
import time

import jax
import numpy as np

from .. import _checks, mat
from .._files import check_inside, fsync_dir, process_alive
from .._pickle import read_json_object
from ..body import (
  BODY_DENSITY,
  BodyModel,
  axis_angle_to_matrix,
  body_model_sha256,
  joints_only,
  map_frames,
  mesh_volume,
)
from ..body.builtin import NAME as BUILTIN_NAME
from .motionpro import (
  CONTACT_JOINTS,
  NUM_BETAS,
  SYNTHETIC_INCOMPLETE,
  SequencePath,
  find_sequences,
  layout_of,
  read_sequence,
  split_subjects,
)
from .pipeline import FORMAT, VERSION

__all__ = ["FORMAT", "VERSION", "derive_contact", "prepare", "sequences_of"]

_HEADER_BYTES = 128  # fixed .npy header: magic (6) + version (2) + length (2) + padded dict
_OPTIONAL = ("image_features", "frames")
_TMP_PREFIX = ".prepare-"  # + the writing process's pid + "-" + a random part
_PER_FRAME = ("pressure", "theta", "transl", "joints", "contact") + _OPTIONAL
# Every name prepare writes (or removes) in its output folder.
_OUTPUTS = tuple(f"{k}.npy" for k in (*_PER_FRAME, "betas", "mass", "cam_R", "cam_T")) + (
  "mean_pose.npz",
  "index.json",
)


# --------------------------------------------------------------------------- atomic files


class _RowWriter:
  """Appends rows of a fixed ``row_shape`` and dtype to a ``.npy`` file of unknown length."""

  def __init__(self, path: pathlib.Path, dtype, row_shape):
    self.path = path
    self.dtype = np.dtype(dtype)
    self.row_shape = tuple(int(n) for n in row_shape)
    self.rows = 0
    self.file = open(path, "xb")
    self.file.write(b"\0" * _HEADER_BYTES)

  def append(self, block: np.ndarray) -> None:
    self.file.write(np.ascontiguousarray(block, dtype=self.dtype).tobytes())
    self.rows += block.shape[0]

  def finish(self) -> None:
    header = {
      "descr": np.lib.format.dtype_to_descr(self.dtype),
      "fortran_order": False,
      "shape": (self.rows, *self.row_shape),
    }
    text = repr(header).encode("latin1").ljust(_HEADER_BYTES - 11) + b"\n"
    self.file.seek(0)
    self.file.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text)
    self.file.flush()
    os.fsync(self.file.fileno())
    self.file.close()


def _save_npy(path: pathlib.Path, array: np.ndarray) -> None:
  with open(path, "xb") as f:
    np.save(f, array)
    f.flush()
    os.fsync(f.fileno())


# --------------------------------------------------------------------------- body model


@jax.jit
def _joints_and_rotations(model, theta, transl, *, betas):
  """Ground-truth joints ``(C, 24, 3)`` and joint rotations ``(C, 24, 3, 3)`` of ``C`` frames."""
  return joints_only(model, betas, theta, transl), axis_angle_to_matrix(theta)


_volume = jax.jit(mesh_volume)


def fit_joints(body_model, seq, *, chunk_frames: int = 256) -> np.ndarray:
  """``(T, 24, 3)`` world joints of a ``Sequence``'s SMPL fit with ``body_model`` (metres)."""
  joints, _ = map_frames(
    _joints_and_rotations, body_model, seq.theta, seq.transl, chunk=chunk_frames, betas=seq.betas
  )
  return joints


@functools.partial(jax.jit, static_argnames="geometry")
def _contact_rule(_, pressure, joints, *, geometry):
  return mat.contact_labels(pressure, joints[:, list(CONTACT_JOINTS)], geometry)


def derive_contact(pressure, joints, geometry, *, chunk_frames: int = 256) -> np.ndarray:
  """The paper's contact labels of a sequence: ``mat.contact_labels`` on its readings and joints.

  Args:
    pressure: ``(T, H, W)`` raw readings.
    joints: ``(T, 24, 3)`` world joints in metres (the body model's, e.g. of the SMPL fit).
    geometry: the mat geometry (a ``MatGeometry``).
    chunk_frames: frames per jitted call (one compile for any length).

  Returns:
    ``(T, 10)`` float32 0/1 labels in ``CONTACT_JOINTS`` order (the release's columns).
  """
  labels = map_frames(_contact_rule, None, pressure, joints, chunk=chunk_frames, geometry=geometry)
  return labels.astype(np.float32)


def _chordal_mean(rot_sum: np.ndarray, count: float) -> np.ndarray:
  """``(J, 3, 3)`` summed rotations -> the per-joint chordal mean, projected to SO(3) by SVD."""
  u, _, vt = np.linalg.svd(rot_sum / count)
  d = np.sign(np.linalg.det(u @ vt))
  return u @ (vt * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[..., :, None])


def _check_model(root: pathlib.Path, meta: dict | None, used: dict, allow: bool) -> bool:
  """True when the data's body model differs from ``used``; raises unless ``allow``."""
  meta_path = root / "frappe_synthetic.json"
  recorded = None if meta is None else meta.get("body_model")
  if recorded is not None:
    if not (
      isinstance(recorded, dict)
      and all(isinstance(recorded.get(k), str) for k in ("name", "sha256"))
    ):
      raise ValueError(f"{meta_path}: field 'body_model' must be {{'name': str, 'sha256': str}}")
    recorded = {"name": recorded["name"], "sha256": recorded["sha256"]}
    if recorded == used:
      return False
    reason = (
      f"{meta_path} records body model {recorded['name']!r} (sha256 {recorded['sha256'][:12]}...) "
      f"but prepare uses {used['name']!r} (sha256 {used['sha256'][:12]}...)"
    )
  elif used["name"] == BUILTIN_NAME:
    reason = (
      f"the built-in body model {BUILTIN_NAME!r} was not used to make the data under {root} "
      "(no frappe_synthetic.json names it), so its ground-truth joints would not be the "
      "subjects' bodies; give the SMPL model file the data were fitted with"
    )
  else:
    return False
  if not allow:
    raise ValueError(
      f"body-model mismatch: {reason}. Pass allow_model_mismatch=True (--allow-model-mismatch) "
      "to prepare anyway; every table is then labelled with the mismatch"
    )
  return True


def incomplete_reason(path) -> str | None:
  """Why ``path`` is a half-written dataset, or None.

  An interrupted ``prepare`` leaves its ``.prepare-*`` temporary folder (or, killed while
  renaming, arrays without ``index.json``); an interrupted ``synth`` leaves
  ``frappe_synthetic.incomplete`` (``frappe_synthetic.json`` is written last).
  """
  path = pathlib.Path(path)
  if (path / SYNTHETIC_INCOMPLETE).exists():
    return (
      f"{path} is an incomplete synthetic dataset ({SYNTHETIC_INCOMPLETE} is still there: "
      "`frappe-jax synth` was interrupted before writing frappe_synthetic.json); run synth "
      "again into it or into an empty folder"
    )
  if (path / "index.json").is_file():
    return None
  leftovers = sorted(p.name for p in path.glob(".prepare-*")) + sorted(
    p.name for p in path.glob("*.npy") if p.stem in _PER_FRAME
  )
  if leftovers:
    return (
      f"{path} is an incomplete prepared dataset ({', '.join(leftovers[:3])} but no index.json: "
      "`prepare` was interrupted); prepare the raw dataset into it again"
    )
  return None


def _read_meta(root: pathlib.Path) -> dict | None:
  path = root / "frappe_synthetic.json"
  if not path.is_file():
    return None
  return read_json_object(path)


# --------------------------------------------------------------------------- prepare


def prepare(
  root,
  out_dir,
  *,
  body_model: BodyModel,
  geometry=None,
  fallback_geometry=None,
  layout: str = "auto",
  repair: str | None = None,
  allow_model_mismatch: bool = False,
  val_every: int = 6,
  chunk_frames: int = 256,
  out=print,
) -> dict:
  """Convert the raw dataset under ``root`` into the prepared form in ``out_dir``.

  Args:
    root: the raw dataset root (sequence folders below it, ``frappe_synthetic.json`` for
      generated data).
    out_dir: the output directory (created; earlier prepared files in it are replaced).
    body_model: the body model in use; ground-truth joints are recomputed with it.
    geometry: the mat geometry (preset name, ``MatGeometry`` or dict); None takes the geometry
      ``frappe_synthetic.json`` records, else ``fallback_geometry``.
    fallback_geometry: the geometry of data that record none (default ``mat.DEFAULT_GEOMETRY``;
      a trained run's, when it is evaluated on other data).
    layout: which path level is the participant (``sequences_of``): ``"auto"`` (decided from the
      names; printed), ``"subject/date/motion"`` or ``"date/subject/motion"``.
    repair: None, ``"drop-last"`` or ``"duplicate-first"`` (see ``read_sequence``).
    allow_model_mismatch: prepare even when the data's body model is not ``body_model``.
    val_every: every ``val_every``-th participant is a validation subject (``split_subjects``).
    chunk_frames: frames per jitted body-model call (one compile for any sequence length).
    out: where the layout decision and the per-sequence derived files are printed.

  Returns:
    A summary: ``frames``, ``sequences``, ``train_sequences``, ``val_sequences``,
    ``train_frames``, ``val_frames``, ``max_keypoint_deviation_m`` and ``worst_sequence`` (where
    it occurs; None without any ``keypoints.npy``), ``layout``, ``derived`` (sequence name ->
    the files derived for it, e.g. ``["contact.npy"]``), ``unchecked`` (the sequences without a
    ``keypoints.npy`` to cross-check), ``model_mismatch``, ``synthetic``, ``out_dir``,
    ``seconds``.

  Raises:
    ValueError: ``root`` is half-written (``incomplete_reason``), no sequence under it, a
      body-model mismatch without
      ``allow_model_mismatch``, a sequence that fails ``read_sequence``'s checks, or sequences
      that disagree on which optional streams (features, frames) they hold or their shapes.
    OutsideFolderError: (a ``ValueError``) naming the file, the link and ``out_dir``: one of the
      names prepare writes in ``out_dir`` is a symlink leading out of it (the rename would
      replace the link, the user's file it points at left stale); nothing is written then.
  """
  start = time.perf_counter()
  if not isinstance(body_model, BodyModel):
    raise TypeError(f"body_model must be a BodyModel, got {type(body_model).__name__}")
  if body_model.num_betas != NUM_BETAS:
    raise ValueError(f"body_model has {body_model.num_betas} betas; the data carry {NUM_BETAS}")
  chunk_frames = _checks.integer(chunk_frames, "chunk_frames")
  root, out_path = pathlib.Path(root), pathlib.Path(out_dir)
  reason = incomplete_reason(root)
  if reason:
    raise ValueError(reason)
  meta = _read_meta(root)
  sequences, layout, why = sequences_of(root, layout)
  out(f"layout {layout}: {why}")
  geometry = _resolve_geometry(root, meta, geometry, fallback_geometry)
  used = {"name": body_model.name, "sha256": body_model_sha256(body_model)}
  mismatch = _check_model(root, meta, used, allow_model_mismatch)
  split = split_subjects([s.subject for s in sequences], val_every)

  out_path.mkdir(parents=True, exist_ok=True)
  # A link there that leads out would have the rename below replace it: refused up front, and
  # again right before the rename.
  _check_outputs(out_path, _OUTPUTS)
  _remove_stale_temporaries(out_path)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{os.getpid()}-", dir=out_path))
  writer = None
  derived = {}
  try:
    writer = _DatasetWriter(tmp, geometry)
    for path in sequences:
      seq = read_sequence(path, geometry=geometry, repair=repair)
      joints, rot = map_frames(
        _joints_and_rotations,
        body_model,
        seq.theta,
        seq.transl,
        chunk=chunk_frames,
        betas=seq.betas,
      )
      derived[path.name] = []
      if seq.contact is None:
        seq.contact = derive_contact(seq.pressure, joints, geometry, chunk_frames=chunk_frames)
        derived[path.name].append("contact.npy")
        out(f"  {path.name}: contact.npy derived (mat.contact_labels on pressure and joints)")
      writer.add(seq, joints, rot, split[path.subject], body_model)
    index = writer.finish(
      {
        "format": FORMAT,
        "version": VERSION,
        "geometry": geometry.to_dict(),
        "body_model": used,
        "synthetic": meta is not None,
        "model_mismatch": mismatch,
        "source": os.path.abspath(root),
      }
    )
    _commit(tmp, out_path, index)
  finally:
    if writer is not None:
      writer.close()
    shutil.rmtree(tmp, ignore_errors=True)
  return {
    "frames": index["num_frames"],
    "sequences": len(index["sequences"]),
    "train_sequences": writer.sequence_count("train"),
    "val_sequences": writer.sequence_count("val"),
    "train_frames": writer.train_frames,
    "val_frames": index["num_frames"] - writer.train_frames,
    "max_keypoint_deviation_m": index["max_keypoint_deviation_m"],
    "worst_sequence": writer.worst[1],
    "layout": layout,
    "derived": derived,
    "unchecked": writer.unchecked,
    "model_mismatch": mismatch,
    "synthetic": meta is not None,
    "out_dir": str(out_path),
    "seconds": time.perf_counter() - start,
  }


def _remove_stale_temporaries(out: pathlib.Path) -> None:
  """Delete the temporary folders that ``prepare`` runs which no longer exist left in ``out``
  (killed, or failed without cleaning up); a running one's folder (its pid alive) is kept."""
  for path in out.glob(f"{_TMP_PREFIX}*"):
    pid = path.name[len(_TMP_PREFIX) :].split("-")[0]
    if path.is_dir() and not path.is_symlink() and pid.isdigit() and not process_alive(int(pid)):
      shutil.rmtree(path, ignore_errors=True)


def sequences_of(root, layout: str = "auto"):
  """The sequences under ``root`` named by ``layout``: ``(sequences, layout, why)`` (``"auto"``
  decided by ``layout_of``).

  Raises:
    ValueError: no sequence under ``root``, or a layout ``find_sequences`` refuses.
  """
  if layout == "auto":
    found = find_sequences(root, "subject/date/motion")
    layout, why = layout_of(root, [s.name for s in found])
    found = [SequencePath.from_parts(s.path, s.name.split("/"), layout) for s in found]
  else:
    found, why = find_sequences(root, layout), "as configured"
  if not found:
    raise ValueError(f"{root}: no sequence folder (a folder holding pressure.npz) under it")
  return found, layout, why


def _resolve_geometry(
  root: pathlib.Path, meta: dict | None, geometry, fallback=None
) -> mat.MatGeometry:
  """``geometry`` given, else the one ``frappe_synthetic.json`` records, else ``fallback``, else
  the default."""
  if geometry is None and meta is not None and "geometry" in meta:
    try:
      geometry = mat.get_geometry(meta["geometry"])
    except (TypeError, ValueError) as e:
      raise ValueError(f"{root / 'frappe_synthetic.json'}: field 'geometry': {e}") from None
  if geometry is None:
    geometry = mat.DEFAULT_GEOMETRY if fallback is None else fallback
  return mat.get_geometry(geometry)


class _DatasetWriter:
  """Streams sequences into the prepared arrays in ``tmp``: per-frame rows, per-sequence values,
  the training split's mean pose and translation, the index records."""

  def __init__(self, tmp: pathlib.Path, geometry: mat.MatGeometry):
    self.tmp = tmp
    self.rows = {
      key: _RowWriter(tmp / f"{key}.npy", dtype, row_shape)
      for key, dtype, row_shape in (
        ("pressure", np.uint8, geometry.shape),
        ("theta", np.float32, (24, 3)),
        ("transl", np.float32, (3,)),
        ("joints", np.float32, (24, 3)),
        ("contact", np.uint8, (10,)),
      )
    }
    self.per_seq = {"betas": [], "mass": [], "cam_R": [], "cam_T": []}
    self.records = []
    self.rot_sum, self.transl_sum, self.train_frames = np.zeros((24, 3, 3)), np.zeros(3), 0
    self.worst = (None, None)  # the largest deviation from keypoints.npy, and where
    self.unchecked = []  # sequences without keypoints.npy
    self.first = None

  def add(self, seq, joints, rot, split: str, body_model) -> None:
    self._check_optional(seq)
    n = seq.num_frames
    if split == "train":
      self.rot_sum += rot.sum(0, dtype=np.float64)
      self.transl_sum += seq.transl.sum(0, dtype=np.float64)
      self.train_frames += n
    if seq.keypoints is None:
      self.unchecked.append(seq.path.name)
    else:
      nk = 24 if seq.keypoints.shape[1] >= 24 else 22
      deviation = float(np.linalg.norm(joints[:, :nk] - seq.keypoints[:, :nk], axis=-1).max())
      if self.worst[0] is None or deviation > self.worst[0]:
        self.worst = (deviation, seq.path.name)
    for key, block in (
      ("pressure", seq.pressure),
      ("theta", seq.theta),
      ("transl", seq.transl),
      ("joints", joints),
      ("contact", seq.contact),
      *((k, v) for k, v in _optional(seq).items() if v is not None),
    ):
      self.rows[key].append(block)
    info = seq.subject_info or {}
    mass = (
      float(info["mass"])
      if "mass" in info
      else BODY_DENSITY * float(_volume(body_model, seq.betas))
    )
    self.per_seq["betas"].append(seq.betas)
    self.per_seq["mass"].append(mass)
    self.per_seq["cam_R"].append(np.asarray(seq.camera.R, np.float32))
    self.per_seq["cam_T"].append(np.asarray(seq.camera.T, np.float32))
    offset = sum(r["length"] for r in self.records)
    path = seq.path
    self.records.append(
      {
        "name": path.name,
        "subject": path.subject,
        "motion": path.motion,
        "split": split,
        "offset": offset,
        "length": n,
      }
    )

  def _check_optional(self, seq) -> None:
    """Every sequence carries the first one's optional streams (features, frames), same rows."""
    optional = _optional(seq)
    if self.first is None:
      self.first = seq.path.path
      for key, value in optional.items():
        if value is not None:
          dtype = np.float32 if key == "image_features" else np.uint8
          self.rows[key] = _RowWriter(self.tmp / f"{key}.npy", dtype, value.shape[1:])
    for key, value in optional.items():
      if (value is None) != (key not in self.rows) or (
        value is not None and value.shape[1:] != self.rows[key].row_shape
      ):
        have = "none" if value is None else f"rows of {value.shape[1:]}"
        want = f"rows of {self.rows[key].row_shape}" if key in self.rows else "none"
        raise ValueError(
          f"{seq.path.path}: {key} are {have} but {self.first} has {want}; every "
          "sequence must carry the same optional streams"
        )

  def sequence_count(self, split: str) -> int:
    return sum(r["split"] == split for r in self.records)

  def finish(self, fields: dict) -> dict:
    """Complete every file in ``tmp`` and return the index (``fields`` plus the counts)."""
    for w in self.rows.values():
      w.finish()
    for key, values in self.per_seq.items():
      _save_npy(self.tmp / f"{key}.npy", np.asarray(np.stack(values), np.float32))
    with open(self.tmp / "mean_pose.npz", "xb") as f:
      pose6d = _chordal_mean(self.rot_sum, self.train_frames)[..., :, :2].reshape(24, 6)
      transl = self.transl_sum / self.train_frames
      np.savez(f, pose6d=pose6d.astype(np.float32), transl=transl.astype(np.float32))
      f.flush()
      os.fsync(f.fileno())
    features, frames = self.rows.get("image_features"), self.rows.get("frames")
    return {
      **fields,
      "num_frames": sum(r["length"] for r in self.records),
      "sequences": self.records,
      "feature_dim": None if features is None else features.row_shape[0],
      "frame_shape": None if frames is None else list(frames.row_shape),
      "max_keypoint_deviation_m": self.worst[0],
    }

  def close(self) -> None:
    """Close every file; after a failure too, so an error closing one (a full disk refusing
    its buffered tail) neither keeps the others open nor stops the cleanup."""
    for w in self.rows.values():
      with contextlib.suppress(OSError):
        w.file.close()


def _optional(seq) -> dict:
  return {"image_features": seq.image_features, "frames": seq.frames}


def _check_outputs(out: pathlib.Path, names) -> None:
  """Refuse (``OutsideFolderError``, a ``ValueError``) when one of ``names`` in ``out`` is a
  symlink that leads out of ``out`` (``_files.check_inside``)."""
  for name in names:
    check_inside(out / name, out)


def _commit(tmp: pathlib.Path, out: pathlib.Path, index: dict) -> None:
  """Move the finished files of ``tmp`` into ``out``, the index last; refused, nothing moved,
  when a target name in ``out`` is a symlink leading out of it."""
  _check_outputs(out, sorted({p.name for p in tmp.iterdir()} | set(_OUTPUTS)))
  fsync_dir(tmp)
  # From here on the directory mixes old and new arrays until the new index lands: without an
  # index it is not a dataset, so no reader can pair the old index with new arrays.
  (out / "index.json").unlink(missing_ok=True)
  for produced in sorted(tmp.iterdir()):
    os.replace(produced, out / produced.name)
  present = {"image_features": index["feature_dim"], "frames": index["frame_shape"]}
  for key in _OPTIONAL:  # a stale optional stream of an earlier run would mislead readers
    if present[key] is None:
      (out / f"{key}.npy").unlink(missing_ok=True)
  with open(tmp / "index.json", "x") as f:
    json.dump(index, f, indent=1)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp / "index.json", out / "index.json")
  fsync_dir(out)
