"""The entry-point settings: speed variables, and the XLA CPU correctness workaround in force."""

import os

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _env


def test_settings_reach_this_process_and_subprocesses():
  assert os.environ["JAX_THREEFRY_PARTITIONABLE"] == "0"
  assert os.environ[
    "JAX_COMPILATION_CACHE_DIR"
  ]  # ours (_env.cache_dir()) unless the user chose one
  # The test extra holds jax to a release that takes the flag.
  assert _env.workaround_supported()
  assert _env.XLA_WORKAROUND in os.environ["XLA_FLAGS"].split()
  # The suite's own compile-time setting (tests/conftest.py), inherited by the processes it starts.
  assert "--xla_backend_optimization_level=0" in os.environ["XLA_FLAGS"].split()
  assert not jax.config.jax_threefry_partitionable
  assert _env.apply_speed_settings() is False  # jax is imported: only subprocesses are affected


def test_long_sum_of_products_reduction_is_correct():
  # The jaxlib 0.10.2 CPU miscompilation that XLA_WORKAROUND avoids: without it, entries from
  # 10922 on are wrong by up to ~30.
  rng = np.random.default_rng(0)
  x, y = (rng.normal(size=(20000, 3)).astype(np.float32) for _ in range(2))
  r = np.eye(3, dtype=np.float32)
  got = jax.jit(lambda r, x, y: jnp.sum(jnp.square(jnp.sum(r[None] * x[:, None, :], -1) - y), -1))(
    r, x, y
  )
  np.testing.assert_allclose(np.asarray(got), np.sum((x - y) ** 2, -1), rtol=1e-5, atol=1e-5)


def test_workaround_left_out_for_an_untested_jaxlib(monkeypatch, capsys):
  # XLA aborts on a flag it does not know, so a jaxlib outside the tested range gets no flag and
  # a warning instead; the tested range gets it.
  monkeypatch.delenv("XLA_FLAGS", raising=False)
  monkeypatch.setattr(_env, "_jaxlib_version", lambda: (0, 11, 0))
  assert not _env.workaround_supported()
  _env.apply_speed_settings()
  assert "XLA_FLAGS" not in os.environ
  assert "jaxlib 0.11.0 is outside the tested range [0.10.1, 0.11)" in capsys.readouterr().err
  for version in [(0, 10, 0), None]:
    monkeypatch.setattr(_env, "_jaxlib_version", lambda v=version: v)
    assert not _env.workaround_supported()
  monkeypatch.setattr(_env, "_jaxlib_version", lambda: (0, 10, 2))
  _env.apply_speed_settings()
  assert os.environ["XLA_FLAGS"] == _env.XLA_WORKAROUND
  assert capsys.readouterr().err == ""
