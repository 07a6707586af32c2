"""The frappe-jax command line, end to end in a subprocess (as a user runs it)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from frappe_jax import body


def _run(*args, cwd):
  env = dict(os.environ)
  return subprocess.run([sys.executable, "-m", "frappe_jax.cli", *args], capture_output=True, text=True,
                        cwd=cwd, env=env, timeout=600)  # fmt: skip


def test_body_report_small_batch(tmp_path):
  r = _run("body", "--batch", "4", "--runs", "1", cwd=tmp_path)
  assert r.returncode == 0, r.stderr
  assert "builtin-v1" in r.stdout and "centre of mass" in r.stdout and "frames/s" in r.stdout
  assert "70.2 kg" in r.stdout  # 69.5 L of body at 1010 kg/m^3


def test_convert_smpl_round_trip_and_errors(tmp_path, builtin_model):
  src = tmp_path / "model.npz"
  body.save_body_model(builtin_model, src)
  out = tmp_path / "converted.npz"
  r = _run("convert-smpl", str(src), str(out), cwd=tmp_path)
  assert r.returncode == 0, r.stderr
  back = body.load_body_model(out)
  np.testing.assert_array_equal(np.asarray(back.v_template), np.asarray(builtin_model.v_template))
  bad = tmp_path / "notes.txt"
  bad.write_text("not a model")
  r = _run("convert-smpl", str(bad), str(out), cwd=tmp_path)
  assert r.returncode == 2 and str(bad) in r.stderr and "Traceback" not in r.stderr
  r = _run("body", "--batch", "0", cwd=tmp_path)
  assert r.returncode == 2 and "--batch" in r.stderr


def test_report_function_returns_figures(builtin_model):
  from frappe_jax import cli

  lines = []
  report = cli.body_report(builtin_model, batch=2, runs=1, out=lines.append)
  assert report["vertices"] == builtin_model.num_vertices
  assert report["stature_m"] == pytest.approx(1.70, abs=1e-5)
  com = report["com_standing_m"]
  assert abs(com[0]) < 1e-3 and 0.9 < com[2] < 1.0  # ~55 % of 1.70 m above the floor
  assert json.dumps(report)  # plain numbers, ready for a log


def test_configs_package_resolves_from_any_directory(tmp_path):
  r = subprocess.run([sys.executable, "-c", "import frappe_jax.configs as c; print(c.__name__)"],
                     capture_output=True, text=True, cwd=tmp_path, timeout=60)  # fmt: skip
  assert r.returncode == 0 and r.stdout.strip() == "frappe_jax.configs", r.stderr


def test_synth_then_prepare_end_to_end(tmp_path):
  raw, prepared = tmp_path / "raw", tmp_path / "prepared"
  r = _run("synth", "--out", str(raw), "--subjects", "2", "--seconds", "0.5", "--motions", "stand,jump",
           "--geometry", "40x30@0.05", "--no-frames", "--no-features", cwd=tmp_path)  # fmt: skip
  assert r.returncode == 0, r.stderr
  assert "SYNTHETIC" in r.stdout
  meta = json.loads((raw / "frappe_synthetic.json").read_text())
  assert meta["body_model"]["name"] == "builtin-v1"
  r = _run("prepare", "--data", str(raw), "--out", str(prepared), cwd=tmp_path)
  assert r.returncode == 0, r.stderr
  assert "prepared 60 frames in 4 sequences (SYNTHETIC)" in r.stdout
  index = json.loads((prepared / "index.json").read_text())
  assert index["synthetic"] and index["num_frames"] == 60 and len(index["sequences"]) == 4
  assert np.load(prepared / "pressure.npy", mmap_mode="r").shape == (60, 40, 30)
  r = _run("synth", "--out", str(raw), "--geometry", "40by30", cwd=tmp_path)
  assert r.returncode == 2 and "ROWSxCOLS@CELL" in r.stderr
