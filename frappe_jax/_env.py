"""Settings every entry point applies before JAX is imported (docs/design.md#speed-settings).

They are environment variables rather than ``jax.config`` calls so that subprocesses (Grain
workers, notebook kernels, test workers) inherit them. This module must not import JAX.
"""

import importlib.metadata
import os
import sys

# jaxlib 0.10.2's CPU backend routes dots, elementwise fusions and reductions through YNNPACK by
# default, which costs both correctness and speed here:
# - its reduction fusions silently miscompute a sum-of-products over the last axis whose small
#   operand is broadcast along a long one, once an operand passes 32768 elements (e.g.
#   ``sum((sum(r * x, -1) - y)**2, -1)`` for one 3 x 3 ``r`` and 20,000 points: wrong from
#   output 10922 on; tests/test_env.py holds the reproducer). The project's own functions avoid
#   that form (tests/test_unflagged.py runs them without this flag); the flag is the defence for
#   everything else compiled in the process, e.g. a user's code around them;
# - with it on, XLA's convolutions at the pressure encoder's shapes run 2-5x slower (forward and
#   both gradients of a 3 x 3, 64 -> 64 convolution on 79 x 59 cells: 1.9 s against 0.45 s;
#   benchmarks/bench_conv.py), and its matmuls about a quarter slower.
# Turning every YNNPACK fusion off fixes both.
XLA_WORKAROUND = "--xla_cpu_experimental_ynn_fusion_type="
# The jaxlib releases known to have that flag (checked: 0.10.1, 0.10.2): XLA aborts the process on
# an XLA_FLAGS entry it does not know, so for any other release the flag is left out.
WORKAROUND_JAXLIB = ((0, 10, 1), (0, 11))


def _jaxlib_version() -> tuple[int, ...] | None:
  try:
    release = importlib.metadata.version("jaxlib").split("+")[0]
  except importlib.metadata.PackageNotFoundError:
    return None
  return tuple(int(p) for p in release.split(".")[:3] if p.isdigit())


def workaround_supported() -> bool:
  """Whether the installed jaxlib knows ``XLA_WORKAROUND``'s flag (``WORKAROUND_JAXLIB``)."""
  version = _jaxlib_version()
  low, high = WORKAROUND_JAXLIB
  return version is not None and low <= version < high


def cache_dir() -> str:
  """The persistent compilation cache: ``$XDG_CACHE_HOME/frappe_jax/jax`` (``~/.cache`` default)."""
  root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(root, "frappe_jax", "jax")


def apply_speed_settings() -> bool:
  """Set the RNG and compilation-cache variables unless the user already chose them.

  ``JAX_THREEFRY_PARTITIONABLE=0`` cuts the compile time of RNG-heavy programs (model ``init``)
  about sixfold on CPU; the persistent cache makes a second run of any entry point compile almost
  nothing. ``XLA_FLAGS`` also gets ``XLA_WORKAROUND`` (a correctness and speed fix, see above)
  appended to whatever the user set, unless it already chooses YNNPACK's fusions or the installed
  jaxlib is outside ``WORKAROUND_JAXLIB`` (then a one-line warning says so). The variables
  always reach subprocesses; the running process is affected only when JAX has not been imported
  yet, which the return value says.
  """
  effective = "jax" not in sys.modules
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_cpu_experimental_ynn_fusion_type" not in flags:
    if workaround_supported():
      os.environ["XLA_FLAGS"] = f"{flags} {XLA_WORKAROUND}".strip()
    else:
      version = _jaxlib_version()
      installed = ".".join(map(str, version)) if version else "(not installed)"
      low, high = (".".join(map(str, v)) for v in WORKAROUND_JAXLIB)
      print(
        f"frappe_jax: jaxlib {installed} is outside the tested range "
        f"[{low}, {high}), so XLA_FLAGS does not get {XLA_WORKAROUND} (XLA would abort on an "
        "unknown flag); CPU training may be slower and the README's figures may differ "
        "(README: Speed settings)",
        file=sys.stderr,
      )
  os.environ.setdefault("JAX_THREEFRY_PARTITIONABLE", "0")
  os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache_dir())
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
  return effective
