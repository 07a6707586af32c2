"""What compiling cost this process: programs compiled, seconds spent, and how many the persistent
compilation cache served (counted from ``jax.monitoring`` events).

``train``, ``quickstart``, ``reproduce`` and ``predict`` print ``summary()`` once per process, so
a slow start is visibly the compiler's (or not), and a cold cache is told from a warm one.
"""

import contextlib
import dataclasses
import os
import time

import jax

# The events of jax 0.10's compile path: a backend compile is recorded for every program XLA
# builds, also when the persistent cache serves it (then it is the retrieval's time).
_BACKEND = "/jax/core/compile/backend_compile_duration"
_TRACING = (
  "/jax/core/compile/jaxpr_trace_duration",
  "/jax/core/compile/jaxpr_to_mlir_module_duration",
)
_HITS = "/jax/compilation_cache/cache_hits"
_MISSES = "/jax/compilation_cache/cache_misses"


@dataclasses.dataclass
class Compiles:
  """Counts since the listeners started (``counts()``) or between two snapshots (``-``).

  Attributes:
    programs: programs XLA compiled or the persistent cache loaded.
    seconds: the backend's compile (or cache retrieval) seconds.
    tracing: seconds tracing and lowering to StableHLO (paid even on a cache hit).
    hits, misses: persistent-cache lookups that found, or did not find, the program.
  """

  programs: int = 0
  seconds: float = 0.0
  tracing: float = 0.0
  hits: int = 0
  misses: int = 0

  def __sub__(self, other: "Compiles") -> "Compiles":
    return Compiles(
      *(getattr(self, f.name) - getattr(other, f.name) for f in dataclasses.fields(self))
    )


_counts = Compiles()
_listening = False


def _on_duration(event: str, seconds: float, **_) -> None:
  if event == _BACKEND:
    _counts.programs += 1
    _counts.seconds += seconds
  elif event in _TRACING:
    _counts.tracing += seconds


def _on_event(event: str, **_) -> None:
  if event == _HITS:
    _counts.hits += 1
  elif event == _MISSES:
    _counts.misses += 1


def counts() -> Compiles:
  """A snapshot of this process's counts (the listeners start at the first call)."""
  global _listening
  if not _listening:
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)
    _listening = True
  return dataclasses.replace(_counts)


def summary(c: Compiles, seconds: float | None = None) -> str:
  """One line: ``c``'s programs and seconds, and what the persistent cache did for them
  (``seconds``: the wall time they were counted over, for the share spent compiling)."""
  share = f" of {seconds:.1f} s" if seconds else ""
  line = (
    f"compiled {c.programs} programs in {c.seconds:.1f} s{share} (+{c.tracing:.1f} s tracing "
    "and lowering); "
  )
  cache = _cache_dir()
  if not cache:
    return line + "the persistent compilation cache is off"
  if not c.hits + c.misses:
    return line + f"none went through the persistent cache ({cache}: programs under its minimum)"
  return line + f"the persistent cache ({cache}) served {c.hits} of {c.hits + c.misses}"


def _cache_dir() -> str | None:
  return jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR")


@contextlib.contextmanager
def reported(out=print, label: str = ""):
  """Print ``summary()`` of what the block compiled when it ends, however it ends."""
  start, t0 = counts(), time.perf_counter()
  try:
    yield
  finally:
    line = summary(counts() - start, time.perf_counter() - t0)
    out(f"[{label + ': ' if label else ''}{line}]")
