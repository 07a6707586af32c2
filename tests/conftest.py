"""Test-session settings: DESIGN.md §10 speed settings before JAX is imported, shared fixtures."""

from frappe_jax import _env

_env.apply_speed_settings()

import jax  # noqa: E402  (after the settings, on purpose)
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def builtin_model():
  """The built-in body model, built once per test worker."""
  from frappe_jax.body import builtin_body_model

  return builtin_body_model()


@pytest.fixture(scope="session")
def rng():
  return jax.random.key(0)
