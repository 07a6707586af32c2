"""Runs: a config assembled into data, model and compiled steps; ``train`` with checkpoints and
exact resume; ``evaluate_workdir`` (``frappe-jax eval``); ``quickstart``, the README's main job."""

import concurrent.futures
import contextlib
import dataclasses
import json
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

from frappe_jax import _files, body, losses, mat, metrics
from frappe_jax.data import body_model_sha256, pipeline, prepare
from frappe_jax.models import build_model, param_counts

from .config import load_config, resolve_config, save_config, stored_config
from .evaluation import (
  SequencePredictions,
  baseline_predictions,
  flat_metrics,
  make_eval_step,
  predict_split,
  report_of,
  sequence_rows,
  targets,
)
from .logs import Progress, RunLog
from .step import (
  Optimizer,
  TrainState,
  create_state,
  data_mesh,
  init_variables,
  make_optimizer,
  make_train_step,
  plateau_update,
  replicated,
  shard_batch,
  step_keys,
)


def _initialize_distributed(dist) -> None:
  """``jax.distributed.initialize`` for a multi-host run (``config.distributed``), once."""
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


def open_dataset(path, workdir, body_model, geometry=None, out=print) -> pipeline.PreparedDataset:
  """A prepared dataset at ``path``, or a raw MotionPRO-layout root prepared into
  ``<workdir>/prepared`` on first use."""
  if not path:
    raise ValueError(
      "config.data.path is empty: give --data DIR (a prepared dataset or a raw "
      "MotionPRO-layout root)"
    )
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


# Orbax's checkpoint operations share process-wide state (the signals of its futures): two
# managers saving at once in one process (the quickstart's two runs) collided on a temporary
# directory (FileExistsError on "<step>.orbax-checkpoint-tmp"). Every creation, save (to its
# end) and restore runs alone under this lock; the checkpoints here are small.
ORBAX_LOCK = threading.Lock()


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

  @contextlib.contextmanager
  def manager(self):
    """The run's orbax ``CheckpointManager`` (latest + best), closed on leaving the block."""
    train = self.config.train
    metric = train.best_metric

    def best(m):
      value = m.get(metric)
      return math.inf if value is None or not math.isfinite(value) else value

    options = ocp.CheckpointManagerOptions(
      enable_async_checkpointing=True,
      cleanup_tmp_directories=True,
      best_fn=best,
      best_mode="min",
      preservation_policy=checkpoint_managers.AnyPreservationPolicy(
        [
          checkpoint_managers.LatestN(n=1),
          checkpoint_managers.BestN(get_metric_fn=best, reverse=True, n=int(train.keep_best)),
        ]
      ),
    )
    with ORBAX_LOCK:
      manager = ocp.CheckpointManager(
        os.path.join(self.workdir, "checkpoints"), options=options, item_names=("state", "data")
      )
    try:
      yield manager
    finally:
      with ORBAX_LOCK:
        manager.close()

  def iterator(self):
    data = self.config.data
    return pipeline.make_train_iterator(
      self.dataset,
      batch_size=int(data.batch_size) // jax.process_count(),
      window=int(data.window),
      stride=int(data.stride),
      seed=int(data.seed),
      worker_count=int(data.worker_count),
      read_threads=int(data.read_threads),
      shard_index=jax.process_index(),
      shard_count=jax.process_count(),
    )

  def fresh_state(self) -> TrainState:
    # A copy: the step donates the state, and ``initial`` stays the untrained baseline (B2).
    return create_state(jax.tree.map(jnp.copy, self.initial), self.optimizer, self.mesh)

  def restore(self, manager, step, iterator=None) -> TrainState:
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, self.fresh_state())
    items = {"state": ocp.args.StandardRestore(abstract)}
    if iterator is not None:
      items["data"] = grain.checkpoint.CheckpointRestore(iterator)
    with ORBAX_LOCK:
      return manager.restore(step, args=ocp.args.Composite(**items))["state"]

  def predict(self, variables, split="val") -> SequencePredictions:
    data = self.config.data
    return predict_split(
      self.eval_step,
      variables,
      self.dataset,
      self.body_model,
      split=split,
      window=int(data.window),
      stride=int(data.eval_stride),
      batch_size=int(data.eval_batch_size),
      mesh=self.mesh,
      keys=self.keys,
    )


def build_run(config, workdir, *, data=None, out=print) -> Run:
  """Everything a run needs, nothing trained yet (compiles lazily, on first use)."""
  _initialize_distributed(config.distributed)
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  body_model = load_body(config.body_model)
  dataset = open_dataset(data or config.data.path, workdir, body_model, config.data.geometry, out)
  if dataset.body_model.get("sha256") != body_model_sha256(body_model):
    out(
      f"WARNING: {dataset.path} was prepared with body model "
      f"{dataset.body_model.get('name')!r}, training uses {body_model.name!r}"
    )
  if not dataset.split("val"):
    raise ValueError(f"{dataset.path} has no validation sequences (evaluation needs them)")
  _check_eval_config(config)
  model = model_for(config, dataset)
  mesh = data_mesh()
  if int(config.data.batch_size) % mesh.size:
    raise ValueError(
      f"data.batch_size ({config.data.batch_size}) must divide by the number of "
      f"devices ({mesh.size})"
    )
  # Placed once: a step's replicated arguments are then never broadcast again.
  body_model = jax.device_put(body_model, replicated(mesh))
  source = pipeline.WindowSource(
    dataset, split="train", window=int(config.data.window), stride=int(config.data.stride)
  )
  example = source.read(np.array([0]))
  initial = jax.device_put(init_variables(model, example, int(config.train.seed)), replicated(mesh))
  optimizer = make_optimizer(config.optim, int(config.train.num_steps), initial["params"])
  loss_config = config.loss.to_dict()
  return Run(
    config=config,
    workdir=workdir,
    dataset=dataset,
    body_model=body_model,
    model=model,
    mesh=mesh,
    optimizer=optimizer,
    train_step=make_train_step(model, optimizer, loss_config, mesh),
    eval_step=make_eval_step(model, loss_config, mesh),
    initial=initial,
  )


def _variables(state):
  return {"params": state.params, "batch_stats": state.batch_stats}


def train(
  config, workdir, *, data=None, resume: bool = False, out=print, progress=True, stop_after=None
) -> dict:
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
  config = resolve_config(config, data)
  run = build_run(config, workdir, out=out)
  with run.manager() as manager:
    latest = manager.latest_step()
    if latest is not None:
      if not resume:
        raise ValueError(
          f"{workdir} already holds checkpoints (latest step {latest}); pass "
          f"--resume to continue, or use another --workdir"
        )
      _check_resumable(stored_config(workdir), config, workdir, out)
    # Only now: a refused run must not overwrite the stored config of the run it was refused.
    save_config(config, workdir)
    iterator = run.iterator()
    state = run.fresh_state() if latest is None else run.restore(manager, latest, iterator)
    if latest is not None:
      out(f"resumed {workdir} at step {int(state.step)}")
    state, last_eval = _loop(run, manager, iterator, state, progress, stop_after)
    summary = {
      "workdir": workdir,
      "steps": int(state.step),
      "final": last_eval,
      "best_step": manager.best_step(),
      "seconds": time.perf_counter() - t0,
      "params": param_counts(state.params)["total"],
      "state": state,
      "run": run,
    }
  return summary


def _loop(run, manager, iterator, state, progress, stop_after):
  """Steps from ``state.step`` to ``num_steps`` (or ``stop_after``): log, evaluate, checkpoint."""
  config, tr = run.config, run.config.train
  num_steps, eval_every, log_every = int(tr.num_steps), int(tr.eval_every), int(tr.log_every)
  start = int(state.step)
  log = RunLog(run.workdir, start)
  dropout = jax.random.fold_in(jax.random.key(int(tr.seed)), 1)
  bar = (
    Progress(num_steps, label=config.model.kind, lines=progress == "lines") if progress else None
  )
  last_eval = None
  end = num_steps if stop_after is None else min(num_steps, int(stop_after))
  tick, tick_step = time.perf_counter(), start

  def save(step, value):
    with ORBAX_LOCK:
      manager.save(
        step,
        args=ocp.args.Composite(
          state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(iterator)
        ),
        metrics={tr.best_metric: math.inf if value is None else value},
      )
      manager.wait_until_finished()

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
      if step % eval_every == 0 or step == num_steps:
        last_eval, state = _evaluate_during_training(run, state, log, step)
        save(step, last_eval.get(tr.best_metric))
    if end < num_steps and end > start and end % eval_every:
      # Stopped between evaluations, as an interruption would: keep the work, evaluate nothing
      # (an extra evaluation would move the plateau rule off the uninterrupted schedule).
      save(end, None)
  finally:
    if bar:
      bar.close()
    manager.wait_until_finished()
    log.close()
  return state, last_eval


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


def _evaluate_during_training(run, state, log, step):
  preds = run.predict(_variables(state))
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


# --------------------------------------------------------------------------- evaluation of a run


def restore_variables(run: Run, checkpoint="best") -> tuple[dict, int]:
  """The variables of checkpoint ``"best"``, ``"latest"`` or a step number in ``run.workdir``."""
  with run.manager() as manager:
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
  return _variables(state), step


def compare(
  run: Run,
  models: Mapping[str, dict],
  *,
  split="val",
  baselines=("B1", "B2", "B3"),
  tables=tuple(metrics.TABLES),
) -> tuple[dict, dict]:
  """Evaluate named variable sets of ``run``'s model (and the baselines) on ``split``.

  Args:
    run: from ``build_run``.
    models: ``{row label: variables}``.
    baselines: which of B1, B2 (``run.initial``: the untrained model, same seed) and B3 to add.

  Returns:
    ``({label: EvalReport}, {label: SequencePredictions})``, in row order (models first).
  """
  unknown = set(baselines) - {"B1", "B2", "B3"}
  if unknown:
    raise ValueError(f"baselines must be among B1, B2, B3, got {sorted(unknown)}")
  seq_ids = run.dataset.split(split)
  truth = targets(run.dataset, seq_ids)
  preds = {label: run.predict(v, split) for label, v in models.items()}
  if "B1" in baselines:
    preds["B1 mean pose"] = baseline_predictions(run.dataset, run.body_model, seq_ids, "B1")
  if "B2" in baselines:
    preds["B2 untrained"] = run.predict(run.initial, split)
  if "B3" in baselines:
    preds["B3 mean pose at CoP"] = baseline_predictions(run.dataset, run.body_model, seq_ids, "B3")
  reports = {
    label: report_of(p, run.dataset, run.body_model, label=label, tables=tables, truth=truth)
    for label, p in preds.items()
  }
  return reports, preds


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
  reports, preds = compare(run, {label: variables})
  markdown = metrics.markdown_tables(list(reports.values()))
  out(markdown)
  eval_dir = os.path.join(workdir, "eval")
  os.makedirs(eval_dir, exist_ok=True)
  result = {
    "step": step,
    "checkpoint": checkpoint,
    "reports": {k: r.as_dict() for k, r in reports.items()},
  }
  if jax.process_index() == 0:
    _files.atomic_write_bytes(
      os.path.join(eval_dir, "report.json"), json.dumps(result, indent=2).encode()
    )
    _files.atomic_write_bytes(os.path.join(eval_dir, "report.md"), markdown.encode())
  result["markdown"] = markdown
  result["figures"] = (
    _figures(run, preds[label], eval_dir, os.path.join(workdir, "log.jsonl"))
    if figures and jax.process_index() == 0
    else []
  )
  for path in result["figures"]:
    out(f"wrote {path}")
  return result


def _figures(run, preds: SequencePredictions, eval_dir, log_path) -> list[str]:
  from frappe_jax import viz

  i, seq = 0, preds.seq_ids[0]
  rows = sequence_rows(run.dataset, seq)
  betas = jnp.asarray(run.dataset.array("betas")[seq])
  pred_joints = body.joints_only(
    run.body_model, betas, jnp.asarray(preds.rotmat[i]), jnp.asarray(preds.transl[i])
  )
  return viz.save_eval_figures(
    eval_dir,
    pressure=np.asarray(run.dataset.array("pressure")[rows]),
    geometry=run.dataset.geometry,
    pred_joints=np.asarray(pred_joints),
    gt_joints=np.asarray(run.dataset.array("joints")[rows]),
    contact=np.asarray(run.dataset.array("contact")[rows]),
    parents=run.body_model.parents,
    log=log_path if os.path.isfile(log_path) else None,
    name=run.dataset.sequences[seq].name.replace("/", "_"),
  )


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
      raise ValueError(
        f"quickstart workdir {workdir!r} is not empty and holds no earlier "
        f"quickstart; choose an empty or new directory"
      )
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
  out(
    f"  mat {rows} x {cols} cells of {cell * 100:g} cm ({cols * cell:g} m x {rows * cell:g} m; "
    f"the paper's mat is 160 x 120 cells of 1.25 cm), 6 subjects (5 train / 1 val), "
    f"{len(motions or synthetic.MOTIONS)} motion types x {seconds:g} s each"
  )
  _files.atomic_write_bytes(
    os.path.join(workdir, QUICKSTART_MARKER), json.dumps({"size": size}).encode()
  )
  body_model = body.builtin_body_model()
  with _phase(phases, "generate data", out):
    synthetic.generate_dataset(
      os.path.join(workdir, "raw"),
      num_subjects=6,
      seconds=seconds,
      motions=motions,
      geometry=geometry,
      body_model=body_model,
      frames=False,
      features=True,
    )
  with _phase(phases, "prepare", out):
    prepare(os.path.join(workdir, "raw"), os.path.join(workdir, "prepared"), body_model=body_model)
  # One step of these small models keeps about one core busy: the two runs train side by side.
  names = {"pressure_only": "pressure", "frappe": "frappe"}
  configs = {name: load_config(f"quickstart:{kind},{size}") for name, kind in names.items()}
  for name, config in configs.items():
    out(
      f"training {name}: {config.model.size} size, {config.train.num_steps} steps of "
      f"{config.data.batch_size} x {config.data.window} frames "
      f"(lr {config.optim.learning_rate:g}, {config.optim.schedule})"
    )

  def run_one(name):
    return train(
      configs[name],
      os.path.join(workdir, name),
      out=out,
      progress="lines",
      data=os.path.join(workdir, "prepared"),
    )

  with _phase(phases, "train both models", out):
    pool = concurrent.futures.ThreadPoolExecutor(len(names))
    futures = {name: pool.submit(run_one, name) for name in names}
    # The first failure is reported at once, not after the other run has finished.
    done, _ = concurrent.futures.wait(
      futures.values(), return_when=concurrent.futures.FIRST_EXCEPTION
    )
    failed = [f for f in done if f.exception() is not None]
    pool.shutdown(wait=not failed)
    if failed:
      raise failed[0].exception()
    summaries = {name: f.result() for name, f in futures.items()}
  for name, summary in summaries.items():
    out(
      f"  {name}: {summary['steps']} steps, {summary['params']:,} parameters, "
      f"{summary['seconds']:.1f} s"
    )
  runs = {name: s["run"] for name, s in summaries.items()}
  variables = {name: _variables(s["state"]) for name, s in summaries.items()}
  logs = {name: os.path.join(workdir, name, "log.jsonl") for name in names}
  with _phase(phases, "evaluate", out):
    labels = {"pressure_only": "pressure-only (small)", "frappe": "FRAPPE (small)"}
    reports = {}
    for name, run in runs.items():
      # B1 and B3 depend on the data only: the first run's are everyone's; B2 is per model.
      rep, _ = compare(
        run, {labels[name]: variables[name]}, baselines=("B2",) if reports else ("B1", "B2", "B3")
      )
      for label, r in rep.items():
        if label.startswith("B2"):
          label = f"B2 untrained {labels[name].split(' ')[0]}"
          r = dataclasses.replace(r, label=label)
        reports[label] = r
  order = [
    labels["pressure_only"],
    labels["frappe"],
    "B1 mean pose",
    "B2 untrained pressure-only",
    "B2 untrained FRAPPE",
    "B3 mean pose at CoP",
  ]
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
      checks.append(
        f"  {labels[name]} {key.upper()}: {ours:.1f} mm, {below:.0f} "
        f"% below the better of B1 and B2 ({worst:.1f} mm): "
        f"{'ok' if ok else 'MISSED'} (target 25 %)"
      )
  out("targets (SYNTHETIC):")
  for line in checks:
    out(line)
  p_mpjpe, f_mpjpe = (
    _mm(reports[labels["pressure_only"]], "mpjpe"),
    _mm(reports[labels["frappe"]], "mpjpe"),
  )
  beats = f_mpjpe < p_mpjpe
  out(
    f"FRAPPE {'beats' if beats else 'does NOT beat'} the pressure-only model on MPJPE: "
    f"{f_mpjpe:.1f} vs {p_mpjpe:.1f} mm"
    + ("" if beats else " -- the image branch did not help: a defect to report")
  )
  phases["total"] = time.perf_counter() - t_start
  out("phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in phases.items()))
  result = {
    "workdir": workdir,
    "size": size,
    "synthetic": True,
    "reports": {k: r.as_dict() for k, r in zip(order, ordered)},
    "markdown": markdown,
    "logs": logs,
    "phases": phases,
    "targets_met": bool(met),
    "frappe_beats_pressure": bool(beats),
    "mpjpe": {"pressure_only": p_mpjpe, "frappe": f_mpjpe},
  }
  _files.atomic_write_bytes(
    os.path.join(workdir, "quickstart_report.json"), json.dumps(result, indent=2).encode()
  )
  _files.atomic_write_bytes(os.path.join(workdir, "quickstart_report.md"), markdown.encode())
  return result
