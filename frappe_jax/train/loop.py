"""``train``: the loop from a config to a trained work directory, with evaluation, logs,
checkpoints and exact resume.

A run's work directory::

  config.json          the resolved config (``--resume`` and ``eval`` read it back)
  run.json             the geometry, body model and image input it was trained on (``runinfo``)
  checkpoints/<step>/  orbax: the TrainState and the Grain iterator state, latest + best
  log.jsonl            one JSON object per line (schema: ``logs.RunLog``)
  tensorboard/         TensorBoard event files (the same scalars)
  eval/                ``frappe-jax eval``: report.json, report.md and the figures of ``viz``
"""

import dataclasses
import json
import os
import time

import jax

from frappe_jax.models import param_counts

from .checkpoints import Checkpoints, abstract_state, open_checkpoints, variables_of
from .config import save_config, stored_config
from .logs import Progress, RunLog
from .report import flat_metrics, report_of
from .run import Run, build_run, initialize_distributed
from .runinfo import run_info, save_run_info
from .step import TrainState, plateau_update, shard_batch


@dataclasses.dataclass(frozen=True)
class TrainResult:
  """What ``train`` did (plain values: picklable, JSON-ready with ``dataclasses.asdict``).

  Attributes:
    workdir: the run's directory (absolute).
    steps: steps done (the state's step count).
    best_step: the best checkpoint's step by ``train.best_metric`` (None without evaluation).
    final: the last evaluation's log record (``{"val/loss": ..., "val/mpjpe": ...}``), or None.
    seconds: wall time of this call.
    params: the model's parameter count.
    nonfinite: steps whose update was skipped because the loss or gradient was not finite.
  """

  workdir: str
  steps: int
  best_step: int | None
  final: dict | None
  seconds: float
  params: int
  nonfinite: int


def train(
  config, workdir, *, data=None, resume: bool = False, out=print, progress=True, stop_after=None
) -> TrainResult:
  """Train ``config`` in ``workdir`` (created if needed): checkpoints, logs, ``config.json``.

  Args:
    config: an experiment config (``configs/``, ``load_config``).
    workdir: the run's directory (see the module docstring).
    data: a prepared dataset's path, overriding ``config.data.path`` (a raw root must be
      prepared first: ``run.prepare_if_raw``; the CLI does it).
    resume: continue from the latest complete checkpoint in ``workdir``: the same next batches,
      dropout masks and parameters as an uninterrupted run. Without it, a ``workdir`` that holds
      checkpoints is refused.
    out: where progress lines go (``print``).
    progress: draw a progress bar on stderr (``"lines"``: a line every 15 s even on a terminal,
      for runs side by side).
    stop_after: stop (after checkpointing) once this many steps are done, as an interruption
      would (tests; None: run to ``config.train.num_steps``).

  A multi-host run (``config.distributed``) initialises ``jax.distributed`` first.
  """
  t0 = time.perf_counter()
  initialize_distributed(config)
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  run = build_run(config, workdir, data=data, out=out)
  with open_checkpoints(run) as checkpoints:
    latest = checkpoints.latest_step()
    if latest is not None:
      if not resume:
        raise ValueError(
          f"{workdir} already holds checkpoints (latest step {latest}); pass "
          f"--resume to continue, or use another --workdir"
        )
      _check_resumable(stored_config(workdir), run.config, workdir, out)
    # Only now: a refused run must not overwrite the stored config of the run it was refused.
    save_config(run.config, workdir)
    save_run_info(workdir, run_info(run.config, run.dataset, run.body_model))
    iterator = run.iterator()
    if latest is None:
      state = run.fresh_state()
    else:
      state = checkpoints.restore(latest, abstract_state(run), iterator)
      out(f"resumed {workdir} at step {int(state.step)}")
    state, last_eval = _loop(run, checkpoints, iterator, state, progress, stop_after)
    best = checkpoints.best_step()
  return TrainResult(
    workdir=workdir,
    steps=int(state.step),
    best_step=best,
    final=last_eval,
    seconds=time.perf_counter() - t0,
    params=param_counts(state.params)["total"],
    nonfinite=int(state.nonfinite),
  )


def _loop(run: Run, checkpoints: Checkpoints, iterator, state: TrainState, progress, stop_after):
  """Steps from ``state.step`` to ``num_steps`` (or ``stop_after``): log, evaluate, checkpoint."""
  tr = run.config.train
  start = int(state.step)
  log = RunLog(run.workdir, start)
  dropout = jax.random.fold_in(jax.random.key(tr.seed), 1)
  bar = (
    Progress(tr.num_steps, label=run.config.model.kind, lines=progress == "lines")
    if progress
    else None
  )
  last_eval = None
  end = tr.num_steps if stop_after is None else min(tr.num_steps, stop_after)
  tick, tick_step = time.perf_counter(), start
  try:
    for step in range(start + 1, end + 1):
      batch = shard_batch(next(iterator), run.mesh, run.batch_keys)
      state, m = run.train_step(state, batch, dropout, run.body_model)
      if step % tr.log_every == 0 or step == end:
        m = jax.device_get(m)
        now = time.perf_counter()
        rate = (step - tick_step) / max(now - tick, 1e-9)
        tick, tick_step = now, step
        rec = {k: v for k, v in m.items() if k != "finite"}
        log.write("train", step, {**rec, "nonfinite": int(state.nonfinite), "steps_per_s": rate})
        if bar:
          bar.update(step, f"loss {float(m['loss']):.4f}")
      if step % tr.eval_every == 0 or step == tr.num_steps:
        last_eval, state = _evaluate(run, state, log, step)
        checkpoints.save(step, state, iterator, value=last_eval.get(tr.best_metric))
    if start < end < tr.num_steps and end % tr.eval_every:
      # Stopped between evaluations, as an interruption would: keep the work, evaluate nothing
      # (an extra evaluation would move the plateau rule off the uninterrupted schedule).
      checkpoints.save(end, state, iterator)
  finally:
    if bar:
      bar.close()
    log.close()
  return state, last_eval


def _evaluate(run: Run, state: TrainState, log: RunLog, step: int):
  """Evaluate on the validation split, feed the plateau rule, log; -> (eval record, state)."""
  preds = run.predict(variables_of(state))
  tables = tuple(run.config.train.eval_tables)
  report = report_of(preds, run.dataset, run.body_model, label=run.config.model.kind, tables=tables)
  state = plateau_update(state, run.optimizer, preds.loss)
  values = {
    "val/loss": preds.loss,
    **{f"val/{k}": v for k, v in preds.terms.items()},
    **flat_metrics(report),
    "lr_scale": float(state.plateau.scale),
  }
  return log.write("eval", step, values), state


# What a checkpoint's state and data-iterator position depend on: these must not change on resume.
RESUME_FIXED = (
  "model",
  "init_pose",
  "body_model",
  "data.path",
  "data.window",
  "data.stride",
  "data.batch_size",
  "data.seed",
  "data.worker_count",
  "optim.freeze",
  "optim.clip_norm",
  "train.seed",
)


def _check_resumable(stored, config, workdir, out) -> None:
  """Refuse to resume with a config whose model, optimizer layout or data order differs from the
  stored run's; warn when the schedule's length changes."""

  def plain(c, key):
    node = json.loads(c.to_json())
    for part in key.split("."):
      node = node.get(part) if isinstance(node, dict) else None
    return node

  changed = [k for k in RESUME_FIXED if plain(stored, k) != plain(config, k)]
  if changed:
    raise ValueError(
      f"cannot resume {workdir}: {', '.join(changed)} differ from its config.json "
      f"(the checkpoint was made with them); start a new --workdir instead"
    )
  steps = plain(stored, "train.num_steps"), plain(config, "train.num_steps")
  if steps[0] != steps[1] and config.optim.schedule != "constant":
    out(
      f"WARNING: train.num_steps changed from {steps[0]} to {steps[1]}: the "
      f"{config.optim.schedule} schedule is stretched from here on, so this is not the run "
      f"either length would give"
    )
