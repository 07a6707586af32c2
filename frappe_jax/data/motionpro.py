"""Reader of the MotionPRO release layout and of what the generator adds (docs/data.md).

One folder per sequence, three levels below the dataset root, ``<subject>/<date>/<motion>/`` or
``<date>/<subject>/<motion>/`` (the layout: ``find_sequences``), 30 Hz:

- ``pressure.npz``: key ``pressure``, ``(T, H, W)`` readings 0..255 (raw, not divided by 255);
- ``smpl.npy``: a pickled dict ``betas (>=10,)``, ``body_pose (T, 69)``, ``global_orient (T, 3)``,
  ``transl (T, 3)`` (world frame, metres, axis-angle), read by the restricted unpickler;
- optional ``keypoints.npy``: ``(T, >=22, 3)`` joints in metres, world frame (only cross-checked);
- optional ``contact.npy``: ``(T, K)`` 0/1 labels of any bool/int/float dtype, ``K = 10`` in
  ``CONTACT_JOINTS`` order or ``K = 24`` (sliced to those 10); any other ``K`` is an error (when
  absent, ``prepare`` derives the labels with the paper's rule);
- ``feature_hrnet.pth`` (a torch tensor, read without torch) or ``feature_hrnet.npy``: ``(T, F)``
  per-frame image features; the ``.pth`` is read when both exist (it is the release's file);
- optional ``frames.npy`` ``(T, h, w)`` uint8, ``camera.json`` (the default frontal camera when
  absent) and ``subject.json`` (stature, mass, betas, sex).

Every file is untrusted: only regular files are read (a FIFO would block forever), pickles build
only arrays and containers, array headers must fit the bytes their file holds before anything is
allocated, and every array is checked for dtype, shape, frame count and finiteness, with errors that
name the file and the field. Frame counts: ``smpl.npy`` one frame shorter than ``pressure.npz`` is
the release's known off-by-one; it is an error naming both files unless a ``repair`` says how to
pair the streams: ``"drop-last"`` pairs pressure frame ``f`` with pose frame ``f`` and drops the
last pressure frame (what the release's training reader does), ``"duplicate-first"`` duplicates
frame 0 of every stream derived from the SMPL fit (what the release's contact-label script does),
so pressure frame ``f`` is paired with pose frame ``f - 1``. Any other mismatch is an error.

Split (``split_subjects``): 5 : 1 by participant, so no (participant, motion) pair is in both sets;
the participant is the path level the layout names, so a participant recorded on several dates is
never in both sets.
"""

import dataclasses
import os
import pathlib
import re
import warnings

import numpy as np

from .. import _checks, body, mat
from .._pickle import (
  NpzArchive,
  load_npy,
  load_pickled_npy,
  load_pth,
  plain_array,
  read_json_object,
)
from ..render.camera import Camera, camera_from_json, default_camera

__all__ = [
  "CONTACT_JOINTS",
  "LAYOUTS",
  "REPAIRS",
  "Recording",
  "Sequence",
  "SequencePath",
  "detect_layout",
  "find_sequences",
  "layout_of",
  "read_recording",
  "read_sequence",
  "split_subjects",
]

# Left/right hip, knee, ankle, foot, wrist (docs/conventions.md); the columns of a 10-column
# contact.npy.
CONTACT_JOINTS = body.CONTACT_JOINTS
NUM_BETAS = 10
REPAIRS = (None, "drop-last", "duplicate-first")
# "auto" decides from the names (detect_layout); the others name the three path levels.
LAYOUTS = ("auto", "subject/date/motion", "date/subject/motion")
# Present in a synthetic root while the generator writes it (frappe_synthetic.json comes last):
# a root that still has it is an interrupted run, not data made with another body model.
SYNTHETIC_INCOMPLETE = "frappe_synthetic.incomplete"
_SMPL_KEYS = ("betas", "body_pose", "global_orient", "transl")
# A folder name that is a date: 4 to 8 digits (0729, 20240729), or YYYY-MM-DD / YYYY_MM_DD.
_DATE_NAME = re.compile(r"\d{4,8}|\d{4}([-_])\d{2}\1\d{2}")


@dataclasses.dataclass(frozen=True)
class SequencePath:
  """Where a sequence lives and the names its path gives it.

  Attributes:
    path: the sequence folder.
    name: its path relative to the dataset root, ``/``-separated (``"S01/20240101/walk"``).
    subject, date, motion: the participant, date and motion levels of ``name`` by the layout:
      ``subject/date/motion`` takes the first component as the participant, ``date/subject/motion``
      the second; the motion is the last component and the date the remaining middle ones joined
      by ``/`` (empty for a two-level tree; a folder at the root itself is named after the root).
  """

  path: pathlib.Path
  name: str
  subject: str
  date: str
  motion: str

  @classmethod
  def from_parts(cls, path, parts, layout: str = "subject/date/motion") -> "SequencePath":
    parts = tuple(parts)
    if layout == "date/subject/motion":
      if len(parts) < 3:
        raise ValueError(
          f"{path}: layout 'date/subject/motion' needs <date>/<subject>/<motion> folders, but "
          f"this one is {'/'.join(parts)!r}"
        )
      subject, date = parts[1], "/".join((parts[0], *parts[2:-1]))
    elif layout == "subject/date/motion":
      subject, date = parts[0], "/".join(parts[1:-1])
    else:
      raise ValueError(f"layout must be one of {LAYOUTS[1:]}, got {layout!r}")
    return cls(
      path=pathlib.Path(path), name="/".join(parts), subject=subject, date=date, motion=parts[-1]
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
    keypoints: ``(T, J, 3)`` float32 joints from ``keypoints.npy``, ``J >= 22``, or None when the
      folder has none.
    contact: ``(T, 10)`` float32 0/1 labels in ``CONTACT_JOINTS`` order, or None when the folder
      has no ``contact.npy``.
    image_features: ``(T, F)`` float32, or None when the folder has no feature file.
    frames: ``(T, h, w)`` uint8 frontal frames, or None.
    camera: from ``camera.json``, else the default frontal camera.
    subject_info: the ``subject.json`` object, or None.
    repaired: True when a ``repair`` changed a stream (``"drop-last"`` dropped the last frame,
      ``"duplicate-first"`` duplicated frame 0).
  """

  path: SequencePath
  pressure: np.ndarray
  betas: np.ndarray
  theta: np.ndarray
  transl: np.ndarray
  keypoints: np.ndarray | None
  contact: np.ndarray | None
  image_features: np.ndarray | None
  frames: np.ndarray | None
  camera: Camera
  subject_info: dict | None
  repaired: bool = False

  @property
  def num_frames(self) -> int:
    return self.pressure.shape[0]


# --------------------------------------------------------------------------- discovery


def find_sequences(root, layout: str = "auto") -> list[SequencePath]:
  """Every folder under ``root`` (``root`` included) that holds a ``pressure.npz``.

  Sorted by relative path, so the order is the same on every machine; hidden folders are skipped.
  Symlinked folders are followed (a dataset assembled from links to subject folders) and named by
  their path under ``root``; a folder reached a second time (a link loop, or a second link to the
  same folder) is skipped with a warning, so no sequence is found twice.

  Args:
    root: the dataset root.
    layout: which path level is the participant: ``"subject/date/motion"``,
      ``"date/subject/motion"`` (the authors' scripts point at ``MotionPRO/0729/csy/``), or
      ``"auto"``: decided by ``layout_of``.

  Raises:
    ValueError: ``root`` is not a directory, an unknown ``layout``, a tree ``"auto"`` cannot
      decide (the message names the choices), or a folder too shallow for the layout.
  """
  if layout not in LAYOUTS:
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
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
      found.append((folder, rel or (root.resolve().name,)))
  if layout == "auto":
    layout = layout_of(root, ["/".join(parts) for _, parts in found])[0]
  return sorted(
    (SequencePath.from_parts(folder, parts, layout) for folder, parts in found),
    key=lambda s: s.name,
  )


def _examples(names, k=3) -> str:
  shown = ", ".join(names[:k])
  return shown + (f", ... ({len(names)} names)" if len(names) > k else "")


def layout_of(root, names) -> tuple[str, str]:
  """The ``"auto"`` layout of the tree under ``root``: ``(layout, why)``.

  The generator's data (``frappe_synthetic.json`` at the root) are ``<subject>/synth/<motion>``
  by construction; any other tree is decided from its sequences' relative ``names`` by
  ``detect_layout``.

  Raises:
    ValueError: naming ``root``, when ``detect_layout`` cannot decide.
  """
  if (pathlib.Path(root) / "frappe_synthetic.json").is_file():
    return "subject/date/motion", "the generator's <subject>/synth/<motion> tree"
  try:
    return detect_layout(names)
  except ValueError as e:
    raise ValueError(f"{root}: {e}") from None


def detect_layout(names) -> tuple[str, str]:
  """Which path level is the participant, from the sequences' relative names: ``(layout, why)``.

  Of the first two levels of the sequences at least three levels deep, the one whose names all
  look like dates (4 to 8 digits such as ``0729`` or ``20240729``, or ``YYYY-MM-DD``) is the date,
  the other the participant. A tree with no sequence three levels deep has no date level: the
  first level is the participant.

  Args:
    names: ``/``-separated paths of the sequences relative to the root (``SequencePath.name``).

  Returns:
    ``("subject/date/motion" | "date/subject/motion", a sentence saying why)``.

  Raises:
    ValueError: both levels, or neither, look like dates; the message names both choices.
  """
  deep = [n.split("/") for n in names if n.count("/") >= 2]
  if not deep:
    return (
      "subject/date/motion",
      "no sequence is three levels deep: the first level is the participant",
    )
  levels = [sorted({parts[i] for parts in deep}) for i in (0, 1)]
  dates = [all(_DATE_NAME.fullmatch(n) for n in level) for level in levels]
  if dates[0] != dates[1]:
    d = 0 if dates[0] else 1
    layout = "date/subject/motion" if d == 0 else "subject/date/motion"
    why = (
      f"level {d + 1} names are dates ({_examples(levels[d])}), level {2 - d} names are the "
      f"participants ({_examples(levels[1 - d])})"
    )
    return layout, why
  both = (
    "both look like dates" if dates[0] else "neither looks like dates (4-8 digits or YYYY-MM-DD)"
  )
  raise ValueError(
    f"cannot tell which path level is the participant: level 1 ({_examples(levels[0])}) and "
    f"level 2 ({_examples(levels[1])}) {both}; choose layout 'subject/date/motion' or "
    "'date/subject/motion' (config data.layout, --layout)"
  )


def split_subjects(subjects, val_every: int = 6) -> dict[str, str]:
  """The deterministic participant split: ``{subject: "train" | "val"}``.

  Subjects are sorted by name; every ``val_every``-th (positions ``val_every - 1``,
  ``2 val_every - 1``, ...) is a validation subject, a 5 : 1 split for the default 6. With fewer
  than ``val_every`` (but at least 2) subjects the last one is the validation subject, so both
  sets are non-empty; a single subject is all training. Sequences inherit their subject's split,
  so no (participant, motion) pair can be in both sets.
  """
  val_every = _checks.integer(val_every, "val_every", minimum=2)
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
  # Numbers only: an array of Python objects is refused before its pickle is read.
  return load_npy(path, field=field)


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
  # plain_array first: np.asarray of a pickle's nested lists would expand the references they share.
  a = {
    k: _numeric(src, k, plain_array(data[k], f"{src}: field {k!r}")).astype(np.float32)
    for k in _SMPL_KEYS
  }
  betas = _betas(src, a["betas"])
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


def _betas(source: str, value) -> np.ndarray:
  """``(10,)`` float32 from ``(>= 10,)`` or ``(1, >= 10)`` betas (longer ones warn and are cut)."""
  a = _numeric(source, "betas", value).astype(np.float32)
  betas = a[0] if a.ndim == 2 and a.shape[0] == 1 else a
  if betas.ndim != 1 or betas.shape[0] < NUM_BETAS:
    raise _shape_error(source, "betas", a.shape, f"({NUM_BETAS},) or longer")
  if betas.shape[0] > NUM_BETAS:
    warnings.warn(
      f"{source}: field 'betas' holds {betas.shape[0]} shape coefficients; keeping the first "
      f"{NUM_BETAS}",
      stacklevel=4,
    )
    betas = betas[:NUM_BETAS]
  return betas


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

  ``pressure.npz`` and ``smpl.npy`` are required; ``keypoints.npy`` and ``contact.npy`` are read
  when present (None otherwise: ``prepare`` derives the labels), like the features, frames,
  camera and subject files.

  Args:
    path: a ``SequencePath`` from ``find_sequences``, or the folder (then named by its last three
      path components, subject / date / motion).
    geometry: the mat geometry (preset name, ``MatGeometry`` or dict) the frames must fit.
    repair: when ``smpl.npy`` has one frame fewer than ``pressure.npz``: None (an error),
      ``"drop-last"`` (pressure frame ``f`` with pose frame ``f``, the last frame of every
      per-pressure-frame stream dropped: the release's training reader) or ``"duplicate-first"``
      (frame 0 of every SMPL-derived stream that is one short duplicated: the release's
      contact-label script).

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
  for name in ("pressure.npz", "smpl.npy"):
    if not _present(folder / name):
      raise ValueError(f"{folder / name}: missing (every sequence folder needs it)")
  pressure = _read_pressure(folder / "pressure.npz", geometry)
  n = pressure.shape[0]
  smpl = _read_smpl(folder / "smpl.npy")
  keypoints = contact = None
  if _present(folder / "keypoints.npy"):
    keypoints = _read_keypoints(folder / "keypoints.npy")
  if _present(folder / "contact.npy"):
    contact = _read_contact(folder / "contact.npy")
  # drop-last keeps n - 1 frames of every stream when the fit is one frame short.
  drop = repair == "drop-last" and smpl["theta"].shape[0] == n - 1
  keep = n - 1 if drop else n
  repaired = drop

  def frames_of(file: str, array: np.ndarray, smpl_derived: bool) -> np.ndarray:
    nonlocal repaired
    m = array.shape[0]
    if m == keep:
      return array
    if drop and m == n:
      return array[:keep]
    where = f"{folder / file} has {m} frames but {folder / 'pressure.npz'} has {n}"
    if m == n - 1 and smpl_derived:
      if repair == "duplicate-first":
        repaired = True
        return np.concatenate([array[:1], array], axis=0)
      if repair is None:
        raise ValueError(
          f"{where}: the release's known off-by-one; pass repair='drop-last' "
          "(--repair=drop-last: pressure frame f with pose frame f, the last pressure frame "
          "dropped, as the release's training reader pairs them) or repair='duplicate-first' "
          "(--repair=duplicate-first: pose frame 0 duplicated, as the release's contact-label "
          "script does)"
        )
      raise ValueError(f"{where}: repair='drop-last' applies when smpl.npy is one frame short")
    raise ValueError(f"{where}; every stream needs one row per pressure frame")

  pressure = frames_of("pressure.npz", pressure, False)
  theta = frames_of("smpl.npy", smpl["theta"], True)
  transl = frames_of("smpl.npy", smpl["transl"], True)
  if keypoints is not None:
    keypoints = frames_of("keypoints.npy", keypoints, True)
  if contact is not None:
    contact = frames_of("contact.npy", contact, True)
  features, _, frames, camera, subject_info = _read_side_streams(folder, frames_of)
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


def _read_side_streams(folder: pathlib.Path, frames_of):
  """``(features, feature file, frames, camera, subject_info)`` of a folder.

  ``frames_of(file, array, False)`` checks (and aligns) a per-frame stream against the pressure.
  """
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
  return features, feature_path, frames, camera, subject_info


@dataclasses.dataclass
class Recording:
  """The inputs of one sequence folder for prediction: no ground truth needed.

  Attributes:
    path: where it was read from.
    pressure: ``(T, H, W)`` uint8 raw readings.
    image_features: ``(T, F)`` float32, or None.
    feature_file: the file ``image_features`` came from, or None.
    frames: ``(T, h, w)`` uint8, or None.
    camera: from ``camera.json``, else the default frontal camera.
    betas: ``(10,)`` float32 from ``subject.json``'s ``betas``, else ``smpl.npy``'s, else None.
    betas_file: the file the betas came from, or None.
  """

  path: SequencePath
  pressure: np.ndarray
  image_features: np.ndarray | None
  feature_file: pathlib.Path | None
  frames: np.ndarray | None
  camera: Camera
  betas: np.ndarray | None
  betas_file: pathlib.Path | None

  @property
  def num_frames(self) -> int:
    return self.pressure.shape[0]


def read_recording(path, *, geometry) -> Recording:
  """Read the inputs of a sequence folder that may hold only ``pressure.npz``.

  Image features (``feature_hrnet.pth`` / ``.npy``), ``frames.npy`` and ``camera.json`` are read
  when present and must have one row per pressure frame; the subject's betas come from
  ``subject.json`` (field ``betas``) or, failing that, ``smpl.npy`` (its other fields are not
  needed and not read into the result).

  Args:
    path: a ``SequencePath`` or the folder.
    geometry: the mat geometry the frames must fit.

  Raises:
    ValueError: naming the file and the field, as ``read_sequence``: a missing or malformed
      ``pressure.npz``, readings that are not integers in 0..255 (NaN, negative), frames of another
      shape than the geometry's, streams of another length.
  """
  seq = _as_sequence_path(path)
  folder = seq.path
  if not folder.is_dir():
    raise ValueError(f"{folder}: sequence folder does not exist")
  if not _present(folder / "pressure.npz"):
    raise ValueError(f"{folder / 'pressure.npz'}: missing (every sequence folder needs it)")
  pressure = _read_pressure(folder / "pressure.npz", geometry)
  n = pressure.shape[0]

  def frames_of(file: str, array: np.ndarray, _smpl_derived: bool) -> np.ndarray:
    if array.shape[0] != n:
      raise ValueError(
        f"{folder / file} has {array.shape[0]} frames but {folder / 'pressure.npz'} has {n}; "
        "every stream needs one row per pressure frame"
      )
    return array

  features, feature_file, frames, camera, subject_info = _read_side_streams(folder, frames_of)
  betas = betas_file = None
  if subject_info is not None and "betas" in subject_info:
    betas_file = folder / "subject.json"
    betas = _betas(str(betas_file), subject_info["betas"])
  elif _present(folder / "smpl.npy"):
    betas_file = folder / "smpl.npy"
    data = load_pickled_npy(betas_file)
    if not isinstance(data, dict) or "betas" not in data:
      raise ValueError(f"{betas_file}: expected a pickled dict with key 'betas'")
    betas = _betas(str(betas_file), plain_array(data["betas"], f"{betas_file}: field 'betas'"))
  return Recording(
    path=seq,
    pressure=pressure,
    image_features=features,
    feature_file=feature_file,
    frames=frames,
    camera=camera,
    betas=betas,
    betas_file=betas_file,
  )
