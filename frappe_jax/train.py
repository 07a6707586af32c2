"""Training and evaluation: the jitted step, stitched evaluation, baselines, checkpoints, logs.

The top layer below the CLI (DESIGN.md §9): config -> pipeline -> model -> losses -> train_step
-> metrics. Everything here runs unchanged on one CPU, on every device of one host (data
parallel: the batch is sharded over a one-axis mesh, parameters are replicated) and on several
hosts (``config.distributed``: ``jax.distributed.initialize``, one Grain shard per process).

A run's work directory::

  config.json          the resolved config (``--resume`` reads it back)
  checkpoints/<step>/  orbax: the TrainState and the Grain iterator state, latest + best
  log.jsonl            one JSON object per line (schema: ``RunLog``)
  tensorboard/         TensorBoard event files (the same scalars)
  eval/                ``frappe-jax eval``: report.json, report.md and the PNGs of ``viz``
"""

import ast
import concurrent.futures
import contextlib
import dataclasses
import importlib
import importlib.util
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import flax.linen as nn
import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct
from jax.experimental import multihost_utils
from jax.sharding import AxisType, NamedSharding, PartitionSpec
from orbax.checkpoint import checkpoint_managers

from frappe_jax import _files, body, losses, mat, metrics
from frappe_jax._log import read_log
from frappe_jax.data import body_model_sha256, pipeline, prepare
from frappe_jax.models import batch_inputs, build_model, param_counts

# The batch fields the step reads (the model's inputs are added per model).
LOSS_FIELDS = ("theta", "transl", "contact", "betas", "cam_R", "mask")
DATA_AXIS = "data"

# --------------------------------------------------------------------------- configs


def load_config(name_or_path: str) -> ml_collections.ConfigDict:
  """A config from ``frappe_jax.configs`` by name, or from a ``.py`` file with ``get_config()``.

  ``NAME:ARG`` passes ``ARG`` (a string) to ``get_config`` (ml_collections' convention), e.g.
  ``quickstart:frappe,notebook``.
  """
  name, _, arg = str(name_or_path).partition(":")
  if name.endswith(".py"):
    if not os.path.isfile(name):
      raise FileNotFoundError(f"config file {name!r} does not exist")
    spec = importlib.util.spec_from_file_location(f"_frappe_config_{abs(hash(name))}", name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
  else:
    if name.startswith("_") or not name.isidentifier():
      raise ValueError(f"--config must be a config name ({', '.join(config_names())}) or a "
                       f".py file, got {name_or_path!r}")  # fmt: skip
    try:
      module = importlib.import_module(f"frappe_jax.configs.{name}")
    except ModuleNotFoundError:
      raise ValueError(f"unknown config {name!r}; known: {', '.join(config_names())} (or a "
                       f".py path)") from None  # fmt: skip
  if not callable(getattr(module, "get_config", None)):
    raise ValueError(f"config {name_or_path!r} defines no get_config()")
  config = module.get_config(arg) if arg else module.get_config()
  if not isinstance(config, ml_collections.ConfigDict):
    raise TypeError(f"get_config() of {name_or_path!r} must return a ConfigDict")
  return config


def config_names() -> list[str]:
  """The configs shipped in ``frappe_jax.configs``."""
  from frappe_jax import configs

  folder = os.path.dirname(configs.__file__)
  return sorted(f[:-3] for f in os.listdir(folder) if f.endswith(".py") and f[0] != "_")


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
  """``["train.num_steps=10", "optim.learning_rate=1e-3", ...]`` applied to a copy of config.

  Values are Python literals (``10``, ``1e-3``, ``"fcam"``, ``(1, 2)``, ``None``); anything else is
  taken as a string. The field must exist.
  """
  config = ml_collections.ConfigDict(config.to_dict())
  for item in overrides or ():
    key, sep, text = item.partition("=")
    if not sep:
      raise ValueError(f"override {item!r} must look like KEY=VALUE, e.g. train.num_steps=10")
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = text
    *path, leaf = key.split(".")
    parent = config
    for part in path:
      if not isinstance(parent, ml_collections.ConfigDict) or part not in parent:
        raise ValueError(f"override {item!r}: no config field {part!r} (in {key!r})")
      parent = parent[part]
    if leaf not in parent:
      raise ValueError(f"override {item!r}: no config field {key!r}")
    with parent.ignore_type():
      parent[leaf] = value
  return config


# --------------------------------------------------------------------------- state and step


@struct.dataclass
class TrainState:
  """Everything a step changes (a pytree; orbax saves and restores it as is).

  Attributes:
    step: int32 scalar, steps taken (skipped non-finite ones included).
    params: the model's parameters.
    batch_stats: BatchNorm running statistics.
    opt_state: the optax state of ``Optimizer.tx``.
    plateau: ``optax.contrib`` reduce-on-plateau state (its ``scale`` multiplies the learning
      rate; fed the validation loss once per evaluation).
    nonfinite: int32 scalar, steps whose loss or gradient was not finite (their update skipped).
  """

  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  plateau: Any
  nonfinite: jax.Array


class Optimizer(NamedTuple):
  """AdamW (+ clipping, freezing), the plateau rule and the learning-rate schedule of a config."""

  tx: optax.GradientTransformation
  plateau: optax.GradientTransformation
  schedule: Callable


def _schedule(optim, num_steps):
  lr, kind = float(optim.learning_rate), optim.schedule
  warmup = int(optim.warmup_steps)
  if kind == "constant":
    if warmup:
      return optax.linear_schedule(0.0, lr, warmup)  # holds lr after the warmup
    return optax.constant_schedule(lr)
  if kind in ("cosine", "warmup_cosine"):
    end = lr * float(optim.final_lr_factor)
    return optax.warmup_cosine_decay_schedule(0.0 if warmup else lr, lr, max(warmup, 0),
                                              max(int(num_steps), warmup + 1), end)  # fmt: skip
  raise ValueError(f"optim.schedule must be 'constant', 'cosine' or 'warmup_cosine', got {kind!r}")


def make_optimizer(optim, num_steps: int, params) -> Optimizer:
  """The optimizer of ``config.optim`` for ``params`` (whose top-level blocks ``freeze`` names).

  AdamW with decoupled weight decay; ``clip_norm`` clips the global gradient norm first; frozen
  blocks get a zero update (no decay either). The plateau rule multiplies the learning rate by
  ``plateau_factor`` after more than ``plateau_patience`` evaluations without a relative
  improvement of ``plateau_rtol`` (torch's ``ReduceLROnPlateau`` semantics).
  """
  schedule = _schedule(optim, num_steps)
  tx = optax.adamw(schedule, weight_decay=float(optim.weight_decay))
  if optim.clip_norm is not None:
    tx = optax.chain(optax.clip_by_global_norm(float(optim.clip_norm)), tx)
  freeze = tuple(optim.freeze or ())
  if freeze:
    unknown = sorted(set(freeze) - set(params))
    if unknown:
      raise ValueError(f"optim.freeze names {unknown}, which are no parameter blocks; the "
                       f"model has {sorted(params)}")  # fmt: skip
    labels = {k: ("frozen" if k in freeze else "train") for k in params}
    tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
  # torch's ReduceLROnPlateau (the published code) tolerates ``patience`` evaluations without
  # improvement and cuts at the next one; optax cuts at the ``patience``-th.
  plateau = optax.contrib.reduce_on_plateau(
    factor=float(optim.plateau_factor), patience=int(optim.plateau_patience) + 1,
    rtol=float(optim.plateau_rtol),
  )  # fmt: skip
  return Optimizer(tx, plateau, schedule)


def loss_fn(model: nn.Module, params, batch_stats, batch, rng, body_model, *, loss_config,
            train: bool = True):  # fmt: skip
  """The training objective of one batch.

  Args:
    model: ``PressureNet`` or ``FRAPPE``.
    params, batch_stats: the model's variables.
    batch: a DESIGN.md §2.3 batch (pressure stays uint8: the model scales it).
    rng: the dropout key (unused when ``train`` is False).
    body_model: the ``BodyModel`` of the loss's joints (an argument, not a baked-in constant).
    loss_config: ``weights``, ``rho`` and ``pose_representation`` (``config.loss``).
    train: train mode (dropout, BatchNorm batch statistics over the valid frames).

  Returns:
    ``(total, (terms, new_batch_stats, pred))``.
  """
  variables = {"params": params, "batch_stats": batch_stats}
  inputs = batch_inputs(model, batch)
  if train:
    pred, updates = model.apply(variables, **inputs, train=True, rngs={"dropout": rng},
                                mutable=["batch_stats"])  # fmt: skip
    batch_stats = updates["batch_stats"]
  else:
    pred = model.apply(variables, **inputs)
  total, terms = losses.total_loss(
    pred, batch, dict(loss_config["weights"]), body_model, rho=loss_config["rho"],
    pose_representation=loss_config["pose_representation"],
  )  # fmt: skip
  return total, (terms, batch_stats, pred)


def data_mesh(devices=None) -> jax.sharding.Mesh:
  """A one-axis ``"data"`` mesh over ``devices`` (default: all), axis type Auto (STACK.md §5)."""
  devices = jax.devices() if devices is None else list(devices)
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(AxisType.Auto,),
                       devices=devices)  # fmt: skip


def _replicated(mesh):
  return NamedSharding(mesh, PartitionSpec())


def shard_batch(batch: Mapping, mesh, keys=None) -> dict:
  """This process's part of a global batch -> global arrays sharded along ``B`` over ``mesh``.

  Args:
    batch: NumPy arrays with leading axis ``B / process_count`` (this process's windows).
    mesh: from ``data_mesh``; ``B`` must divide by its size.
    keys: the fields to keep, where present (default: all).
  """
  sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  keys = list(batch) if keys is None else [k for k in keys if k in batch]
  out = {}
  for k in keys:
    x = np.asarray(batch[k])
    if (x.shape[0] * jax.process_count()) % mesh.size:
      raise ValueError(f"the global batch ({x.shape[0] * jax.process_count()} windows) must divide"
                       f" by the number of devices ({mesh.size})")  # fmt: skip
    out[k] = jax.make_array_from_process_local_data(sharding, x)
  return out


def step_keys(model) -> tuple[str, ...]:
  """The batch fields ``train_step`` reads for ``model`` (the rest stay on the host)."""
  image = ("image_features", "frames") if type(model).__name__ == "FRAPPE" else ()
  return ("pressure",) + image + LOSS_FIELDS


def make_train_step(model, optimizer: Optimizer, loss_config, mesh=None):
  """``train_step(state, batch, rng, body_model) -> (state, metrics)``, jitted, state donated.

  ``rng`` is the run's dropout key: each step folds in ``state.step``, so a resumed run draws
  the same dropout masks as an uninterrupted one. A non-finite loss or gradient norm leaves
  params, optimizer state and batch statistics unchanged and counts in ``state.nonfinite``
  (``optax.apply_if_finite`` semantics; ``step`` still advances). ``metrics``: ``loss``,
  ``loss/<term>`` for every term of ``losses.TERMS``, ``grad_norm`` (before clipping), ``lr``
  (schedule times plateau scale) and ``finite``.

  With ``mesh``, the batch is sharded along ``B`` and everything else replicated.
  """
  loss_config = {k: loss_config[k] for k in ("weights", "rho", "pose_representation")}

  def train_step(state, batch, rng, body_model):
    key = jax.random.fold_in(rng, state.step)
    grad_fn = jax.value_and_grad(loss_fn, argnums=1, has_aux=True)
    (total, (terms, batch_stats, _)), grads = grad_fn(
      model, state.params, state.batch_stats, batch, key, body_model, loss_config=loss_config
    )
    grad_norm = optax.tree.norm(grads)
    updates, opt_state = optimizer.tx.update(grads, state.opt_state, state.params)
    scale = state.plateau.scale
    updates = jax.tree.map(lambda u: (u * scale).astype(u.dtype), updates)
    finite = jnp.isfinite(total) & jnp.isfinite(grad_norm)

    def keep(new, old):
      return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)

    state = state.replace(
      step=state.step + 1,
      params=keep(optax.apply_updates(state.params, updates), state.params),
      opt_state=keep(opt_state, state.opt_state),
      batch_stats=keep(batch_stats, state.batch_stats),
      nonfinite=state.nonfinite + (~finite).astype(jnp.int32),
    )
    out = {"loss": total, **{f"loss/{k}": v for k, v in terms.items()},
           "grad_norm": grad_norm, "lr": optimizer.schedule(state.step - 1) * scale,
           "finite": finite}  # fmt: skip
    return state, out

  if mesh is None:
    return jax.jit(train_step, donate_argnums=(0,))
  repl, data = _replicated(mesh), NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  return jax.jit(train_step, donate_argnums=(0,), in_shardings=(repl, data, repl, repl),
                 out_shardings=(repl, repl))  # fmt: skip


def init_variables(model, example_batch, seed: int) -> dict:
  """``model.init`` (jitted) on one window of ``example_batch`` with ``jax.random.key(seed)``."""
  one = {k: np.asarray(v)[:1] for k, v in batch_inputs(model, example_batch).items()}
  params_key, dropout_key = jax.random.split(jax.random.key(seed))
  variables = jax.jit(model.init)({"params": params_key, "dropout": dropout_key}, **one)
  return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def create_state(variables, optimizer: Optimizer, mesh=None) -> TrainState:
  """A step-0 ``TrainState`` from ``init_variables``' output (replicated over ``mesh``)."""
  params = variables["params"]
  state = TrainState(
    step=jnp.zeros((), jnp.int32), params=params, batch_stats=variables["batch_stats"],
    opt_state=optimizer.tx.init(params), plateau=optimizer.plateau.init(params),
    nonfinite=jnp.zeros((), jnp.int32),
  )  # fmt: skip
  return state if mesh is None else jax.device_put(state, _replicated(mesh))


def plateau_update(state: TrainState, optimizer: Optimizer, value) -> TrainState:
  """Feed one validation loss to the reduce-on-plateau rule (patience counts these calls)."""
  _, plateau = optimizer.plateau.update(updates=state.params, state=state.plateau,
                                        value=jnp.asarray(value, jnp.float32))  # fmt: skip
  return state.replace(plateau=plateau)


# --------------------------------------------------------------------------- evaluation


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
    total, (terms, _, pred) = loss_fn(model, variables["params"], variables["batch_stats"],
                                      batch, None, body_model, loss_config=loss_config,
                                      train=False)  # fmt: skip
    frames = jnp.sum(batch["mask"])
    return pred["rotmat"], pred["transl"], total, terms, frames

  if mesh is None:
    return jax.jit(eval_step)
  repl, data = _replicated(mesh), NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  return jax.jit(eval_step, in_shardings=(repl, data, repl), out_shardings=(data, data, repl,
                                                                            repl, repl))


def predict_split(eval_step, variables, dataset, body_model, *, split="val", window=20, stride=10,
                  batch_size=64, mesh=None, keys=None) -> SequencePredictions:  # fmt: skip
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
  batches = pipeline.make_eval_windows(dataset, split=split, window=window, stride=stride,
                                       batch_size=batch_size)  # fmt: skip
  pid, count = jax.process_index(), jax.process_count()
  per_process = batch_size // count
  for batch in batches.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=2)):
    part = {k: v[pid * per_process:(pid + 1) * per_process] for k, v in batch.items()}
    r, t, loss, terms, n = eval_step(variables, shard_batch(part, mesh, keys), body_model)
    r, t = (np.asarray(multihost_utils.process_allgather(x, tiled=True)) for x in (r, t))
    n = int(n)
    loss_sum += float(loss) * n
    frames_sum += n
    for k, v in terms.items():
      term_sums[k] = term_sums.get(k, 0.0) + float(v) * n
    sid, start, mask = batch["seq_id"], batch["start"], batch["mask"]
    frame = start[:, None] + np.arange(window)
    real = sid >= 0
    owner = owner_starts(frame, np.where(real, lengths[np.maximum(sid, 0)], 1)[:, None], window,
                         stride)  # fmt: skip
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


def _rows(dataset, seq_id):
  info = dataset.sequences[seq_id]
  return slice(info.offset, info.offset + info.length)


def targets(dataset, seq_ids) -> dict:
  """Ground truth of ``seq_ids`` for ``metrics.evaluate``: ``target``, ``contact``, ``pressure``."""
  betas = dataset.array("betas")
  target, contact, pressure = [], [], []
  for i in seq_ids:
    rows = _rows(dataset, i)
    target.append({"betas": np.asarray(betas[i]), "theta": np.asarray(dataset.array("theta")[rows]),
                   "transl": np.asarray(dataset.array("transl")[rows])})  # fmt: skip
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
  train_rows = np.concatenate([np.arange(_rows(dataset, i).start, _rows(dataset, i).stop)
                               for i in dataset.split("train")])  # fmt: skip
  height = float(np.mean(dataset.array("joints")[train_rows, 0, 2]))
  center = mat_center(dataset.geometry)
  rotmat, transl = [], []
  for i in seq_ids:
    rows = _rows(dataset, i)
    n = rows.stop - rows.start
    j0 = np.asarray(body.rest_joints(body_model, jnp.asarray(dataset.array("betas")[i]))[0])
    pelvis = np.broadcast_to(np.array([*center, height], np.float32), (n, 3)).copy()
    if kind == "B3":
      cop, valid = mat.center_of_pressure(jnp.asarray(dataset.array("pressure")[rows]),
                                          dataset.geometry, return_valid=True)  # fmt: skip
      pelvis[:, :2] = np.where(np.asarray(valid)[:, None], np.asarray(cop), center)
    rotmat.append(np.broadcast_to(rot, (n, 24, 3, 3)))
    transl.append((pelvis - j0).astype(np.float32))
  return SequencePredictions(seq_ids=tuple(seq_ids), rotmat=rotmat, transl=transl)


def report_of(predictions: SequencePredictions, dataset, body_model, *, label: str,
              tables=tuple(metrics.TABLES), truth=None, notes=()) -> metrics.EvalReport:
  """``metrics.evaluate`` of stitched predictions against the dataset's ground truth.

  Shape is not estimated (DESIGN.md §4): predictions use the subjects' betas.
  """
  truth = targets(dataset, predictions.seq_ids) if truth is None else truth
  pred = [{"betas": t["betas"], "pose": r, "transl": x}
          for t, r, x in zip(truth["target"], predictions.rotmat, predictions.transl)]
  tables = tuple(t for t in tables if t != "humanoid")  # needs robot data we do not have
  return metrics.evaluate(
    body_model, pred, truth["target"], contact=truth["contact"], pressure=truth["pressure"],
    geometry=dataset.geometry, tables=tables, synthetic=dataset.synthetic, label=label,
    notes=notes,
  )  # fmt: skip


def flat_metrics(report: metrics.EvalReport, prefix: str = "val/") -> dict:
  """``{"val/mpjpe": mm, ...}`` from a report (each metric once; None where undefined)."""
  out = {}
  for name, cols in report.tables.items():
    for col, key in report.columns[name]:
      res = cols[col]
      value = None if res is None or res.count == 0 or math.isnan(res.mean) else res.mean
      out.setdefault(prefix + key, value)
  return out


# --------------------------------------------------------------------------- logs


class RunLog:
  """The run's JSONL log and TensorBoard scalars (README "Logs").

  Every line of ``log.jsonl`` is one JSON object with ``kind`` (``"train"`` or ``"eval"``),
  ``step`` (int) and ``time`` (seconds since this process started the run). Train lines add
  ``loss``, ``loss/<term>`` (``pose``, ``joints3d``, ``proj2d``, ``trans``, ``contact``),
  ``grad_norm``, ``lr``, ``nonfinite`` (skipped steps so far) and ``steps_per_s``; eval lines add
  ``val/loss``, ``val/<term>``, ``val/<metric>`` in the units of ``metrics.UNITS`` (null when
  undefined) and ``lr_scale``. Resuming from step ``s`` first drops lines after ``s`` (they
  belong to the interrupted tail that is about to be redone), atomically.
  """

  def __init__(self, workdir, start_step: int = 0, *, tensorboard: bool = True):
    self.path = os.path.join(workdir, "log.jsonl")
    self._start = time.perf_counter()
    self._lead = jax.process_index() == 0
    self._tb = None
    if not self._lead:
      return
    if os.path.exists(self.path) and os.path.getsize(self.path):
      kept = [r for r in read_log(self.path) if r["step"] <= start_step]
      text = "".join(json.dumps(r) + "\n" for r in kept)
      _files.atomic_write_bytes(self.path, text.encode())
    if tensorboard:
      from tensorboardX import SummaryWriter

      self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"), purge_step=start_step + 1)

  def write(self, kind: str, step: int, values: Mapping) -> dict:
    record = {"kind": kind, "step": int(step), "time": round(time.perf_counter() - self._start, 3)}
    record.update({k: _plain(v) for k, v in values.items()})
    if self._lead:
      with open(self.path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
      if self._tb is not None:
        for k, v in record.items():
          if k not in ("kind", "step", "time") and isinstance(v, (int, float)) and v is not None:
            self._tb.add_scalar(k if "/" in k else f"{kind}/{k}", v, step)
    return record

  def close(self):
    if self._tb is not None:
      self._tb.close()


def _plain(v):
  v = np.asarray(v).item() if hasattr(v, "shape") or isinstance(v, np.generic) else v
  if isinstance(v, float) and not math.isfinite(v):
    return None
  return v


class Progress:
  """A progress bar with steps/s and ETA: redrawn in place on a terminal, a line every
  ``every_s`` seconds otherwise (logs, notebooks). The rate is measured from the first update,
  so compilation before it does not count."""

  def __init__(self, total: int, *, label="train", stream=None, every_s=15.0, lines=False):
    self.total, self.label = total, label
    self.stream = sys.stderr if stream is None else stream
    self.tty = not lines and getattr(self.stream, "isatty", lambda: False)()
    self.every_s, self._last = every_s, -math.inf
    self._first = None  # (time, step) of the first update

  def update(self, step: int, info: str = "") -> None:
    now = time.perf_counter()
    if self._first is None:
      self._first = (now, step)
    if not self.tty and now - self._last < self.every_s and step < self.total:
      return
    self._last = now
    t0, s0 = self._first
    rate = (step - s0) / (now - t0) if now > t0 and step > s0 else math.nan
    eta = (self.total - step) / rate if rate > 0 else math.nan
    filled = int(24 * step / max(self.total, 1))
    eta_text = "?" if math.isnan(eta) else f"{int(eta // 60)}:{int(eta % 60):02d}"
    rate_text = "?" if math.isnan(rate) else f"{rate:.2f}"
    text = (f"{self.label} [{'#' * filled}{'-' * (24 - filled)}] {step}/{self.total} "
            f"{rate_text} steps/s ETA {eta_text}" + (f"  {info}" if info else ""))  # fmt: skip
    self.stream.write(("\r" + text + "\x1b[K") if self.tty else text + "\n")
    self.stream.flush()

  def close(self) -> None:
    if self.tty:
      self.stream.write("\n")
      self.stream.flush()


# --------------------------------------------------------------------------- runs


def _initialize_distributed(dist) -> None:
  if dist.coordinator_address is None:
    return
  if jax.distributed.is_initialized():
    return
  jax.distributed.initialize(coordinator_address=dist.coordinator_address,
                             num_processes=dist.num_processes, process_id=dist.process_id)


def load_body(spec) -> body.BodyModel:
  """``"builtin"`` -> the built-in body model; else a licensed SMPL file's path."""
  return body.builtin_body_model() if spec in (None, "", "builtin") else body.load_body_model(spec)


def open_dataset(path, workdir, body_model, geometry=None, out=print) -> pipeline.PreparedDataset:
  """A prepared dataset at ``path``, or a raw MotionPRO-layout root prepared into
  ``<workdir>/prepared`` on first use."""
  if not path:
    raise ValueError("config.data.path is empty: give --data DIR (a prepared dataset or a raw "
                     "MotionPRO-layout root)")  # fmt: skip
  if not os.path.isdir(path):
    raise FileNotFoundError(f"data directory {path!r} does not exist")
  if os.path.isfile(os.path.join(path, "index.json")):
    return pipeline.PreparedDataset(path)
  target = os.path.join(workdir, "prepared")
  if not os.path.isfile(os.path.join(target, "index.json")):
    out(f"preparing {path} -> {target}")
    prepare(path, target, body_model=body_model, geometry=geometry)
  return pipeline.PreparedDataset(target)


def model_for(config, dataset) -> nn.Module:
  """The model of ``config.model``, its initial pose from ``config.init_pose``."""
  model_cfg = ml_collections.ConfigDict(config.model.to_dict())
  if config.init_pose == "mean":
    mean = dataset.mean_pose()
    with model_cfg.ignore_type():
      model_cfg.init_pose6d = mean["pose6d"].astype(float).tolist()
      model_cfg.init_transl = mean["transl"].astype(float).tolist()
  elif config.init_pose != "fallback":
    raise ValueError(f"init_pose must be 'mean' or 'fallback', got {config.init_pose!r}")
  return build_model(model_cfg)


@dataclasses.dataclass
class Run:
  """A run assembled from a config: data, model, optimizer, compiled steps, checkpoints."""

  config: ml_collections.ConfigDict
  workdir: str
  dataset: pipeline.PreparedDataset
  body_model: body.BodyModel
  model: nn.Module
  mesh: Any
  optimizer: Optimizer
  train_step: Callable
  eval_step: Callable
  initial: dict

  @property
  def keys(self):
    return step_keys(self.model)

  def manager(self) -> ocp.CheckpointManager:
    train = self.config.train
    metric = train.best_metric

    def best(m):
      value = m.get(metric)
      return math.inf if value is None or not math.isfinite(value) else value

    options = ocp.CheckpointManagerOptions(
      enable_async_checkpointing=True, cleanup_tmp_directories=True, best_fn=best,
      best_mode="min",
      preservation_policy=checkpoint_managers.AnyPreservationPolicy([
        checkpoint_managers.LatestN(n=1),
        checkpoint_managers.BestN(get_metric_fn=best, reverse=True, n=int(train.keep_best)),
      ]),
    )  # fmt: skip
    return ocp.CheckpointManager(os.path.join(self.workdir, "checkpoints"), options=options,
                                 item_names=("state", "data"))  # fmt: skip

  def iterator(self):
    data = self.config.data
    return pipeline.make_train_iterator(
      self.dataset, batch_size=int(data.batch_size) // jax.process_count(),
      window=int(data.window), stride=int(data.stride), seed=int(data.seed),
      worker_count=int(data.worker_count), read_threads=int(data.read_threads),
      shard_index=jax.process_index(), shard_count=jax.process_count(),
    )  # fmt: skip

  def fresh_state(self) -> TrainState:
    # A copy: the step donates the state, and ``initial`` stays the untrained baseline (B2).
    return create_state(jax.tree.map(jnp.copy, self.initial), self.optimizer, self.mesh)

  def restore(self, manager, step, iterator=None) -> TrainState:
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, self.fresh_state())
    items = {"state": ocp.args.StandardRestore(abstract)}
    if iterator is not None:
      items["data"] = grain.checkpoint.CheckpointRestore(iterator)
    return manager.restore(step, args=ocp.args.Composite(**items))["state"]

  def predict(self, variables, split="val") -> SequencePredictions:
    data = self.config.data
    return predict_split(self.eval_step, variables, self.dataset, self.body_model, split=split,
                         window=int(data.window), stride=int(data.eval_stride),
                         batch_size=int(data.eval_batch_size), mesh=self.mesh,
                         keys=self.keys)  # fmt: skip


def build_run(config, workdir, *, data=None, out=print) -> Run:
  """Everything a run needs, nothing trained yet (compiles lazily, on first use)."""
  _initialize_distributed(config.distributed)
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  body_model = load_body(config.body_model)
  dataset = open_dataset(data or config.data.path, workdir, body_model, config.data.geometry, out)
  if dataset.body_model.get("sha256") != body_model_sha256(body_model):
    out(f"WARNING: {dataset.path} was prepared with body model "
        f"{dataset.body_model.get('name')!r}, training uses {body_model.name!r}")  # fmt: skip
  model = model_for(config, dataset)
  mesh = data_mesh()
  if int(config.data.batch_size) % mesh.size:
    raise ValueError(f"data.batch_size ({config.data.batch_size}) must divide by the number of "
                     f"devices ({mesh.size})")  # fmt: skip
  source = pipeline.WindowSource(dataset, split="train", window=int(config.data.window),
                                 stride=int(config.data.stride))  # fmt: skip
  example = source.read(np.array([0]))
  initial = init_variables(model, example, int(config.train.seed))
  optimizer = make_optimizer(config.optim, int(config.train.num_steps), initial["params"])
  loss_config = config.loss.to_dict()
  return Run(config=config, workdir=workdir, dataset=dataset, body_model=body_model, model=model,
             mesh=mesh, optimizer=optimizer,
             train_step=make_train_step(model, optimizer, loss_config, mesh),
             eval_step=make_eval_step(model, loss_config, mesh), initial=initial)  # fmt: skip


def _variables(state):
  return {"params": state.params, "batch_stats": state.batch_stats}


def _save_config(config, workdir, data_path):
  stored = ml_collections.ConfigDict(config.to_dict())
  stored.data.path = os.path.abspath(data_path) if data_path else stored.data.path
  if jax.process_index() == 0:
    _files.atomic_write_bytes(os.path.join(workdir, "config.json"),
                              stored.to_json(indent=2).encode())  # fmt: skip
  return stored


def stored_config(workdir) -> ml_collections.ConfigDict:
  """The ``config.json`` a run wrote into ``workdir``."""
  path = os.path.join(workdir, "config.json")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{workdir!r} holds no config.json: not a frappe-jax work directory")
  with open(path, encoding="utf-8") as f:
    try:
      return ml_collections.ConfigDict(json.load(f))
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not valid JSON ({e})") from None


def train(config, workdir, *, data=None, resume: bool = False, out=print, progress=True,
          stop_after=None) -> dict:  # fmt: skip
  """Train ``config`` in ``workdir`` (checkpoints, logs); returns a summary dict.

  Args:
    config: an experiment config (``configs/``, ``load_config``).
    workdir: the run's directory (module docstring).
    data: the dataset path, overriding ``config.data.path``.
    resume: continue from the latest complete checkpoint in ``workdir``: the same next batches,
      dropout masks and parameters as an uninterrupted run. Without it, a ``workdir`` that holds
      checkpoints is refused.
    out: where progress lines go (``print``).
    progress: draw a progress bar on stderr (``"lines"``: a line every 15 s even on a terminal,
      for runs side by side).
    stop_after: stop (after checkpointing) once this many steps are done, as an interruption
      would (tests; None: run to ``config.train.num_steps``).

  Returns:
    ``{"workdir", "steps", "final": eval record, "best_step", "seconds", "params"}``.
  """
  t0 = time.perf_counter()
  workdir = os.path.abspath(workdir)
  run = build_run(config, workdir, data=data, out=out)
  config = _save_config(config, workdir, data or config.data.path)
  tr = config.train
  num_steps, eval_every, log_every = int(tr.num_steps), int(tr.eval_every), int(tr.log_every)
  manager = run.manager()
  iterator = run.iterator()
  latest = manager.latest_step()
  if latest is not None and not resume:
    raise ValueError(f"{workdir} already holds checkpoints (latest step {latest}); pass --resume "
                     f"to continue, or use another --workdir")  # fmt: skip
  state = run.fresh_state() if latest is None else run.restore(manager, latest, iterator)
  start = int(state.step)
  if latest is not None:
    out(f"resumed {workdir} at step {start}")
  log = RunLog(workdir, start)
  dropout = jax.random.fold_in(jax.random.key(int(tr.seed)), 1)
  bar = (Progress(num_steps, label=config.model.kind, lines=progress == "lines") if progress
         else None)  # fmt: skip
  last_eval = None
  end = num_steps if stop_after is None else min(num_steps, int(stop_after))
  tick, tick_step = time.perf_counter(), start
  try:
    for step in range(start + 1, end + 1):
      batch = shard_batch(next(iterator), run.mesh, run.keys)
      state, m = run.train_step(state, batch, dropout, run.body_model)
      if step % log_every == 0 or step == end:
        m = jax.device_get(m)
        now = time.perf_counter()
        rate = (step - tick_step) / max(now - tick, 1e-9)
        tick, tick_step = now, step
        rec = {k: v for k, v in m.items() if k != "finite"}
        log.write("train", step, {**rec, "nonfinite": int(state.nonfinite), "steps_per_s": rate})
        if bar:
          bar.update(step, f"loss {float(m['loss']):.4f}")
      if step % eval_every == 0 or step == end:
        last_eval, state = _evaluate_during_training(run, state, log, step)
        metric = last_eval.get(tr.best_metric)
        manager.save(step, args=ocp.args.Composite(
          state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(iterator)),
          metrics={tr.best_metric: metric if metric is not None else math.inf})  # fmt: skip
  finally:
    if bar:
      bar.close()
    manager.wait_until_finished()
    log.close()
  summary = {"workdir": workdir, "steps": int(state.step), "final": last_eval,
             "best_step": manager.best_step(), "seconds": time.perf_counter() - t0,
             "params": param_counts(state.params)["total"], "state": state, "run": run}  # fmt: skip
  manager.close()
  return summary


def _evaluate_during_training(run, state, log, step):
  preds = run.predict(_variables(state))
  tables = tuple(run.config.train.eval_tables)
  report = report_of(preds, run.dataset, run.body_model, label=run.config.model.kind,
                     tables=tables)  # fmt: skip
  state = plateau_update(state, run.optimizer, preds.loss)
  values = {"val/loss": preds.loss, **{f"val/{k}": v for k, v in preds.terms.items()},
            **flat_metrics(report), "lr_scale": float(state.plateau.scale)}  # fmt: skip
  return log.write("eval", step, values), state


# --------------------------------------------------------------------------- evaluation of a run


def restore_variables(run: Run, checkpoint="best") -> tuple[dict, int]:
  """The variables of checkpoint ``"best"``, ``"latest"`` or a step number in ``run.workdir``."""
  manager = run.manager()
  try:
    steps = manager.all_steps()
    if not steps:
      raise FileNotFoundError(f"{run.workdir}/checkpoints holds no complete checkpoint")
    if checkpoint == "best":
      step = manager.best_step()
    elif checkpoint == "latest":
      step = manager.latest_step()
    else:
      step = int(checkpoint)
      if step not in steps:
        raise ValueError(f"no checkpoint at step {step} in {run.workdir}; have {sorted(steps)}")
    state = run.restore(manager, step)
  finally:
    manager.close()
  return _variables(state), step


def compare(run: Run, models: Mapping[str, dict], *, split="val", baselines=True,
            tables=tuple(metrics.TABLES)) -> dict:  # fmt: skip
  """Evaluate named variable sets of ``run``'s model (and the baselines) on ``split``.

  Args:
    run: from ``build_run``.
    models: ``{row label: variables}``.
    baselines: add B1, B2 (``run.initial``: the untrained model, same seed) and B3.

  Returns:
    ``{label: EvalReport}`` in row order (models first), plus the predictions under
    ``"_predictions"``.
  """
  seq_ids = run.dataset.split(split)
  truth = targets(run.dataset, seq_ids)
  preds = {label: run.predict(v, split) for label, v in models.items()}
  if baselines:
    preds["B1 mean pose"] = baseline_predictions(run.dataset, run.body_model, seq_ids, "B1")
    preds["B2 untrained"] = run.predict(run.initial, split)
    preds["B3 mean pose at CoP"] = baseline_predictions(run.dataset, run.body_model, seq_ids, "B3")
  reports = {label: report_of(p, run.dataset, run.body_model, label=label, tables=tables,
                              truth=truth) for label, p in preds.items()}  # fmt: skip
  reports["_predictions"] = preds
  return reports


def evaluate_workdir(workdir, *, data=None, checkpoint="best", out=print, figures=True) -> dict:
  """``frappe-jax eval``: restore a run, evaluate it and the baselines, write ``<workdir>/eval``.

  Returns:
    ``{"step", "reports": {label: dict}, "markdown", "figures": [paths]}``.
  """
  workdir = os.path.abspath(workdir)
  config = stored_config(workdir)
  run = build_run(config, workdir, data=data, out=out)
  variables, step = restore_variables(run, checkpoint)
  label = f"{config.model.kind} ({config.model.size}, step {step})"
  reports = compare(run, {label: variables})
  preds = reports.pop("_predictions")
  markdown = metrics.markdown_tables(list(reports.values()))
  out(markdown)
  eval_dir = os.path.join(workdir, "eval")
  os.makedirs(eval_dir, exist_ok=True)
  result = {"step": step, "checkpoint": checkpoint,
            "reports": {k: r.as_dict() for k, r in reports.items()}}  # fmt: skip
  if jax.process_index() == 0:
    _files.atomic_write_bytes(os.path.join(eval_dir, "report.json"),
                              json.dumps(result, indent=2).encode())  # fmt: skip
    _files.atomic_write_bytes(os.path.join(eval_dir, "report.md"), markdown.encode())
  result["markdown"] = markdown
  result["figures"] = (_figures(run, preds[label], eval_dir, os.path.join(workdir, "log.jsonl"))
                       if figures and jax.process_index() == 0 else [])  # fmt: skip
  for path in result["figures"]:
    out(f"wrote {path}")
  return result


def _figures(run, preds: SequencePredictions, eval_dir, log_path) -> list[str]:
  from frappe_jax import viz

  i, seq = 0, preds.seq_ids[0]
  rows = _rows(run.dataset, seq)
  betas = jnp.asarray(run.dataset.array("betas")[seq])
  pred_joints = body.joints_only(run.body_model, betas, jnp.asarray(preds.rotmat[i]),
                                 jnp.asarray(preds.transl[i]))  # fmt: skip
  return viz.save_eval_figures(
    eval_dir, pressure=np.asarray(run.dataset.array("pressure")[rows]),
    geometry=run.dataset.geometry, pred_joints=np.asarray(pred_joints),
    gt_joints=np.asarray(run.dataset.array("joints")[rows]),
    contact=np.asarray(run.dataset.array("contact")[rows]), parents=run.body_model.parents,
    log=log_path if os.path.isfile(log_path) else None,
    name=run.dataset.sequences[seq].name.replace("/", "_"),
  )  # fmt: skip


@contextlib.contextmanager
def _phase(phases, name, out):
  t = time.perf_counter()
  yield
  phases[name] = time.perf_counter() - t
  out(f"[{name}: {phases[name]:.1f} s]")


# --------------------------------------------------------------------------- quickstart

QUICKSTART_DATA = {  # size -> (seconds per sequence, motions or None for all)
  "default": (4.0, None),
  "notebook": (1.5, None),
  "smoke": (1.0, ("walk", "squat", "prone_swim")),
}
QUICKSTART_GEOMETRY = (40, 30, 0.05)  # rows, cols, cell (m): a coarse 2.0 m x 1.5 m mat
QUICKSTART_MARKER = "frappe_quickstart.json"
QUICKSTART_TARGET = 0.25  # both models at least 25 % below B1 and B2 on MPJPE and GTraj


def _quickstart_dir(workdir) -> str:
  import shutil
  import tempfile

  if workdir is None:
    return tempfile.mkdtemp(prefix="frappe_quickstart_")
  workdir = os.path.abspath(workdir)
  if os.path.isdir(workdir) and os.listdir(workdir):
    if not os.path.isfile(os.path.join(workdir, QUICKSTART_MARKER)):
      raise ValueError(f"quickstart workdir {workdir!r} is not empty and holds no earlier "
                       f"quickstart; choose an empty or new directory")  # fmt: skip
    for name in ("raw", "prepared", "pressure_only", "frappe", QUICKSTART_MARKER):
      path = os.path.join(workdir, name)
      if os.path.isdir(path):
        shutil.rmtree(path)
      elif os.path.exists(path):
        os.remove(path)
  os.makedirs(workdir, exist_ok=True)
  return workdir


def _mm(report, key):
  res = report.tables["pressure_only"][{"mpjpe": "MPJPE", "gtraj": "GTraj"}[key]]
  return res.mean


def quickstart(size: str = "default", workdir=None, out=print) -> dict:
  """The README's main job: synthetic data -> pressure-only and FRAPPE (``small``) -> tables.

  Generates 6 synthetic subjects (split 5 / 1) with every motion type on a coarse mat, trains
  both models (``configs/quickstart.py``), evaluates them on the held-out subject next to the
  baselines B1-B3 and prints the paper-style tables, labelled SYNTHETIC, the time of each phase,
  whether both models are at least 25 % below B1 and B2 on MPJPE and GTraj, and whether FRAPPE
  beats the pressure-only model on MPJPE.

  Args:
    size: ``"default"`` (the README's numbers, at most 10 minutes on 2 cores), ``"notebook"``
      (shorter) or ``"smoke"`` (tiny models, seconds: a check that everything runs).
    workdir: where data, runs and the report go (None: a new temporary directory, printed).
    out: where the report lines go.

  Returns:
    ``{"workdir", "size", "reports": {label: dict}, "markdown", "logs": {run: path},
    "phases": {name: s}, "targets_met": bool, "frappe_beats_pressure": bool, "mpjpe", "gtraj"}``.
  """
  from frappe_jax.data import synthetic

  if size not in QUICKSTART_DATA:
    raise ValueError(f"size must be one of {sorted(QUICKSTART_DATA)}, got {size!r}")
  t_start = time.perf_counter()
  workdir = _quickstart_dir(workdir)
  seconds, motions = QUICKSTART_DATA[size]
  rows, cols, cell = QUICKSTART_GEOMETRY
  geometry = mat.centered_geometry(rows, cols, cell, name=f"quickstart_{rows}x{cols}")
  phases = {}
  out(f"frappe-jax quickstart ({size}): SYNTHETIC data, workdir {workdir}")
  out(f"  mat {rows} x {cols} cells of {cell * 100:g} cm ({cols * cell:g} m x {rows * cell:g} m; "
      f"the paper's mat is 160 x 120 cells of 1.25 cm), 6 subjects (5 train / 1 val), "
      f"{len(motions or synthetic.MOTIONS)} motion types x {seconds:g} s each")  # fmt: skip
  _files.atomic_write_bytes(os.path.join(workdir, QUICKSTART_MARKER),
                            json.dumps({"size": size}).encode())  # fmt: skip
  body_model = body.builtin_body_model()
  with _phase(phases, "generate data", out):
    synthetic.generate_dataset(os.path.join(workdir, "raw"), num_subjects=6, seconds=seconds,
                               motions=motions, geometry=geometry, body_model=body_model,
                               frames=False, features=True)  # fmt: skip
  with _phase(phases, "prepare", out):
    prepare(os.path.join(workdir, "raw"), os.path.join(workdir, "prepared"),
            body_model=body_model)  # fmt: skip
  # One step of these small models keeps about one core busy: the two runs train side by side.
  names = {"pressure_only": "pressure", "frappe": "frappe"}
  configs = {name: load_config(f"quickstart:{kind},{size}") for name, kind in names.items()}
  for name, config in configs.items():
    out(f"training {name}: {config.model.size} size, {config.train.num_steps} steps of "
        f"{config.data.batch_size} x {config.data.window} frames "
        f"(lr {config.optim.learning_rate:g}, {config.optim.schedule})")  # fmt: skip

  def run_one(name):
    return train(configs[name], os.path.join(workdir, name), out=out, progress="lines",
                 data=os.path.join(workdir, "prepared"))  # fmt: skip

  with _phase(phases, "train both models", out):
    with concurrent.futures.ThreadPoolExecutor(len(names)) as pool:
      futures = {name: pool.submit(run_one, name) for name in names}
      summaries = {name: f.result() for name, f in futures.items()}
  for name, summary in summaries.items():
    out(f"  {name}: {summary['steps']} steps, {summary['params']:,} parameters, "
        f"{summary['seconds']:.1f} s")  # fmt: skip
  runs = {name: s["run"] for name, s in summaries.items()}
  variables = {name: _variables(s["state"]) for name, s in summaries.items()}
  logs = {name: os.path.join(workdir, name, "log.jsonl") for name in names}
  with _phase(phases, "evaluate", out):
    labels = {"pressure_only": "pressure-only (small)", "frappe": "FRAPPE (small)"}
    reports = {}
    for name, run in runs.items():
      rep = compare(run, {labels[name]: variables[name]}, baselines=True)
      rep.pop("_predictions")
      for label, r in rep.items():
        if label.startswith("B2"):
          label = f"B2 untrained {labels[name].split(' ')[0]}"
          r = dataclasses.replace(r, label=label)
        reports.setdefault(label, r)
  order = [labels["pressure_only"], labels["frappe"], "B1 mean pose",
           "B2 untrained pressure-only", "B2 untrained FRAPPE", "B3 mean pose at CoP"]
  ordered = [reports[k] for k in order]
  markdown = metrics.markdown_tables(ordered)
  out("")
  out(markdown)
  checks, met = [], True
  for name in ("pressure_only", "frappe"):
    rep = reports[labels[name]]
    b2 = reports[f"B2 untrained {labels[name].split(' ')[0]}"]
    for key in ("mpjpe", "gtraj"):
      ours, worst = _mm(rep, key), min(_mm(reports["B1 mean pose"], key), _mm(b2, key))
      ok = ours <= (1 - QUICKSTART_TARGET) * worst
      met &= ok
      below = 100 * (1 - ours / worst)
      checks.append(f"  {labels[name]} {key.upper()}: {ours:.1f} mm, {below:.0f} "
                    f"% below the better of B1 and B2 ({worst:.1f} mm): "
                    f"{'ok' if ok else 'MISSED'} (target 25 %)")  # fmt: skip
  out("targets (SYNTHETIC):")
  for line in checks:
    out(line)
  p_mpjpe, f_mpjpe = _mm(reports[labels["pressure_only"]], "mpjpe"), _mm(reports[labels["frappe"]],
                                                                          "mpjpe")  # fmt: skip
  beats = f_mpjpe < p_mpjpe
  out(f"FRAPPE {'beats' if beats else 'does NOT beat'} the pressure-only model on MPJPE: "
      f"{f_mpjpe:.1f} vs {p_mpjpe:.1f} mm"
      + ("" if beats else " -- the image branch did not help: a defect to report"))  # fmt: skip
  phases["total"] = time.perf_counter() - t_start
  out("phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in phases.items()))
  result = {
    "workdir": workdir, "size": size, "synthetic": True,
    "reports": {k: r.as_dict() for k, r in zip(order, ordered)}, "markdown": markdown,
    "logs": logs, "phases": phases, "targets_met": bool(met), "frappe_beats_pressure": bool(beats),
    "mpjpe": {"pressure_only": p_mpjpe, "frappe": f_mpjpe},
  }  # fmt: skip
  _files.atomic_write_bytes(os.path.join(workdir, "quickstart_report.json"),
                            json.dumps(result, indent=2).encode())  # fmt: skip
  _files.atomic_write_bytes(os.path.join(workdir, "quickstart_report.md"), markdown.encode())
  return result
