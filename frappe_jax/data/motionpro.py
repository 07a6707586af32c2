"""Reader of the MotionPRO release layout (DESIGN.md §2.1) and of what the generator adds (§2.2).

One folder per sequence, ``<root>/<subject>/<date>/<motion>/``, 30 Hz:

- ``pressure.npz``: key ``pressure``, ``(T, H, W)`` readings 0..255 (raw, not divided by 255);
- ``smpl.npy``: a pickled dict ``betas (>=10,)``, ``body_pose (T, 69)``, ``global_orient (T, 3)``,
  ``transl (T, 3)`` (world frame, metres, axis-angle), read by the restricted unpickler;
- ``keypoints.npy``: ``(T, >=22, 3)`` joints in metres, world frame (only cross-checked);
- ``contact.npy``: ``(T, K)`` 0/1 labels of any bool/int/float dtype, ``K = 10`` in
  ``CONTACT_JOINTS`` order or ``K = 24`` (sliced to those 10); any other ``K`` is an error;
- ``feature_hrnet.pth`` (a torch tensor, read without torch) or ``feature_hrnet.npy``: ``(T, F)``
  per-frame image features; the ``.pth`` is read when both exist (it is the release's file);
- optional ``frames.npy`` ``(T, h, w)`` uint8, ``camera.json`` (the default frontal camera when
  absent) and ``subject.json`` (stature, mass, betas, sex).

Every file is untrusted: only regular files are read (a FIFO would block forever), pickles build
only arrays and containers, array headers must fit the bytes their file holds before anything is
allocated, and every array is checked for dtype, shape, frame count and finiteness, with errors that
name the file and the field. Frame counts: ``smpl.npy`` one frame shorter than ``pressure.npz`` is
the release's known off-by-one; it is an error naming both files unless
``repair="duplicate-first"``, the published fix, duplicates frame 0 of every stream derived from the
SMPL fit (``smpl.npy``, ``keypoints.npy``, ``contact.npy``) that is one frame short. Any other
mismatch is an error.

Split (``split_subjects``): 5 : 1 by participant, so no (participant, motion) pair is in both sets.
"""

import dataclasses
import json
import os
import pathlib
import warnings

import numpy as np

from .. import body, mat
from .._pickle import NpzArchive, load_pickled_npy, load_pth, open_regular
from ..render.camera import Camera, camera_from_json, default_camera

__all__ = [
  "CONTACT_JOINTS",
  "REPAIRS",
  "Sequence",
  "SequencePath",
  "find_sequences",
  "read_sequence",
  "split_subjects",
]

# DESIGN.md §1: left/right hip, knee, ankle, foot, wrist; the columns of a 10-column contact.npy.
CONTACT_JOINTS = body.CONTACT_JOINTS
NUM_BETAS = 10
REPAIRS = (None, "duplicate-first")
_SMPL_KEYS = ("betas", "body_pose", "global_orient", "transl")


@dataclasses.dataclass(frozen=True)
class SequencePath:
  """Where a sequence lives and the names its path gives it.

  Attributes:
    path: the sequence folder.
    name: its path relative to the dataset root, ``/``-separated (``"S01/20240101/walk"``).
    subject, date, motion: the first, middle and last components of ``name`` (``date`` is the
      middle components joined by ``/``, empty for a two-level layout; a folder at the root
      itself is named after the root folder).
  """

  path: pathlib.Path
  name: str
  subject: str
  date: str
  motion: str

  @classmethod
  def from_parts(cls, path, parts) -> "SequencePath":
    parts = tuple(parts)
    return cls(
      path=pathlib.Path(path),
      name="/".join(parts),
      subject=parts[0],
      date="/".join(parts[1:-1]),
      motion=parts[-1],
    )


@dataclasses.dataclass
class Sequence:
  """One validated sequence as NumPy arrays (``T`` frames, world frame z-up, metres).

  Attributes:
    path: where it was read from, with its subject, date and motion names.
    pressure: ``(T, H, W)`` uint8 raw readings, ``(H, W)`` = the geometry's ``(rows, cols)``.
    betas: ``(10,)`` float32 shape coefficients.
    theta: ``(T, 24, 3)`` float32 axis-angle, joint 0 = ``global_orient``.
    transl: ``(T, 3)`` float32 translation (world pelvis = ``J_0(betas) + transl``).
    keypoints: ``(T, J, 3)`` float32 joints from ``keypoints.npy``, ``J >= 22``.
    contact: ``(T, 10)`` float32 0/1 labels in ``CONTACT_JOINTS`` order.
    image_features: ``(T, F)`` float32, or None when the folder has no feature file.
    frames: ``(T, h, w)`` uint8 frontal frames, or None.
    camera: from ``camera.json``, else the default frontal camera.
    subject_info: the ``subject.json`` object, or None.
    repaired: True when ``repair="duplicate-first"`` duplicated frame 0 of a stream.
  """

  path: SequencePath
  pressure: np.ndarray
  betas: np.ndarray
  theta: np.ndarray
  transl: np.ndarray
  keypoints: np.ndarray
  contact: np.ndarray
  image_features: np.ndarray | None
  frames: np.ndarray | None
  camera: Camera
  subject_info: dict | None
  repaired: bool = False

  @property
  def num_frames(self) -> int:
    return self.pressure.shape[0]


# --------------------------------------------------------------------------- discovery


def find_sequences(root) -> list[SequencePath]:
  """Every folder under ``root`` (``root`` included) that holds a ``pressure.npz``.

  Sorted by relative path, so the order is the same on every machine; hidden folders are skipped.
  Symlinked folders are followed (a dataset assembled from links to subject folders) and named by
  their path under ``root``; a folder reached a second time (a link loop, or a second link to the
  same folder) is skipped with a warning, so no sequence is found twice.

  Raises:
    ValueError: ``root`` is not a directory.
  """
  root = pathlib.Path(root)
  if not root.is_dir():
    raise ValueError(f"{root}: dataset root is not a directory")
  found, seen = [], {}
  for folder, dirs, files in os.walk(root, followlinks=True):
    info = os.stat(folder)
    first = seen.setdefault((info.st_dev, info.st_ino), folder)
    if first != folder:
      warnings.warn(
        f"{folder}: skipped, the same folder as {first} (a symlink loop or a second link to it)",
        stacklevel=2,
      )
      dirs[:] = []
      continue
    dirs[:] = sorted(d for d in dirs if not d.startswith("."))
    if "pressure.npz" in files:
      rel = pathlib.Path(folder).relative_to(root).parts
      found.append(SequencePath.from_parts(folder, rel or (root.resolve().name,)))
  return sorted(found, key=lambda s: s.name)


def split_subjects(subjects, val_every: int = 6) -> dict[str, str]:
  """The deterministic participant split: ``{subject: "train" | "val"}``.

  Subjects are sorted by name; every ``val_every``-th (positions ``val_every - 1``,
  ``2 val_every - 1``, ...) is a validation subject, a 5 : 1 split for the default 6. With fewer
  than ``val_every`` (but at least 2) subjects the last one is the validation subject, so both
  sets are non-empty; a single subject is all training. Sequences inherit their subject's split,
  so no (participant, motion) pair can be in both sets.
  """
  if isinstance(val_every, bool) or not isinstance(val_every, int) or val_every < 2:
    raise ValueError(f"val_every must be an int >= 2, got {val_every!r}")
  names = sorted(set(subjects))
  val = {s for i, s in enumerate(names) if i % val_every == val_every - 1}
  if not val and len(names) >= 2:
    val = {names[-1]}
  return {s: "val" if s in val else "train" for s in names}


# --------------------------------------------------------------------------- file readers


def _numeric(source: str, field: str, value, *, floating=True) -> np.ndarray:
  """``value`` as a numeric array, finite when floating."""
  try:
    a = np.asarray(value)
  except Exception as e:  # stubs and odd objects may fail in __array__
    raise ValueError(f"{source}: field {field!r} cannot be read as an array ({e})") from e
  if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
    raise ValueError(f"{source}: field {field!r} must be numeric, got dtype {a.dtype}")
  if floating and np.issubdtype(a.dtype, np.inexact) and not np.all(np.isfinite(a)):
    bad = int(np.argmax(~np.isfinite(a).reshape(a.shape[0], -1).all(-1))) if a.ndim else 0
    raise ValueError(f"{source}: field {field!r} contains NaN or inf (first at index {bad})")
  return a


def _shape_error(source, field, shape, expected):
  return ValueError(f"{source}: field {field!r} has shape {tuple(shape)}, expected {expected}")


def _read_npy(path: pathlib.Path, field: str) -> np.ndarray:
  data = load_pickled_npy(path, field=field)
  if not isinstance(data, np.ndarray):
    raise ValueError(f"{path}: field {field!r}: expected an array, got a {type(data).__name__}")
  return data


def _read_pressure(path: pathlib.Path, geometry) -> np.ndarray:
  with NpzArchive(path) as archive:
    if "pressure" not in archive.files:
      found = ", ".join(archive.files) or "none"
      raise ValueError(f"{path}: missing key 'pressure' (found {found})")
    p = archive["pressure"]
  p = _numeric(str(path), "pressure", p)
  if p.ndim != 3 or p.shape[0] == 0:
    raise _shape_error(path, "pressure", p.shape, "(T, H, W) with T >= 1")
  mat.validate_frames(geometry, p.shape, source=f"{path}: field 'pressure'")
  if p.dtype != np.uint8:
    integral = np.issubdtype(p.dtype, np.integer) or np.all(p == np.round(p))
    if not (integral and p.min() >= 0 and p.max() <= 255):
      raise ValueError(
        f"{path}: field 'pressure' must hold uint8 readings 0..255, got dtype {p.dtype} with "
        f"values in [{p.min()}, {p.max()}]"
      )
    p = p.astype(np.uint8)
  return p


def _read_smpl(path: pathlib.Path) -> dict:
  data = load_pickled_npy(path)
  if not isinstance(data, dict):
    raise ValueError(
      f"{path}: expected a pickled dict of SMPL parameters, got {type(data).__name__}"
    )
  missing = [k for k in _SMPL_KEYS if k not in data]
  if missing:
    raise ValueError(
      f"{path}: missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
      f"(expected {', '.join(_SMPL_KEYS)})"
    )
  src = str(path)
  a = {k: _numeric(src, k, data[k]).astype(np.float32) for k in _SMPL_KEYS}
  betas = a["betas"]
  if betas.ndim == 2 and betas.shape[0] == 1:
    betas = betas[0]
  if betas.ndim != 1 or betas.shape[0] < NUM_BETAS:
    raise _shape_error(src, "betas", a["betas"].shape, f"({NUM_BETAS},) or longer")
  if betas.shape[0] > NUM_BETAS:
    warnings.warn(
      f"{path}: field 'betas' holds {betas.shape[0]} shape coefficients; keeping the first "
      f"{NUM_BETAS}",
      stacklevel=3,
    )
    betas = betas[:NUM_BETAS]
  body_pose, orient, transl = a["body_pose"], a["global_orient"], a["transl"]
  if body_pose.ndim == 3 and body_pose.shape[1:] == (23, 3):
    body_pose = body_pose.reshape(-1, 69)
  if body_pose.ndim != 2 or body_pose.shape[1] != 69 or body_pose.shape[0] == 0:
    raise _shape_error(src, "body_pose", a["body_pose"].shape, "(T, 69) or (T, 23, 3)")
  n = body_pose.shape[0]
  if orient.ndim == 3 and orient.shape[1:] == (1, 3):
    orient = orient[:, 0]
  if orient.shape != (n, 3):
    raise _shape_error(src, "global_orient", a["global_orient"].shape, f"({n}, 3) like body_pose")
  if transl.shape != (n, 3):
    raise _shape_error(src, "transl", transl.shape, f"({n}, 3) like body_pose")
  theta = np.concatenate([orient[:, None], body_pose.reshape(n, 23, 3)], axis=1)
  return {"betas": betas, "theta": theta, "transl": transl}


def _read_keypoints(path: pathlib.Path) -> np.ndarray:
  k = _numeric(str(path), "keypoints", _read_npy(path, "keypoints"))
  if k.ndim != 3 or k.shape[1] < 22 or k.shape[2] != 3:
    raise _shape_error(path, "keypoints", k.shape, "(T, J, 3) with J >= 22")
  return k.astype(np.float32)


def _read_contact(path: pathlib.Path) -> np.ndarray:
  c = _numeric(str(path), "contact", _read_npy(path, "contact"), floating=False)
  if c.ndim != 2 or c.shape[1] not in (10, 24):
    raise ValueError(
      f"{path}: field 'contact' has shape {c.shape}, expected (T, 10) (the contact joints "
      f"{list(CONTACT_JOINTS)}) or (T, 24) (all joints); K = {c.shape[-1] if c.ndim else None} "
      "is not a known layout"
    )
  binary = (c == 0) | (c == 1)
  if not np.all(binary):
    t, j = np.argwhere(~binary)[0]
    raise ValueError(
      f"{path}: field 'contact' must hold only 0 and 1, found {c[t, j].item()!r} at frame {t}, "
      f"column {j}"
    )
  if c.shape[1] == 24:
    c = c[:, CONTACT_JOINTS]
  return c.astype(np.float32)


def _read_features(folder: pathlib.Path) -> tuple[np.ndarray | None, pathlib.Path | None]:
  for name in ("feature_hrnet.pth", "feature_hrnet.npy"):
    path = folder / name
    if _present(path):
      data = load_pth(path) if name.endswith(".pth") else _read_npy(path, "features")
      if not isinstance(data, np.ndarray):
        raise ValueError(f"{path}: expected one (T, F) tensor, got {type(data).__name__}")
      f = _numeric(str(path), "features", data)
      if f.ndim != 2 or f.shape[1] == 0:
        raise _shape_error(path, "features", f.shape, "(T, F)")
      return f.astype(np.float32), path
  return None, None


def _read_frames(path: pathlib.Path) -> np.ndarray:
  f = _numeric(str(path), "frames", _read_npy(path, "frames"))
  if f.dtype != np.uint8 or f.ndim != 3:
    raise ValueError(f"{path}: field 'frames' must be (T, h, w) uint8, got {f.shape} {f.dtype}")
  return f


def read_json_object(path: pathlib.Path) -> dict:
  """A JSON file (a regular file, UTF-8) that must hold an object; errors name the file."""
  with open_regular(path) as f:
    raw = f.read()
  try:
    info = json.loads(raw.decode("utf-8"))
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ValueError(f"{path}: not valid JSON ({e})") from e
  except RecursionError:  # the decoder recurses once per nesting level
    raise ValueError(f"{path}: JSON nested too deeply to be read") from None
  if not isinstance(info, dict):
    raise ValueError(f"{path}: expected a JSON object, got {type(info).__name__}")
  return info


def _read_subject(path: pathlib.Path) -> dict:
  info = read_json_object(path)
  for key in ("mass", "stature"):
    if key in info:
      value = info[key]
      ok = isinstance(value, (int, float)) and not isinstance(value, bool)
      if not (ok and np.isfinite(value) and value > 0):
        raise ValueError(f"{path}: field {key!r} must be a positive number, got {value!r}")
  return info


# --------------------------------------------------------------------------- the sequence


def _present(path: pathlib.Path) -> bool:
  """Whether ``path`` exists (symlinks followed); one that is not a regular file is an error (a
  FIFO would block its reader forever, a folder cannot be read)."""
  if not path.exists():
    return False
  if not path.is_file():
    raise ValueError(f"{path}: not a regular file (only regular files are read)")
  return True


def _as_sequence_path(path) -> SequencePath:
  if isinstance(path, SequencePath):
    return path
  folder = pathlib.Path(path)
  return SequencePath.from_parts(folder, folder.resolve().parts[-3:])


def read_sequence(path, *, geometry, repair: str | None = None) -> Sequence:
  """Read and validate one sequence folder.

  Args:
    path: a ``SequencePath`` from ``find_sequences``, or the folder (then named by its last three
      path components, subject / date / motion).
    geometry: the mat geometry (preset name, ``MatGeometry`` or dict) the frames must fit.
    repair: None, or ``"duplicate-first"``: when ``smpl.npy`` has one frame fewer than
      ``pressure.npz``, duplicate frame 0 of the SMPL-derived streams (the published fix).

  Returns:
    The ``Sequence``.

  Raises:
    UnsafePickleError: ``smpl.npy`` (or any other pickle) names code; nothing was called.
    OversizeError: a file asks for more memory than its size accounts for (nothing that large is
      allocated).
    ValueError: naming the file and the field: a missing, unreadable or not regular file (a FIFO,
      a folder), a header whose shape the file cannot hold, a missing key, a
      wrong dtype or shape, NaN or inf, contact values other than 0/1 or an unknown ``K``, or
      frame counts that disagree.
  """
  if repair not in REPAIRS:
    raise ValueError(f"repair must be one of {REPAIRS}, got {repair!r}")
  seq = _as_sequence_path(path)
  folder = seq.path
  if not folder.is_dir():
    raise ValueError(f"{folder}: sequence folder does not exist")
  for name in ("pressure.npz", "smpl.npy", "keypoints.npy", "contact.npy"):
    if not _present(folder / name):
      raise ValueError(f"{folder / name}: missing (every sequence folder needs it)")
  pressure = _read_pressure(folder / "pressure.npz", geometry)
  n = pressure.shape[0]
  smpl = _read_smpl(folder / "smpl.npy")
  keypoints = _read_keypoints(folder / "keypoints.npy")
  contact = _read_contact(folder / "contact.npy")
  repaired = False

  def frames_of(file: str, array: np.ndarray, smpl_derived: bool) -> np.ndarray:
    nonlocal repaired
    if array.shape[0] == n:
      return array
    where = f"{folder / file} has {array.shape[0]} frames but {folder / 'pressure.npz'} has {n}"
    if array.shape[0] == n - 1 and smpl_derived:
      if repair == "duplicate-first":
        repaired = True
        return np.concatenate([array[:1], array], axis=0)
      raise ValueError(
        f"{where}: the release's known off-by-one; pass repair='duplicate-first' "
        "(--repair=duplicate-first) to duplicate frame 0, the published fix"
      )
    raise ValueError(f"{where}; every stream needs one row per pressure frame")

  theta = frames_of("smpl.npy", smpl["theta"], True)
  transl = frames_of("smpl.npy", smpl["transl"], True)
  keypoints = frames_of("keypoints.npy", keypoints, True)
  contact = frames_of("contact.npy", contact, True)
  features, feature_path = _read_features(folder)
  if features is not None:
    features = frames_of(feature_path.name, features, False)
  frames = None
  if _present(folder / "frames.npy"):
    frames = frames_of("frames.npy", _read_frames(folder / "frames.npy"), False)
  if _present(folder / "camera.json"):
    camera = camera_from_json(folder / "camera.json")
  else:
    camera = default_camera()
  subject_info = None
  if _present(folder / "subject.json"):
    subject_info = _read_subject(folder / "subject.json")
  return Sequence(
    path=seq,
    pressure=pressure,
    betas=smpl["betas"],
    theta=theta,
    transl=transl,
    keypoints=keypoints,
    contact=contact,
    image_features=features,
    frames=frames,
    camera=camera,
    subject_info=subject_info,
    repaired=repaired,
  )
