"""What a trained run carries besides its config, so it can predict on other data: ``run.json``.

``config.json`` holds the resolved config, the regressor's initial pose and translation included
(``run.resolve_model_config``). ``run.json``, written atomically beside it when training starts,
holds what the weights were trained against and the config does not say: the mat geometry, the
body model (name and hash of its arrays) and FRAPPE's image input (``image_features`` of width
``F``, or ``frames`` of shape ``(h, w)`` for the frozen encoder). Rebuilding the run on other data
(``eval --data``, ``predict``) checks the data against it: a different geometry, body model or
image input is an error naming both values, never a silently different model.

It also records the config the run was (last) started with, as written to ``config.json``:
``train --resume`` refuses a ``config.json`` edited since, naming the fields that differ
(``edited_fields``), since its checkpoints were made under the recorded one.
"""

import json
import math
import os

import jax

from frappe_jax import _files, body, mat
from frappe_jax._pickle import read_json

RUN_FILE = "run.json"
FORMAT = "frappe_run"
# 2: a checkpoint's state holds the regressor's starting point (``TrainState.constants``).
# 3: it holds the config's numbers (``TrainState.hyper``) and the optimizer state of a rule built
# from them. An earlier version's checkpoints do not restore into this version's state: why.
VERSION = 3
_OLDER = {
  1: "lack the regressor's starting point (TrainState.constants)",
  2: (
    "lack the config's numbers (TrainState.hyper: the learning-rate schedule, weight decay, "
    "clip norm and loss weights, now inputs of the compiled steps) and hold an optimizer state "
    "of another layout"
  ),
}
IMAGE_INPUTS = ("image_features", "frames")


def run_info(config, dataset, body_model) -> dict:
  """The ``run.json`` record of a run built from ``config`` on ``dataset`` with ``body_model``."""
  image = None
  if config.model.kind != "pressure":
    if dataset.feature_dim is not None:
      image = {"input": "image_features", "feature_dim": dataset.feature_dim}
    else:
      image = {"input": "frames", "frame_shape": list(dataset.frame_shape or ())}
  return {
    "format": FORMAT,
    "version": VERSION,
    "geometry": dataset.geometry.to_dict(),
    "body_model": {"name": body_model.name, "sha256": body.body_model_sha256(body_model)},
    "image": image,
    "config": json.loads(config.to_json()),
  }


def save_run_info(workdir, info: dict) -> None:
  """Write ``<workdir>/run.json`` atomically (process 0 of a multi-host run)."""
  if jax.process_index() == 0:
    _files.atomic_write_bytes(os.path.join(workdir, RUN_FILE), json.dumps(info, indent=2).encode())


def load_run_info(workdir, *, required=False) -> dict | None:
  """The validated ``run.json`` of ``workdir`` (None when there is none and not ``required``).

  Raises:
    FileNotFoundError: ``required`` and the file is missing.
    ValueError: a field is missing or malformed (naming the file and the field).
  """
  path = os.path.join(workdir, RUN_FILE)
  if not os.path.isfile(path):
    if required:
      raise FileNotFoundError(
        f"{workdir!r} holds no {RUN_FILE} (the geometry, body model and image input a run was "
        "trained with): train it with this version of frappe-jax"
      )
    return None
  info = read_json(path)
  if not isinstance(info, dict) or info.get("format") != FORMAT:
    raise ValueError(f"{path}: field 'format' must be {FORMAT!r}")
  version = info.get("version")
  if version != VERSION:
    why = _OLDER.get(version) if type(version) is int else None
    raise ValueError(
      f"{path}: field 'version' must be {VERSION}, got {version!r}: the run was trained by a "
      "frappe-jax whose checkpoints this one cannot restore; retrain it, or evaluate it with the "
      "version that trained it" + (f" (version {version}'s checkpoints {why})" if why else "")
    )
  try:
    info["geometry"] = mat.get_geometry(info.get("geometry"))
  except (TypeError, ValueError) as e:
    raise ValueError(f"{path}: field 'geometry': {e}") from None
  model = info.get("body_model")
  if not (
    isinstance(model, dict) and all(isinstance(model.get(k), str) for k in ("name", "sha256"))
  ):
    raise ValueError(f"{path}: field 'body_model' must be {{'name': str, 'sha256': str}}")
  image = info.get("image")
  if image is not None:
    ok = isinstance(image, dict) and image.get("input") in IMAGE_INPUTS
    if ok and image["input"] == "image_features":
      ok = _positive_ints([image.get("feature_dim")])
    elif ok:
      shape = image.get("frame_shape")
      ok = isinstance(shape, list) and len(shape) == 2 and _positive_ints(shape)
    if not ok:
      raise ValueError(
        f"{path}: field 'image' must be null, {{'input': 'image_features', 'feature_dim': F}} "
        f"or {{'input': 'frames', 'frame_shape': [h, w]}}, got {image!r}"
      )
  if not isinstance(info.get("config", {}), dict):
    raise ValueError(f"{path}: field 'config' must be the config as a JSON object")
  return info


def edited_fields(info: dict, workdir) -> list[str] | None:
  """The dotted fields of ``<workdir>/config.json`` that differ from the config ``info`` (the
  run's ``run.json``) records; None when ``run.json`` records none (written by an earlier
  version). Fields that only one of them has count as differing."""
  recorded = info.get("config")
  if recorded is None:
    return None
  path = os.path.join(workdir, "config.json")
  on_disk = read_json(path)
  return differing_fields(recorded, on_disk)


def differing_fields(a: dict, b: dict) -> list[str]:
  """The dotted fields in which two plain (JSON) configs differ, sorted; a field only one of
  them has counts as differing."""
  a, b = _flat(a), _flat(b)
  return sorted(k for k in a.keys() | b.keys() if a.get(k, _MISSING) != b.get(k, _MISSING))


_MISSING = object()


def _flat(node, prefix="") -> dict:
  if not isinstance(node, dict) or not node:
    return {prefix.rstrip("."): node}
  return {k: v for key, value in node.items() for k, v in _flat(value, f"{prefix}{key}.").items()}


def _positive_ints(values) -> bool:
  return all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in values)


def describe_geometry(g: mat.MatGeometry) -> str:
  x, y = g.origin
  return (
    f"{g.name!r} ({g.rows}x{g.cols} cells of {g.cell * 1000:g} mm, origin ({x:g}, {y:g}), "
    f"flip_h={g.flip_h}, flip_v={g.flip_v})"
  )


def same_placement(a: mat.MatGeometry, b: mat.MatGeometry) -> bool:
  """Whether two geometries place every cell at the same world point (names aside)."""
  close = all(
    math.isclose(u, v, rel_tol=1e-9, abs_tol=1e-9)
    for u, v in zip((a.cell, *a.origin), (b.cell, *b.origin))
  )
  return close and (a.shape, a.flip_h, a.flip_v) == (b.shape, b.flip_h, b.flip_v)


def check_geometry(info: dict, geometry, *, source: str, workdir) -> None:
  """``geometry`` (the data's, from ``source``) must place the mat as the run's did."""
  geometry = mat.get_geometry(geometry)
  if not same_placement(info["geometry"], geometry):
    raise ValueError(
      f"{source}: mat geometry {describe_geometry(geometry)} differs from the geometry "
      f"{describe_geometry(info['geometry'])} that the run {workdir} was trained on "
      f"({RUN_FILE}); prepare or record the data with the run's geometry"
    )


def check_body_model(info: dict, body_model, *, workdir) -> None:
  """``body_model`` (the one in use) must be the run's (by the hash of its arrays)."""
  stored, sha = info["body_model"], body.body_model_sha256(body_model)
  if stored["sha256"] != sha:
    raise ValueError(
      f"body model {body_model.name!r} (sha256 {sha[:12]}...) is not the model "
      f"{stored['name']!r} (sha256 {stored['sha256'][:12]}...) that the run {workdir} was "
      f"trained with ({RUN_FILE}); give the same body model file"
    )


def check_image_input(info: dict, *, feature_dim, frame_shape, source: str, workdir) -> None:
  """FRAPPE's image input of the data (from ``source``) must be the one the run was trained on.

  ``feature_dim``: ``F`` of the data's image features (None without); ``frame_shape``: ``(h, w)``
  of its frames (None without). A pressure-only run reads neither.
  """
  image = info.get("image")
  if image is None:
    return
  where = f"the run {workdir} was trained on"
  if image["input"] == "image_features":
    if feature_dim is None:
      raise ValueError(
        f"{source}: no image features (field 'image_features'); {where} features of width "
        f"F = {image['feature_dim']} ({RUN_FILE})"
      )
    if feature_dim != image["feature_dim"]:
      raise ValueError(
        f"{source}: image features (field 'image_features') of width F = {feature_dim}, but "
        f"{where} F = {image['feature_dim']} ({RUN_FILE})"
      )
  elif frame_shape is None or tuple(frame_shape) != tuple(image["frame_shape"]):
    have = "none" if frame_shape is None else "x".join(map(str, frame_shape))
    raise ValueError(
      f"{source}: frames (field 'frames') {have}, but {where} frames of "
      f"{'x'.join(map(str, image['frame_shape']))} ({RUN_FILE})"
    )


def check_dataset(info: dict, dataset, body_model, *, workdir) -> None:
  """A prepared dataset and the body model in use against the run's ``run.json``."""
  source = os.path.join(dataset.path, "index.json")
  check_geometry(info, dataset.geometry, source=source, workdir=workdir)
  check_body_model(info, body_model, workdir=workdir)
  check_image_input(
    info,
    feature_dim=dataset.feature_dim,
    frame_shape=dataset.frame_shape,
    source=source,
    workdir=workdir,
  )
