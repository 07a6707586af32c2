"""Training and evaluation of a run (the top layer below the apps and the CLI).

Data flows one way: config -> pipeline -> model -> losses -> train_step -> metrics. Modules, in
the order a run uses them:

- ``config``: experiment configs by name or ``.py`` file, type-checked overrides, ``config.json``.
- ``step``: ``TrainState``, the optimizer, the one jitted ``train_step``, meshes and sharding.
- ``stitch``: the evaluation step, sliding windows over whole sequences, per-frame stitching.
- ``run``: ``build_run`` (data, body model, model, compiled steps; no side effects) and the
  explicit ``prepare_if_raw`` / ``initialize_distributed``.
- ``checkpoints``: orbax checkpoints of a work directory (latest + best, verified against their
  manifests, exact resume).
- ``report``: baselines B1-B3, metric tables, ``compare``, ``evaluate_workdir`` (``frappe-jax eval``).
- ``logs``: ``log.jsonl`` + TensorBoard, the progress bar.
- ``loop``: ``train`` -> ``TrainResult`` (the work-directory layout is in its docstring);
  ``train_seeds``: the seeds of one config in one compiled program.
- ``compiles``: what compiling cost the process (programs, seconds, persistent-cache hits).

Everything runs unchanged on one CPU, on every device of one host (data parallel: the batch is
sharded over a one-axis mesh, parameters are replicated) and on several hosts
(``config.distributed``).
"""

from .checkpoints import Checkpoints, DamagedCheckpoint, restore_variables, variables_of
from .config import (
  apply_overrides,
  config_names,
  load_config,
  save_config,
  stored_config,
  validate_config,
)
from .logs import RunLog
from .loop import (
  TrainingFailed,
  TrainingInterrupted,
  TrainResult,
  seed_configs,
  seed_workdirs,
  stored_seeds,
  train,
  train_seeds,
)
from .report import (
  BASELINE_LABELS,
  baseline_predictions,
  baseline_reports,
  compare,
  evaluate_workdir,
  flat_metrics,
  report_of,
  sequence_arrays,
  targets,
)
from .run import Run, build_run, initialize_distributed, load_body, prepare_if_raw
from .step import (
  TrainState,
  create_state,
  data_mesh,
  init_variables,
  loss_fn,
  make_optimizer,
  make_train_step,
  plateau_update,
  shard_batch,
)
from .stitch import SequencePredictions, owner_starts, predict_split

__all__ = [
  "BASELINE_LABELS",
  "Checkpoints",
  "DamagedCheckpoint",
  "Run",
  "RunLog",
  "SequencePredictions",
  "TrainResult",
  "TrainState",
  "TrainingFailed",
  "TrainingInterrupted",
  "apply_overrides",
  "baseline_predictions",
  "baseline_reports",
  "build_run",
  "compare",
  "config_names",
  "create_state",
  "data_mesh",
  "evaluate_workdir",
  "flat_metrics",
  "init_variables",
  "initialize_distributed",
  "load_body",
  "load_config",
  "loss_fn",
  "make_optimizer",
  "make_train_step",
  "owner_starts",
  "plateau_update",
  "predict_split",
  "prepare_if_raw",
  "report_of",
  "restore_variables",
  "save_config",
  "seed_configs",
  "seed_workdirs",
  "sequence_arrays",
  "shard_batch",
  "stored_config",
  "stored_seeds",
  "targets",
  "train",
  "train_seeds",
  "validate_config",
  "variables_of",
]
