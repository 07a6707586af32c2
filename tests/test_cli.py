"""The frappe-jax command line, end to end as a user runs it: through ``cli.main`` in this process
(the same parser, commands and exit codes as ``python -m frappe_jax.cli``), and in a subprocess
where a fresh interpreter is the point (the persistent compilation cache serving a second
process, a kill, the configs package from another directory)."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import QUICKSTART_GROUP

from frappe_jax import body, cli


def _process(*args, cwd):
  return subprocess.run(
    [sys.executable, "-m", "frappe_jax.cli", *args],
    capture_output=True,
    text=True,
    cwd=cwd,
    env=dict(os.environ),
    timeout=600,
  )


class Result:
  def __init__(self, returncode, stdout, stderr):
    self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


@pytest.fixture
def run(capfd, monkeypatch, tmp_path):
  """``run(*args)``: ``frappe-jax ARGS`` through ``cli.main`` in ``tmp_path`` -> its exit code and
  what it printed (file descriptors: child processes' output included)."""
  monkeypatch.chdir(tmp_path)

  def frappe_jax(*args):
    capfd.readouterr()
    try:
      code = cli.main([str(a) for a in args])
    except SystemExit as e:  # argparse's usage errors
      code = e.code
    out, err = capfd.readouterr()
    return Result(code, out, err)

  return frappe_jax


def test_body_report_small_batch(run):
  r = run("body", "--batch", "4", "--runs", "1")
  assert r.returncode == 0, r.stderr
  assert "builtin-v1" in r.stdout and "centre of mass" in r.stdout and "frames/s" in r.stdout
  assert "70.2 kg" in r.stdout  # 69.5 L of body at 1010 kg/m^3


def test_convert_smpl_round_trip_and_errors(run, tmp_path, builtin_model):
  src = tmp_path / "model.npz"
  body.save_body_model(builtin_model, src)
  out = tmp_path / "converted.npz"
  r = run("convert-smpl", str(src), str(out))
  assert r.returncode == 0, r.stderr
  back = body.load_body_model(out)
  np.testing.assert_array_equal(np.asarray(back.v_template), np.asarray(builtin_model.v_template))
  bad = tmp_path / "notes.txt"
  bad.write_text("not a model")
  r = run("convert-smpl", str(bad), str(out))
  assert r.returncode == 2 and str(bad) in r.stderr and "Traceback" not in r.stderr
  r = run("body", "--batch", "0")
  assert r.returncode == 2 and "--batch" in r.stderr


def test_report_function_returns_figures(builtin_model):
  from frappe_jax.apps import body_report

  lines = []
  report = body_report(builtin_model, batch=2, runs=1, out=lines.append)
  assert report["vertices"] == builtin_model.num_vertices
  assert report["stature_m"] == pytest.approx(1.70, abs=1e-5)
  com = report["com_standing_m"]
  assert abs(com[0]) < 1e-3 and 0.9 < com[2] < 1.0  # ~55 % of 1.70 m above the floor
  assert json.dumps(report)  # plain numbers, ready for a log


def test_configs_package_resolves_from_any_directory(tmp_path):
  r = subprocess.run(
    [sys.executable, "-c", "import frappe_jax.configs as c; print(c.__name__)"],
    capture_output=True,
    text=True,
    cwd=tmp_path,
    timeout=60,
  )
  assert r.returncode == 0 and r.stdout.strip() == "frappe_jax.configs", r.stderr


def test_synth_then_prepare_end_to_end(run, tmp_path):
  raw, prepared = tmp_path / "raw", tmp_path / "prepared"
  r = run(
    "synth",
    "--out",
    str(raw),
    "--subjects",
    "2",
    "--seconds",
    "0.5",
    "--motions",
    "stand,jump",
    "--geometry",
    "40x30@0.05",
    "--no-frames",
    "--no-features",
  )
  assert r.returncode == 0, r.stderr
  assert "SYNTHETIC" in r.stdout
  meta = json.loads((raw / "frappe_synthetic.json").read_text())
  assert meta["body_model"]["name"] == "builtin-v1"
  r = run("prepare", "--data", str(raw), "--out", str(prepared))
  assert r.returncode == 0, r.stderr
  assert "prepared 60 frames in 4 sequences (SYNTHETIC)" in r.stdout
  index = json.loads((prepared / "index.json").read_text())
  assert index["synthetic"] and index["num_frames"] == 60 and len(index["sequences"]) == 4
  assert np.load(prepared / "pressure.npy", mmap_mode="r").shape == (60, 40, 30)
  assert "layout subject/date/motion: the generator's" in r.stdout
  # The release's contact files: kept where they exist, written where they do not.
  (raw / "S01" / "synth" / "jump" / "contact.npy").unlink()
  r = run("label-contacts", str(raw))
  assert r.returncode == 0, r.stderr
  assert "wrote 1 contact.npy files" in r.stdout and "kept 3 (--force" in r.stdout
  labels = np.load(raw / "S01" / "synth" / "jump" / "contact.npy")
  assert labels.shape == (15, 10) and labels.dtype == np.float64
  r = run("check-geometry", str(raw), "--geometry", "40x30@0.05")
  assert r.returncode == 0, r.stderr
  assert "median (mm)" in r.stdout and "best fit: custom_40x30_0.05m" in r.stdout
  r = run(
    "prepare",
    "--data",
    str(raw),
    "--out",
    str(prepared),
    "--layout",
    "date/subject/motion",
    "--repair",
    "drop-last",
  )
  assert r.returncode == 0 and "layout date/subject/motion: as configured" in r.stdout, r.stderr
  r = run("prepare", "--data", str(raw), "--out", str(prepared), "--layout", "x")
  assert r.returncode == 2 and "invalid choice: 'x'" in r.stderr
  r = run("synth", "--out", str(raw), "--geometry", "40by30")
  assert r.returncode == 2 and "ROWSxCOLS@CELL" in r.stderr


def _tiny_raw(run, tmp_path, motions):
  """A SYNTHETIC raw dataset: 6 subjects of 0.5 s on a 16 x 12 mat, features but no frames."""
  raw = tmp_path / "raw"
  r = run(
    "synth",
    "--out",
    str(raw),
    "--subjects",
    "6",
    "--seconds",
    "0.5",
    "--motions",
    motions,
    "--geometry",
    "16x12@0.125",
    "--no-frames",
  )
  assert r.returncode == 0, r.stderr
  return raw


def test_train_resume_eval_at_smoke_size(run, tmp_path):
  raw, work = _tiny_raw(run, tmp_path, "stand,walk"), tmp_path / "run"
  # A raw dataset root is prepared into the workdir on first use.
  r = run("train", "--config", "smoke", "--workdir", str(work), "--data", str(raw))
  assert r.returncode == 0, r.stderr
  assert "trained 6 steps" in r.stdout and "val/mpjpe" in r.stdout
  assert (work / "prepared" / "index.json").is_file() and (work / "config.json").is_file()
  assert "frappe [" in r.stderr and "steps/s" in r.stderr  # the progress bar
  # One line of what compiling cost the process (issue 27).
  assert re.search(
    r"^\[compiled \d+ programs in [\d.]+ s of [\d.]+ s \(\+[\d.]+ s tracing", r.stdout, re.M
  )
  r = run("train", "--config", "smoke", "--workdir", str(work), "--data", str(raw))
  assert r.returncode == 2 and "--resume" in r.stderr and "Traceback" not in r.stderr
  # A second process: the persistent compilation cache the first one filled serves it.
  r = _process(
    "train", "--workdir", str(work), "--resume", "--set", "train.num_steps=9", cwd=tmp_path
  )
  assert r.returncode == 0, r.stderr
  assert "resumed" in r.stdout and "trained 9 steps" in r.stdout
  served = re.search(r"the persistent cache \(.*\) served (\d+) of (\d+)\]", r.stdout)
  assert served and 0 < int(served[1]) <= int(served[2]), r.stdout  # the first run filled it
  records = [json.loads(line) for line in (work / "log.jsonl").read_text().splitlines()]
  assert [r_["step"] for r_ in records if r_["kind"] == "train"] == list(range(1, 10))
  r = run("eval", "--workdir", str(work), "--checkpoint", "latest")
  assert r.returncode == 0, r.stderr
  for row in ("frappe (small, step 9)", "B1 mean pose", "B2 untrained", "B3 mean pose at CoP"):
    assert row in r.stdout, row
  assert "SYNTHETIC" in r.stdout
  report = json.loads((work / "eval" / "report.json").read_text())
  assert report["step"] == 9 and report["reports"]["B1 mean pose"]["synthetic"]
  pngs = sorted(p.name for p in (work / "eval").glob("*.png"))
  # training.png, then 4 figures for each of the 2 validation sequences (S06's stand and walk)
  assert len(pngs) == 1 + 4 * 2 and "training.png" in pngs, pngs
  r = run("eval", "--workdir", str(work), "--checkpoint", "4")
  assert (
    r.returncode == 2 and "step 4" in r.stderr
  )  # checkpoints are kept at evaluations (3, 6, 9) only
  # The trained run on the raw recordings, without their ground truth being read.
  out = tmp_path / "pred"
  r = run(
    "predict",
    "--workdir",
    str(work),
    "--data",
    str(raw / "S06"),
    "--out",
    str(out),
    "--checkpoint",
    "latest",
    "--render",
  )
  assert r.returncode == 0, r.stderr
  assert "predicted 2 sequences" in r.stdout and "(step 9)" in r.stdout
  assert sorted(p.name for p in (out / "synth" / "walk").iterdir()) == ["pred.gif", "pred_smpl.npz"]
  assert "walk [" in r.stderr  # a progress bar per sequence
  r = run("predict", "--workdir", str(tmp_path), "--data", str(raw), "--out", str(out))
  assert r.returncode == 2 and "config.json" in r.stderr and "Traceback" not in r.stderr
  r = run("train", "--config", "nope", "--workdir", str(tmp_path / "x"))
  assert r.returncode == 2 and "unknown config" in r.stderr


@pytest.mark.xdist_group(QUICKSTART_GROUP)  # with notebook 03 (tests/test_notebooks.py)
def test_quickstart_at_smoke_size(run, tmp_path, smoke_quickstart):
  work, r = smoke_quickstart
  assert r.returncode == 0, r.stderr
  out = r.stdout
  assert "SYNTHETIC" in out and "40 x 30 cells of 5 cm" in out
  for row in (
    "pressure-only (small)",
    "FRAPPE (small)",
    "B1 mean pose",
    "B2 untrained FRAPPE",
    "B3 mean pose at CoP",
  ):
    assert row in out, row
  assert "the pressure-only model on MPJPE" in out and "phases:" in out
  for name in ("pressure_only", "frappe"):  # each training process reports its own compiles
    assert re.search(rf"^\[{name}: compiled \d+ programs in", out, re.M), out
  result = json.loads((work / "quickstart_report.json").read_text())
  assert result["synthetic"] and set(result["logs"]) == {"pressure_only", "frappe"}
  mpjpe = result["mpjpe"]
  assert result["frappe_beats_pressure"] == (mpjpe["frappe"] < mpjpe["pressure_only"])
  # A non-empty directory that is no earlier quickstart is refused.
  (tmp_path / "mine").mkdir()
  (tmp_path / "mine" / "keep.txt").write_text("x")
  r = run("quickstart", "--size", "smoke", "--workdir", str(tmp_path / "mine"))
  assert r.returncode == 2 and "not empty" in r.stderr


def test_a_run_killed_mid_training_resumes_from_its_last_complete_checkpoint(run, tmp_path):
  """SIGKILL while checkpoints are being written (one per step), then ``--resume``."""
  import signal
  import time

  raw, work = _tiny_raw(run, tmp_path, "stand"), tmp_path / "run"
  args = [
    "train",
    "--config",
    "smoke",
    "--workdir",
    str(work),
    "--data",
    str(raw),
    "--set",
    "train.num_steps=16",
    "--set",
    "train.eval_every=1",
  ]
  proc = subprocess.Popen(
    [sys.executable, "-m", "frappe_jax.cli", *args],
    cwd=tmp_path,
    stdout=subprocess.DEVNULL,
    stderr=subprocess.DEVNULL,
  )
  deadline = time.monotonic() + 300
  try:
    while time.monotonic() < deadline and proc.poll() is None:
      steps = [p for p in (work / "checkpoints").glob("*") if p.name.split(".")[0].isdigit()]
      if len(steps) >= 2:
        break
      time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  r = run("train", "--workdir", str(work), "--resume")
  assert r.returncode == 0, r.stderr
  assert "resumed" in r.stdout and "trained 16 steps" in r.stdout
  records = [json.loads(line) for line in (work / "log.jsonl").read_text().splitlines()]
  assert [x["step"] for x in records if x["kind"] == "train"] == list(range(1, 17))
