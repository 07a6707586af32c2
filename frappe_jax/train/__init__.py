"""Training and evaluation: the jitted step, stitched evaluation, baselines, checkpoints, logs.

Modules: ``config`` (configs by name or file, overrides), ``step`` (TrainState, the optimizer, the
jitted train step, meshes), ``evaluation`` (stitched predictions, baselines, reports), ``logs``
(JSONL + TensorBoard, progress bar), ``runs`` (``train``, ``evaluate_workdir``, ``quickstart``).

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

from frappe_jax._log import read_log

from .config import (
  apply_overrides,
  config_names,
  load_config,
  resolve_config,
  save_config,
  stored_config,
)
from .evaluation import (
  SequencePredictions,
  baseline_predictions,
  flat_metrics,
  make_eval_step,
  mat_center,
  owner_starts,
  predict_split,
  report_of,
  sequence_rows,
  targets,
)
from .logs import Progress, RunLog
from .runs import (
  QUICKSTART_DATA,
  QUICKSTART_GEOMETRY,
  QUICKSTART_TARGET,
  Run,
  build_run,
  compare,
  evaluate_workdir,
  load_body,
  model_for,
  open_dataset,
  quickstart,
  restore_variables,
  train,
)
from .step import (
  DATA_AXIS,
  LOSS_FIELDS,
  Optimizer,
  TrainState,
  create_state,
  data_mesh,
  init_variables,
  loss_fn,
  make_optimizer,
  make_train_step,
  plateau_update,
  replicated,
  shard_batch,
  shard_global_batch,
  step_keys,
)

__all__ = [
  "DATA_AXIS",
  "LOSS_FIELDS",
  "QUICKSTART_DATA",
  "QUICKSTART_GEOMETRY",
  "QUICKSTART_TARGET",
  "Optimizer",
  "Progress",
  "Run",
  "RunLog",
  "SequencePredictions",
  "TrainState",
  "apply_overrides",
  "baseline_predictions",
  "build_run",
  "compare",
  "config_names",
  "create_state",
  "data_mesh",
  "evaluate_workdir",
  "flat_metrics",
  "init_variables",
  "load_body",
  "load_config",
  "loss_fn",
  "make_eval_step",
  "make_optimizer",
  "make_train_step",
  "mat_center",
  "model_for",
  "open_dataset",
  "owner_starts",
  "plateau_update",
  "predict_split",
  "quickstart",
  "read_log",
  "replicated",
  "report_of",
  "resolve_config",
  "restore_variables",
  "save_config",
  "sequence_rows",
  "shard_batch",
  "shard_global_batch",
  "step_keys",
  "stored_config",
  "targets",
  "train",
]
