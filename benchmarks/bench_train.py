"""Training throughput: compile time, then steps/s and frames/s of the jitted train step.

Runs ``frappe_jax.train.make_train_step`` (AdamW, the full loss, BatchNorm updates, the
non-finite guard) on random batches of the docs/data.md#the-batch layout, data parallel over every
device. Rows (docs/design.md#benchmarks):

- ``smoke``: the smoke config's tiny FRAPPE, batch 4 x 8 on a 40 x 30 mat;
- ``small``: both models at ``small`` size on the quickstart's batch (16 x 20, 40 x 30 mat), and
  with ``--paper-mat`` also the published batch 64 x 20 on the paper's 160 x 120 mat;
- ``published``: both models at ``published`` size, 64 x 20 on 160 x 120 (~77 TFLOP per step):
  timed on an accelerator; on CPU, with ``--published``, compiled only at 64 x 20 (its memory)
  and timed at ``--published-batch`` windows (default 2).

Compile time (lower + compile, with the persistent cache as the CLI has it: run twice to see
the warm figure) is reported apart from the medians of ``--runs`` timed steps. ``memory_gb`` is
XLA's own estimate of what the compiled step holds at once (``compiled.memory_analysis()``:
arguments + outputs - donated aliases + temporaries), the figure to compare with the RAM or
accelerator memory at hand.

Run: ``python benchmarks/bench_train.py [--runs 5] [--paper-mat] [--published] [--quick]``.
"""

import argparse
import time

from frappe_jax import _env

_env.apply_speed_settings()

import jax  # noqa: E402  (after the speed settings, on purpose)
import numpy as np  # noqa: E402
from _common import emit_json, print_table  # noqa: E402
from frappe_jax.configs import quickstart, smoke  # noqa: E402
from frappe_jax.configs._base import base_config  # noqa: E402

from frappe_jax import train  # noqa: E402
from frappe_jax.body import builtin_body_model  # noqa: E402
from frappe_jax.data import pipeline  # noqa: E402
from frappe_jax.models import build_model, param_counts  # noqa: E402
from frappe_jax.train.step import step_keys  # noqa: E402

FEATURES = 256  # the synthetic features' width (frappe_jax.render.encoder)


def step_memory_gb(compiled) -> float:
  """What a compiled step holds at once, GB (None where the backend gives no analysis)."""
  mem = compiled.memory_analysis()
  if mem is None:
    return None
  held = (
    mem.argument_size_in_bytes
    + mem.output_size_in_bytes
    - mem.alias_size_in_bytes
    + mem.temp_size_in_bytes
  )
  return held / 1e9


def bench(name, config, b, t, frame_shape, body_model, runs):
  """One row; ``runs=0`` compiles only (memory, no timed step)."""
  model = build_model(config.model)
  batch = pipeline.random_batch(b, t, frame_shape, feature_dim=FEATURES)
  mesh = train.data_mesh()
  start = time.perf_counter()
  variables = train.init_variables(model, batch, 0)
  jax.block_until_ready(variables)
  init_s = time.perf_counter() - start
  optimizer = train.make_optimizer(config.optim, 1000, variables["params"])
  step = train.make_train_step(model, optimizer, config.loss.to_dict(), mesh)
  state = train.create_state(variables, optimizer, mesh)
  sharded = train.shard_batch(batch, mesh, step_keys(model))
  key = jax.random.key(0)
  start = time.perf_counter()
  compiled = step.lower(state, sharded, key, body_model).compile()
  compile_s = time.perf_counter() - start
  memory_gb = step_memory_gb(compiled)
  times, finite = [], None
  if runs:
    state, m = compiled(state, sharded, key, body_model)  # warm-up
    jax.block_until_ready(m)
    for _ in range(runs):
      start = time.perf_counter()
      state, m = compiled(state, sharded, key, body_model)
      jax.block_until_ready(m)
      times.append(time.perf_counter() - start)
    finite = bool(m["finite"])
  median = float(np.median(times)) if times else float("nan")
  return {
    "row": name,
    "kind": config.model.kind,
    "size": config.model.size,
    "batch": f"{b}x{t}",
    "mat": f"{frame_shape[0]}x{frame_shape[1]}",
    "params": param_counts(state.params)["total"],
    "init_s": init_s,
    "compile_s": compile_s,
    "memory_gb": memory_gb,
    "step_ms": 1e3 * median,
    "steps_per_s": 1.0 / median,
    "frames_per_s": b * t / median,
    "finite": finite,
  }


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument(
    "--paper-mat",
    action="store_true",
    help="also small at 64 x 20 on 160 x 120 (tens of seconds a step on CPU)",
  )
  parser.add_argument(
    "--published",
    action="store_true",
    help="on CPU: the published size's memory at 64 x 20 (compiled, not run) and its step at "
    "--published-batch windows",
  )
  parser.add_argument("--published-batch", type=int, default=2)
  parser.add_argument("--quick", action="store_true", help="the smoke row only")
  args = parser.parse_args(argv)
  accelerator = jax.default_backend() != "cpu"
  body_model = builtin_body_model()
  rows = [("smoke", smoke.get_config(), 4, 8, (40, 30))]
  if not args.quick:
    for kind in ("pressure", "frappe"):
      config = quickstart.get_config(f"{kind},default")
      rows.append(("small (quickstart)", config, 16, 20, (40, 30)))
    if args.paper_mat or accelerator:
      for kind in ("pressure", "frappe"):
        rows.append(("small (paper batch)", base_config(kind, "small"), 64, 20, (160, 120)))
    if accelerator:
      for kind in ("pressure", "frappe"):
        rows.append(("published", base_config(kind, "published"), 64, 20, (160, 120)))
    elif args.published:
      for kind in ("pressure", "frappe"):
        config = base_config(kind, "published")
        rows.append(("published (memory only)", config, 64, 20, (160, 120), 0))
        rows.append(("published", config, args.published_batch, 20, (160, 120)))
  results = [
    bench(*r[:5], body_model=body_model, runs=r[5] if len(r) > 5 else args.runs) for r in rows
  ]
  print(
    f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}), "
    f"{len(jax.devices())} device(s), median of {args.runs} steps"
  )
  keys = list(results[0])
  print_table(keys, [[r[k] for k in keys] for r in results])
  emit_json(
    "bench_train",
    {
      "backend": jax.default_backend(),
      "device": jax.devices()[0].device_kind,
      "devices": len(jax.devices()),
      "runs": args.runs,
      "results": results,
    },
  )


if __name__ == "__main__":
  main()
