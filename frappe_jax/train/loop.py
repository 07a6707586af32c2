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
import copy
import dataclasses
import json
import os
import re
import signal
import sys
import threading
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _checks, _files
from frappe_jax.data import pipeline
from frappe_jax.models import param_counts

from .checkpoints import Checkpoints, abstract_state, open_checkpoints, variables_of
from .config import CONFIG, save_config, stored_config, validate_config
from .logs import RECORD_KEYS, Progress, RunLog
from .report import flat_metrics, report_of
from .run import Run, build_run, initialize_distributed
from .runinfo import (
  RUN_FILE,
  differing_fields,
  edited_fields,
  load_run_info,
  run_info,
  save_run_info,
)
from .step import (
  TrainState,
  make_train_step,
  plateau_update,
  replicated,
  shard_batch,
  stack_seeds,
  tree_finite,
  unstack_seeds,
)

# Every step of this long a stretch skipped: the parameters (unchanged by skipped steps) fail on
# every batch, so the run cannot recover.
HOPELESS_STREAK = 100


class TrainingFailed(RuntimeError):
  """The run cannot give a usable model: too many skipped steps, or non-finite parameters."""


class TrainingInterrupted(Exception):
  """SIGINT or SIGTERM stopped the run after a checkpoint of its current step.

  Attributes:
    signum: the signal's number; step: the step saved; workdir: the run's directory (of seeds
    trained together, the folder above theirs); seeds: how many were trained together.
  """

  def __init__(self, signum: int, step: int, workdir: str, seeds: int = 1):
    name = signal.Signals(signum).name
    together = f" --seeds {seeds}" if seeds > 1 else ""
    super().__init__(
      f"{name}: stopped at step {step}, checkpoint saved; continue with "
      f"frappe-jax train --workdir {workdir}{together} --resume"
    )
    self.signum, self.step, self.workdir, self.seeds = signum, step, workdir, seeds

  def __reduce__(self):  # rebuilt from its fields when it crosses a process boundary
    return type(self), (self.signum, self.step, self.workdir, self.seeds)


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
  return _train_together([config], [workdir], data, resume, out, progress, stop_after)[0]


def train_seeds(
  configs, workdirs, *, data=None, resume: bool = False, out=print, progress=True, stop_after=None
) -> list[TrainResult]:
  """Train the seeds of one config together: one process, ONE compiled train step.

  The K states (parameters, BatchNorm statistics, optimizer and plateau states) are stacked
  along a leading seed axis and stepped by ``make_train_step(..., seeds=True)`` (the train step
  vmapped); each seed draws its own batches (its own iterator, ``data.seed``) and dropout masks
  (``train.seed``). Each seed has its own work directory, written as ``train`` writes it, so
  each is restorable, evaluable and resumable alone; its losses and parameters are those it
  gets trained alone, to float32 rounding (the vmapped convolutions sum in another order).

  Args:
    configs: K configs that differ in ``train.seed`` and ``data.seed`` only.
    workdirs: their K work directories.
    data, resume, out, progress, stop_after: as for ``train``, for every seed; resumed seeds
      must all be at the same step.

  Returns:
    the K seeds' ``TrainResult``s, in order.

  Raises:
    ValueError: the configs differ elsewhere, or resumed seeds stand at different steps.
    TrainingFailed: one seed failed (as ``train`` says); the others stop with it.
    TrainingInterrupted: SIGINT or SIGTERM, after a checkpoint of every seed.
  """
  if not configs or len(configs) != len(workdirs):
    raise ValueError(
      f"train_seeds needs one work directory per config, got {len(configs)} configs and "
      f"{len(workdirs)} work directories"
    )
  _check_seeds_only(configs)
  return _train_together(configs, workdirs, data, resume, out, progress, stop_after)


SEED_FIELDS = ("train.seed", "data.seed")
SEED_FOLDER = re.compile(r"s(\d+)")


def seed_configs(config, count: int) -> list:
  """``count`` copies of ``config``, the k-th with ``train.seed`` and ``data.seed`` raised by k
  (its own initialisation, dropout masks and window order), for ``train_seeds``."""
  if count < 1:
    raise ValueError(f"--seeds must be >= 1, got {count}")
  out = []
  for k in range(count):
    seeded = copy.deepcopy(config)
    seeded.train.seed += k
    seeded.data.seed += k
    out.append(seeded)
  return out


def seed_workdirs(workdir, configs) -> list[str]:
  """The work directory of each of ``configs`` below ``workdir``: ``<workdir>/s<train.seed>``."""
  return [os.path.join(workdir, f"s{c.train.seed}") for c in configs]


def stored_seeds(workdir, count: int) -> list[str]:
  """The ``count`` seed folders of a ``train --seeds`` run below ``workdir`` (``s<seed>``
  holding a ``config.json``), by seed.

  Raises:
    ValueError: ``workdir`` holds another number of them.
  """
  found = sorted(
    (int(m[1]), os.path.join(workdir, name))
    for name in (os.listdir(workdir) if os.path.isdir(workdir) else ())
    if (m := SEED_FOLDER.fullmatch(name)) and os.path.isfile(os.path.join(workdir, name, CONFIG))
  )
  if len(found) != count:
    raise ValueError(
      f"{workdir} holds {len(found)} seed runs (s<seed>/{CONFIG}), not --seeds {count}"
      + (f": {', '.join(os.path.basename(p) for _, p in found)}" if found else "")
    )
  return [path for _, path in found]


def _check_seeds_only(configs) -> None:
  def plain(config):
    node = json.loads(config.to_json())
    for field in SEED_FIELDS:
      section, key = field.split(".")
      node[section].pop(key, None)
    return node

  first = plain(configs[0])
  for i, config in enumerate(configs[1:], 1):
    differ = differing_fields(first, plain(config))
    if differ:
      raise ValueError(
        f"seeds trained together differ in {', '.join(SEED_FIELDS)} only; config {i} also "
        f"differs from config 0 in {_checks.first_few(differ, 8)}"
      )


@dataclasses.dataclass
class _Member:
  """One run of those trained together: its run, checkpoints, data iterator, log, health."""

  run: Run
  checkpoints: Checkpoints
  iterator: Any
  log: RunLog | None = None
  health: "_Health | None" = None
  last_eval: dict | None = None


class _Together:
  """The runs trained together and how their states travel: one run's state as it is, several
  stacked along a leading seed axis (``step.stack_seeds``) for the vmapped train step."""

  def __init__(self, members: list[_Member]):
    self.members = members
    self.stacked = len(members) > 1
    run = members[0].run
    self.run = run
    if self.stacked:
      loss = run.config.loss.to_dict()
      self.train_step = make_train_step(
        run.model, run.optimizer, loss, run.mesh, run.config.train.precision, seeds=True
      )
    else:
      self.train_step = run.train_step
    keys = [jax.random.fold_in(jax.random.key(m.run.config.train.seed), 1) for m in members]
    self.dropout = jnp.stack(keys) if self.stacked else keys[0]

  def batch(self) -> dict:
    """The next batch of every run (stacked along the seed axis), sharded for the step."""
    batches = [next(m.iterator) for m in self.members]
    if not self.stacked:
      return shard_batch(batches[0], self.run.mesh, self.run.batch_keys)
    keys = [k for k in self.run.batch_keys if k in batches[0]]
    stacked = {k: np.stack([b[k] for b in batches]) for k in keys}
    return shard_batch(stacked, self.run.mesh, keys, seeds=True)

  def split(self, tree) -> list:
    """The runs' own parts of a state or of device-fetched metrics."""
    if not self.stacked:
      return [tree]
    if isinstance(tree, TrainState):
      return unstack_seeds(tree, len(self.members))
    return [jax.tree.map(lambda x, k=k: x[k], tree) for k in range(len(self.members))]

  def join(self, states: list) -> TrainState:
    return stack_seeds(states) if self.stacked else states[0]


def _train_together(configs, workdirs, data, resume, out, progress, stop_after):
  t0 = time.perf_counter()
  for config in configs:
    validate_config(config)
  initialize_distributed(configs[0])
  workdirs = [os.path.abspath(w) for w in workdirs]
  with contextlib.ExitStack() as stack:
    for workdir in workdirs:
      os.makedirs(workdir, exist_ok=True)
      stack.enter_context(workdir_lock(workdir))
    members, states = [], []
    for config, workdir in zip(configs, workdirs):
      run = build_run(config, workdir, data=data, out=out)
      checkpoints = stack.enter_context(open_checkpoints(run, out))
      state, iterator = _start(run, checkpoints, resume, out)
      members.append(_Member(run, checkpoints, iterator))
      states.append(state)
    steps = [int(s.step) for s in states]
    if len(set(steps)) > 1:
      at = ", ".join(f"{w} at step {s}" for w, s in zip(workdirs, steps))
      raise ValueError(
        f"seeds trained together must stand at the same step: {at}; resume them apart "
        "(frappe-jax train --workdir W --resume)"
      )
    together = _Together(members)
    state = _loop(together, together.join(states), progress, stop_after)
    results, seconds = [], time.perf_counter() - t0
    for member, own in zip(members, together.split(state)):
      results.append(
        TrainResult(
          workdir=member.run.workdir,
          steps=int(own.step),
          best_step=member.checkpoints.best_step(),
          final=member.last_eval,
          seconds=seconds,
          params=param_counts(own.params)["total"],
          nonfinite=int(own.nonfinite),
        )
      )
      if not bool(tree_finite(own.params)):
        raise TrainingFailed(
          f"training failed: the parameters are not finite after step {int(own.step)} "
          f"({member.run.workdir}); lower optim.learning_rate or set optim.clip_norm"
        )
  return results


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


def _loop(together: _Together, state: TrainState, progress, stop_after) -> TrainState:
  """Steps from the state's step to ``num_steps`` (or ``stop_after``): log, evaluate, checkpoint
  every run of ``together`` (its ``last_eval``: the last evaluation's record, or None)."""
  members, run = together.members, together.run
  tr = run.config.train
  start = int(np.ravel(jax.device_get(state.step))[0])
  for member, skipped in zip(members, np.ravel(jax.device_get(state.nonfinite))):
    member.log = RunLog(member.run.workdir, start)
    member.health = _Health(tr, start, int(skipped))
  label = run.config.model.kind + (f" x{len(members)} seeds" if together.stacked else "")
  bar = Progress(tr.num_steps, label=label, lines=progress == "lines") if progress else None
  epoch = _epoch_steps(run)
  end = tr.num_steps if stop_after is None else min(tr.num_steps, stop_after)
  tick, tick_step = time.perf_counter(), start
  try:
    with _signals_stop() as stop:
      for step in range(start + 1, end + 1):
        state, m = together.train_step(state, together.batch(), together.dropout, run.body_model)
        if step % tr.log_every == 0 or step == end:
          now = time.perf_counter()
          rate = (step - tick_step) / max(now - tick, 1e-9)
          tick, tick_step = now, step
          skipped = np.ravel(jax.device_get(state.nonfinite))
          losses = []
          for member, own, k in zip(members, together.split(jax.device_get(m)), skipped):
            rec = {key: v for key, v in own.items() if key != "finite"}
            member.log.write("train", step, {**rec, "nonfinite": int(k), "steps_per_s": rate})
            losses.append(f"{float(own['loss']):.4f}")
          if bar:
            bar.update(step, f"loss {' '.join(losses)}")
          for member, k in zip(members, skipped):
            member.health.check(step, int(k), member.run.workdir)
        evaluated = step % tr.eval_every == 0 or step == tr.num_steps
        plateau = epoch and step % epoch == 0
        saved = step % tr.checkpoint_every == 0 or step == end or stop
        if evaluated or plateau or saved:
          owns = together.split(state)
          for i, member in enumerate(members):
            owns[i] = _checkpoint_step(member, owns[i], step, evaluated, plateau, saved)
          state = together.join(owns)
        if stop and step < end:
          workdirs = [m.run.workdir for m in members]
          where = os.path.commonpath(workdirs) if together.stacked else workdirs[0]
          raise TrainingInterrupted(stop[0], step, where, len(members))
  finally:
    if bar:
      bar.close()
    for member in members:
      if member.log is not None:
        member.log.close()
  return state


def _checkpoint_step(member: _Member, state, step, evaluated, plateau, saved) -> TrainState:
  """One run's work at a step that evaluates, feeds the epoch's plateau rule or checkpoints."""
  run = member.run
  if evaluated:
    member.last_eval, state = _evaluate(run, state, member.log, step)
  if plateau:
    state = _epoch_plateau(run, state, member.last_eval["val/loss"] if evaluated else None)
  if evaluated:
    member.checkpoints.save(step, state, member.iterator, metrics=_eval_values(member.last_eval))
  elif saved:
    # Between evaluations (on schedule, at stop_after, or interrupted): keep the work,
    # evaluate nothing (an extra evaluation would move the plateau rule off the
    # uninterrupted schedule).
    member.checkpoints.save(step, state, member.iterator)
  return state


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
