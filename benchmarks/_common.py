"""Shared benchmark helpers (docs/design.md#benchmarks): warm-run medians, compile timing, a table,
one JSON line.

The caller applies ``frappe_jax._env.apply_speed_settings()`` before JAX is imported; this module
imports JAX only inside the functions that need it, so importing it first is safe.
"""

import json
import os
import platform
import statistics
import time

MIN_RUNS = 5


def time_round_robin(fns: dict, runs: int = MIN_RUNS, warmup: int = 1) -> dict:
  """Time several no-argument callables in alternation, one call of each per round.

  Alternating means that a change in the machine's load (other users) hits every callable alike,
  so their ratios stay meaningful where back-to-back blocks of runs would not.

  Args:
    fns: name -> callable; each must finish its work before returning (block on async results).
    runs: timed rounds after the warm-up, at least ``MIN_RUNS``.
    warmup: untimed rounds first.

  Returns:
    name -> ``{"median_s", "min_s", "runs_s", "cpu_median_s"}``; the last is the process's CPU
    time (all threads, user + system) per call, steadier than wall time on a shared machine.
  """
  if runs < MIN_RUNS:
    raise ValueError(f"runs must be >= {MIN_RUNS} (docs/design.md#benchmarks), got {runs}")
  for _ in range(warmup):
    for fn in fns.values():
      fn()
  times = {name: [] for name in fns}
  cpu = {name: [] for name in fns}
  for _ in range(runs):
    for name, fn in fns.items():
      start, start_cpu = time.perf_counter(), time.process_time()
      fn()
      times[name].append(time.perf_counter() - start)
      cpu[name].append(time.process_time() - start_cpu)
  return {
    name: {
      "median_s": statistics.median(times[name]),
      "min_s": min(times[name]),
      "runs_s": times[name],
      "cpu_median_s": statistics.median(cpu[name]),
    }
    for name in fns
  }


def time_runs(fn, runs: int = MIN_RUNS, warmup: int = 1) -> dict:
  """Wall-clock seconds of ``fn()``: ``time_round_robin`` with a single callable."""
  return time_round_robin({"fn": fn}, runs=runs, warmup=warmup)["fn"]


def compile_jitted(fn, *args):
  """``(compiled, compile_s)``: ``jax.jit(fn)`` traced, lowered and compiled for ``args``.

  A hit in the persistent compilation cache (docs/design.md#speed-settings) makes ``compile_s``
  small.
  """
  import jax

  start = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  return compiled, time.perf_counter() - start


def jitted_call(compiled, *args):
  """A no-argument callable that runs ``compiled(*args)`` and waits for the result."""
  import jax

  return lambda: jax.block_until_ready(compiled(*args))


def time_jitted(fn, *args, runs: int = MIN_RUNS, warmup: int = 1) -> dict:
  """Compile ``jax.jit(fn)`` for ``args`` (timed apart), then time warm calls like ``time_runs``.

  Returns:
    ``time_runs``'s figures plus ``compile_s``.
  """
  compiled, compile_s = compile_jitted(fn, *args)
  out = time_runs(jitted_call(compiled, *args), runs=runs, warmup=warmup)
  return {"compile_s": compile_s, **out}


def machine() -> dict:
  """What the figures were measured on, with the load average (other users skew wall times)."""
  return {
    "cpu_count": os.cpu_count(),
    "machine": platform.machine(),
    "python": platform.python_version(),
    "load_avg_1min": os.getloadavg()[0],
  }


def print_table(headers, rows) -> None:
  """Print ``rows`` (sequences of cells; floats get 4 significant digits) under ``headers``."""

  def cell(x):
    if isinstance(x, float):
      return f"{x:.4g}"
    return "-" if x is None else str(x)

  text = [[str(h) for h in headers]] + [[cell(x) for x in row] for row in rows]
  widths = [max(len(r[i]) for r in text) for i in range(len(headers))]
  for i, r in enumerate(text):
    print("  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths))))
    if i == 0:
      print("  ".join("-" * w for w in widths))


def print_records(records) -> None:
  """``print_table`` of dicts sharing their keys: the keys of the first are the headers."""
  keys = list(records[0])
  print_table(keys, [[r[k] for k in keys] for r in records])


def import_torch():
  """torch with one intra-op thread per core (raises ``ImportError`` when it is not installed)."""
  # Passive waiting: torch's OpenMP workers otherwise spin between parallel regions, which on a
  # machine whose cores other processes share slowed smplx up to 5x here; at these sizes passive
  # waiting costs nothing on an idle machine. libgomp reads this when torch loads it.
  os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
  import torch

  torch.set_num_threads(os.cpu_count())
  return torch


def emit_json(benchmark: str, figures: dict) -> None:
  """Print the benchmark's one final JSON line: ``{"benchmark": ..., "machine": ..., **figures}``."""
  # NumPy scalars and arrays (``.tolist()`` gives Python numbers) are accepted as figures.
  line = {"benchmark": benchmark, "machine": machine(), **figures}
  print(json.dumps(line, sort_keys=True, default=lambda x: x.tolist()))
