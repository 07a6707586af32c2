"""Files the release's README has users generate, and a check of the mat's placement.

``label_contacts`` (``frappe-jax label-contacts``) writes each sequence's ``contact.npy`` with the
paper's rule (``mat.contact_labels``) on its pressure and the joints of its SMPL fit, for tools that
expect the file (``prepare`` derives the same labels itself when the file is absent).

``check_geometry`` (``frappe-jax check-geometry``) measures how well mat placements fit real data:
over every frame, each contact joint low enough to touch the floor (``z <= 0.15 m``) should stand
over loaded cells, so the distance from its ground projection to the nearest loaded cell centre is
small under the right placement and large under a mirrored or shifted one. The median over all
such joint-frames ranks the candidates. A body standing symmetrically on both feet looks the same
mirrored, so data with walking or one-legged stances tell placements apart best.
"""

import functools
import io
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from .. import mat
from .._files import atomic_write_bytes, check_inside, remove_stale_temporaries
from .._pickle import NpzArchive
from ..body import BodyModel, body_model_sha256, map_frames
from .convert import _check_model, _read_meta, _resolve_geometry, derive_contact, fit_joints
from .motionpro import CONTACT_JOINTS, find_sequences, read_sequence

__all__ = ["check_geometry", "label_contacts"]


def _model_check(root, body_model, allow_model_mismatch) -> dict | None:
  if not isinstance(body_model, BodyModel):
    raise TypeError(f"body_model must be a BodyModel, got {type(body_model).__name__}")
  meta = _read_meta(root)
  used = {"name": body_model.name, "sha256": body_model_sha256(body_model)}
  _check_model(root, meta, used, allow_model_mismatch)
  return meta


def label_contacts(
  root,
  *,
  body_model,
  geometry=None,
  repair=None,
  force: bool = False,
  allow_model_mismatch: bool = False,
  chunk_frames: int = 256,
  out=print,
) -> dict:
  """Write ``contact.npy`` into every sequence folder under ``root``.

  Each file is ``(T, 10)`` float64 0/1 (the dtype the release's script writes), columns in
  ``CONTACT_JOINTS`` order (the release's), one row per frame of the aligned streams (so
  ``read_sequence`` with the same ``repair`` reads it back), written atomically. An existing
  ``contact.npy`` is kept unless ``force``, so a run killed part-way is finished by running it
  again (the temporary a kill mid-write leaves is removed then).

  Args:
    root: the raw dataset root.
    body_model: the body model of the SMPL fits (the model-mismatch rule of ``prepare`` holds).
    geometry: the mat geometry; None: as ``frappe_synthetic.json`` records, else the default.
    repair: as ``read_sequence``.
    force: replace existing files.
    allow_model_mismatch: as ``prepare``.
    chunk_frames: frames per jitted call.
    out: where one line per sequence goes.

  Returns:
    ``{"written": [sequence names], "kept": [sequence names]}``.

  Raises:
    OutsideFolderError: (a ``ValueError``) a ``contact.npy`` to write is a symlink leading out
      of its sequence folder (``_files.check_inside``): the rename would replace the link, not
      the file it points at; checked for every sequence first, so nothing is written then.
  """
  root = pathlib.Path(root)
  meta = _model_check(root, body_model, allow_model_mismatch)
  geometry = _resolve_geometry(root, meta, geometry)
  sequences = find_sequences(root, "subject/date/motion")
  if not sequences:
    raise ValueError(f"{root}: no sequence folder (a folder holding pressure.npz) under it")
  # A sequence folder may itself be a link (a dataset assembled from links): only the file in it
  # is checked. All before the first (slow) fit, so a refusal leaves no dataset half labelled.
  for path in sequences:
    target = path.path / "contact.npy"
    if force or not target.exists():
      check_inside(target, path.path)
  written, kept = [], []
  for path in sequences:
    target = path.path / "contact.npy"
    for name in remove_stale_temporaries(target):
      out(f"  {path.name}: removed {name}, left by a run killed while writing contact.npy")
    if target.exists() and not force:
      kept.append(path.name)
      out(f"  {path.name}: contact.npy kept (pass --force to replace it)")
      continue
    seq = read_sequence(path, geometry=geometry, repair=repair)
    joints = fit_joints(body_model, seq, chunk_frames=chunk_frames)
    labels = derive_contact(seq.pressure, joints, geometry, chunk_frames=chunk_frames)
    buffer = io.BytesIO()
    np.save(buffer, labels.astype(np.float64))
    atomic_write_bytes(target, buffer.getvalue(), inside=path.path)
    written.append(path.name)
    out(f"  {path.name}: wrote contact.npy {labels.shape} ({int(labels.sum())} contacts)")
  return {"written": written, "kept": kept}


@functools.partial(jax.jit, static_argnames=("geometry",))
def _placement_fit(_, pressure, joints, *, geometry, threshold, height):
  """Both directions of the fit of ``C`` frames: per contact joint ``(C, 10)``, the distance from
  its ground projection to the nearest cell reading at least ``threshold`` (inf on an empty
  frame), whether it is low enough to touch the floor and whether its projection is on the mat;
  per frame ``(C,)``, the reading-weighted mean distance from the loaded cells to the nearest low
  contact joint (NaN without load or without a low joint)."""
  centres = mat.cell_centers(geometry)[..., :2].reshape(-1, 2)  # (HW, 2)
  readings = pressure.reshape(pressure.shape[0], -1).astype(jnp.float32)  # (C, HW)
  loaded = readings >= threshold
  xy = joints[:, list(CONTACT_JOINTS), :2]  # (C, 10, 2)
  low = joints[:, list(CONTACT_JOINTS), 2] <= height
  d2 = jnp.sum((xy[:, :, None, :] - centres) ** 2, axis=-1)  # (C, 10, HW)
  nearest = jnp.sqrt(jnp.min(jnp.where(loaded[:, None], d2, jnp.inf), axis=-1))
  to_joint = jnp.sqrt(jnp.min(jnp.where(low[:, :, None], d2, jnp.inf), axis=1))  # (C, HW)
  weights = jnp.where(loaded, readings, 0.0)
  total = jnp.sum(weights, axis=-1)
  usable = (total > 0) & jnp.any(low, axis=-1)
  mean = jnp.sum(jnp.where(loaded, weights * to_joint, 0.0), -1) / jnp.where(usable, total, 1.0)
  return nearest, low, mat.in_mat(geometry, xy), jnp.where(usable, mean, jnp.nan)


def _frame_shape(folder: pathlib.Path) -> tuple[int, ...]:
  with NpzArchive(folder / "pressure.npz") as archive:
    if "pressure" not in archive.files:
      raise ValueError(f"{folder / 'pressure.npz'}: missing key 'pressure'")
    return tuple(archive["pressure"].shape[1:])


def check_geometry(
  root,
  geometries=None,
  *,
  body_model,
  repair=None,
  threshold: float = 1.0,
  height: float = 0.15,
  allow_model_mismatch: bool = False,
  chunk_frames: int = 32,
  out=print,
) -> dict:
  """How well each candidate mat placement fits the data under ``root``.

  For every frame with load and every contact joint at most ``height`` above the floor: the
  distance from the joint's ground projection to the nearest cell centre reading at least
  ``threshold``. Under the right placement feet stand on their own footprints (a few cm); a
  mirrored or shifted placement puts them tens of cm away.

  Args:
    root: the raw dataset root (folders with ``pressure.npz`` and ``smpl.npy``).
    geometries: preset names, ``MatGeometry`` objects or mappings; None: every preset whose
      frame shape is the data's.
    body_model: the body model of the SMPL fits (the model-mismatch rule of ``prepare`` holds).
    repair: as ``read_sequence``.
    threshold: the reading (raw units) from which a cell counts as loaded.
    height: metres; higher joints are not expected to touch the mat.
    allow_model_mismatch: as ``prepare``.
    chunk_frames: frames per jitted call.
    out: where the table goes.

  Returns:
    ``{geometry name: {"median_m", "p90_m", "count", "on_mat", "load_to_joint_m"}}`` in the
    candidates' order: the median and 90th percentile of those distances (metres), how many
    joint-frames they cover, the fraction of them whose projection lies on the mat, and the
    other direction: the median over frames of the reading-weighted mean distance from the
    loaded cells to the nearest low contact joint (it also separates placements on frames where
    both feet are down and a mirror puts each foot over the other's footprint).
  """
  root = pathlib.Path(root)
  _model_check(root, body_model, allow_model_mismatch)
  sequences = find_sequences(root, "subject/date/motion")
  if not sequences:
    raise ValueError(f"{root}: no sequence folder (a folder holding pressure.npz) under it")
  if geometries is None:
    shape = _frame_shape(sequences[0].path)
    candidates = [g for g in mat.PRESETS.values() if g.shape == shape]
    if not candidates:
      raise ValueError(
        f"{sequences[0].path / 'pressure.npz'}: no mat preset has {'x'.join(map(str, shape))} "
        f"frames; name the candidates (--geometry)"
      )
  else:
    candidates = [mat.get_geometry(g) for g in geometries]
  if len({g.shape for g in candidates}) > 1:
    raise ValueError(
      "the candidate geometries must share one frame shape, got "
      + ", ".join(f"{g.name} {g.rows}x{g.cols}" for g in candidates)
    )
  found = {g.name: ([], [], []) for g in candidates}
  for path in sequences:
    seq = read_sequence(path, geometry=candidates[0], repair=repair)
    joints = fit_joints(body_model, seq, chunk_frames=256)
    for g in candidates:
      nearest, low, on, load = map_frames(
        _placement_fit,
        None,
        seq.pressure,
        joints,
        chunk=chunk_frames,
        geometry=g,
        threshold=threshold,
        height=height,
      )
      keep = low & np.isfinite(nearest)
      for bucket, values in zip(found[g.name], (nearest[keep], on[keep], load[np.isfinite(load)])):
        bucket.append(values)
  result = {}
  for g in candidates:
    nearest, on, load = (np.concatenate(b) for b in found[g.name])
    result[g.name] = {
      "median_m": float(np.median(nearest)) if nearest.size else math.nan,
      "p90_m": float(np.percentile(nearest, 90)) if nearest.size else math.nan,
      "count": int(nearest.size),
      "on_mat": float(np.mean(on)) if nearest.size else math.nan,
      "load_to_joint_m": float(np.median(load)) if load.size else math.nan,
    }
  width = max(len("geometry"), *(len(name) for name in result))
  out(
    f"{'geometry'.ljust(width)}  median (mm)  p90 (mm)  load->joint (mm)  joint-frames  on the mat"
  )
  for name, r in result.items():
    out(
      f"{name.ljust(width)}  {r['median_m'] * 1000:11.1f}  {r['p90_m'] * 1000:8.1f}  "
      f"{r['load_to_joint_m'] * 1000:16.1f}  {r['count']:12d}  {r['on_mat']:10.0%}"
    )
  best = min(result, key=lambda k: (math.isnan(result[k]["median_m"]), result[k]["median_m"]))
  out(
    f"best fit: {best} (the smallest median distance from a low contact joint to the nearest "
    "loaded cell)"
  )
  return result
