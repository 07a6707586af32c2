"""``frappe-jax quickstart``, the README's main job: synthetic data -> the pressure-only model and
FRAPPE (``small``) trained side by side -> the paper's tables next to the baselines B1-B3.

The experiment (sizes, subjects, mat, training) is ``configs/quickstart.py``. The two models train
in two processes at once (one step of these small models keeps about one core busy), each
evaluating its own model and untrained twin (B2); this process evaluates B1 and B3 (they depend on
the data only) and writes the report.
"""

import contextlib
import dataclasses
import json
import multiprocessing
import os
import pickle
import queue as queue_lib
import shutil
import tempfile
import time

from frappe_jax import _files, body, mat, metrics, train
from frappe_jax._pickle import read_json_object
from frappe_jax.configs import quickstart as experiment
from frappe_jax.data import prepare, synthetic
from frappe_jax.data.pipeline import PreparedDataset
from frappe_jax.train import compiles

MARKER = "frappe_quickstart.json"
TARGET = 0.25  # both models at least 25 % below B1 and B2 on MPJPE and GTraj
MODELS = {"pressure_only": "pressure", "frappe": "frappe"}  # run directory -> config kind
LABELS = {"pressure_only": "pressure-only (small)", "frappe": "FRAPPE (small)"}


def quickstart(size: str = "default", workdir=None, out=print) -> dict:
  """Generate the data, train both models, evaluate them against the baselines, report.

  Prints the paper-style tables (labelled SYNTHETIC), the time of each phase, whether both models
  are at least 25 % below B1 and B2 on MPJPE and GTraj, and whether FRAPPE beats the pressure-only
  model on MPJPE; writes ``quickstart_report.md`` / ``.json`` into ``workdir``.

  Args:
    size: ``"default"`` (the README's numbers, about 6 minutes on 2 cores), ``"notebook"``
      (shorter) or ``"smoke"`` (tiny models, seconds: a check that everything runs).
    workdir: where data, runs and the report go (None: a new temporary directory, printed).
    out: where the report lines go (the training processes print to this process's stdout).

  Returns:
    ``{"workdir", "size", "synthetic", "reports": {label: dict}, "markdown", "logs": {run: path},
    "phases": {name: s}, "targets_met", "frappe_beats_pressure", "mpjpe": {run: mm}}``.
  """
  if size not in experiment.SIZES:
    raise ValueError(f"size must be one of {sorted(experiment.SIZES)}, got {size!r}")
  t_start = time.perf_counter()
  workdir = _workdir(workdir)
  spec = experiment.SIZES[size]
  rows, cols, cell = experiment.GEOMETRY
  geometry = mat.centered_geometry(rows, cols, cell, name=f"quickstart_{rows}x{cols}")
  motions = spec["motions"]
  phases = {}
  out(f"frappe-jax quickstart ({size}): SYNTHETIC data, workdir {workdir}")
  out(
    f"  mat {rows} x {cols} cells of {cell * 100:g} cm ({cols * cell:g} m x {rows * cell:g} m; "
    f"the paper's mat is 160 x 120 cells of 1.25 cm), {experiment.SUBJECTS} subjects "
    f"(5 train / 1 val), {len(motions or synthetic.MOTIONS)} motion types x "
    f"{spec['seconds']:g} s each"
  )
  _files.atomic_write_bytes(os.path.join(workdir, MARKER), json.dumps({"size": size}).encode())
  body_model = body.builtin_body_model()
  raw, prepared = os.path.join(workdir, "raw"), os.path.join(workdir, "prepared")
  with _phase(phases, "generate data", out):
    synthetic.generate_dataset(
      raw,
      num_subjects=experiment.SUBJECTS,
      seconds=spec["seconds"],
      motions=motions,
      geometry=geometry,
      body_model=body_model,
      frames=False,
      features=True,
    )
  with _phase(phases, "prepare", out):
    prepare(raw, prepared, body_model=body_model)
  for name, kind in MODELS.items():
    config = train.load_config(f"quickstart:{kind},{size}")
    out(
      f"training {name}: {config.model.size} size, {config.train.num_steps} steps of "
      f"{config.data.batch_size} x {config.data.window} frames "
      f"(lr {config.optim.learning_rate:g}, {config.optim.schedule})"
    )
  with _phase(phases, "train and evaluate both models", out):
    results = in_processes(
      {name: (kind, size, os.path.join(workdir, name), prepared) for name, kind in MODELS.items()}
    )
  reports = {}
  for name, (summary, model_reports) in results.items():
    out(f"  {name}: {summary.steps} steps, {summary.params:,} parameters, {summary.seconds:.1f} s")
    label = LABELS[name]
    reports[label] = model_reports[label]
    b2 = f"B2 untrained {label.split(' ')[0]}"
    reports[b2] = dataclasses.replace(model_reports[train.BASELINE_LABELS["B2"]], label=b2)
  with _phase(phases, "evaluate baselines", out):
    baselines, _ = train.baseline_reports(PreparedDataset(prepared), body_model)
  reports.update(baselines)
  order = [
    LABELS["pressure_only"],
    LABELS["frappe"],
    train.BASELINE_LABELS["B1"],
    "B2 untrained pressure-only",
    "B2 untrained FRAPPE",
    train.BASELINE_LABELS["B3"],
  ]
  ordered = [reports[k] for k in order]
  markdown = metrics.markdown_tables(ordered)
  out("")
  out(markdown)
  met, mpjpe = _check_targets(reports, out)
  phases["total"] = time.perf_counter() - t_start
  out("phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in phases.items()))
  result = {
    "workdir": workdir,
    "size": size,
    "synthetic": True,
    "reports": {k: r.as_dict() for k, r in zip(order, ordered)},
    "markdown": markdown,
    "logs": {name: os.path.join(workdir, name, "log.jsonl") for name in MODELS},
    "phases": phases,
    "targets_met": met,
    "frappe_beats_pressure": mpjpe["frappe"] < mpjpe["pressure_only"],
    "mpjpe": mpjpe,
  }
  _files.atomic_write_bytes(os.path.join(workdir, REPORT), json.dumps(result, indent=2).encode())
  _files.atomic_write_bytes(os.path.join(workdir, "quickstart_report.md"), markdown.encode())
  return result


REPORT = "quickstart_report.json"


def load_report(workdir) -> dict:
  """What ``quickstart`` returned for the finished quickstart in ``workdir`` (its
  ``quickstart_report.json``), to look at a run again without training it again.

  Raises:
    FileNotFoundError: ``workdir`` holds no finished quickstart.
  """
  path = os.path.join(workdir, REPORT)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{workdir} holds no finished quickstart (no {REPORT})")
  return read_json_object(path)


def _workdir(workdir) -> str:
  """A new temporary directory, or ``workdir`` emptied of an earlier quickstart's outputs."""
  if workdir is None:
    return tempfile.mkdtemp(prefix="frappe_quickstart_")
  workdir = os.path.abspath(workdir)
  if os.path.isdir(workdir) and os.listdir(workdir):
    if not os.path.isfile(os.path.join(workdir, MARKER)):
      raise ValueError(
        f"quickstart workdir {workdir!r} is not empty and holds no earlier "
        f"quickstart; choose an empty or new directory"
      )
    for name in ("raw", "prepared", *MODELS, MARKER):
      path = os.path.join(workdir, name)
      if os.path.isdir(path):
        shutil.rmtree(path)
      elif os.path.exists(path):
        os.remove(path)
  os.makedirs(workdir, exist_ok=True)
  return workdir


@contextlib.contextmanager
def _phase(phases, name, out):
  t = time.perf_counter()
  yield
  phases[name] = time.perf_counter() - t
  out(f"[{name}: {phases[name]:.1f} s]")


def _train_and_evaluate(kind, size, workdir, data):
  """One model: train it, then evaluate its final state and its untrained twin (B2)."""
  config = train.load_config(f"quickstart:{kind},{size}")
  summary = train.train(config, workdir, data=data, progress="lines")
  run = train.build_run(train.stored_config(workdir), workdir)
  variables, _ = train.restore_variables(run, "latest")
  label = LABELS["frappe" if kind == "frappe" else "pressure_only"]
  reports, _ = train.compare(run, {label: variables}, baselines=("B2",))
  return summary, reports


def _child(name, fn, args, results):
  try:
    with compiles.reported(print, name):
      value = fn(*args)
    results.put((name, "ok", value))
  except BaseException as e:  # reported to the parent, which raises it
    try:
      pickle.dumps(e)
    except Exception:
      e = RuntimeError(f"{type(e).__name__}: {e}")
    results.put((name, "error", e))


def in_processes(jobs: dict, fn=_train_and_evaluate, parallel: int | None = None) -> dict:
  """``{name: fn(*args)}`` for ``{name: args}``, each in its own process, at most ``parallel``
  at once (None: all); ``fn`` a module-level function.

  Separate processes keep the runs' JAX and orbax state apart. The first failure is raised at
  once (the other runs are stopped), also when a process dies without a word.
  """
  ctx = multiprocessing.get_context("spawn")
  results = ctx.Queue()
  waiting = list(jobs)
  procs, done = {}, {}
  try:
    while len(done) < len(jobs):
      while waiting and len(procs) - len(done) < (parallel or len(jobs)):
        name = waiting.pop(0)
        procs[name] = ctx.Process(target=_child, args=(name, fn, jobs[name], results))
        procs[name].start()
      try:
        name, status, value = results.get(timeout=1.0)
      except queue_lib.Empty:
        dead = [n for n, p in procs.items() if n not in done and p.exitcode not in (None, 0)]
        if dead:
          raise RuntimeError(
            f"run {dead[0]} stopped with exit code {procs[dead[0]].exitcode}"
          ) from None
        continue
      if status == "error":
        raise value
      done[name] = value
  finally:
    for p in procs.values():
      if p.is_alive() and len(done) < len(jobs):
        p.terminate()
      p.join()
  return done


def _check_targets(reports, out) -> tuple[bool, dict]:
  """Print whether both models beat B1 and B2 by ``TARGET`` and FRAPPE beats pressure-only."""

  def value(label, column):
    return reports[label].tables["pressure_only"][column].mean

  met, lines = True, []
  for label in LABELS.values():
    b2 = f"B2 untrained {label.split(' ')[0]}"
    for column in ("MPJPE", "GTraj"):
      ours = value(label, column)
      worst = min(value(train.BASELINE_LABELS["B1"], column), value(b2, column))
      ok = ours <= (1 - TARGET) * worst
      met &= ok
      lines.append(
        f"  {label} {column.upper()}: {ours:.1f} mm, {100 * (1 - ours / worst):.0f} "
        f"% below the better of B1 and B2 ({worst:.1f} mm): "
        f"{'ok' if ok else 'MISSED'} (target {TARGET * 100:.0f} %)"
      )
  out("targets (SYNTHETIC):")
  for line in lines:
    out(line)
  mpjpe = {name: value(label, "MPJPE") for name, label in LABELS.items()}
  beats = mpjpe["frappe"] < mpjpe["pressure_only"]
  out(
    f"FRAPPE {'beats' if beats else 'does NOT beat'} the pressure-only model on MPJPE: "
    f"{mpjpe['frappe']:.1f} vs {mpjpe['pressure_only']:.1f} mm"
    + ("" if beats else " -- the image branch did not help: a defect to report")
  )
  return bool(met), mpjpe
