"""A run's checkpoints: orbax, in ``<workdir>/checkpoints/<step>/``, the latest and the best kept.

Each checkpoint holds the ``TrainState`` and the Grain iterator's position, so a resumed run draws
the same next batches. Saves are synchronous: a save returns once its step is complete on disk (an
orbax save killed half-way leaves a temporary folder that is ignored and cleaned up).

After each save a manifest of the step's files (sizes and SHA-256), ``<step>/frappe_manifest.json``,
is written atomically, last. A checkpoint is restored only when its files match it; a damaged one
(a truncated or altered file, an emptied folder, a save that never wrote its manifest) is skipped
with a warning for the next one in order, and ``train`` moves the ones it skipped to
``<workdir>/checkpoints.damaged/`` (the resumed run redoes their steps). A directory none of
whose checkpoints has a manifest (written before manifests existed) is read unchecked.
"""

import contextlib
import errno
import gc
import hashlib
import json
import logging
import math
import numbers
import os
import re
import shutil
import time

import grain
import jax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from orbax.checkpoint import checkpoint_managers

from frappe_jax import _files
from frappe_jax._pickle import read_json_object
from frappe_jax.models import CONSTANTS

from .step import TrainState

MANIFEST = "frappe_manifest.json"
_UNFINISHED = re.compile(r"\d+\.orbax-checkpoint-tmp.*")


class CheckpointWriteError(OSError):
  """A checkpoint could not be written (a full disk, a file-size limit): the earlier ones stand."""


class DamagedCheckpoint(ValueError):
  """No checkpoint asked for could be verified and read (the message names each and why)."""


class Checkpoints:
  """The checkpoints of one work directory (a context manager; closed on leaving it).

  Args:
    workdir: the run's directory.
    best_metric: the eval-log key that ranks checkpoints (lower is better; None or non-finite
      values rank last).
    keep_best: how many best checkpoints are kept besides the latest.
  """

  def __init__(self, workdir, best_metric: str, keep_best: int = 1, *, out=print):
    self.workdir = os.path.abspath(workdir)
    self.directory = os.path.join(self.workdir, "checkpoints")
    self.best_metric = best_metric
    self.out = out
    if jax.process_index() == 0:
      _remove_unfinished(self.directory)
    options = ocp.CheckpointManagerOptions(
      enable_async_checkpointing=False,
      # Orbax's own clean-up runs in a thread that ``close`` does not join: a process that opens
      # and exits at once (a refused run) tore it down mid-work. ``_remove_unfinished`` does it
      # in place, under the work directory's lock.
      cleanup_tmp_directories=False,
      best_fn=self._rank,
      best_mode="min",
      preservation_policy=checkpoint_managers.AnyPreservationPolicy(
        [
          checkpoint_managers.LatestN(n=1),
          checkpoint_managers.BestN(get_metric_fn=self._rank, reverse=True, n=keep_best),
          _KeepUnranked(self._unranked),
        ]
      ),
    )

    def manager():
      return ocp.CheckpointManager(self.directory, options=options, item_names=("state", "data"))

    try:
      self._manager = manager()
    except Exception:
      # Orbax reads every step's metrics on opening: a damaged one makes the whole directory
      # unreadable. Set the steps that fail their manifest aside and open the rest.
      damaged = {step: why for step in _step_folders(self.directory) if (why := self.verify(step))}
      if not damaged:
        raise
      self.set_aside(damaged)
      self._manager = manager()

  def _unranked(self, metrics) -> bool:
    """Whether a checkpoint was evaluated but not on ``best_metric`` (saved while another metric
    ranked the run, or before every metric was recorded): nothing says it is worse, so it stays."""
    metrics = metrics or {}
    return self.best_metric not in metrics and any(_finite(v) for v in metrics.values())

  def _rank(self, metrics) -> float:
    # Unevaluated (only an infinite best_metric recorded), non-finite and unranked checkpoints
    # sort last: none of them is "best".
    value = (metrics or {}).get(self.best_metric)
    return value if _finite(value) else math.inf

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

  def save(self, step: int, state: TrainState, iterator=None, metrics=None) -> None:
    """Save ``state`` (and ``iterator``'s position, when given) as ``step``, then its manifest.

    ``metrics``: the step's eval record (None: not evaluated). Every finite number in it is kept
    with the checkpoint, so the checkpoint can be ranked by any of them; it ranks by
    ``best_metric``, a missing or non-finite one last."""
    record = {k: float(v) for k, v in (metrics or {}).items() if _finite(v)}
    record.setdefault(self.best_metric, math.inf)
    items = {"state": ocp.args.StandardSave(state)}
    if iterator is not None:
      items["data"] = grain.checkpoint.CheckpointSave(iterator)
    failure = self._no_room(step, state)
    if failure is not None:  # refused up front: orbax's failing writer threads flood stderr
      raise failure
    with _quiet_asyncio():
      try:
        saved = self._manager.save(step, args=ocp.args.Composite(**items), metrics=record)
        self._manager.wait_until_finished()
        if saved and jax.process_index() == 0:
          self._write_manifest(step)
      except (OSError, ValueError) as e:  # tensorstore reports a failed write as a ValueError
        failure = self._write_failure(step, e)
      if failure is not None:
        # orbax's abandoned write futures log "exception was never retrieved" with a traceback
        # each when collected: collected here, quietly, so the one-line error is all a user sees.
        gc.collect()
    if failure is not None:
      raise failure
    if not saved:
      raise ValueError(
        f"checkpoint {step} was not written to {self.directory}: it holds steps {self.steps()}"
      )

  def _write_manifest(self, step: int) -> None:
    folder = self._folder(step)
    files = {
      rel: {"size": os.path.getsize(path), "sha256": _sha256(path)}
      for rel, path in _files_below(folder)
    }
    data = json.dumps({"step": step, "files": files}, indent=1).encode()
    _files.atomic_write_bytes(os.path.join(folder, MANIFEST), data)

  def _no_room(self, step: int, state) -> CheckpointWriteError | None:
    """The error a save of ``state`` would end in for want of room, known before writing: less
    free disk than the latest checkpoint took (else than the state's bytes), or a file-size limit
    (``ulimit -f``) below the largest file of the latest checkpoint."""
    latest = self.latest_step()
    sizes = (
      [] if latest is None else [os.path.getsize(p) for _, p in _files_below(self._folder(latest))]
    )
    need = sum(sizes) or sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(state))
    free = shutil.disk_usage(self.directory).free
    if free < need:
      return self._write_failure(
        step, OSError(errno.ENOSPC, f"{free / 1e6:.1f} MB free, it needs about {need / 1e6:.1f} MB")
      )
    limit = _file_size_limit()
    if sizes and limit is not None and limit < max(sizes):
      return self._write_failure(
        step,
        OSError(
          errno.EFBIG,
          f"{limit / 1e6:.2f} MB per file, its largest file needs {max(sizes) / 1e6:.2f} MB",
        ),
      )
    return None

  def _write_failure(self, step: int, error: Exception) -> CheckpointWriteError:
    text = str(error)
    codes = {errno.EFBIG: "a file-size limit (ulimit -f) was hit", errno.ENOSPC: "the disk is full"}
    code = getattr(error, "errno", None)
    if code not in codes:  # tensorstore's message carries the OS error's text and code
      found = re.search(r"os_error_code='?(\d+)", text)
      code = int(found.group(1)) if found else None
    reason = codes.get(code) or (text.splitlines() or [type(error).__name__])[0][:300]
    if code in codes and getattr(error, "strerror", None):
      reason += f": {error.strerror}"
    kept = [s for s in self.steps() if s != step]
    failure = CheckpointWriteError(
      f"{self.directory}: checkpoint {step} could not be written ({reason}); the checkpoints "
      f"before it ({', '.join(map(str, kept)) or 'none'}) are intact: make room, then "
      "train --resume continues from the latest"
    )
    failure.errno = code
    return failure

  def verify(self, step: int) -> str | None:
    """Why checkpoint ``step`` cannot be trusted (None: its files match its manifest)."""
    folder = self._folder(step)
    try:
      files = read_json_object(os.path.join(folder, MANIFEST))["files"]
      entries = [(rel, int(e["size"]), str(e["sha256"])) for rel, e in files.items()]
    except FileNotFoundError:
      if not self._has_manifests():
        return None  # a directory written before manifests existed: nothing to check against
      return f"it has no {MANIFEST} (its save did not complete)"
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
      return f"its {MANIFEST} cannot be read ({type(e).__name__}: {e})"
    paths = []
    for rel, size, _ in entries:
      path = os.path.normpath(os.path.join(folder, rel))
      inside = os.path.relpath(path, folder)
      if os.path.isabs(rel) or inside == MANIFEST or inside.split(os.sep)[0] == "..":
        return f"its {MANIFEST} names {rel!r}, which is not a file of the checkpoint"
      try:
        found = os.path.getsize(path)
      except OSError:
        return f"{rel} is missing"
      if found != size:
        return f"{rel} has {found} bytes, its manifest says {size}"
      paths.append(path)
    for (rel, _, digest), path in zip(entries, paths):
      try:
        if _sha256(path) != digest:
          return f"{rel} does not match its SHA-256 in the manifest"
      except OSError as e:
        return f"{rel} cannot be read ({e.strerror})"
    return None

  def _has_manifests(self) -> bool:
    return any(
      os.path.isfile(os.path.join(self._folder(step), MANIFEST))
      for step in _step_folders(self.directory)
    )

  def candidates(self, checkpoint="best") -> list[int]:
    """The steps to try for ``checkpoint``, in order: ``"latest"`` newest first, ``"best"`` by
    ``best_metric`` (ties newest first), a step number alone (see ``select``)."""
    step = self.select(checkpoint)
    steps = sorted(self.steps(), reverse=True)
    if checkpoint == "latest":
      return steps
    if checkpoint == "best":
      return sorted(steps, key=lambda s: (s != step, self._rank(self._manager.metrics(s))))
    return [step]

  def restore(self, steps, abstract_state: TrainState, iterator=None) -> tuple[TrainState, int]:
    """The state of the first of ``steps`` (an int or a list of them) that verifies and reads.

    ``abstract_state``: its shapes, dtypes and shardings; with ``iterator``, its position is
    restored in place too. Each checkpoint skipped is reported through ``out`` with the reason.

    Returns:
      ``(state, step)``.

    Raises:
      DamagedCheckpoint: none of ``steps`` verifies and reads (naming the directory and, for
        each, why).
    """
    steps = [steps] if isinstance(steps, int) else list(steps)
    reasons = []
    for step in steps:
      why = self.verify(step)
      if why is None:
        items = {"state": ocp.args.StandardRestore(abstract_state)}
        if iterator is not None:
          items["data"] = grain.checkpoint.CheckpointRestore(iterator)
        try:
          state = self._manager.restore(step, args=ocp.args.Composite(**items))["state"]
          return state, step
        except Exception as e:  # orbax and TensorStore raise plain Exceptions for unreadable data
          why = f"it cannot be read ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
      reasons.append(f"checkpoint {step}: {why}")
      if step != steps[-1]:
        self.out(f"WARNING: skipping checkpoint {step} of {self.directory}: {why}")
    raise DamagedCheckpoint(
      f"{self.directory}: no usable checkpoint among steps {steps}: " + "; ".join(reasons)
    )

  def set_aside(self, steps) -> None:
    """Move damaged ``steps`` (a mapping step -> reason, or steps) out of the checkpoints folder,
    into ``<workdir>/checkpoints.damaged/`` (kept for inspection; orbax no longer sees them)."""
    reasons = steps if isinstance(steps, dict) else dict.fromkeys(steps)
    if not reasons:
      return
    target = os.path.join(self.workdir, "checkpoints.damaged")
    if jax.process_index() == 0:
      os.makedirs(target, exist_ok=True)
      for step, why in sorted(reasons.items()):
        name = str(step)
        if os.path.exists(os.path.join(target, name)):
          name = f"{step}-{time.strftime('%Y%m%d-%H%M%S')}"
        os.replace(self._folder(step), os.path.join(target, name))
        because = f": {why}" if why else ""
        self.out(
          f"WARNING: checkpoint {step} of {self.directory}{because}; moved to "
          f"{os.path.join(target, name)}"
        )
    if jax.process_count() > 1:
      multihost_utils.sync_global_devices("frappe_jax checkpoints set aside")
    if hasattr(self, "_manager"):
      self._manager.reload()

  def set_aside_newer(self, step: int) -> None:
    """Set aside every checkpoint after ``step`` (the damaged ones a resume skipped)."""
    self.set_aside([s for s in self.steps() if s > step])

  def _folder(self, step: int) -> str:
    return os.path.join(self.directory, str(step))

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


def _file_size_limit() -> int | None:
  """This process's ``RLIMIT_FSIZE`` in bytes (None: unlimited, or not POSIX)."""
  try:
    import resource
  except ImportError:
    return None
  soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
  return None if soft == resource.RLIM_INFINITY else soft


@contextlib.contextmanager
def _quiet_asyncio():
  logger = logging.getLogger("asyncio")
  disabled, logger.disabled = logger.disabled, True
  try:
    yield
  finally:
    logger.disabled = disabled


def _finite(value) -> bool:
  return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


class _KeepUnranked(checkpoint_managers.PreservationPolicy):
  """Preserves the checkpoints that ``unranked(metrics)`` says cannot be ranked: retention never
  deletes a checkpoint because it lacks the metric that ranks the others."""

  def __init__(self, unranked):
    self.unranked = unranked

  def should_preserve(self, checkpoints, *, context):
    return [self.unranked(c.metrics) for c in checkpoints]


def _remove_unfinished(directory) -> None:
  """Delete the temporary folders of orbax saves that never finished (``<step>.orbax-checkpoint-tmp*``)."""
  try:
    names = os.listdir(directory)
  except FileNotFoundError:
    return
  for name in names:
    if _UNFINISHED.fullmatch(name):
      shutil.rmtree(os.path.join(directory, name), ignore_errors=True)


def _step_folders(directory) -> list[int]:
  """The step numbers of the folders in ``directory`` (orbax's temporary ones excluded)."""
  try:
    names = os.listdir(directory)
  except FileNotFoundError:
    return []
  return sorted(int(n) for n in names if n.isdigit() and os.path.isdir(os.path.join(directory, n)))


def _files_below(folder):
  """``(relative path, path)`` of every file below ``folder`` (the manifest excluded), sorted."""
  found = []
  for root, _, names in os.walk(folder):
    for name in names:
      path = os.path.join(root, name)
      rel = os.path.relpath(path, folder)
      if rel != MANIFEST:
        found.append((rel, path))
  return sorted(found)


def _sha256(path) -> str:
  digest = hashlib.sha256()
  with open(path, "rb") as f:
    while chunk := f.read(1 << 20):
      digest.update(chunk)
  return digest.hexdigest()


def abstract_state(run) -> TrainState:
  """The shapes, dtypes and shardings of ``run``'s state, for ``Checkpoints.restore``."""
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, run.fresh_state())


def open_checkpoints(run, out=print) -> Checkpoints:
  """The checkpoints of ``run``'s work directory, ranked by its ``train.best_metric``."""
  tr = run.config.train
  return Checkpoints(run.workdir, tr.best_metric, tr.keep_best, out=out)


def restore_variables(run, checkpoint="best", out=print) -> tuple[dict, int]:
  """The variables of checkpoint ``"best"``, ``"latest"`` or a step number of ``run``.

  A damaged ``"best"`` or ``"latest"`` falls back to the next checkpoint in its order (the next
  best, the next newest), saying so through ``out``; a damaged step number is an error.

  Returns:
    ``({"params", "batch_stats", "constants"}, step)``.
  """
  with open_checkpoints(run, out) as checkpoints:
    state, step = checkpoints.restore(checkpoints.candidates(checkpoint), abstract_state(run))
  return variables_of(state), step


def variables_of(state: TrainState) -> dict:
  """The model variables of a state (what ``model.apply`` takes)."""
  return {"params": state.params, "batch_stats": state.batch_stats, CONSTANTS: state.constants}
