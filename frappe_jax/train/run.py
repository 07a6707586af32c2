"""A run assembled from a config: the prepared dataset, the body model, the model with its initial
pose, the optimizer and the compiled steps.

``build_run`` reads files and compiles lazily; it writes nothing and starts nothing. The two steps
that do are explicit: ``prepare_if_raw`` (a raw MotionPRO-layout root becomes a prepared dataset)
and ``initialize_distributed`` (``jax.distributed`` for a multi-host run).
"""

import copy
import dataclasses
import hashlib
import os
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import ml_collections
import numpy as np

from frappe_jax import _files, body, losses, metrics
from frappe_jax.data import incomplete_reason, pipeline, prepare
from frappe_jax.models import build_model, encoder_from_torchvision

from . import runinfo
from .step import (
  Optimizer,
  TrainState,
  create_state,
  data_mesh,
  hyperparameters,
  init_variables,
  make_optimizer,
  make_train_step,
  replicated,
  step_keys,
)
from .stitch import SequencePredictions, make_eval_step, predict_split


def initialize_distributed(config) -> None:
  """``jax.distributed.initialize`` for a multi-host run (``config.distributed``), once."""
  dist = config.distributed
  if dist.coordinator_address is None or jax.distributed.is_initialized():
    return
  jax.distributed.initialize(
    coordinator_address=dist.coordinator_address,
    num_processes=dist.num_processes,
    process_id=dist.process_id,
  )


def load_body(spec) -> body.BodyModel:
  """``"builtin"`` -> the built-in body model; else a licensed SMPL file's path."""
  return body.builtin_body_model() if spec in (None, "", "builtin") else body.load_body_model(spec)


def is_prepared(path) -> bool:
  """Whether ``path`` holds a prepared dataset (its ``index.json``)."""
  return os.path.isfile(os.path.join(path, "index.json"))


def prepare_if_raw(path, workdir, *, body_model, geometry=None, layout="auto", out=print) -> str:
  """The prepared dataset for ``path``: ``path`` itself when it is one, else the raw
  MotionPRO-layout root prepared into ``<workdir>/prepared`` (prepared once, and reused while it
  was prepared from the same root; another root gets ``<workdir>/prepared-<hash of its path>``,
  so evaluating on other data never reuses the training data).

  ``geometry`` and ``layout`` go to ``prepare`` (``config.data.geometry`` / ``data.layout``);
  when ``workdir`` is a trained run (its ``run.json``), data that record no geometry are
  prepared with the run's.

  Returns:
    the prepared dataset's path.

  Raises:
    OutsideFolderError: (a ``ValueError``) ``<workdir>/prepared...`` is to be written and is a
      symlink leading out of ``workdir``.
  """
  _check_data_path(path)
  if is_prepared(path):
    return path
  source = os.path.abspath(path)
  target = os.path.join(os.path.abspath(workdir), "prepared")
  if is_prepared(target) and pipeline.PreparedDataset(target).index.get("source") != source:
    digest = hashlib.sha256(source.encode()).hexdigest()[:12]
    target = f"{target}-{digest}"
  if is_prepared(target):
    out(f"using {target} (prepared from {source})")
  else:
    # A link there leading out would have prepare write the dataset (and its lock) elsewhere.
    _files.check_inside(target, workdir)
    out(f"preparing {source} -> {target}")
    stored = runinfo.load_run_info(workdir)
    prepare(
      source,
      target,
      body_model=body_model,
      geometry=geometry,
      fallback_geometry=None if stored is None else stored["geometry"],
      layout=layout,
      out=out,
    )
  return target


def _check_data_path(path) -> None:
  if not path:
    raise ValueError(
      "config.data.path is empty: give --data DIR (a prepared dataset or a raw "
      "MotionPRO-layout root)"
    )
  if not os.path.isdir(path):
    raise FileNotFoundError(f"data directory {path!r} does not exist")


def open_dataset(path) -> pipeline.PreparedDataset:
  """The prepared dataset at ``path`` (a raw root is refused: ``prepare_if_raw`` first)."""
  _check_data_path(path)
  if incomplete_reason(path):
    raise ValueError(incomplete_reason(path))
  if not is_prepared(path):
    raise ValueError(
      f"{path} is not a prepared dataset (no index.json); prepare it first "
      f"(frappe_jax.data.prepare, or frappe-jax prepare --data {path} --out DIR; "
      f"frappe-jax train does it for you)"
    )
  return pipeline.PreparedDataset(path)


def resolve_model_config(config, dataset) -> ml_collections.ConfigDict:
  """``config.model`` with the regressor's initial pose filled in, as the run will store it.

  ``config.init_pose`` ``"mean"`` takes the training-set mean pose of ``prepare``'s
  ``mean_pose.npz``, ``"fallback"`` leaves ``models.fallback_init`` to ``build_model``; an initial
  pose already in the model config (a stored run's) is kept, so a run rebuilt on other data keeps
  the pose it was trained from.
  """
  model = copy.deepcopy(config.model)
  if config.init_pose not in ("mean", "fallback"):
    raise ValueError(f"init_pose must be 'mean' or 'fallback', got {config.init_pose!r}")
  if config.init_pose == "mean" and model.init_pose6d is None:
    mean = dataset.mean_pose()
    model.init_pose6d = mean["pose6d"].astype(float).tolist()
    model.init_transl = mean["transl"].astype(float).tolist()
  return model


@dataclasses.dataclass
class Run:
  """A run assembled from a config (``build_run``).

  Attributes:
    config: the resolved config (``data.path`` absolute, the model's initial pose filled in).
    workdir: the run's directory (absolute; not created here).
    dataset: the prepared dataset.
    body_model: the body model of the losses and metrics (replicated over ``mesh``).
    model: the Flax module.
    mesh: the one-axis data mesh over every device.
    optimizer: AdamW, the plateau rule and the schedule's numbers.
    train_step: the jitted ``train_step(state, batch, rng, body_model)``.
    eval_step: the jitted evaluation step of ``stitch.make_eval_step`` (the loss weights an
      argument).
    untrained: the initial variables (``train.seed``): the B2 baseline and step 0's state.
  """

  config: ml_collections.ConfigDict
  workdir: str
  dataset: pipeline.PreparedDataset
  body_model: body.BodyModel
  model: nn.Module
  mesh: Any
  optimizer: Optimizer
  train_step: Callable
  eval_step: Callable
  untrained: dict

  @property
  def batch_keys(self) -> tuple[str, ...]:
    """The batch fields the steps read (the rest stay on the host)."""
    return step_keys(self.model)

  def iterator(self):
    """This process's rows of the global training batches (a Grain iterator, checkpointable):
    the same global batches whatever the process count."""
    data = self.config.data
    return pipeline.make_train_iterator(
      self.dataset,
      batch_size=data.batch_size,
      window=data.window,
      stride=data.stride,
      seed=data.seed,
      shuffle=data.shuffle,
      worker_count=data.worker_count,
      read_threads=data.read_threads,
      shard_index=jax.process_index(),
      shard_count=jax.process_count(),
    )

  @property
  def hyper(self) -> dict:
    """The config's numbers, a state's ``hyper`` (``step.hyperparameters``): what a fresh state
    holds and what a resumed one is given (so ``--set optim.learning_rate=...`` takes effect)."""
    return hyperparameters(self.optimizer, self.config.loss.weights)

  def fresh_state(self) -> TrainState:
    """A step-0 state from (copies of) ``untrained``."""
    return create_state(self.untrained, self.optimizer, self.mesh, self.config.loss.weights)

  def predict(self, variables, split="val") -> SequencePredictions:
    """Stitched per-frame predictions of ``variables`` on every sequence of ``split`` (the loss
    weighted by the config's ``loss.weights``)."""
    data = self.config.data
    weights = jax.device_put(self.hyper["loss_weights"], replicated(self.mesh))

    def eval_step(variables, batch, body_model):
      return self.eval_step(variables, batch, body_model, weights)

    return predict_split(
      eval_step,
      variables,
      self.dataset,
      self.body_model,
      split=split,
      window=data.window,
      stride=data.eval_stride,
      batch_size=data.eval_batch_size,
      mesh=self.mesh,
      keys=self.batch_keys,
    )


def build_run(config, workdir, *, data=None, out=print) -> Run:
  """Everything a run needs, nothing trained yet (compiles lazily, on first use).

  Args:
    config: an experiment config (``load_config``).
    workdir: the run's directory (read for its ``run.json`` only: a trained run's data must
      match its geometry, body model and image input, ``runinfo.check_dataset``).
    data: a prepared dataset's path, overriding ``config.data.path``.
    out: where warnings go.
  """
  from .config import resolve_config

  config = resolve_config(config, data)
  body_model = load_body(config.body_model)
  dataset = open_dataset(config.data.path)
  stored = runinfo.load_run_info(workdir)
  if stored is not None:  # a trained run rebuilt: the data must be what it was trained on
    runinfo.check_dataset(stored, dataset, body_model, workdir=os.path.abspath(workdir))
  if dataset.body_model.get("sha256") != body.body_model_sha256(body_model):
    out(
      f"WARNING: {dataset.path} was prepared with body model "
      f"{dataset.body_model.get('name')!r}, training uses {body_model.name!r}"
    )
  if not dataset.split("val"):
    raise ValueError(f"{dataset.path} has no validation sequences (evaluation needs them)")
  _check_eval_config(config)
  config.model = resolve_model_config(config, dataset)
  model = build_model(config.model)
  mesh = data_mesh()
  if config.data.batch_size % mesh.size:
    raise ValueError(
      f"data.batch_size ({config.data.batch_size}) must divide by the number of "
      f"devices ({mesh.size})"
    )
  # Placed once: a step's replicated arguments are then never broadcast again.
  body_model = jax.device_put(body_model, replicated(mesh))
  source = pipeline.WindowSource(
    dataset, split="train", window=config.data.window, stride=config.data.stride
  )
  example = source.read(np.array([0]))
  untrained = init_variables(model, example, config.train.seed)
  if config.model.encoder_init is not None:
    untrained = encoder_from_torchvision(untrained, config.model.encoder_init)
  untrained = jax.device_put(untrained, replicated(mesh))
  optimizer = make_optimizer(config.optim, config.train.num_steps, untrained["params"])
  loss_config = config.loss.to_dict()
  return Run(
    config=config,
    workdir=os.path.abspath(workdir),
    dataset=dataset,
    body_model=body_model,
    model=model,
    mesh=mesh,
    optimizer=optimizer,
    train_step=make_train_step(model, optimizer, loss_config, mesh, config.train.precision),
    eval_step=make_eval_step(model, loss_config, mesh),
    untrained=untrained,
  )


def _check_eval_config(config) -> None:
  """``train.eval_tables`` and ``train.best_metric`` name things evaluation produces."""
  tables = tuple(config.train.eval_tables)
  unknown = [t for t in tables if t not in metrics.TABLES or t == "humanoid"]
  if unknown:
    raise ValueError(
      f"train.eval_tables: {unknown} are not tables of a run's evaluation; choose "
      f"from {[t for t in metrics.TABLES if t != 'humanoid']}"
    )
  keys = {
    "val/loss",
    *(f"val/{t}" for t in losses.TERMS),
    *(f"val/{key}" for t in tables for _, key in metrics.TABLES[t][1]),
  }
  if config.train.best_metric not in keys:
    raise ValueError(
      f"train.best_metric {config.train.best_metric!r} is not an evaluation value "
      f"of train.eval_tables {list(tables)}; choose from {sorted(keys)}"
    )
