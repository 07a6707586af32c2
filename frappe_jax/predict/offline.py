"""``predict`` (``frappe-jax predict``): a trained run on recordings that hold no ground truth.

Per sequence folder of the data (``pressure.npz``, plus image features for FRAPPE), each frame is
encoded once, the windows of its features slide and are stitched as evaluation does
(``train.predict_split``: each frame from the window in which it is most central), and
``<out>/<sequence>/pred_smpl.npz`` holds the release's ``smpl.npy`` fields and the predicted joints
and contact states. Every file is written atomically and inside ``<out>`` (a symlink under it that
leads out is refused, ``_files.check_inside``); ``<out>/predict.json`` (the run, the checkpoint,
one record per sequence) comes last.
"""

import io
import json
import os
import pathlib

import jax
import numpy as np

from frappe_jax import _checks, _files, body, viz
from frappe_jax._pickle import read_json_object
from frappe_jax.data import find_sequences, read_recording
from frappe_jax.data.pipeline import InMemoryDataset
from frappe_jax.train import predict_split, runinfo
from frappe_jax.train.logs import Progress
from frappe_jax.train.stitch import ENCODED, make_eval_step

from .trained import Trained, as_betas, encode_frames, load_trained, smpl_outputs_jit

RENDER_FORMATS = ("gif", "mp4")
OUTPUT_FILE = "pred_smpl.npz"


def predict(
  workdir,
  data,
  out,
  *,
  checkpoint="best",
  betas=None,
  render=None,
  render_stride: int = 1,
  progress=True,
  log=print,
) -> dict:
  """Predict every sequence folder under ``data`` with the run in ``workdir``.

  Args:
    workdir: a trained run (``config.json``, ``run.json``, checkpoints).
    data: a folder holding sequence folders (any depth; a folder with ``pressure.npz`` is one),
      or one sequence folder. Frames must have the run's mat geometry; a
      ``frappe_synthetic.json`` at its root that records another geometry is refused.
    out: the output folder (sequence names become sub-folders). It may itself be a symlink; a
      symlink under it that leads out of it is refused before anything is written through it.
    checkpoint: ``"best"``, ``"latest"`` or a step number.
    betas: the shape ``(10,)`` for sequences without their own (``subject.json``'s ``betas``,
      else ``smpl.npy``'s); None: the neutral shape (zeros), with a warning.
    render: None, ``"gif"`` or ``"mp4"``: an animation per sequence beside its predictions
      (``viz.animate_prediction``; MP4 needs PyAV, the ``video`` extra).
    render_stride: animate every ``render_stride``-th frame.
    progress: a progress bar per sequence on stderr.
    log: where warnings and paths go.

  Returns:
    The ``predict.json`` record: ``workdir``, ``checkpoint``, ``step``, ``sequences`` (``name``,
    ``frames``, ``betas_from``, ``files``).

  Raises:
    FileNotFoundError: the run has no config, ``run.json`` or checkpoint.
    ValueError: naming the file and field: frames of another shape than the run's geometry,
      NaN or negative readings, image features missing or of another width (FRAPPE), another
      recorded geometry; an unknown ``render``.
    OutsideFolderError: (a ``ValueError``) naming the file, the link and ``out``: a symlink
      under ``out`` (e.g. ``out/<subject> -> /elsewhere``) would take a write out of it; checked
      for every sequence before the first is predicted, so nothing is written then.
  """
  if render not in (None, *RENDER_FORMATS):
    raise ValueError(f"render must be None or one of {RENDER_FORMATS}, got {render!r}")
  render_stride = _checks.integer(render_stride, "render_stride")
  fallback = None if betas is None else as_betas(betas)
  trained = load_trained(workdir, checkpoint)
  root, out = pathlib.Path(data), pathlib.Path(out)
  _check_recorded_geometry(trained, root)
  sequences = find_sequences(root, "subject/date/motion")
  if not sequences:
    raise ValueError(f"{root}: no sequence folder (a folder holding pressure.npz) under it")
  # Every target is checked before the first (slow) prediction, so a refusal costs nothing and
  # leaves nothing half done; each write checks again.
  names = [OUTPUT_FILE] + ([] if render is None else [f"pred.{render}"])
  for target in [out / s.name / n for s in sequences for n in names] + [out / "predict.json"]:
    _files.check_inside(target, out)
  records = []
  for path in sequences:
    rec = read_recording(path, geometry=trained.geometry)
    inputs = _image_input(trained, rec)
    if rec.betas is not None:
      shape, source = rec.betas, os.fspath(rec.betas_file)
    elif fallback is not None:
      shape, source = fallback, "betas argument"
    else:
      shape, source = np.zeros(10, np.float32), "neutral"
      log(
        f"WARNING: {path.path}: no subject.json betas, no smpl.npy and no --betas; predicting "
        "with the neutral shape (betas = 0)"
      )
    bar = Progress(1, label=path.name) if progress else None
    result = predict_arrays(
      trained,
      rec.pressure,
      betas=shape,
      progress=None if bar is None else _bar_update(bar),
      **inputs,
    )
    if bar is not None:
      bar.close()
    folder = out / path.name
    files = [_save_npz(folder / OUTPUT_FILE, result, inside=out)]
    if render is not None:
      files.append(
        viz.animate_prediction(
          folder / f"pred.{render}",
          rec.pressure,
          result["joints"],
          geometry=trained.geometry,
          parents=trained.body_model.parents,
          stride=render_stride,
          title=path.name,
          inside=out,
        )
      )
    for f in files:
      log(f"wrote {f}")
    records.append(
      {"name": path.name, "frames": rec.num_frames, "betas_from": source, "files": files}
    )
  summary = {
    "workdir": trained.workdir,
    "checkpoint": checkpoint,
    "step": trained.step,
    "sequences": records,
  }
  _files.atomic_write_bytes(
    out / "predict.json", json.dumps(summary, indent=2).encode(), inside=out
  )
  return summary


def _bar_update(bar: Progress):
  def update(done, total):
    bar.total = total
    bar.update(done)

  return update


def _check_recorded_geometry(trained: Trained, root: pathlib.Path) -> None:
  meta = root / "frappe_synthetic.json"
  if meta.is_file():
    recorded = read_json_object(meta).get("geometry")
    if recorded is not None:
      runinfo.check_geometry(
        trained.info, recorded, source=f"{meta}: field 'geometry'", workdir=trained.workdir
      )


def _image_input(trained: Trained, rec) -> dict:
  """The image input a FRAPPE run reads, checked against the run's (nothing for pressure-only)."""
  if trained.image_input is None:
    return {}
  folder = rec.path.path
  if trained.image_input == "image_features":
    source = (
      f"{folder}/feature_hrnet.pth (or feature_hrnet.npy)"
      if rec.feature_file is None
      else os.fspath(rec.feature_file)
    )
    value = rec.image_features
  else:
    source, value = os.fspath(folder / "frames.npy"), rec.frames
  runinfo.check_image_input(
    trained.info,
    feature_dim=None if rec.image_features is None else rec.image_features.shape[1],
    frame_shape=None if rec.frames is None else rec.frames.shape[1:],
    source=source,
    workdir=trained.workdir,
  )
  return {trained.image_input: value}


def predict_arrays(
  trained: Trained,
  pressure,
  *,
  betas,
  image_features=None,
  frames=None,
  progress=None,
) -> dict:
  """Predictions of one recording given as arrays (``predict`` without files).

  Each frame is encoded once (the model's per-frame stage, ``encode``, in fixed chunks); then the
  windows of those features slide and are stitched as evaluation does (``train.predict_split``
  with the prediction step of ``make_eval_step``, each frame from the window in which it is
  most central), and the body model gives the joints.

  Args:
    trained: from ``load_trained``.
    pressure: ``(T, H, W)`` uint8 readings on the run's geometry.
    betas: ``(10,)`` the subject's shape.
    image_features, frames: FRAPPE's image input (the one the run was trained on).
    progress: ``progress(frames_done, frames)`` while encoding.

  Returns:
    The ``pred_smpl.npz`` arrays: ``betas (10,)``, ``global_orient (T, 3)``, ``body_pose
    (T, 69)``, ``transl (T, 3)`` (the release's ``smpl.npy`` fields, axis-angle, world frame,
    metres), ``joints (T, 24, 3)`` and ``contact (T, 10)`` uint8 0/1 (the paper's rule on the
    readings and the predicted joints).
  """
  pressure = np.asarray(pressure)
  inputs = {"pressure": pressure}
  for key, value in (("image_features", image_features), ("frames", frames)):
    if value is not None:
      inputs[key] = np.asarray(value)
  encode, step = _stages(trained)
  names, t = tuple(inputs), pressure.shape[0]
  encoded = []
  for start in range(0, t, ENCODE_BLOCK):
    block = [inputs[k][start : start + ENCODE_BLOCK] for k in names]
    encoded.append(
      body.map_frames(encode, trained.variables, *block, chunk=ENCODE_CHUNK, names=names)
    )
    if progress is not None:
      progress(min(start + ENCODE_BLOCK, t), t)
  windows = {ENCODED + k: np.concatenate([e[k] for e in encoded]) for k in encoded[0]}
  data = trained.config.data
  preds = predict_split(
    step,
    trained.variables,
    InMemoryDataset([{**windows, "betas": betas}]),
    None,
    split=None,
    window=data.window,
    stride=data.eval_stride,
    batch_size=data.eval_batch_size,
    mesh=trained.mesh,
    keys=(*windows, "mask"),
  )
  out = body.map_frames(
    smpl_outputs_jit,
    trained.body_model,
    preds.rotmat[0],
    preds.transl[0],
    pressure,
    chunk=256,
    betas=np.asarray(betas, np.float32),
    geometry=trained.geometry,
  )
  out = {k: np.asarray(v, np.float32) for k, v in out.items()}
  out["contact"] = out["contact"].astype(np.uint8)
  return {"betas": np.asarray(betas, np.float32), **out}


# Frames per compiled encoder call, and per progress update.
ENCODE_CHUNK = 64
ENCODE_BLOCK = 8 * ENCODE_CHUNK
# The compiled stages by model config: a run loaded again (another call, another checkpoint)
# reuses them.
_STAGES = {}


def _stages(trained: Trained):
  """``(encode, step)``: the jitted per-frame stage ``encode(variables, *frames, names)``
  (``(C, ...)`` arrays of the inputs ``names`` -> ``{stream: (C, D)}``) and the prediction step
  on windows of its features (``make_eval_step`` without a loss)."""
  key = (trained.config.model.to_json(), tuple(d.id for d in trained.mesh.devices.flat))
  if key not in _STAGES:
    model = trained.model

    def encode(variables, *frames, names):
      return encode_frames(model, variables, dict(zip(names, frames)))

    _STAGES[key] = (
      jax.jit(encode, static_argnames="names"),
      make_eval_step(model, None, trained.mesh),
    )
  return _STAGES[key]


def _save_npz(path: pathlib.Path, arrays: dict, *, inside) -> str:
  buffer = io.BytesIO()
  np.savez(buffer, **arrays)
  _files.atomic_write_bytes(path, buffer.getvalue(), inside=inside)
  return os.fspath(path)
