"""Reliability of a run (issues 14 and 19): config values refused at the edge, the non-finite
guard and a failing run's exit, damaged checkpoints skipped, one writer per work directory,
interruption by a signal, resume checks, the CLI's clear errors.

Everything trains the ``smoke`` config on the session's tiny dataset (``conftest.tiny_dataset``);
one trained work directory (checkpoints at steps 2 and 4) is shared and copied by the tests that
damage it. Subprocesses only where a real second process or a real signal is the point.
"""

import dataclasses
import errno
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import _files, cli, train
from frappe_jax._log import read_log
from frappe_jax.train import checkpoints as ckpt
from frappe_jax.train.loop import TrainingInterrupted, _Health
from frappe_jax.train.step import tree_finite


def _config(**train_fields):
  config = train.load_config("smoke")
  config.train.update(train_fields)
  return config


def _trained_config():
  return _config(num_steps=4, eval_every=2, log_every=1, keep_best=2)


def _leaves_equal(a, b):
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
  """A finished 4-step run with checkpoints at steps 2 and 4 (both kept)."""
  workdir = tmp_path_factory.mktemp("trained") / "w"
  train.train(_trained_config(), workdir, data=tiny_dataset.path, progress=False)
  return workdir


@pytest.fixture(scope="module")
def run(trained):
  return train.build_run(train.stored_config(trained), trained)


@pytest.fixture(scope="module")
def states(run):
  """The trained run's saved states by step."""
  with ckpt.open_checkpoints(run) as c:
    assert c.steps() == [2, 4]
    return {s: jax.device_get(c.restore(s, ckpt.abstract_state(run))[0]) for s in (2, 4)}


def _copy(trained, tmp_path):
  target = tmp_path / "w"
  shutil.copytree(trained, target)
  return target


def _step_files(workdir, step):
  folder = workdir / "checkpoints" / str(step)
  return sorted(
    (p for p in folder.rglob("*") if p.is_file() and p.name != ckpt.MANIFEST),
    key=lambda p: p.stat().st_size,
  )


def _cli(capsys, *args):
  code = cli.main([str(a) for a in args])
  out, err = capsys.readouterr()
  return code, out, err


# --------------------------------------------------------------------------- 14.1 NaN models


def test_config_values_no_run_can_use_are_refused():
  for name in train.config_names():
    train.validate_config(train.load_config(name))
  bad = {
    "optim.learning_rate=nan": "optim.learning_rate",  # --set parses "nan" into a float
    "optim.learning_rate=1e999": "optim.learning_rate",  # inf
    "optim.learning_rate=0": "optim.learning_rate",
    "optim.learning_rate=-1e-3": "optim.learning_rate",
    "train.eval_every=0": "train.eval_every",
    "train.log_every=0": "train.log_every",
    "train.num_steps=0": "train.num_steps",
    "train.checkpoint_every=-5": "train.checkpoint_every",
    "train.max_skipped_fraction=1.5": "train.max_skipped_fraction",
    "optim.clip_norm=0.0": "optim.clip_norm",
    "optim.weight_decay=inf": "optim.weight_decay",
    "loss.weights.pose=nan": "loss.weights.pose",
    "data.batch_size=0": "data.batch_size",
  }
  for override, field in bad.items():
    config = train.apply_overrides(train.load_config("smoke"), [override])
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
      train.validate_config(config)
  train.validate_config(train.apply_overrides(train.load_config("smoke"), ["optim.clip_norm=1"]))


def test_an_update_that_makes_the_state_non_finite_is_skipped(run):
  """Loss and gradient finite, the update not: a damaged second moment (negative, so its root
  is NaN) must not reach the parameters."""
  batch = train.shard_batch(next(run.iterator()), run.mesh, run.batch_keys)
  state, _ = run.train_step(run.fresh_state(), batch, jax.random.key(0), run.body_model)
  path_leaves, treedef = jax.tree_util.tree_flatten_with_path(state.opt_state)
  damaged = [-jnp.ones_like(x) if "nu" in jax.tree_util.keystr(p) else x for p, x in path_leaves]
  assert any("nu" in jax.tree_util.keystr(p) for p, _ in path_leaves)
  state = state.replace(opt_state=jax.tree_util.tree_unflatten(treedef, damaged))
  before = jax.device_get(state)
  state, m = run.train_step(state, batch, jax.random.key(0), run.body_model)
  assert np.isfinite(float(m["loss"])) and np.isfinite(float(m["grad_norm"]))
  assert not bool(m["finite"]) and int(state.nonfinite) == 1 and int(state.step) == 2
  after = jax.device_get(state)
  for field in ("params", "opt_state", "batch_stats"):
    assert _leaves_equal(getattr(before, field), getattr(after, field)), field
  assert bool(tree_finite(after.params))
  assert not bool(tree_finite({"a": jnp.array([1.0, jnp.nan])}))


def test_a_run_whose_steps_are_all_skipped_exits_non_zero(
  run, tiny_dataset, tmp_path, capsys, monkeypatch
):
  """Every batch poisoned (a NaN target): before, the run printed "trained" and exited 0."""

  def poisoned(state, batch, rng, body_model):
    return run.train_step(state, dict(batch, transl=batch["transl"] * jnp.nan), rng, body_model)

  def build_run(config, workdir, **kwargs):  # the compiled run of the fixture, poisoned
    return dataclasses.replace(run, workdir=str(workdir), train_step=poisoned)

  monkeypatch.setattr(train.loop, "build_run", build_run)
  args = ["train", "--config", "smoke", "--data", tiny_dataset.path, "--workdir", tmp_path / "w"]
  code, out, err = _cli(capsys, *args)
  last = err.strip().splitlines()[-1]
  assert code == 3, err
  assert last.startswith("frappe-jax: error: training failed at step 1")
  assert "train.max_skipped_fraction" in last and "trained" not in out
  args[-1] = tmp_path / "w2"
  code, out, err = _cli(capsys, *args, "--set", "optim.learning_rate=nan")
  assert code == 2 and "optim.learning_rate must be a finite number > 0, got nan" in err
  assert not (tmp_path / "w2").exists()  # refused before anything was made
  # The rule itself: certain failure (more than the fraction of num_steps) or a hopeless streak.
  health = _Health(_config(num_steps=1000, max_skipped_fraction=0.5).train, 0, 0)
  health.check(40, 40, "W")  # 40 of 40 skipped: the run can still end at 40 / 1000
  health.check(60, 45, "W")  # the streak is broken
  with pytest.raises(train.TrainingFailed, match="every one of the last 100 steps"):
    health.check(160, 145, "W")
  health = _Health(_config(num_steps=1000, max_skipped_fraction=0.05).train, 0, 0)
  with pytest.raises(train.TrainingFailed, match="51 of the 300 steps"):
    health.check(300, 51, "W")


# --------------------------------------------------------------------------- 14.2 checkpoints


def _truncate(workdir):
  path = _step_files(workdir, 4)[-1]
  os.truncate(path, path.stat().st_size // 2)
  return "bytes, its manifest says"


def _empty(workdir):
  folder = workdir / "checkpoints" / "4"
  shutil.rmtree(folder)
  folder.mkdir()
  return f"no {ckpt.MANIFEST}"


def _flip(workdir):
  path = _step_files(workdir, 4)[-1]
  with open(path, "r+b") as f:
    f.seek(path.stat().st_size // 2)
    chunk = f.read(8)
    f.seek(path.stat().st_size // 2)
    f.write(bytes(b ^ 0xFF for b in chunk))
  return "does not match its SHA-256"


def _bad_metrics(workdir):
  # Orbax reads every step's metrics on opening: the whole directory would be unreadable.
  (workdir / "checkpoints" / "4" / "metrics" / "metrics").write_text("{")
  return "has 1 bytes, its manifest says"


@pytest.mark.parametrize("damage", [_truncate, _empty, _flip, _bad_metrics])
def test_a_damaged_latest_checkpoint_is_skipped_for_the_earlier_one(
  damage, trained, run, states, tmp_path
):
  workdir = _copy(trained, tmp_path)
  reason = damage(workdir)
  lines = []
  copy = dataclasses.replace(run, workdir=str(workdir))
  with ckpt.open_checkpoints(copy, lines.append) as c:
    state, step = c.restore(c.candidates("latest"), ckpt.abstract_state(run))
  assert step == 2 and _leaves_equal(jax.device_get(state), states[2])
  assert any(f"checkpoint 4 of {workdir / 'checkpoints'}" in x and reason in x for x in lines), (
    lines
  )
  # eval: the best is step 2 or 4; either way the variables are a verified checkpoint's.
  lines.clear()
  variables, step = train.restore_variables(copy, "latest", out=lines.append)
  assert step == 2 and _leaves_equal(jax.device_get(variables["params"]), states[2].params)


def test_checkpoints_written_before_manifests_are_read_unchecked(trained, run, states, tmp_path):
  """A directory none of whose checkpoints has a manifest (an older run) still resumes; once one
  step has a manifest, a step without one is a save that did not complete."""
  workdir = _copy(trained, tmp_path)
  manifests = sorted((workdir / "checkpoints").glob(f"*/{ckpt.MANIFEST}"))
  assert len(manifests) == 2
  manifests[1].unlink()  # step 4 without, step 2 with: step 4 is incomplete
  copy = dataclasses.replace(run, workdir=str(workdir))
  lines = []
  with ckpt.open_checkpoints(copy, lines.append) as c:
    _, step = c.restore(c.candidates("latest"), ckpt.abstract_state(run))
  assert step == 2 and any("has no frappe_manifest.json" in x for x in lines), lines
  manifests[0].unlink()  # no manifest anywhere: read as it is
  lines.clear()
  with ckpt.open_checkpoints(copy, lines.append) as c:
    state, step = c.restore(c.candidates("latest"), ckpt.abstract_state(run))
  assert step == 4 and _leaves_equal(jax.device_get(state), states[4]) and not lines


def test_no_usable_checkpoint_is_one_clear_error(trained, run, tmp_path):
  workdir = _copy(trained, tmp_path)
  for step in (2, 4):
    path = _step_files(workdir, step)[-1]
    os.truncate(path, path.stat().st_size // 2)
  copy = dataclasses.replace(run, workdir=str(workdir))
  with pytest.raises(train.DamagedCheckpoint) as e:
    train.restore_variables(copy, "best", out=lambda line: None)
  assert str(workdir / "checkpoints") in str(e.value) and "checkpoint 2:" in str(e.value)
  with ckpt.open_checkpoints(copy) as c, pytest.raises(train.DamagedCheckpoint, match="step"):
    c.restore(4, ckpt.abstract_state(run))  # a step asked for by number never falls back


def test_resume_from_a_damaged_latest_checkpoint_redoes_its_steps_exactly(
  trained, states, tiny_dataset, tmp_path
):
  workdir = _copy(trained, tmp_path)
  _truncate(workdir)
  lines = []
  result = train.train(
    _trained_config(),
    workdir,
    data=tiny_dataset.path,
    resume=True,
    progress=False,
    out=lines.append,
  )
  assert result.steps == 4
  assert any("skipping checkpoint 4" in x for x in lines), lines
  assert any("resumed" in x and "at step 2" in x for x in lines), lines
  assert (workdir / "checkpoints.damaged" / "4").is_dir()
  run = train.build_run(train.stored_config(workdir), workdir)
  with ckpt.open_checkpoints(run) as c:
    assert c.steps() == [2, 4] and c.verify(4) is None
    state, _ = c.restore(4, ckpt.abstract_state(run))
  assert _leaves_equal(jax.device_get(state), states[4])


# --------------------------------------------------------------------------- 14.3 lock


def _cli_process(*args, cwd):
  return subprocess.run(
    [sys.executable, "-m", "frappe_jax.cli", *map(str, args)],
    capture_output=True,
    text=True,
    cwd=cwd,
    timeout=300,
  )


def test_one_writer_per_work_directory(tiny_dataset, tmp_path):
  work, out = tmp_path / "w", tmp_path / "prepared"
  holder = subprocess.Popen(
    [
      sys.executable,
      "-c",
      "import sys\nfrom frappe_jax import _files\n"
      f"with _files.exclusive({str(work)!r}), _files.exclusive({str(out)!r}):\n"
      "  print('held', flush=True)\n  sys.stdin.read()\n",
    ],
    stdin=subprocess.PIPE,
    stdout=subprocess.PIPE,
    text=True,
  )
  try:
    assert holder.stdout.readline().strip() == "held"
    r = _cli_process(
      "train", "--config", "smoke", "--workdir", work, "--data", tiny_dataset.path, cwd=tmp_path
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"work directory {work} is in use by another process (pid {holder.pid})" in r.stderr
    assert not (work / "config.json").exists()
    raw = os.path.dirname(tiny_dataset.path) + "/raw"
    r = _cli_process("prepare", "--data", raw, "--out", out, cwd=tmp_path)
    assert r.returncode == 2 and f"(pid {holder.pid})" in r.stderr, r.stderr
    assert not (out / "index.json").exists()
  finally:
    holder.kill()  # SIGKILL: no cleanup runs; the OS drops the lock
    holder.wait()
  with _files.exclusive(work), _files.exclusive(work):  # free again, and re-entrant
    assert (work / ".lock").read_text().strip() == str(os.getpid())


# --------------------------------------------------------------------------- 14.5, 14.9, 14.10


def test_eval_on_other_raw_data_evaluates_that_data(trained, tiny_dataset, tmp_path, capsys):
  from frappe_jax.data.synthetic import generate_dataset

  workdir = _copy(trained, tmp_path)
  raw_a = os.path.dirname(tiny_dataset.path) + "/raw"
  body_model = train.load_body(train.stored_config(workdir).body_model)
  prepared = train.prepare_if_raw(raw_a, workdir, body_model=body_model, out=lambda line: None)
  assert prepared == str(workdir / "prepared")
  raw_b = tmp_path / "other"  # 2 subjects standing: one validation sequence of 15 frames
  generate_dataset(
    raw_b,
    num_subjects=2,
    seconds=0.5,
    motions=["stand"],
    geometry=tiny_dataset.geometry,
    frames=False,
  )
  code, out, err = _cli(capsys, "eval", "--workdir", workdir, "--data", raw_b, "--no-figures")
  assert code == 0, err
  assert f"preparing {raw_b}" in out
  report = json.loads((workdir / "eval" / "report.json").read_text())
  counts = {
    label: r["tables"]["pressure_only"]["MPJPE"]["count"] for label, r in report["reports"].items()
  }
  index = json.loads((workdir / "prepared" / "index.json").read_text())
  assert index["source"] == raw_a  # the training data's prepared form is left as it was
  val_a = sum(s["length"] for s in tiny_dataset.index["sequences"] if s["split"] == "val")
  assert val_a == 30 and set(counts.values()) == {15}, counts  # B's frames, not A's


def test_changing_best_metric_on_resume_is_refused(trained, tiny_dataset, tmp_path):
  workdir = _copy(trained, tmp_path)
  config = _trained_config()
  config.train.best_metric = "val/mpjpe"
  with pytest.raises(ValueError, match=r"train\.best_metric differ"):
    train.train(config, workdir, data=tiny_dataset.path, resume=True, progress=False)
  assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["2", "4"]


def test_resuming_from_an_edited_config_json_is_refused(trained, tmp_path, capsys):
  # Issue 28, attack 1: the file is edited, not --set; the resume reads the edited file back.
  workdir = _copy(trained, tmp_path)
  path = workdir / "config.json"
  before = path.read_bytes()
  edited = json.loads(before)
  edited["train"]["best_metric"] = "val/mpjpe"
  edited["train"]["num_steps"] = 6
  path.write_text(json.dumps(edited, indent=2))
  code, _, err = _cli(capsys, "train", "--workdir", workdir, "--resume")
  assert code == 2, err
  assert "config.json was edited after the run started" in err
  assert "(train.best_metric, train.num_steps differ from the config recorded in run.json" in err
  assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["2", "4"]
  assert path.read_text() == json.dumps(edited, indent=2)  # nothing rewritten
  # Restored, it resumes; --set changes what may change, and run.json records the new config.
  path.write_bytes(before)
  code, out, err = _cli(
    capsys, "train", "--workdir", workdir, "--resume", "--set", "train.num_steps=6"
  )
  assert code == 0, err
  assert json.loads((workdir / "run.json").read_text())["config"]["train"]["num_steps"] == 6


def test_retention_keeps_checkpoints_it_cannot_rank(tmp_path):
  # Checkpoints ranked by one metric, then opened by another (an edited best_metric, or runs of an
  # earlier version that recorded only the ranking metric): retention keeps what it cannot rank.
  state = {"w": np.zeros(3, np.float32)}
  workdir = tmp_path / "w"
  with ckpt.Checkpoints(workdir, "val/a", keep_best=2) as c:
    c.save(1, state, metrics={"val/a": 5.0})  # as an earlier version recorded: this metric only
    c.save(2, state, metrics={"val/a": 3.0})
    assert c.steps() == [1, 2] and c.best_step() == 2
  with ckpt.Checkpoints(workdir, "val/b", keep_best=1) as c:
    c.save(3, state, metrics={"val/a": 9.0, "val/b": 7.0, "val/loss": float("nan")})
    c.save(4, state)  # not evaluated: the latest, then prunable
    c.save(5, state, metrics={"val/a": 1.0, "val/b": 8.0})
    # 1 and 2 lack val/b: kept; 3 is the best by val/b; 4 was never evaluated: pruned.
    assert c.steps() == [1, 2, 3, 5] and c.best_step() == 3
    assert c.candidates("best")[0] == 3
  with ckpt.Checkpoints(workdir, "val/a", keep_best=1) as c:
    assert c.best_step() == 5  # every finite eval value is kept with its checkpoint


@pytest.fixture
def file_size_limit():
  """``limit(n)``: this process may write no file beyond ``n`` bytes (``ulimit -f``) until the
  test ends or ``limit(None)``; a write past it fails with EFBIG instead of killing the process
  (SIGXFSZ)."""
  resource = pytest.importorskip("resource")
  before = resource.getrlimit(resource.RLIMIT_FSIZE)
  handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
  yield lambda n: resource.setrlimit(resource.RLIMIT_FSIZE, before if n is None else (n, before[1]))
  resource.setrlimit(resource.RLIMIT_FSIZE, before)
  signal.signal(signal.SIGXFSZ, handler)


def test_a_full_disk_during_train_is_one_line_and_loses_nothing(
  trained, tmp_path, capsys, monkeypatch, file_size_limit
):
  # Issue 28, untried case: ``ulimit -f`` during ``train``. The checkpoint that does not fit is
  # refused before orbax writes it; the earlier ones stay verified and the run resumes from them.
  workdir = _copy(trained, tmp_path)
  more = ("train", "--workdir", workdir, "--resume", "--set", "train.num_steps=8")
  file_size_limit(200_000)  # the smoke checkpoint's largest file is 250-350 kB
  code, _, err = _cli(capsys, *more)
  line = _error_line(err, progress="frappe [")
  assert code == 2
  largest = max(os.path.getsize(p) for p in (workdir / "checkpoints" / "4").rglob("*"))
  assert line == (
    f"frappe-jax: error: {workdir / 'checkpoints'}: checkpoint 6 could not be written (a "
    f"file-size limit (ulimit -f) was hit: 0.20 MB per file, its largest file needs "
    f"{largest / 1e6:.2f} MB); the checkpoints before it (2, 4) are intact: make room, then train "
    "--resume continues from the latest"
  )
  assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["2", "4"]
  # Past the check (a disk filling up while orbax writes): orbax's own failure, told the same way.
  monkeypatch.setattr(ckpt.Checkpoints, "_no_room", lambda *a: None)
  code, _, err = _cli(capsys, *more)
  assert code == 2
  last = err.strip().splitlines()[-1]  # orbax's writer threads log above it
  assert re.fullmatch(
    rf"frappe-jax: error: {re.escape(str(workdir / 'checkpoints'))}: checkpoint 6 could not be "
    r"written \(a file-size limit \(ulimit -f\) was hit(: File too large)?\); the checkpoints "
    r"before it \(2, 4\) are intact: .*",
    last,
  ), last
  monkeypatch.undo()
  file_size_limit(None)  # room again: the run resumes from step 4
  code, _, err = _cli(capsys, *more)
  assert code == 0, err
  with ckpt.Checkpoints(workdir, "val/loss") as c:
    assert c.steps()[-1] == 8 and all(c.verify(s) is None for s in c.steps())
  assert [r["step"] for r in read_log(workdir / "log.jsonl") if r["kind"] == "eval"] == [2, 4, 6, 8]


def test_humanoid_refuses_nan_predictions_before_tracking(trained, tmp_path, capsys, monkeypatch):
  # Issue 28, untried case: a diverged checkpoint's NaN predictions fed to the humanoid.
  workdir = _copy(trained, tmp_path)
  restore = train.restore_variables

  def diverged(run, checkpoint, **kwargs):
    variables, step = restore(run, checkpoint, **kwargs)
    params = jax.tree.map(lambda x: x * jnp.nan, variables["params"])
    return {**variables, "params": params}, step

  monkeypatch.setattr(train, "restore_variables", diverged)
  with train.Checkpoints(workdir, _trained_config().train.best_metric, keep_best=2) as c:
    best = c.best_step()  # humanoid's default checkpoint (2 or 4, by float32 rounding)
  code, _, err = _cli(capsys, "humanoid", "--workdir", workdir)
  assert code == 2, err
  assert f"{workdir}: checkpoint step {best} predicts NaN or inf for 2 of 2 validation" in err
  assert "S06/synth/walk (15 of 15 frames); nothing was tracked" in err
  assert not (workdir / "humanoid").exists()


def test_label_contacts_killed_part_way_is_finished_by_a_rerun(tiny_dataset, tmp_path, capsys):
  # Issue 28, untried case: ``kill -9`` during ``label-contacts``.
  raw = os.path.dirname(tiny_dataset.path) + "/raw"
  names = ["S01/synth/stand", "S01/synth/walk", "S02/synth/stand"]
  roots = {}
  for label in ("killed", "clean"):
    root = roots[label] = tmp_path / label
    for name in names:
      shutil.copytree(f"{raw}/{name}", root / name)
      (root / name / "contact.npy").unlink()
    shutil.copy(f"{raw}/frappe_synthetic.json", root)
  command = [sys.executable, "-m", "frappe_jax.cli", "label-contacts", str(roots["killed"])]
  proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
  for line in proc.stdout:
    if "wrote contact.npy" in line:
      proc.kill()  # SIGKILL: no handler runs
      break
  assert proc.wait(timeout=60) == -signal.SIGKILL
  # A kill that lands mid-write leaves the atomic write's temporary (here: of a dead process).
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  planted = roots["killed"] / names[2] / f".contact.npy.{dead.pid}-x1y2.tmp"
  planted.write_bytes(b"\x93NUMPY half a file")
  present = sorted(roots["killed"].glob("*/*/*/contact.npy"))
  assert 1 <= len(present) < len(names)
  for path in present:  # what a kill leaves is whole or absent, never torn
    assert np.load(path).shape == (15, 10)
  code, out, err = _cli(capsys, "label-contacts", roots["killed"])
  assert code == 0, err
  assert f"{names[2]}: removed {planted.name}, left by a run killed while writing" in out
  assert out.count("contact.npy kept") == len(present)
  assert _cli(capsys, "label-contacts", roots["clean"])[0] == 0
  for name in names:
    got, want = (np.load(roots[k] / name / "contact.npy") for k in ("killed", "clean"))
    np.testing.assert_array_equal(got, want)
  assert not list(roots["killed"].rglob(".*"))


def test_cli_turns_a_readers_memory_error_into_one_line_naming_the_file(
  tmp_path, capsys, monkeypatch
):
  # Issue 28: a MemoryError escaped as a traceback (the CLI caught only ValueError and OSError).
  boxes = tmp_path / "bbox.npy"
  boxes.write_bytes(b"\x93NUMPY")

  def read_boxes(path):
    return np.empty(10**16)  # 80 PB: refused by the allocator, as a lying header would be

  monkeypatch.setattr(cli.vision, "read_boxes", read_boxes)
  code, _, err = _cli(
    capsys, "features", "--video", tmp_path, "--boxes", boxes, "--weights", boxes, "--out", "f"
  )
  assert code == 2
  lines = err.strip().splitlines()
  assert len(lines) == 1 and "Traceback" not in err, err
  assert lines[0].startswith(f"frappe-jax: error: out of host memory while reading {boxes} (")
  assert "Unable to allocate" in lines[0]


def test_cli_names_the_bad_argument(trained, tmp_path, capsys):
  code, _, err = _cli(
    capsys, "train", "--config", "smoke", "--workdir", tmp_path, "--set", "model=3"
  )
  assert code == 2 and "'model' is a section" in err
  code, _, err = _cli(capsys, "eval", "--workdir", trained, "--checkpoint", "abc", "--no-figures")
  assert code == 2 and "--checkpoint must be best, latest or a step number, got 'abc'" in err
  for seconds in ("inf", "nan", "-1", "0"):
    code, _, err = _cli(capsys, "synth", "--out", tmp_path / "s", "--seconds", seconds)
    assert code == 2 and "--seconds must be a finite number > 0" in err, (seconds, err)
  assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------- 14.6, 14.8 data


def test_synth_refuses_a_non_empty_out_and_replaces_an_earlier_dataset_whole(tmp_path, capsys):
  from frappe_jax.data.synthetic import generate_dataset

  def synth(out, subjects, **kw):
    kw = dict(seconds=0.5, motions=["stand"], frames=False, features=False, **kw)
    return generate_dataset(out, num_subjects=subjects, **kw)

  def listing():
    return sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))

  real = tmp_path / "release"  # e.g. the real MotionPRO data
  (real / "S01" / "2024" / "walk").mkdir(parents=True)
  (real / "S01" / "2024" / "walk" / "pressure.npz").write_bytes(b"real")
  before = listing()
  with pytest.raises(ValueError, match="holds no synthetic dataset"):
    synth(real, 1, force=True)
  assert listing() == before  # nothing written, not even a marker
  out = tmp_path / "raw"
  synth(out, 2)
  with pytest.raises(ValueError, match="--force"):
    synth(out, 1)
  code, _, err = _cli(capsys, "synth", "--out", out, "--subjects", "1", "--no-frames")
  assert code == 2 and "holds an earlier synthetic dataset; pass --force" in err
  summary = synth(out, 1, force=True)
  assert sorted(p.name for p in out.iterdir()) == ["S01", "frappe_synthetic.json"]  # S02 gone
  assert [s["subject"] for s in summary["sequences"]] == ["S01"]
  assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left


class _FullDisk:
  """A file on a full disk: every write fails, and so does closing (its buffered tail)."""

  def __init__(self, f):
    self.f = f

  def write(self, data):
    raise OSError(errno.ENOSPC, "No space left on device")

  def close(self):
    self.f.close()
    raise OSError(errno.ENOSPC, "No space left on device")

  def __getattr__(self, name):
    return getattr(self.f, name)


def test_prepare_cleans_up_after_a_full_disk_and_after_killed_runs(
  tiny_dataset, builtin_model, tmp_path, monkeypatch
):
  from frappe_jax.data import convert, prepare

  out = tmp_path / "out"
  out.mkdir()
  ended = subprocess.run(
    [sys.executable, "-c", "import os; print(os.getpid())"],
    check=True,
    capture_output=True,
    text=True,
  )
  stale = out / f".prepare-{int(ended.stdout)}-k9"  # left by a run killed with SIGKILL
  stale.mkdir()
  (stale / "pressure.npy").write_bytes(b"\0" * 1000)
  running = out / f".prepare-{os.getpid()}-live"  # a run in progress (this process)
  running.mkdir()
  opened = convert._RowWriter.__init__

  def on_full_disk(self, *args, **kwargs):
    opened(self, *args, **kwargs)
    self.file = _FullDisk(self.file)

  monkeypatch.setattr(convert._RowWriter, "__init__", on_full_disk)
  with pytest.raises(OSError, match="No space left"):
    prepare(os.path.dirname(tiny_dataset.path) + "/raw", out, body_model=builtin_model)
  assert [p.name for p in out.iterdir()] == [running.name]


# --------------------------------------------------------------------------- 19.2 signals


def _wait_for_step(log, step, proc, timeout=300):
  deadline = time.monotonic() + timeout
  while time.monotonic() < deadline and proc.poll() is None:
    try:
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a line being written reads as torn
        if any(r["kind"] == "train" and r["step"] >= step for r in read_log(log)):
          return
    except ValueError:  # not written yet
      pass
    time.sleep(0.02)
  raise AssertionError(f"the run ended or stalled before step {step}")


def test_a_signal_saves_the_current_step_and_resume_equals_the_uninterrupted_run(
  tiny_dataset, tmp_path
):
  steps = 200
  sets = [f"train.num_steps={steps}", "train.eval_every=100", "train.checkpoint_every=60"]
  config = train.apply_overrides(_config(log_every=1), sets)
  straight = train.train(config, tmp_path / "straight", data=tiny_dataset.path, progress=False)
  work = tmp_path / "parted"
  args = ["train", "--workdir", work, "--data", tiny_dataset.path]
  options = [a for s in (*sets, "train.log_every=1") for a in ("--set", s)]
  stopped = []
  for signum, launch in (
    (signal.SIGINT, [*args, "--config", "smoke", *options]),
    (signal.SIGTERM, [*args, "--resume"]),
  ):
    proc = subprocess.Popen(
      [sys.executable, "-m", "frappe_jax.cli", *map(str, launch)],
      cwd=tmp_path,
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
    )
    try:
      _wait_for_step(work / "log.jsonl", (stopped[-1] if stopped else 0) + 5, proc)
      proc.send_signal(signum)
      out, err = proc.communicate(timeout=300)
    finally:
      proc.kill()
      proc.wait()
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err and "--resume" in err, err
    if stopped:  # the second run went on from the step the first one saved
      assert f"resumed {work} at step {stopped[-1]}" in out, out
    line = next(x for x in err.splitlines() if x.startswith(f"frappe-jax: {signum.name}"))
    stopped.append(int(line.split("stopped at step ")[1].split(",")[0]))
  assert stopped[0] < stopped[1] < steps
  lines = []
  resumed = train.train(
    config, work, data=tiny_dataset.path, resume=True, progress=False, out=lines.append
  )
  assert f"resumed {work} at step {stopped[1]}" in lines
  assert resumed.steps == straight.steps == steps
  run = train.build_run(train.stored_config(work), work)
  a, b = (_latest_state(run, w) for w in (work, tmp_path / "straight"))
  for field in ("params", "batch_stats", "opt_state", "plateau", "step", "nonfinite"):
    assert _leaves_equal(getattr(a, field), getattr(b, field)), field
  kinds = [(r["kind"], r["step"]) for r in read_log(work / "log.jsonl")]
  assert kinds == [(r["kind"], r["step"]) for r in read_log(tmp_path / "straight" / "log.jsonl")]


def _latest_state(run, workdir):
  with ckpt.Checkpoints(workdir, run.config.train.best_metric) as c:
    return jax.device_get(c.restore(c.latest_step(), ckpt.abstract_state(run))[0])


def test_training_interrupted_survives_pickling():
  # reproduce and the quickstart train in child processes: the error must reach the parent whole.
  e = pickle.loads(pickle.dumps(TrainingInterrupted(signal.SIGTERM, 42, "/runs/p")))
  assert (e.signum, e.step, e.workdir) == (signal.SIGTERM, 42, "/runs/p")
  assert str(e).startswith("SIGTERM: stopped at step 42") and "--workdir /runs/p --resume" in str(e)


# --- issue 28: writes stay inside their folders
# Each attack plants a link (or a user's files) where a command writes, then checks the command
# refuses in one line naming the path, and that the user's file outside is byte-for-byte intact.


def _error_line(err, progress=None):
  """The CLI's one error line (stderr holds nothing else but, for ``progress``, its bar)."""
  lines = [x for x in err.strip().splitlines() if not (progress and x.startswith(progress))]
  assert len(lines) == 1 and lines[0].startswith("frappe-jax: error: "), err
  return lines[0]


def _users_file(tmp_path, rel, content=b"the user's"):
  """A file of the user's outside every output folder: ``tmp_path/elsewhere/rel``."""
  path = tmp_path / "elsewhere" / rel
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_bytes(content)
  return path


def _tree(root):
  return sorted(
    (str(p.relative_to(root)), None if p.is_dir() else p.read_bytes()) for p in root.rglob("*")
  )


def test_predict_refuses_a_sequence_folder_linked_out_of_out(
  trained, tiny_dataset, tmp_path, capsys, monkeypatch
):
  raw = os.path.dirname(tiny_dataset.path) + "/raw"
  elsewhere = tmp_path / "elsewhere"
  user = _users_file(tmp_path, "synth/stand/pred_smpl.npz")  # where S01's result would land
  before = _tree(elsewhere)
  out = tmp_path / "out"
  out.mkdir()
  (out / "S01").symlink_to(elsewhere)
  monkeypatch.chdir(tmp_path)  # --out relative, as typed
  code, _, err = _cli(capsys, "predict", "--workdir", trained, "--data", raw, "--out", "out")
  assert code == 2, err
  line = _error_line(err)
  assert line.startswith("frappe-jax: error: out/S01/synth/stand/pred_smpl.npz: refusing")
  assert f"{out / 'S01'} is a symlink to {os.path.realpath(elsewhere)}, which leads out" in line
  assert user.read_bytes() == b"the user's" and _tree(elsewhere) == before
  assert os.listdir(out) == ["S01"]  # checked before the first prediction: nothing written


def test_prepare_refuses_an_output_name_linked_out_of_out(tiny_dataset, tmp_path, capsys):
  raw = os.path.dirname(tiny_dataset.path) + "/raw"
  user = _users_file(tmp_path, "index.json")
  out = tmp_path / "out"
  out.mkdir()
  for name in ("index.json", "pressure.npy"):
    link = out / name
    link.symlink_to(user)
    code, _, err = _cli(capsys, "prepare", "--data", raw, "--out", out)
    assert code == 2, err
    line = _error_line(err)
    assert f"{link}: refusing to write there: {link} is a symlink to" in line, line
    assert f"leads out of the output folder {out}" in line
    assert user.read_bytes() == b"the user's"
    assert sorted(os.listdir(out)) == [".lock", name]  # no temporary folder either
    link.unlink()
  # The lock file is truncated and written when taken: a link there must not reach the user's.
  (out / ".lock").unlink()
  (out / ".lock").symlink_to(user)
  code, _, err = _cli(capsys, "prepare", "--data", raw, "--out", out)
  assert code == 2 and f"{out / '.lock'} is a symlink to" in _error_line(err)
  assert user.read_bytes() == b"the user's" and os.listdir(out) == [".lock"]


def test_eval_refuses_an_eval_folder_linked_out_of_the_workdir(trained, tmp_path, capsys):
  workdir = _copy(trained, tmp_path)
  shutil.rmtree(workdir / "eval", ignore_errors=True)
  elsewhere = tmp_path / "elsewhere"
  user = _users_file(tmp_path, "report.json")
  (workdir / "eval").symlink_to(elsewhere)
  code, _, err = _cli(capsys, "eval", "--workdir", workdir, "--no-figures")
  assert code == 2, err
  line = _error_line(err)
  assert f"{workdir / 'eval' / 'report.json'}: refusing to write there" in line
  assert f"{workdir / 'eval'} is a symlink to {os.path.realpath(elsewhere)}" in line
  assert user.read_bytes() == b"the user's" and os.listdir(elsewhere) == ["report.json"]


def test_eval_on_raw_data_refuses_a_prepared_folder_linked_out(
  trained, tiny_dataset, tmp_path, capsys
):
  workdir = _copy(trained, tmp_path)
  elsewhere = tmp_path / "elsewhere"
  elsewhere.mkdir()
  (workdir / "prepared").symlink_to(elsewhere)
  raw = os.path.dirname(tiny_dataset.path) + "/raw"
  code, _, err = _cli(capsys, "eval", "--workdir", workdir, "--data", raw, "--no-figures")
  assert code == 2, err
  assert f"{workdir / 'prepared'} is a symlink to {elsewhere}, which leads out" in err
  assert not any(elsewhere.iterdir())


def test_features_refuses_an_out_file_linked_out_of_its_folder(tmp_path, capsys, monkeypatch):
  from frappe_jax import vision

  # No network and no video: the extraction is stubbed; what is checked is where it is written.
  np.save(tmp_path / "bbox.npy", np.tile(np.float32([4, 6, 30, 40]), (3, 1)))
  frames = type("Frames", (), {"count": 3, "source": "clip"})()
  monkeypatch.setattr(vision, "open_frames", lambda video: frames)
  monkeypatch.setattr(vision, "import_hrnet", lambda weights: (None, None))
  monkeypatch.setattr(vision, "extract_features", lambda *a, **k: np.ones((3, 8), np.float32))
  user = _users_file(tmp_path, "feature_hrnet.npy")
  seq = tmp_path / "seq"
  seq.mkdir()
  (seq / "feature_hrnet.npy").symlink_to(user)
  args = ["features", "--video", "clip", "--boxes", tmp_path / "bbox.npy", "--weights", "w.pt"]
  code, _, err = _cli(capsys, *args, "--out", seq / "feature_hrnet.npy")
  assert code == 2, err
  line = _error_line(err)
  assert f"{seq / 'feature_hrnet.npy'}: refusing to write there" in line
  assert f"leads out of the output folder {seq}" in line
  assert user.read_bytes() == b"the user's" and os.listdir(seq) == ["feature_hrnet.npy"]
  # The folder named may itself be a link (the user's choice): written there, inside it.
  (tmp_path / "alias").symlink_to(seq)
  (seq / "feature_hrnet.npy").unlink()
  code, _, err = _cli(capsys, *args, "--out", tmp_path / "alias" / "feature_hrnet.npy")
  assert code == 0, err
  assert np.load(seq / "feature_hrnet.npy").shape == (3, 8)
  assert user.read_bytes() == b"the user's"


def test_label_contacts_refuses_a_contact_file_linked_out_of_its_sequence(
  tiny_dataset, tmp_path, capsys
):
  raw = os.path.dirname(tiny_dataset.path) + "/raw"
  root = tmp_path / "raw"
  for name in ("S01/synth/stand", "S02/synth/stand"):
    shutil.copytree(f"{raw}/{name}", root / name)
  shutil.copy(f"{raw}/frappe_synthetic.json", root)
  kept = (root / "S01/synth/stand/contact.npy").read_bytes()
  user = _users_file(tmp_path, "contact.npy")
  link = root / "S02/synth/stand/contact.npy"
  link.unlink()
  link.symlink_to(user)
  code, _, err = _cli(capsys, "label-contacts", root, "--force")
  assert code == 2, err
  line = _error_line(err)
  assert f"{link}: refusing to write there: {link} is a symlink to {os.path.realpath(user)}" in line
  assert user.read_bytes() == b"the user's" and link.is_symlink()
  # Checked for every sequence before the first is labelled: S01 is not rewritten either.
  assert (root / "S01/synth/stand/contact.npy").read_bytes() == kept
  assert not [p for p in root.rglob(".*")]  # no temporary left
  # A dangling link counts as no file (it would be written, without --force): refused too.
  link.unlink()
  link.symlink_to(tmp_path / "elsewhere" / "missing.npy")
  code, _, err = _cli(capsys, "label-contacts", root)
  assert code == 2 and f"{link} is a symlink to" in _error_line(err)
  assert not (tmp_path / "elsewhere" / "missing.npy").exists()


_SYNTH_CLI = (
  *("--subjects", "1", "--seconds", "0.5", "--motions", "stand"),
  *("--no-frames", "--no-features"),
)


def _synth(out, subjects=1, **kw):
  from frappe_jax.data.synthetic import generate_dataset

  kw = dict(seconds=0.5, motions=["stand"], frames=False, features=False, **kw)
  return generate_dataset(out, num_subjects=subjects, **kw)


def test_synth_force_refuses_a_root_holding_what_it_did_not_write(tmp_path, capsys):
  root = tmp_path / "raw"
  _synth(root, 2)
  (root / "P07" / "20240101" / "walk").mkdir(parents=True)
  (root / "P07" / "20240101" / "walk" / "pressure.npz").write_bytes(b"a real recording")
  (root / "NOTES.txt").write_text("my notes")
  before = _tree(tmp_path)
  code, _, err = _cli(capsys, "synth", "--out", root, *_SYNTH_CLI, "--force")
  assert code == 2, err
  line = _error_line(err, progress="synth [")
  assert f"{root} holds 2 entries that synth did not write (NOTES.txt, P07/)" in line
  assert "so nothing is deleted" in line
  assert _tree(tmp_path) == before  # nothing deleted, nothing written, no temporaries
  # A link is never the generator's, whatever its name: one leading out is refused, not followed.
  shutil.rmtree(root / "P07")
  (root / "NOTES.txt").unlink()
  user = _users_file(tmp_path, "pressure.npz")
  planted = root / "S02" / "synth" / "stand" / "pressure.npz"
  planted.unlink()
  planted.symlink_to(user)
  with pytest.raises(ValueError, match=r"1 entry that synth did not write \(S02/synth/stand/pre"):
    _synth(root, 1, force=True)
  assert planted.is_symlink() and user.read_bytes() == b"the user's"


def test_synth_force_replaces_its_own_dataset_and_nothing_else(tmp_path, capsys):
  root = tmp_path / "raw"
  _synth(root, 2)
  beside = _users_file(tmp_path, "beside.txt")  # next to the root: never touched
  code, _, err = _cli(capsys, "synth", "--out", root, *_SYNTH_CLI, "--force")
  assert code == 0, err
  meta = json.loads((root / "frappe_synthetic.json").read_text())
  written = {p.relative_to(root).as_posix() for p in root.rglob("*")}
  assert written == {*meta["written"]["folders"], *meta["written"]["files"]}
  assert "S02" not in written and "S01/synth/stand/pressure.npz" in written
  assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere", "raw"]  # no temporaries
  assert beside.read_bytes() == b"the user's"


def test_synth_force_deletes_only_the_listed_files_even_past_its_checks(tmp_path, monkeypatch):
  from frappe_jax.data.synthetic import generate

  root = tmp_path / "raw"
  _synth(root, 2)
  (root / "S02" / "synth" / "stand" / "mine.txt").write_text("added while it ran")
  (root / "NOTES.txt").write_text("my notes")
  # As if both came after its last look (the instant between the check and the rename).
  monkeypatch.setattr(generate, "_refuse_foreign", lambda *a: None)
  with pytest.warns(UserWarning, match="kept what the earlier dataset"):
    _synth(root, 1, force=True)
  assert sorted(p.name for p in root.iterdir()) == ["S01", "frappe_synthetic.json"]
  (aside,) = [p for p in tmp_path.iterdir() if p.name.startswith(".raw.old-")]
  kept = aside / "dataset"
  left = sorted(p.relative_to(kept).as_posix() for p in kept.rglob("*"))
  assert left == ["NOTES.txt", "S02", "S02/synth", "S02/synth/stand", "S02/synth/stand/mine.txt"]


def test_synth_force_replaces_a_root_of_a_run_killed_midway(tmp_path):
  killed = tmp_path / "killed"

  def copy_then_die(done):  # a copy of the root taken mid-way, then the run is killed
    (folder,) = tmp_path.glob(".src.synth-*")
    shutil.copytree(folder, killed)
    raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    _synth(tmp_path / "src", 2, progress=copy_then_die)
  assert not (killed / "frappe_synthetic.json").exists()
  assert (killed / "frappe_synthetic.incomplete").is_file()
  # A temporary of an atomic write it was doing when killed is its own too.
  (killed / "S01" / "synth" / "stand" / ".smpl.npy.k1ll3d.tmp").write_bytes(b"half")
  with pytest.raises(ValueError, match="pass --force"):
    _synth(killed, 1)
  _synth(killed, 1, force=True)
  assert not (killed / "frappe_synthetic.incomplete").exists()
  assert not [p for p in killed.rglob(".*")]
  assert sorted(p.name for p in tmp_path.iterdir()) == ["killed"]


def test_synth_force_refuses_an_older_dataset_that_lists_nothing(tmp_path):
  root = tmp_path / "raw"
  _synth(root, 1)
  meta = json.loads((root / "frappe_synthetic.json").read_text())
  del meta["written"]  # as versions before the listing wrote it
  (root / "frappe_synthetic.json").write_text(json.dumps(meta))
  before = _tree(tmp_path)
  with pytest.raises(ValueError, match="made by an older frappe-jax") as e:
    _synth(root, 1, force=True)
  assert "cannot tell them from files of yours, so it deletes nothing" in str(e.value)
  assert _tree(tmp_path) == before
  (root / "frappe_synthetic.json").unlink()  # an older killed run: its marker was plain text
  (root / "frappe_synthetic.incomplete").write_text("frappe-jax synth is writing this dataset\n")
  with pytest.raises(ValueError, match="made by an older frappe-jax"):
    _synth(root, 1, force=True)
  assert (root / "S01" / "synth" / "stand" / "pressure.npz").is_file()
