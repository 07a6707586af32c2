"""A run's checkpoints: orbax, in ``<workdir>/checkpoints/<step>/``, the latest and the best kept.

Each checkpoint holds the ``TrainState`` and the Grain iterator's position, so a resumed run draws
the same next batches. Saves are synchronous: a save returns once its step is complete on disk (an
orbax save killed half-way leaves a temporary folder that is ignored and cleaned up).
"""

import math
import os

import grain
import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

from .step import TrainState


class Checkpoints:
  """The checkpoints of one work directory (a context manager; closed on leaving it).

  Args:
    workdir: the run's directory.
    best_metric: the eval-log key that ranks checkpoints (lower is better; None or non-finite
      values rank last).
    keep_best: how many best checkpoints are kept besides the latest.
  """

  def __init__(self, workdir, best_metric: str, keep_best: int = 1):
    self.directory = os.path.join(os.path.abspath(workdir), "checkpoints")
    self.best_metric = best_metric

    def rank(m):
      value = m.get(best_metric)
      return math.inf if value is None or not math.isfinite(value) else value

    options = ocp.CheckpointManagerOptions(
      enable_async_checkpointing=False,
      cleanup_tmp_directories=True,
      best_fn=rank,
      best_mode="min",
      preservation_policy=checkpoint_managers.AnyPreservationPolicy(
        [
          checkpoint_managers.LatestN(n=1),
          checkpoint_managers.BestN(get_metric_fn=rank, reverse=True, n=keep_best),
        ]
      ),
    )
    self._manager = ocp.CheckpointManager(
      self.directory, options=options, item_names=("state", "data")
    )

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def close(self) -> None:
    self._manager.close()

  def steps(self) -> list[int]:
    """The steps of every complete checkpoint, ascending."""
    return sorted(self._manager.all_steps())

  def latest_step(self) -> int | None:
    return self._manager.latest_step()

  def best_step(self) -> int | None:
    return self._manager.best_step()

  def save(self, step: int, state: TrainState, iterator=None, value=None) -> None:
    """Save ``state`` (and ``iterator``'s position, when given) as ``step``, ranked by ``value``
    (the eval-log value of ``best_metric``; None: not evaluated)."""
    items = {"state": ocp.args.StandardSave(state)}
    if iterator is not None:
      items["data"] = grain.checkpoint.CheckpointSave(iterator)
    self._manager.save(
      step,
      args=ocp.args.Composite(**items),
      metrics={self.best_metric: math.inf if value is None else value},
    )
    self._manager.wait_until_finished()

  def restore(self, step: int, abstract_state: TrainState, iterator=None) -> TrainState:
    """The state saved at ``step`` (``abstract_state``: its shapes, dtypes and shardings); with
    ``iterator``, its position is restored in place too."""
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    if iterator is not None:
      items["data"] = grain.checkpoint.CheckpointRestore(iterator)
    return self._manager.restore(step, args=ocp.args.Composite(**items))["state"]

  def select(self, checkpoint="best") -> int:
    """The step of checkpoint ``"best"``, ``"latest"`` or a step number (int or digits)."""
    steps = self.steps()
    if not steps:
      raise FileNotFoundError(f"{self.directory} holds no complete checkpoint")
    if checkpoint == "best":
      return self.best_step()
    if checkpoint == "latest":
      return self.latest_step()
    if isinstance(checkpoint, bool) or not str(checkpoint).isdigit():
      raise ValueError(f"--checkpoint must be best, latest or a step number, got {checkpoint!r}")
    step = int(checkpoint)
    if step not in steps:
      raise ValueError(f"no checkpoint at step {step} in {self.directory}; have {steps}")
    return step


def abstract_state(run) -> TrainState:
  """The shapes, dtypes and shardings of ``run``'s state, for ``Checkpoints.restore``."""
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, run.fresh_state())


def open_checkpoints(run) -> Checkpoints:
  """The checkpoints of ``run``'s work directory, ranked by its ``train.best_metric``."""
  tr = run.config.train
  return Checkpoints(run.workdir, tr.best_metric, tr.keep_best)


def restore_variables(run, checkpoint="best") -> tuple[dict, int]:
  """The variables of checkpoint ``"best"``, ``"latest"`` or a step number of ``run``.

  Returns:
    ``({"params", "batch_stats"}, step)``.
  """
  with open_checkpoints(run) as checkpoints:
    step = checkpoints.select(checkpoint)
    state = checkpoints.restore(step, abstract_state(run))
  return variables_of(state), step


def variables_of(state: TrainState) -> dict:
  """The model variables of a state (what ``model.apply`` takes)."""
  return {"params": state.params, "batch_stats": state.batch_stats}
