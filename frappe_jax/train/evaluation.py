"""Evaluation over whole sequences: sliding windows stitched per frame, the baselines B1-B3 and
the metric tables of ``frappe_jax.metrics``."""

import dataclasses
import math

import grain
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec

from frappe_jax import body, mat, metrics
from frappe_jax.data import pipeline

from .step import DATA_AXIS, data_mesh, loss_fn, replicated, shard_global_batch


def owner_starts(frames, length, window: int, stride: int) -> np.ndarray:
  """The start of the window that owns each frame: the one in which it is most central.

  Windows start at ``0, stride, ...`` (``pipeline.window_starts``); a frame's distance from the
  centre ``(window - 1) / 2`` of a window is convex in the window's index, so the unconstrained
  best index clipped to the windows that hold the frame is the best of those; ties go to the
  earlier window. Integer arithmetic only (doubled distances).

  Args:
    frames: int array of frame indices within their sequences.
    length: sequence lengths, broadcastable against ``frames``.
    window, stride: the windowing.

  Returns:
    int64 array of window starts, the shape of ``frames``.
  """
  f, n = np.asarray(frames, np.int64), np.asarray(length, np.int64)
  last = np.maximum(0, -(-(n - window) // stride))  # index of the last window
  best = -((-(2 * f - (window - 1) - stride)) // (2 * stride))  # ceil(((f - c) / s) - 1/2)
  lowest = np.maximum(0, -(-(f - window + 1) // stride))
  highest = np.minimum(f // stride, last)
  return np.clip(best, lowest, highest) * stride


@dataclasses.dataclass
class SequencePredictions:
  """Stitched per-frame predictions of a split: one entry per sequence.

  Attributes:
    seq_ids: positions in ``PreparedDataset.sequences``.
    rotmat: per sequence ``(L, 24, 3, 3)`` local joint rotations.
    transl: per sequence ``(L, 3)`` metres.
    loss: frame-weighted mean validation loss over the evaluation windows.
    terms: the same for every loss term.
  """

  seq_ids: tuple
  rotmat: list
  transl: list
  loss: float = math.nan
  terms: dict = dataclasses.field(default_factory=dict)


def make_eval_step(model, loss_config, mesh=None):
  """``eval_step(variables, batch, body_model) -> (rotmat, transl, total, terms, frames)``."""
  loss_config = {k: loss_config[k] for k in ("weights", "rho", "pose_representation")}

  def eval_step(variables, batch, body_model):
    total, (terms, _, pred) = loss_fn(
      model,
      variables["params"],
      variables["batch_stats"],
      batch,
      None,
      body_model,
      loss_config=loss_config,
      train=False,
    )
    frames = jnp.sum(batch["mask"])
    return pred["rotmat"], pred["transl"], total, terms, frames

  if mesh is None:
    return jax.jit(eval_step)
  repl, data = replicated(mesh), NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  return jax.jit(
    eval_step, in_shardings=(repl, data, repl), out_shardings=(data, data, repl, repl, repl)
  )


def predict_split(
  eval_step,
  variables,
  dataset,
  body_model,
  *,
  split="val",
  window=20,
  stride=10,
  batch_size=64,
  mesh=None,
  keys=None,
) -> SequencePredictions:
  """Slide windows over every sequence of ``split`` and stitch per-frame predictions.

  Each frame takes the prediction of the window in which it is most central (``owner_starts``;
  stride = window reproduces the published non-overlapping windows, DESIGN.md §6).
  ``batch_size`` is rounded up to a multiple of the device count.
  """
  mesh = data_mesh() if mesh is None else mesh
  batch_size = -(-batch_size // mesh.size) * mesh.size
  seq_ids = dataset.split(split)
  infos = [dataset.sequences[i] for i in seq_ids]
  lengths = np.array([s.length for s in dataset.sequences], np.int64)
  local = np.zeros(len(dataset.sequences), np.int64) - 1
  offsets = np.cumsum([0] + [s.length for s in infos])
  local[list(seq_ids)] = offsets[:-1]
  total = int(offsets[-1])
  rot = np.zeros((total, 24, 3, 3), np.float32)
  tr = np.zeros((total, 3), np.float32)
  loss_sum, term_sums, frames_sum = 0.0, {}, 0
  batches = pipeline.make_eval_windows(
    dataset, split=split, window=window, stride=stride, batch_size=batch_size
  )
  for batch in batches.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=2)):
    r, t, loss, terms, n = eval_step(variables, shard_global_batch(batch, mesh, keys), body_model)
    r, t = (np.asarray(multihost_utils.process_allgather(x, tiled=True)) for x in (r, t))
    n = int(n)
    loss_sum += float(loss) * n
    frames_sum += n
    for k, v in terms.items():
      term_sums[k] = term_sums.get(k, 0.0) + float(v) * n
    sid, start, mask = batch["seq_id"], batch["start"], batch["mask"]
    frame = start[:, None] + np.arange(window)
    real = sid >= 0
    owner = owner_starts(
      frame, np.where(real, lengths[np.maximum(sid, 0)], 1)[:, None], window, stride
    )
    take = mask & real[:, None] & (owner == start[:, None])
    rows = (local[np.maximum(sid, 0)][:, None] + frame)[take]
    rot[rows], tr[rows] = r[take], t[take]
  frames_sum = max(frames_sum, 1)
  return SequencePredictions(
    seq_ids=tuple(seq_ids),
    rotmat=[rot[a:b] for a, b in zip(offsets[:-1], offsets[1:])],
    transl=[tr[a:b] for a, b in zip(offsets[:-1], offsets[1:])],
    loss=loss_sum / frames_sum,
    terms={k: v / frames_sum for k, v in term_sums.items()},
  )


def sequence_rows(dataset, seq_id):
  info = dataset.sequences[seq_id]
  return slice(info.offset, info.offset + info.length)


def targets(dataset, seq_ids) -> dict:
  """Ground truth of ``seq_ids`` for ``metrics.evaluate``: ``target``, ``contact``, ``pressure``."""
  betas = dataset.array("betas")
  target, contact, pressure = [], [], []
  for i in seq_ids:
    rows = sequence_rows(dataset, i)
    target.append(
      {
        "betas": np.asarray(betas[i]),
        "theta": np.asarray(dataset.array("theta")[rows]),
        "transl": np.asarray(dataset.array("transl")[rows]),
      }
    )
    contact.append(np.asarray(dataset.array("contact")[rows]))
    pressure.append(np.asarray(dataset.array("pressure")[rows]))
  return {"target": target, "contact": contact, "pressure": pressure}


def mat_center(geometry) -> np.ndarray:
  """World ``(x, y)`` of the mat's centre, metres."""
  x0, y0, x1, y1 = mat.get_geometry(geometry).bounds
  return np.array([(x0 + x1) / 2, (y0 + y1) / 2], np.float32)


def baseline_predictions(dataset, body_model, seq_ids, kind: str) -> SequencePredictions:
  """The trivial baselines of DESIGN.md §6 on ``seq_ids``.

  ``"B1"``: the training-set mean pose (root included, ``mean_pose.npz``) with the pelvis at the
  mat centre and the training set's mean pelvis height; ``"B3"``: B1 with the pelvis xy at each
  frame's centre of pressure (the mat centre on an empty frame). B2, the untrained model, is
  ``predict_split`` with the initial variables.
  """
  if kind not in ("B1", "B3"):
    raise ValueError(f"kind must be 'B1' or 'B3' (B2 is the untrained model), got {kind!r}")
  mean = dataset.mean_pose()
  rot = np.asarray(body.rot6d_to_matrix(jnp.asarray(mean["pose6d"])), np.float32)
  train_rows = np.concatenate(
    [np.arange(dataset.num_frames)[sequence_rows(dataset, i)] for i in dataset.split("train")]
  )
  height = float(np.mean(dataset.array("joints")[train_rows, 0, 2]))
  center = mat_center(dataset.geometry)
  rotmat, transl = [], []
  for i in seq_ids:
    rows = sequence_rows(dataset, i)
    n = rows.stop - rows.start
    j0 = np.asarray(body.rest_joints(body_model, jnp.asarray(dataset.array("betas")[i]))[0])
    pelvis = np.broadcast_to(np.array([*center, height], np.float32), (n, 3)).copy()
    if kind == "B3":
      cop, valid = mat.center_of_pressure(
        jnp.asarray(dataset.array("pressure")[rows]), dataset.geometry, return_valid=True
      )
      pelvis[:, :2] = np.where(np.asarray(valid)[:, None], np.asarray(cop), center)
    rotmat.append(np.broadcast_to(rot, (n, 24, 3, 3)))
    transl.append((pelvis - j0).astype(np.float32))
  return SequencePredictions(seq_ids=tuple(seq_ids), rotmat=rotmat, transl=transl)


def report_of(
  predictions: SequencePredictions,
  dataset,
  body_model,
  *,
  label: str,
  tables=tuple(metrics.TABLES),
  truth=None,
  notes=(),
) -> metrics.EvalReport:
  """``metrics.evaluate`` of stitched predictions against the dataset's ground truth.

  Shape is not estimated (DESIGN.md §4): predictions use the subjects' betas.
  """
  truth = targets(dataset, predictions.seq_ids) if truth is None else truth
  pred = [
    {"betas": t["betas"], "pose": r, "transl": x}
    for t, r, x in zip(truth["target"], predictions.rotmat, predictions.transl)
  ]
  tables = tuple(t for t in tables if t != "humanoid")  # needs robot data we do not have
  return metrics.evaluate(
    body_model,
    pred,
    truth["target"],
    contact=truth["contact"],
    pressure=truth["pressure"],
    geometry=dataset.geometry,
    tables=tables,
    synthetic=dataset.synthetic,
    label=label,
    notes=notes,
  )


def flat_metrics(report: metrics.EvalReport, prefix: str = "val/") -> dict:
  """``{"val/mpjpe": mm, ...}`` from a report (each metric once; None where undefined)."""
  out = {}
  for name, cols in report.tables.items():
    for col, key in report.columns[name]:
      res = cols[col]
      value = None if res is None or res.count == 0 or math.isnan(res.mean) else res.mean
      out.setdefault(prefix + key, value)
  return out
