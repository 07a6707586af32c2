"""Whole sequences from windows: the evaluation step, sliding windows and per-frame stitching.

A trained model sees 20-frame windows; evaluation (and prediction on a recording) slides windows
over each whole sequence and gives every frame the prediction of the window in which it is most
central (``owner_starts``).
"""

import dataclasses
import functools
import json
import math

import grain
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec

from frappe_jax.data import pipeline
from frappe_jax.models import CONSTANTS

from .step import (
  DATA_AXIS,
  STEPS_KEPT,
  data_mesh,
  loss_fn,
  loss_options_key,
  replicated,
  shard_global_batch,
)

# The batch fields of a prediction step: ``encoded_`` + the keys of ``model.encode``'s output.
ENCODED = "encoded_"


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
  """``eval_step(variables, batch, body_model, loss_weights) -> (rotmat, transl, total, terms,
  frames)``, jitted.

  ``loss_weights`` (term -> weight, every term of ``losses.TERMS``: a state's
  ``hyper["loss_weights"]``) is an input, not compiled in: the program depends on the model (its
  starting point aside, ``variables["constants"]``), the options of ``loss_config``
  (``step.loss_options``; its weights are not read) and ``mesh``, and calls with the same ones
  return the same jitted function.

  ``loss_config`` None makes a prediction step ``predict_step(variables, batch, body_model)``
  for recordings (no ground truth): its windows hold the per-frame features of ``model.encode``
  (fields ``encoded_<name>``, computed once per frame rather than once per overlapping window)
  and it runs ``model.decode`` on them; ``total`` is NaN and ``terms`` empty (``body_model`` is
  not used).
  """
  options = None if loss_config is None else loss_options_key(loss_config)
  return _eval_step(model.at_fallback_start(), options, mesh)


@functools.lru_cache(maxsize=STEPS_KEPT)
def _eval_step(model, options, mesh):
  if options is None:

    def predict_step(variables, batch, body_model):
      encoded = {k[len(ENCODED) :]: v for k, v in batch.items() if k.startswith(ENCODED)}
      pred = model.apply(variables, encoded, batch["mask"], method=model.decode)
      return pred["rotmat"], pred["transl"], jnp.float32(jnp.nan), {}, jnp.sum(batch["mask"])

    return _jit_step(predict_step, mesh)
  options = json.loads(options)

  def eval_step(variables, batch, body_model, loss_weights):
    total, (terms, _, pred) = loss_fn(
      model,
      variables["params"],
      variables["batch_stats"],
      batch,
      None,
      body_model,
      constants=variables[CONSTANTS],
      loss_config={**options, "weights": loss_weights},
      train=False,
    )
    frames = jnp.sum(batch["mask"])
    return pred["rotmat"], pred["transl"], total, terms, frames

  return _jit_step(eval_step, mesh, inputs=4)


def _jit_step(step, mesh, inputs=3):
  """``step`` (of ``inputs`` arguments) jitted; with ``mesh``, its second argument (the batch)
  and its per-window outputs are sharded along ``B``, everything else replicated."""
  if mesh is None:
    return jax.jit(step)
  repl, data = replicated(mesh), NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  return jax.jit(
    step,
    in_shardings=(repl, data) + (repl,) * (inputs - 2),
    out_shardings=(data, data, repl, repl, repl),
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
  progress=None,
) -> SequencePredictions:
  """Slide windows over every sequence of ``split`` and stitch per-frame predictions.

  Each frame takes the prediction of the window in which it is most central (``owner_starts``;
  stride = window reproduces the published non-overlapping windows, docs/design.md).
  ``batch_size`` is rounded up to a multiple of the device count.

  Args:
    dataset: a ``PreparedDataset``, or a ``pipeline.InMemoryDataset`` of recordings.
    split: ``"train"``, ``"val"`` or None (every sequence).
    progress: called as ``progress(batches_done, batches)`` after each batch.
  """
  mesh = data_mesh() if mesh is None else mesh
  batch_size = -(-batch_size // mesh.size) * mesh.size
  seq_ids = tuple(range(len(dataset.sequences))) if split is None else dataset.split(split)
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
  reader = batches.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=2))
  for done, batch in enumerate(reader, 1):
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
    if progress is not None:
      progress(done, len(batches))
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
