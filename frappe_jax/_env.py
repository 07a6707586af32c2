"""Speed settings every entry point applies before JAX is imported (DESIGN.md §10).

They are environment variables rather than ``jax.config`` calls so that subprocesses (Grain
workers, notebook kernels, test workers) inherit them. This module must not import JAX.
"""

import os
import sys


def cache_dir() -> str:
  """The persistent compilation cache: ``$XDG_CACHE_HOME/frappe_jax/jax`` (``~/.cache`` default)."""
  root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(root, "frappe_jax", "jax")


def apply_speed_settings() -> bool:
  """Set the RNG and compilation-cache variables unless the user already chose them.

  ``JAX_THREEFRY_PARTITIONABLE=0`` cuts the compile time of RNG-heavy programs (model ``init``)
  about sixfold on CPU; the persistent cache makes a second run of any entry point compile almost
  nothing. The variables always reach subprocesses; the running process is affected only when JAX
  has not been imported yet, which the return value says.
  """
  effective = "jax" not in sys.modules
  os.environ.setdefault("JAX_THREEFRY_PARTITIONABLE", "0")
  os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache_dir())
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
  return effective
