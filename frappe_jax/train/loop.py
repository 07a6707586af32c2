"""``train``: the loop from a config to a trained work directory, with evaluation, logs,
checkpoints and exact resume.

A run's work directory::

  config.json          the resolved config (``--resume`` and ``eval`` read it back)
  .lock                held (``fcntl.flock``) by the one process that trains here; its pid
  run.json             the geometry, body model and image input it was trained on (``runinfo``)
  checkpoints/<step>/  orbax: the TrainState and the Grain iterator state, latest + best, each
                       with its manifest (``checkpoints``)
  checkpoints.damaged/ checkpoints that failed their manifest, set aside by a resume
  log.jsonl            one JSON object per line (schema: ``logs.RunLog``)
  tensorboard/         TensorBoard event files (the same scalars)
  eval/                ``frappe-jax eval``: report.json, report.md and the figures of ``viz``
"""

import contextlib
import dataclasses
import json
import os
import signal
import sys
import threading
import time

import jax

from frappe_jax import _checks, _files
from frappe_jax.data import pipeline
from frappe_jax.models import param_counts

from .checkpoints import Checkpoints, abstract_state, open_checkpoints, variables_of
from .config import save_config, stored_config, validate_config
from .logs import RECORD_KEYS, Progress, RunLog
from .report import flat_metrics, report_of
from .run import Run, build_run, initialize_distributed
from .runinfo import RUN_FILE, edited_fields, load_run_info, run_info, save_run_info
from .step import TrainState, plateau_update, replicated, shard_batch, tree_finite

# Every step of this long a stretch skipped: the parameters (unchanged by skipped steps) fail on
# every batch, so the run cannot recover.
HOPELESS_STREAK = 100


class TrainingFailed(RuntimeError):
  """The run cannot give a usable model: too many skipped steps, or non-finite parameters."""


class TrainingInterrupted(Exception):
  """SIGINT or SIGTERM stopped the run after a checkpoint of its current step.

  Attributes:
    signum: the signal's number; step: the step saved; workdir: the run's directory.
  """

  def __init__(self, signum: int, step: int, workdir: str):
    name = signal.Signals(signum).name
    super().__init__(
      f"{name}: stopped at step {step}, checkpoint saved; continue with "
      f"frappe-jax train --workdir {workdir} --resume"
    )
    self.signum, self.step, self.workdir = signum, step, workdir

  def __reduce__(self):  # rebuilt from its fields when it crosses a process boundary
    return type(self), (self.signum, self.step, self.workdir)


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
    config: an experiment config (``configs/``, ``load_config``); ``validate_config`` checks it.
    workdir: the run's directory (see the module docstring); one process at a time trains in
      it (``W/.lock``).
    data: a prepared dataset's path, overriding ``config.data.path`` (a raw root must be
      prepared first: ``run.prepare_if_raw``; the CLI does it).
    resume: continue from the latest complete checkpoint in ``workdir`` that matches its
      manifest (damaged newer ones are reported and set aside): the same next batches, dropout
      masks and parameters as an uninterrupted run. Without it, a ``workdir`` that holds
      checkpoints is refused.
    out: where progress lines go (``print``).
    progress: draw a progress bar on stderr (``"lines"``: a line every 15 s even on a terminal,
      for runs side by side).
    stop_after: stop (after checkpointing) once this many steps are done, as an interruption
      would (tests; None: run to ``config.train.num_steps``).

  Checkpoints are written every ``train.checkpoint_every`` steps and at every evaluation. In the
  main thread, SIGINT (Ctrl-C) and SIGTERM (preemption) stop the run after the current step with
  a checkpoint of it (a second signal aborts at once).

  A multi-host run (``config.distributed``) initialises ``jax.distributed`` first.

  Raises:
    TrainingFailed: more than ``train.max_skipped_fraction`` of ``num_steps`` steps had a
      non-finite loss, gradient or update (raised as soon as that is certain, or after
      ``HOPELESS_STREAK`` skipped steps in a row), or the final parameters are not finite.
    TrainingInterrupted: SIGINT or SIGTERM, after the checkpoint.
    DirectoryBusy: another process trains in ``workdir``.
  """
  t0 = time.perf_counter()
  validate_config(config)
  initialize_distributed(config)
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  with workdir_lock(workdir):
    run = build_run(config, workdir, data=data, out=out)
    with open_checkpoints(run, out) as checkpoints:
      state, iterator = _start(run, checkpoints, resume, out)
      state, last_eval = _loop(run, checkpoints, iterator, state, progress, stop_after)
      best = checkpoints.best_step()
  result = TrainResult(
    workdir=workdir,
    steps=int(state.step),
    best_step=best,
    final=last_eval,
    seconds=time.perf_counter() - t0,
    params=param_counts(state.params)["total"],
    nonfinite=int(state.nonfinite),
  )
  if not bool(tree_finite(state.params)):
    raise TrainingFailed(
      f"training failed: the parameters are not finite after step {result.steps} "
      f"({workdir}); lower optim.learning_rate or set optim.clip_norm"
    )
  return result


def workdir_lock(workdir):
  """The work directory's one-writer lock (process 0 of a multi-host run takes it)."""
  if jax.process_index() != 0:
    return contextlib.nullcontext()
  return _files.exclusive(
    workdir, what="work directory", hint="wait for it to finish, or use another --workdir"
  )


def _start(run: Run, checkpoints: Checkpoints, resume: bool, out):
  """The state to train from (fresh, or the newest checkpoint that verifies) and the iterator;
  writes ``config.json`` and ``run.json`` once the run is accepted."""
  workdir = run.workdir
  latest = checkpoints.latest_step()
  if latest is not None:
    if not resume:
      raise ValueError(
        f"{workdir} already holds checkpoints (latest step {latest}); pass "
        f"--resume to continue, or use another --workdir"
      )
    _check_unedited(workdir, out)
    _check_resumable(stored_config(workdir), run.config, workdir, out)
  # Only now: a refused run must not overwrite the stored config of the run it was refused.
  save_config(run.config, workdir)
  save_run_info(workdir, run_info(run.config, run.dataset, run.body_model))
  iterator = run.iterator()
  if latest is None:
    return run.fresh_state(), iterator
  state, step = checkpoints.restore(checkpoints.candidates("latest"), abstract_state(run), iterator)
  # The numbers come from the config, as a fresh run's do: a resume with --set
  # optim.learning_rate=... continues at that rate (unchanged ones are the checkpoint's values).
  state = state.replace(hyper=jax.device_put(run.hyper, replicated(run.mesh)))
  # The damaged newer ones go: orbax writes no step at or below its latest one.
  checkpoints.set_aside_newer(step)
  out(f"resumed {workdir} at step {int(state.step)}")
  return state, iterator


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
  health = _Health(tr, start, int(state.nonfinite))
  last_eval = None
  epoch = _epoch_steps(run)
  end = tr.num_steps if stop_after is None else min(tr.num_steps, stop_after)
  tick, tick_step = time.perf_counter(), start
  try:
    with _signals_stop() as stop:
      for step in range(start + 1, end + 1):
        batch = shard_batch(next(iterator), run.mesh, run.batch_keys)
        state, m = run.train_step(state, batch, dropout, run.body_model)
        if step % tr.log_every == 0 or step == end:
          m = jax.device_get(m)
          now = time.perf_counter()
          rate = (step - tick_step) / max(now - tick, 1e-9)
          tick, tick_step = now, step
          rec = {k: v for k, v in m.items() if k != "finite"}
          skipped = int(state.nonfinite)
          log.write("train", step, {**rec, "nonfinite": skipped, "steps_per_s": rate})
          if bar:
            bar.update(step, f"loss {float(m['loss']):.4f}")
          health.check(step, skipped, run.workdir)
        evaluated = step % tr.eval_every == 0 or step == tr.num_steps
        if evaluated:
          last_eval, state = _evaluate(run, state, log, step)
        if epoch and step % epoch == 0:
          state = _epoch_plateau(run, state, last_eval["val/loss"] if evaluated else None)
        if evaluated:
          checkpoints.save(step, state, iterator, metrics=_eval_values(last_eval))
        elif step % tr.checkpoint_every == 0 or step == end or stop:
          # Between evaluations (on schedule, at stop_after, or interrupted): keep the work,
          # evaluate nothing (an extra evaluation would move the plateau rule off the
          # uninterrupted schedule).
          checkpoints.save(step, state, iterator)
        if stop and step < end:
          raise TrainingInterrupted(stop[0], step, run.workdir)
  finally:
    if bar:
      bar.close()
    log.close()
  return state, last_eval


class _Health:
  """Stops a run once it cannot end within ``train.max_skipped_fraction`` of skipped steps."""

  def __init__(self, tr, start_step: int, start_skipped: int):
    self.limit = tr.max_skipped_fraction * tr.num_steps
    self.fraction, self.num_steps = tr.max_skipped_fraction, tr.num_steps
    self.streak_from = None  # (step, skipped) where the current all-skipped stretch began
    self.last = (start_step, start_skipped)

  def check(self, step: int, skipped: int, workdir) -> None:
    last_step, last_skipped = self.last
    self.last = (step, skipped)
    if skipped - last_skipped < step - last_step:
      self.streak_from = None
    elif self.streak_from is None:
      self.streak_from = (last_step, last_skipped)
    streak = step - self.streak_from[0] if self.streak_from else 0
    if skipped > self.limit or streak >= HOPELESS_STREAK:
      why = (
        f"every one of the last {streak} steps"
        if skipped <= self.limit
        else f"{skipped} of the {step} steps so far (more than train.max_skipped_fraction = "
        f"{self.fraction:g} of {self.num_steps})"
      )
      raise TrainingFailed(
        f"training failed at step {step} ({workdir}): {why} had a non-finite loss, gradient "
        f"or update and were skipped; lower optim.learning_rate, set optim.clip_norm or check "
        f"the data"
      )


@contextlib.contextmanager
def _signals_stop():
  """A list that holds the signal's number once SIGINT or SIGTERM arrived (main thread only;
  elsewhere signals keep their handlers). A second signal raises ``KeyboardInterrupt``."""
  stop = []
  if threading.current_thread() is not threading.main_thread():
    yield stop
    return

  def handler(signum, frame):
    if stop:
      raise KeyboardInterrupt
    stop.append(signum)
    print(
      f"\n{signal.Signals(signum).name}: saving a checkpoint after the current step "
      f"(send it again to abort without one)",
      file=sys.stderr,
      flush=True,
    )

  previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
  try:
    yield stop
  finally:
    for s, h in previous.items():
      signal.signal(s, h)


def _evaluate(run: Run, state: TrainState, log: RunLog, step: int):
  """Evaluate on the validation split, feed the plateau rule, log; -> (eval record, state)."""
  preds = run.predict(variables_of(state))
  tables = tuple(run.config.train.eval_tables)
  report = report_of(preds, run.dataset, run.body_model, label=run.config.model.kind, tables=tables)
  if run.config.optim.plateau_every == "eval":
    state = plateau_update(state, run.optimizer, preds.loss)
  values = {
    "val/loss": preds.loss,
    **{f"val/{k}": v for k, v in preds.terms.items()},
    **flat_metrics(report),
    "lr_scale": float(state.plateau.scale),
  }
  return log.write("eval", step, values), state


def _eval_values(record: dict) -> dict:
  """An eval log record's measured values (without its kind, step and time)."""
  return {k: v for k, v in record.items() if k not in RECORD_KEYS}


def _epoch_steps(run: Run) -> int | None:
  """Steps per epoch when the plateau rule is fed once per epoch (``optim.plateau_every``), else
  None: ``ceil(training windows / global batch)``, the length of the release's torch loader."""
  if run.config.optim.plateau_every != "epoch":
    return None
  data = run.config.data
  windows = len(pipeline.WindowSource(run.dataset, "train", data.window, data.stride))
  return -(-windows // data.batch_size)


def _epoch_plateau(run: Run, state: TrainState, val_loss) -> TrainState:
  """Feed the plateau rule at an epoch's end: this step's validation loss (``val_loss``, when it
  was just evaluated), else one computed now. Before the checkpoint of the step, so a resumed run
  continues from the same plateau state."""
  if val_loss is None:
    val_loss = run.predict(variables_of(state)).loss
  return plateau_update(state, run.optimizer, val_loss)


# What a checkpoint's state and data-iterator position depend on: these must not change on resume.
RESUME_FIXED = (
  "model",
  "init_pose",
  "body_model",
  "data.path",
  "data.window",
  "data.stride",
  "data.batch_size",
  "data.shuffle",
  "data.seed",
  "data.worker_count",
  "optim.freeze",
  "train.seed",
  # Ranks the kept checkpoints: another metric would make orbax delete the earlier best one.
  "train.best_metric",
)


def _check_unedited(workdir, out) -> None:
  """Refuse to resume from a ``config.json`` edited since the run started (its ``run.json``
  records the config it was started with)."""
  info = load_run_info(workdir)
  edited = None if info is None else edited_fields(info, workdir)
  if edited is None:
    out(
      f"WARNING: {workdir}/{RUN_FILE} records no config (written by an earlier version): edits "
      "of its config.json since the run started cannot be detected"
    )
  elif edited:
    raise ValueError(
      f"cannot resume {workdir}: its config.json was edited after the run started "
      f"({_checks.first_few(edited, 8)} differ from the config recorded in {RUN_FILE}, under "
      "which its checkpoints were made); "
      "restore config.json, change what may change on resume with --set, or start a new --workdir"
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
