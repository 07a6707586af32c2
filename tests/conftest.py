"""Test-session settings: the speed settings (docs/design.md#speed-settings) before JAX is imported,
shared fixtures."""

import os
import subprocess
import sys

from frappe_jax import _env

# The suite's programs are tiny and run for milliseconds, so compiling them is most of its time:
# XLA's CPU backend at optimisation level 0 compiles them about twice as fast (the smoke train
# step: 35 s against 70 s cold, its step 70 ms against 44 ms; its loss equal to 1e-7). For the
# tests only (and the processes they start, which inherit it): users keep XLA's default.
TEST_XLA_FLAG = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAG}".strip()
_env.apply_speed_settings()

import jax  # noqa: E402  (after the settings, on purpose)
import pytest  # noqa: E402

# The tests that read the smoke quickstart (``smoke_quickstart``) share a worker, so it runs once.
QUICKSTART_GROUP = "quickstart_smoke"


@pytest.fixture(scope="session")
def builtin_model():
  """The built-in body model, built once per test worker."""
  from frappe_jax.body import builtin_body_model

  return builtin_body_model()


@pytest.fixture(scope="session")
def rng():
  return jax.random.key(0)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, builtin_model):
  """A SYNTHETIC dataset, raw (``<root>/raw``) and prepared: 6 subjects x (stand, walk) of 0.5 s
  on a 16 x 12 mat of 12.5 cm cells, image features, no frames. Made once per test worker (the
  training tests share it)."""
  from frappe_jax import mat
  from frappe_jax.data import pipeline, prepare
  from frappe_jax.data.synthetic import generate_dataset

  root = tmp_path_factory.mktemp("tiny_data")
  generate_dataset(
    root / "raw",
    num_subjects=6,
    seconds=0.5,
    motions=["stand", "walk"],
    geometry=mat.centered_geometry(16, 12, 0.125, name="test_16x12"),
    body_model=builtin_model,
    frames=False,
    features=True,
  )
  prepare(root / "raw", root / "prepared", body_model=builtin_model)
  return pipeline.PreparedDataset(root / "prepared")


@pytest.fixture(scope="session")
def config_diff():
  """``diff(a, b)``: the dotted keys of config dict ``a`` whose values differ in ``b``."""

  def diff(a, b, prefix=""):
    out = []
    for k in a:
      if isinstance(a[k], dict):
        out += diff(a[k], b[k], prefix + k + ".")
      elif a[k] != b[k]:
        out.append(prefix + k)
    return out

  return diff


@pytest.fixture(scope="session")
def smoke_quickstart(tmp_path_factory):
  """``frappe-jax quickstart --size smoke`` as a user runs it (a process of its own), once per
  worker: ``(workdir, completed process)``. tests/test_cli.py checks what it printed and wrote;
  notebook 03 reads the finished workdir (``FRAPPE_NB_QUICKSTART``). Tests that use it carry
  ``pytest.mark.xdist_group(QUICKSTART_GROUP)``."""
  root = tmp_path_factory.mktemp("quickstart")
  workdir = root / "qs"
  proc = subprocess.run(
    [sys.executable, "-m", "frappe_jax.cli", "quickstart", "--size", "smoke", "--workdir", workdir],
    capture_output=True,
    text=True,
    cwd=root,
    env=dict(os.environ),
    timeout=1200,
  )
  return workdir, proc
