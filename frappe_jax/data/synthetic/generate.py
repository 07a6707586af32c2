"""The synthetic MotionPRO generator (docs/design.md#the-synthetic-generator; ``frappe-jax synth``).

``generate_dataset`` writes one folder per (subject, motion), ``<root>/<subject>/synth/<motion>/``,
with the files of the release (``pressure.npz``, ``smpl.npy``, ``keypoints.npy``, ``contact.npy``,
``feature_hrnet.npy``) and the generator's own (``frames.npy``, ``camera.json``, ``subject.json``),
then ``<root>/frappe_synthetic.json``. Everything is deterministic by seed and written atomically;
the whole dataset is written next to ``<root>`` and renamed into place at the end, so an earlier
dataset there is replaced (``force``), never mixed with the new one.
While it is written the new root holds ``frappe_synthetic.incomplete``, so a copy taken mid-way
is recognised as interrupted.

What the generator writes is listed (``_plan``: every folder and file, relative paths): the marker
holds the plan from the start and ``frappe_synthetic.json`` (written last) holds it as
``"written"``. ``force`` deletes only what such a listing names, and refuses a root that holds
anything else (``_check_replaceable``), so a user's notes or real recordings that were put there
are never deleted.

Per sequence (``generate_sequence``):

1. the motion (``motions.MOTIONS``) gives local joint rotations per frame for the subject's rest
   joints;
2. pass A (jitted, fixed chunks of ``CHUNK`` frames) poses the body at the origin: lowest vertex,
   centre of mass (``frappe_jax.body`` segment centroids and de Leva masses), joints, xy extent;
3. placement: the root height puts the lowest vertex on the floor, with take-off and ballistic
   flight where the floor would have to pull (``physics.vertical_dynamics``); the horizontal root
   motion keeps the planted foot's point (mean of its ankle and foot joints) fixed, follows the
   ballistic centre of mass in flight and ``root_xy`` when no foot is planted; the whole trajectory
   is then centred on the mat;
4. ground reaction and zero moment point from the placed centre of mass (``physics``);
5. pass B (jitted, same chunks) poses the placed body and makes the sensor readings, the joints,
   the axis-angle pose and, when asked, the rendered frames,
   and the contact labels by the paper's rule on those readings (``mat.contact_labels``);
6. features from the frozen image encoder of ``frappe_jax.render`` when asked
   (``generate_dataset``).
"""

import dataclasses
import functools
import io
import json
import os
import pathlib
import secrets
import shutil
import stat
import warnings
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _checks, body, mat
from frappe_jax._files import atomic_write_bytes, fsync_dir
from frappe_jax._pickle import read_json_object
from frappe_jax.data.motionpro import CONTACT_JOINTS, SYNTHETIC_INCOMPLETE
from frappe_jax.render import camera as camera_lib
from frappe_jax.render import encode, encoder_params, rasterize

from . import physics
from .motions import FREE, MOTIONS

GENERATOR_VERSION = "1.0"
FPS = 30
STATURE_RANGE = (1.57, 1.85)  # m (the paper's participants)
BMI_RANGE = (18.5, 31.5)  # kg/m^2
MASS_RANGE = (44.0, 108.0)  # kg
CHUNK = 64  # frames per compiled call of each pass (body.map_frames)
DATE = "synth"  # the <date> level of the release layout
_PIN_JOINTS = ((7, 10), (8, 11))  # ankle and foot joint of the left / right leg


@dataclasses.dataclass(frozen=True)
class Subject:
  """A synthetic participant: stature (m), mass (kg), BMI (kg/m^2), betas ``(10,)`` float32."""

  stature: float
  mass: float
  bmi: float
  betas: np.ndarray


# --------------------------------------------------------------------------- subjects


@jax.jit
def _shape_measures(model, betas):
  """``(N, 10)`` betas -> ``(stature (N,), volume (N,))`` of the shaped rest mesh (m, m^3)."""
  v = body.shaped_vertices(model, betas)
  return jnp.max(v[..., 1], -1) - jnp.min(v[..., 1], -1), body.mesh_volume(model, betas)


def subject_betas(model, stature, mass, *, density=body.BODY_DENSITY):
  """Betas whose rest mesh has ``stature`` (m) and ``volume x density = mass`` (kg).

  beta0 sets the stature (on the built-in model it is linear: +-1 = +-7 cm, solved by a secant
  step that is exact for a linear map; two more for other models), beta1 the volume: the mesh
  volume is a cubic polynomial of each beta (vertices are linear in them), so four samples fit
  it exactly and Newton steps on that cubic solve it.

  Returns:
    ``(10,)`` float32 betas.

  Raises:
    ValueError: when no beta1 in ``[-5, 5]`` gives the mass.
  """
  nb = model.num_betas
  betas = np.zeros(nb, np.float64)
  b0, step = 0.0, 1.0
  for _ in range(3):  # secant steps on a local slope; the first is exact for a linear map
    probe = np.zeros((2, nb), np.float32)
    probe[:, 0] = [b0, b0 + step]
    h = np.asarray(_shape_measures(model, probe)[0], np.float64)
    if abs(stature - h[0]) < 1e-5:
      break
    b0 += (stature - h[0]) * step / (h[1] - h[0])
    step = 0.1
  betas[0] = b0
  nodes = np.array([-3.0, -1.0, 1.0, 3.0])
  probe = np.tile(betas.astype(np.float32), (4, 1))
  probe[:, 1] = nodes
  _, vol = _shape_measures(model, probe)
  coef = np.polyfit(nodes, np.asarray(vol, np.float64) * density - mass, 3)
  x = 0.0
  for _ in range(30):
    x -= np.polyval(coef, x) / np.polyval(np.polyder(coef), x)
  if not (np.isfinite(x) and -5.0 <= x <= 5.0):
    raise ValueError(f"no girth coefficient gives mass {mass:.1f} kg at stature {stature:.3f} m")
  betas[1] = x
  return betas.astype(np.float32)


def sample_subject(rng: np.random.Generator, body_model=None) -> Subject:
  """Stature uniform in ``STATURE_RANGE``, BMI uniform in ``BMI_RANGE`` (mass clipped to
  ``MASS_RANGE``), and the betas of ``subject_betas``."""
  model = body.builtin_body_model() if body_model is None else body_model
  stature = float(rng.uniform(*STATURE_RANGE))
  mass = float(np.clip(rng.uniform(*BMI_RANGE) * stature**2, *MASS_RANGE))
  betas = subject_betas(model, stature, mass)
  return Subject(stature=stature, mass=mass, bmi=mass / stature**2, betas=betas)


# --------------------------------------------------------------------------- jitted passes


@jax.jit
def _body_at_origin(model, rot, *, betas, masses):
  """Body at the origin: ``(lowest z (C,), CoM (C, 3), joints (C, 24, 3), xy min (C, 2), max)``;
  ``masses (16,)`` are the segment mass fractions."""
  out = body.forward(model, betas, rot)
  v = out.vertices
  return (
    jnp.min(v[..., 2], -1),
    body.center_of_mass_from_vertices(model, v, masses),
    out.joints,
    jnp.min(v[..., :2], -2),
    jnp.max(v[..., :2], -2),
  )


@functools.partial(jax.jit, static_argnames=("geometry", "render_fn"))
def _placed_body(
  model, rot, transl, force, zmp, frame, *, betas, key, dead, areas, geometry, render_fn
):
  """Placed body: ``(readings (C, H, W) uint8, joints (C, 24, 3), pose (C, 24, 3), lowest z (C,),
  contact (C, 10) bool, frames or None)``; contact by the paper's rule on these readings. The
  sensor noise of each chunk draws from ``key`` folded with the chunk's index (``frame[0]``, the
  chunk's first frame, over ``CHUNK``)."""
  out = body.forward(model, betas, rot, transl)
  key = jax.random.fold_in(key, frame[0] // CHUNK)
  readings = physics.pressure_frames(out.vertices, areas, force, zmp, key, dead, geometry)
  contact = mat.contact_labels(readings, out.joints[:, list(CONTACT_JOINTS)], geometry)
  frames = None if render_fn is None else render_fn(out.vertices)
  return (
    readings,
    out.joints,
    body.matrix_to_axis_angle(rot),
    jnp.min(out.vertices[..., 2], -1),
    contact,
    frames,
  )


# --------------------------------------------------------------------------- placement


def _place_xy(stance, air, root_xy, pin_rel, com_rel):
  """Horizontal root translation ``(T, 2)`` (see the module docstring, step 3)."""
  t = len(stance)
  transl = np.zeros((t, 2))
  com = np.zeros((t, 2))
  anchor = None
  # Sequential: each frame's anchor depends on the previous frame's placement.
  for k in range(t):
    s = int(stance[k])
    # The take-off frame still touches the floor, so its foot stays put; flight starts after it.
    if air[k] and k >= 2 and air[k - 1]:
      com[k] = 2 * com[k - 1] - com[k - 2]
      transl[k] = com[k] - com_rel[k]
      anchor = None
      continue
    if s == FREE:
      transl[k] = root_xy[k]
      anchor = None
    else:
      if anchor is None or s != int(stance[k - 1]):
        # The newly planted foot stays where the previous frame put it.
        anchor = pin_rel[k - 1, s] + transl[k - 1] if k else pin_rel[0, s]
      transl[k] = anchor - pin_rel[k, s]
    com[k] = com_rel[k] + transl[k]
  return transl


def generate_sequence(
  subject: Subject,
  motion,
  params: dict,
  *,
  seed: int,
  body_model=None,
  geometry=mat.DEFAULT_GEOMETRY,
  seconds: float = 10.0,
  frames: bool = False,
  camera=None,
  dead_cells=None,
) -> dict:
  """One synthetic sequence, in memory.

  Args:
    subject: the participant (``sample_subject``).
    motion: a ``motions.Motion`` or its name in ``MOTIONS``.
    params: the motion's parameters (``Motion.sample``); every key of ``motion.params`` required.
    seed: sensor-noise seed.
    body_model: the body model (default: the built-in one).
    geometry: mat geometry (preset name, ``MatGeometry`` or mapping).
    seconds: duration (s); ``round(seconds * FPS)`` frames.
    frames: also render ``(T, 128, 128)`` uint8 frames with the default frontal camera.
    camera: the camera for ``frames`` (default ``render.camera.default_camera()``).
    dead_cells: optional ``(H, W)`` bool mask of cells that always read 0.

  Returns:
    A dict of NumPy arrays: ``pressure (T, H, W) uint8``, ``betas (10,)``, ``body_pose (T, 69)``,
    ``global_orient (T, 3)``, ``transl (T, 3)``, ``keypoints (T, 24, 3)`` (float32),
    ``contact (T, 10) uint8``, and the ground truth of the physics: ``com (T, 3)``,
    ``force (T,)`` N, ``zmp (T, 2)``, ``airborne (T,)`` bool, ``lowest (T,)`` m, ``stance (T,)``;
    plus ``frames`` when asked.
  """
  model = body.builtin_body_model() if body_model is None else body_model
  geometry = mat.get_geometry(geometry)
  if isinstance(motion, str):
    if motion not in MOTIONS:
      raise ValueError(f"unknown motion {motion!r}; known: {sorted(MOTIONS)}")
    motion = MOTIONS[motion]
  missing = sorted(set(motion.params) - set(params))
  if missing:
    raise ValueError(f"params for motion {motion.name!r} lack {missing}")
  n = round(seconds * FPS)
  if n < 3:
    raise ValueError(f"seconds must give at least 3 frames at {FPS} fps, got {seconds!r}")
  dt = 1.0 / FPS
  betas = jnp.asarray(subject.betas, jnp.float32)
  rest = np.asarray(body.rest_joints(model, betas), np.float64)
  traj = motion.build(np.arange(n) / FPS, params, rest)
  rot = traj["rot"].astype(np.float32)

  # Pass A: at the origin.
  masses = body.segment_masses(model, betas, 1.0)
  low, com_rel, joints_rel, lo_xy, hi_xy = (
    np.asarray(x, np.float64)
    for x in body.map_frames(_body_at_origin, model, rot, chunk=CHUNK, betas=betas, masses=masses)
  )

  # Placement.
  com_z, air = physics.vertical_dynamics(com_rel[:, 2] - low, dt)
  root_z = com_z - com_rel[:, 2]
  pin_rel = np.stack([joints_rel[:, list(j), :2].mean(1) for j in _PIN_JOINTS], 1)
  xy = _place_xy(traj["stance"], air, traj["root_xy"], pin_rel, com_rel[:, :2])
  lo, hi = (lo_xy + xy).min(0), (hi_xy + xy).max(0)
  xy = xy + (np.array(geometry.center) - (lo + hi) / 2)
  transl = np.concatenate([xy, root_z[:, None]], -1)
  com = com_rel + transl
  force, zmp = physics.ground_reaction(com, subject.mass, dt, air)

  # Pass B: placed.
  faces = model.faces
  areas = physics.vertex_areas(body.shaped_vertices(model, betas), faces)
  dead = jnp.zeros(geometry.shape, bool) if dead_cells is None else jnp.asarray(dead_cells, bool)
  render_fn = None
  if frames:
    cam = _default_camera() if camera is None else camera
    render_fn = _Renderer(cam, faces, rasterize.render)
  outs = body.map_frames(
    _placed_body,
    model,
    rot,
    *(x.astype(np.float32) for x in (transl, force, zmp)),
    np.arange(n),
    chunk=CHUNK,
    betas=betas,
    key=jax.random.key(seed),
    dead=dead,
    areas=areas,
    geometry=geometry,
    render_fn=render_fn,
  )
  pressure, joints, pose, lowest, contact = outs[:5]
  pose = pose.astype(np.float32)
  result = {
    "pressure": pressure,
    "betas": np.asarray(subject.betas, np.float32),
    "global_orient": pose[:, 0],
    "body_pose": pose[:, 1:].reshape(n, 69),
    "transl": transl.astype(np.float32),
    "keypoints": joints.astype(np.float32),
    "contact": np.asarray(contact).astype(np.uint8),
    "com": com,
    "force": force,
    "zmp": zmp,
    "airborne": air,
    "lowest": lowest.astype(np.float64),
    "stance": traj["stance"],
  }
  if frames:
    result["frames"] = outs[5]
  return result


@functools.cache
def _default_camera():
  """One default camera object, so the compiled pass B (keyed on it) is reused across calls."""
  return camera_lib.default_camera()


@dataclasses.dataclass(frozen=True)
class _Renderer:
  """Hashable vertices -> frames closure (a static argument of ``_pass_b``)."""

  camera: object
  faces: object
  render: object

  def __hash__(self):
    return hash((id(self.camera), id(self.faces), self.render))

  def __eq__(self, other):
    return (
      isinstance(other, _Renderer)
      and self.camera is other.camera
      and self.faces is other.faces
      and self.render is other.render
    )

  def __call__(self, vertices):
    return self.render(vertices, self.faces, self.camera)


# --------------------------------------------------------------------------- files


def _npy_bytes(array, allow_pickle=False) -> bytes:
  buf = io.BytesIO()
  np.save(buf, array, allow_pickle=allow_pickle)
  return buf.getvalue()


def _npz_bytes(**arrays) -> bytes:
  """A compressed ``.npz`` with fixed member timestamps, so equal arrays give equal bytes."""
  buf = io.BytesIO()
  with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
    for name, a in arrays.items():
      info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
      info.compress_type = zipfile.ZIP_DEFLATED
      z.writestr(info, _npy_bytes(np.asarray(a)), compresslevel=1)
  return buf.getvalue()


def _json_bytes(obj) -> bytes:
  return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()


def generate_dataset(
  out_dir,
  *,
  num_subjects: int = 6,
  seconds: float = 60.0,
  motions=None,
  seed: int = 0,
  geometry=mat.DEFAULT_GEOMETRY,
  body_model=None,
  frames: bool = True,
  features: bool = True,
  dead_cell_fraction: float = 0.0,
  force: bool = False,
  progress=None,
) -> dict:
  """Write a synthetic dataset in the release layout (module docstring).

  Args:
    out_dir: dataset root: new, or an empty folder, or (with ``force``) an earlier synthetic
      dataset, which is replaced once the new one is complete: its files and folders, as its
      ``frappe_synthetic.json`` lists them (``"written"``), are deleted, and nothing else. A run
      killed mid-way counts as one (its ``frappe_synthetic.incomplete`` lists what it was
      writing; the temporaries of its atomic writes are its own too). Any other non-empty folder
      is refused: real data must never be mixed with, or labelled as, synthetic data.
    num_subjects: participants ``S01``, ``S02``, ...
    seconds: length of every sequence (s).
    motions: motion names (default: all of ``MOTIONS``).
    seed: everything random (subjects, parameters, noise, dead cells) derives from it.
    geometry: mat geometry.
    body_model: the body model (default: the built-in one).
    frames: write ``frames.npy`` (rendered frontal frames).
    features: write ``feature_hrnet.npy`` from the frozen image encoder (renders frames for it).
    dead_cell_fraction: fraction of mat cells that always read 0 (the same cells everywhere).
    force: replace an earlier synthetic dataset at ``out_dir``. Refused, nothing deleted or
      written, when ``out_dir`` also holds anything that dataset's listing does not name (the
      error names the first few and their count), or when the dataset was made by a version
      before the listing (its ``frappe_synthetic.json`` has no ``"written"``, or its marker is
      the old plain text): then which files are the generator's cannot be told, so the user
      deletes it.
    progress: optional ``progress(done)`` called with the number of sequences written so far
      after each one (up to ``num_subjects * len(motions)``), e.g. ``train.logs.Progress.update``.

  Returns:
    The summary dict also written to ``frappe_synthetic.json`` (``"written"``: ``{"folders",
    "files"}``, the relative paths of what it wrote).

  Raises:
    ValueError: bad arguments (unknown motion, non-positive counts), or an ``out_dir`` that is
      not empty and not replaceable (see above).
  """
  model = body.builtin_body_model() if body_model is None else body_model
  geometry = mat.get_geometry(geometry)
  names = list(MOTIONS) if motions is None else list(motions)
  unknown = [m for m in names if m not in MOTIONS]
  if unknown:
    raise ValueError(f"motions {unknown} are unknown; known: {sorted(MOTIONS)}")
  num_subjects = _checks.integer(num_subjects, "num_subjects")
  if not 0.0 <= dead_cell_fraction < 1.0:
    raise ValueError(f"dead_cell_fraction must be in [0, 1), got {dead_cell_fraction!r}")
  target = pathlib.Path(os.path.abspath(out_dir))
  listing = _check_replaceable(target, force)
  target.parent.mkdir(parents=True, exist_ok=True)
  root = _sibling(target, "synth")
  try:
    summary = _write_dataset(
      root,
      model,
      geometry,
      names,
      num_subjects,
      seconds,
      seed,
      frames,
      features,
      dead_cell_fraction,
      progress,
    )
    _replace(root, target, listing)
  finally:
    shutil.rmtree(root, ignore_errors=True)
  return summary


_META = "frappe_synthetic.json"


def _sequence_files(frames: bool, features: bool) -> tuple[str, ...]:
  """The files of one sequence folder, in the order ``_write_dataset`` writes them."""
  names = ("pressure.npz", "smpl.npy", "keypoints.npy", "contact.npy", "camera.json")
  return (
    *names,
    "subject.json",
    *(("frames.npy",) if frames else ()),
    *(("feature_hrnet.npy",) if features else ()),
  )


def _plan(num_subjects: int, names, frames: bool, features: bool) -> dict:
  """``{"folders", "files"}``: the sorted relative POSIX paths of everything ``_write_dataset``
  writes (the root's metadata files and its marker included), known before the first write."""
  folders, files = set(), {_META, SYNTHETIC_INCOMPLETE}
  for si in range(num_subjects):
    subject = f"S{si + 1:02d}"
    folders |= {subject, f"{subject}/{DATE}"}
    for mname in names:
      folder = f"{subject}/{DATE}/{mname}"
      folders.add(folder)
      files |= {f"{folder}/{n}" for n in _sequence_files(frames, features)}
  return {"folders": sorted(folders), "files": sorted(files)}


def _listing(target: pathlib.Path) -> tuple[set, set] | None:
  """``(folders, files)`` an earlier run of the generator wrote in ``target``, as its
  ``frappe_synthetic.json`` (``"written"``) or, for a run killed mid-way, its marker records;
  None when neither holds a listing (an older version's, or neither file there)."""
  for name in (_META, SYNTHETIC_INCOMPLETE):
    path = target / name
    if path.is_symlink() or not path.is_file():
      continue  # the generator writes no links: a link there is not its file
    try:
      written = read_json_object(path).get("written")
    except (OSError, ValueError):  # unreadable, not JSON, not an object
      continue
    if not isinstance(written, dict):
      continue
    folders, files = written.get("folders"), written.get("files")
    if all(isinstance(x, list) and all(isinstance(e, str) for e in x) for x in (folders, files)):
      return set(folders), set(files) | {_META, SYNTHETIC_INCOMPLETE}
  return None


def _own_file(rel: str, files: set) -> bool:
  """Whether the file at ``rel`` is one of ``files`` or the temporary of an atomic write of one
  (``.<name>.<random>.tmp`` beside it: a run killed mid-write leaves it)."""
  if rel in files:
    return True
  folder, _, name = rel.rpartition("/")
  if not (name.startswith(".") and name.endswith(".tmp")):
    return False
  stem = name[1 : -len(".tmp")].rpartition(".")[0]
  return bool(stem) and (f"{folder}/{stem}" if folder else stem) in files


def _rel(top: str, root: pathlib.Path, name: str) -> str:
  return pathlib.Path(os.path.relpath(os.path.join(top, name), root)).as_posix()


def _foreign(root: pathlib.Path, listing: tuple[set, set]) -> list[str]:
  """What lies in ``root`` that ``listing`` does not name, sorted (folders end in ``/`` and are
  not looked into). Links are never the generator's, whatever their names; none is followed."""
  folders, files = listing
  found = []
  for top, dirs, names in os.walk(root):
    keep = []
    for d in sorted(dirs):
      rel = _rel(top, root, d)
      if os.path.islink(os.path.join(top, d)) or rel not in folders:
        found.append(rel + "/")
      else:
        keep.append(d)
    dirs[:] = keep
    for n in sorted(names):
      path, rel = os.path.join(top, n), _rel(top, root, n)
      if os.path.islink(path) or not os.path.isfile(path) or not _own_file(rel, files):
        found.append(rel)
  return sorted(found)


def _refuse_foreign(target: pathlib.Path, listing: tuple[set, set]) -> None:
  found = _foreign(target, listing)
  if found:
    raise ValueError(
      f"{target} holds {len(found)} entr{'y' if len(found) == 1 else 'ies'} that synth did not "
      f"write ({_checks.first_few(found)}): --force deletes only what an earlier synth wrote "
      "there, so nothing is deleted; move them out or choose another folder"
    )


def _check_replaceable(target: pathlib.Path, force: bool) -> tuple[set, set] | None:
  """What ``force`` may delete in ``target`` (``_listing``), or None when it holds nothing.

  Raises:
    ValueError: ``target`` is a file; it is not empty and holds no synthetic dataset (neither
      ``frappe_synthetic.json`` nor the marker); it holds one and ``force`` is off; its dataset
      lists nothing (an older version's: refused, since its files cannot be told from others);
      it holds anything its listing does not name (``_refuse_foreign``).
  """
  if not target.is_dir() or not any(target.iterdir()):
    if target.exists() and not target.is_dir():
      raise ValueError(f"{target} exists and is not a folder")
    return None
  if not any((target / n).is_file() for n in (_META, SYNTHETIC_INCOMPLETE)):
    raise ValueError(
      f"{target} is not empty and holds no synthetic dataset (no frappe_synthetic.json): "
      f"refusing to write into it; choose a new or empty folder"
    )
  if not force:
    raise ValueError(
      f"{target} holds an earlier synthetic dataset; pass --force (force=True) to replace it"
    )
  listing = _listing(target)
  if listing is None:
    raise ValueError(
      f"{target} holds a synthetic dataset made by an older frappe-jax, whose "
      f"frappe_synthetic.json (or {SYNTHETIC_INCOMPLETE}) does not list the files it wrote: "
      "--force cannot tell them from files of yours, so it deletes nothing; delete the folder "
      "yourself or choose a new one"
    )
  _refuse_foreign(target, listing)
  return listing


def _replace(new: pathlib.Path, target: pathlib.Path, listing: tuple[set, set] | None) -> None:
  """Rename the finished dataset ``new`` to ``target``; an earlier dataset there (``listing``:
  what it holds) is renamed aside first, then only its listed files and folders are deleted."""
  if listing is not None and target.is_dir() and any(target.iterdir()):
    _refuse_foreign(target, listing)  # again: the run took a while, a user may have added some
    old = _sibling(target, "old")
    os.replace(target, old / "dataset")
    os.replace(new, target)
    left = _remove_listed(old / "dataset", listing)
    if left:  # only when something was added between the check and the rename
      warnings.warn(
        f"{old / 'dataset'}: kept what the earlier dataset at {target} did not list "
        f"({', '.join(left[:5])}); move it back where it belongs",
        stacklevel=3,
      )
    else:
      os.rmdir(old)
  else:
    os.replace(new, target)  # a new name, or an empty folder, replaced in one rename
  fsync_dir(target.parent)


def _remove_listed(root: pathlib.Path, listing: tuple[set, set]) -> list[str]:
  """Delete the files and (emptied) folders under ``root`` that ``listing`` names, deepest first,
  following no link (a link is removed only when it is ``root`` itself, not what it leads to);
  returns what is left (``_foreign``), ``root`` gone when nothing is."""
  if root.is_symlink():  # the user's link to a dataset: the link goes, the folder is kept
    root.unlink()
    return []
  folders, files = listing
  for top, dirs, names in os.walk(root, topdown=False):
    for n in names:
      path = os.path.join(top, n)
      if stat.S_ISREG(os.lstat(path).st_mode) and _own_file(_rel(top, root, n), files):
        os.unlink(path)
    for d in dirs:
      path = os.path.join(top, d)
      if not os.path.islink(path) and _rel(top, root, d) in folders:
        try:
          os.rmdir(path)
        except OSError:  # not empty: something unlisted is in it
          pass
  left = _foreign(root, listing)
  if not left:
    os.rmdir(root)
  return left


def _sibling(target: pathlib.Path, tag: str) -> pathlib.Path:
  """A new hidden folder beside ``target`` (``os.mkdir``: the umask's permissions, which the
  dataset keeps after the rename; ``mkdtemp`` would make it private)."""
  path = target.parent / f".{target.name}.{tag}-{os.getpid()}-{secrets.token_hex(4)}"
  path.mkdir()
  return path


def _write_dataset(
  root,
  model,
  geometry,
  names,
  num_subjects,
  seconds,
  seed,
  frames,
  features,
  dead_cell_fraction,
  progress,
) -> dict:
  """``generate_dataset``'s work, into the fresh folder ``root``: the marker (with the plan of
  what is written, so ``force`` can replace a run killed mid-way), the sequences, then
  ``frappe_synthetic.json`` (with the same listing). Every write stays inside ``root``
  (``_files.check_inside``: a link planted there is refused, ``OutsideFolderError``)."""
  plan = _plan(num_subjects, names, frames, features)
  marker = {"note": "frappe-jax synth is writing this dataset", "written": plan}
  atomic_write_bytes(root / SYNTHETIC_INCOMPLETE, _json_bytes(marker), inside=root)
  seeds = np.random.SeedSequence(seed)
  dead_rng, *subject_seeds = (np.random.default_rng(s) for s in seeds.spawn(1 + num_subjects))
  dead = dead_rng.random(geometry.shape) < dead_cell_fraction
  enc_params = encoder_params(seed) if features else None
  camera = _default_camera()
  camera_json = camera_lib.camera_to_json(camera)
  render_frames = frames or features
  sequences = []
  for si, rng in enumerate(subject_seeds):
    subject = sample_subject(rng, model)
    sname = f"S{si + 1:02d}"
    for mname in names:
      motion = MOTIONS[mname]
      params = motion.sample(rng)
      seq_seed = int(rng.integers(2**31 - 1))
      seq = generate_sequence(
        subject,
        motion,
        params,
        seed=seq_seed,
        body_model=model,
        geometry=geometry,
        seconds=seconds,
        frames=render_frames,
        camera=camera,
        dead_cells=dead,
      )
      folder = root / sname / DATE / mname
      info = {
        "stature": subject.stature,
        "mass": subject.mass,
        "bmi": subject.bmi,
        "betas": [float(b) for b in subject.betas],
        "sex": None,
        "motion": mname,
        "category": motion.category,
        "params": params,
      }
      smpl = {k: seq[k] for k in ("betas", "body_pose", "global_orient", "transl")}
      files = {
        "pressure.npz": _npz_bytes(pressure=seq["pressure"]),
        "smpl.npy": _npy_bytes(smpl, allow_pickle=True),
        "keypoints.npy": _npy_bytes(seq["keypoints"]),
        "contact.npy": _npy_bytes(seq["contact"]),
        "camera.json": _json_bytes(camera_json),
        "subject.json": _json_bytes(info),
      }
      if frames:
        files["frames.npy"] = _npy_bytes(seq["frames"])
      if features:
        feats = np.concatenate(
          [
            np.asarray(encode(enc_params, seq["frames"][i : i + CHUNK]))
            for i in range(0, len(seq["frames"]), CHUNK)
          ]
        )
        files["feature_hrnet.npy"] = _npy_bytes(feats.astype(np.float32))
      assert tuple(files) == _sequence_files(frames, features)  # what the plan lists
      for name, data in files.items():
        atomic_write_bytes(folder / name, data, inside=root)
      if progress is not None:
        progress(len(sequences) + 1)
      sequences.append(
        {
          "name": f"{sname}/{DATE}/{mname}",
          "subject": sname,
          "motion": mname,
          "frames": len(seq["pressure"]),
          "airborne_frames": int(seq["airborne"].sum()),
        }
      )
  summary = {
    "format": "frappe_synthetic",
    "generator_version": GENERATOR_VERSION,
    "seed": int(seed),
    "fps": FPS,
    "body_model": {"name": model.name, "sha256": body.body_model_sha256(model)},
    "geometry": geometry.to_dict(),
    "calibration": physics.CALIBRATION,
    "sensor": {
      "noise_std": physics.NOISE_STD,
      "dead_band": physics.DEAD_BAND,
      "saturation": physics.SATURATION,
      "contact_band_m": physics.CONTACT_BAND,
      "dead_cell_fraction": dead_cell_fraction,
    },
    "camera": camera_json,
    "density": body.BODY_DENSITY,
    "seconds": float(seconds),
    "frames": bool(frames),
    "features": features,
    "motions": {m: MOTIONS[m].category for m in names},
    "sequences": sequences,
    "written": {**plan, "files": [f for f in plan["files"] if f != SYNTHETIC_INCOMPLETE]},
  }
  atomic_write_bytes(root / _META, _json_bytes(summary), inside=root)
  (root / SYNTHETIC_INCOMPLETE).unlink()
  return summary
