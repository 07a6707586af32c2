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

``--breakdown`` times the parts of one step alone, each jitted at the step's shapes: forward
and backward of every block of the model (depth 1, and depth 2 inside the temporal blocks: the
GRUs and the attention), of the body model and loss (gradient to the predictions) and the
optimizer update, with XLA's FLOP count (``compiled.cost_analysis()``) per part and for the
whole step, the achieved FLOP/s, and on an accelerator the MFU against the device's dense
bfloat16 peak (``PEAK_FLOPS``; "n/a" on CPU or an unknown device). Its default shapes are issue
15's: FRAPPE with ResNet-18 widths and D = 256, batch 2 x 20 on 160 x 120 (``--quick``: the
smoke row). ``--precision bfloat16`` runs the step (and the model's parts) in bfloat16 compute
(``train.precision``).

Run: ``python benchmarks/bench_train.py [--runs 5] [--paper-mat] [--published] [--quick]
[--breakdown] [--precision float32|bfloat16]``.
"""

import argparse
import time
from functools import partial

from frappe_jax import _env

_env.apply_speed_settings()

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402  (after the speed settings, on purpose)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import (  # noqa: E402
  compile_jitted,
  emit_json,
  jitted_call,
  machine,
  print_records,
  time_round_robin,  # noqa: E402
)
from frappe_jax.configs import quickstart, smoke  # noqa: E402
from frappe_jax.configs._base import base_config  # noqa: E402

from frappe_jax import losses, train  # noqa: E402
from frappe_jax.body import builtin_body_model  # noqa: E402
from frappe_jax.data import pipeline  # noqa: E402
from frappe_jax.models import CONSTANTS, batch_inputs, build_model, param_counts  # noqa: E402
from frappe_jax.train.step import compute_dtype, loss_options, step_keys, update_rule  # noqa: E402

FEATURES = 256  # the synthetic features' width (frappe_jax.render.encoder)
# Dense bfloat16 peak FLOP/s of known accelerators (vendor data sheets; substring of
# ``device_kind``, first match). MFU = the step's XLA FLOPs / its time / this.
PEAK_FLOPS = (
  ("H100", 989e12),  # SXM; the PCIe card's is 756e12
  ("H200", 989e12),
  ("A100", 312e12),
  ("L4", 121e12),
  ("TPU v4", 275e12),
  ("TPU v5 lite", 197e12),
  ("TPU v5p", 459e12),
)


def device_peak(device) -> float | None:
  """The dense bfloat16 peak of ``device`` (None: a CPU or a device not in ``PEAK_FLOPS``)."""
  if device.platform == "cpu":
    return None
  return next((peak for name, peak in PEAK_FLOPS if name in device.device_kind), None)


def flops_of(compiled) -> float | None:
  """XLA's FLOP count of a compiled function (None where the backend gives none)."""
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):  # older JAX: one dict per computation
    cost = cost[0] if cost else None
  return None if not cost or "flops" not in cost else float(cost["flops"])


def step_memory_gb(compiled) -> float | None:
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


def compiled_step(config, b, t, frame_shape, body_model, precision="float32"):
  """The compiled train step of ``config`` on a random batch, with its arguments.

  Returns:
    ``(compiled, state, batch, key, info)``; ``info`` has ``init_s``, ``compile_s``,
    ``memory_gb`` and ``flops``.
  """
  model = build_model(config.model)
  batch = pipeline.random_batch(b, t, frame_shape, feature_dim=FEATURES)
  mesh = train.data_mesh()
  start = time.perf_counter()
  variables = train.init_variables(model, batch, 0)
  jax.block_until_ready(variables)
  init_s = time.perf_counter() - start
  optimizer = train.make_optimizer(config.optim, 1000, variables["params"])
  step = train.make_train_step(model, optimizer, config.loss.to_dict(), mesh, precision)
  state = train.create_state(variables, optimizer, mesh, config.loss.weights)
  sharded = train.shard_batch(batch, mesh, step_keys(model))
  key = jax.random.key(0)
  start = time.perf_counter()
  compiled = step.lower(state, sharded, key, body_model).compile()
  info = {
    "init_s": init_s,
    "compile_s": time.perf_counter() - start,
    "memory_gb": step_memory_gb(compiled),
    "flops": flops_of(compiled),
  }
  return compiled, state, sharded, key, info


def bench(name, config, b, t, frame_shape, body_model, runs, precision="float32"):
  """One row; ``runs=0`` compiles only (memory, no timed step)."""
  compiled, state, sharded, key, info = compiled_step(
    config, b, t, frame_shape, body_model, precision
  )
  init_s, compile_s, memory_gb, flops = (
    info[k] for k in ("init_s", "compile_s", "memory_gb", "flops")
  )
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
    "gflop": None if flops is None else flops / 1e9,
    "tflop_per_s": None if flops is None else flops / median / 1e12,
    "mfu": _mfu(flops, median),
    "precision": precision,
    "finite": finite,
  }


def _mfu(flops, seconds):
  peak = device_peak(jax.devices()[0])
  if peak is None or flops is None or not np.isfinite(seconds):
    return "n/a"
  return flops / seconds / peak


def _random_like(shape, rng):
  """A random array of ``shape``'s shape and dtype (masks all True, integers zero)."""
  if not isinstance(shape, jax.ShapeDtypeStruct):
    return shape
  if shape.dtype == jnp.bool_:
    return jnp.ones(shape.shape, bool)
  if jnp.issubdtype(shape.dtype, jnp.floating):
    return jnp.asarray(rng.normal(size=shape.shape), shape.dtype)
  return jnp.zeros(shape.shape, shape.dtype)


def _module_calls(model, variables, inputs):
  """``[(path, module, args, kwargs)]`` of the submodules one train-mode forward calls at depth 1,
  and at depth 2 inside the temporal blocks (``*lsam*``, ``temporal*``), arrays as shapes, and
  the predictions' shapes."""
  calls = []

  def record(next_fun, args, kwargs, context):
    m = context.module
    path = m.scope.path if m.scope is not None else ()
    top = path[:1] and ("lsam" in path[0] or path[0].startswith("temporal"))
    # At depth 2 only modules that own their parameters (the GRUs, not the Bidirectional that
    # wraps them): a part is run with its own parameter subtree.
    owned = len(path) == 2 and top and path[1] in variables["params"].get(path[0], {})
    if context.method_name == "__call__" and (len(path) == 1 or owned):
      shapes = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype) if hasattr(x, "shape") else x,
        (args, kwargs),
      )
      if not any(c[0] == path for c in calls):
        calls.append((path, m.clone(parent=None), *shapes))
    return next_fun(*args, **kwargs)

  def forward(v, x):
    with nn.intercept_methods(record):
      return model.apply(
        v, **x, train=True, rngs={"dropout": jax.random.key(0)}, mutable=["batch_stats"]
      )

  pred = jax.eval_shape(forward, variables, inputs)[0]
  return calls, pred


def _subtree(tree, path):
  for key in path:
    tree = tree.get(key, {}) if hasattr(tree, "get") else {}
  return tree


def _part_fn(module, collections, dtype, args, kwargs):
  """Forward + backward of one module: gradient of the sum of its float outputs with respect to
  its parameters and array inputs (``args`` / ``kwargs``: shapes, the rest static);
  ``collections``: its other variables (``batch_stats``, ``constants``).

  Returns:
    ``(fn, arrays)``: ``fn(params, arrays)`` and random arrays of the inputs' shapes.
  """
  leaves, treedef = jax.tree.flatten((args, kwargs))
  is_array = [isinstance(x, jax.ShapeDtypeStruct) for x in leaves]
  rng = np.random.default_rng(0)
  arrays = [_random_like(x, rng) for x, a in zip(leaves, is_array) if a]

  def fwd(params, arrays):
    it = iter(arrays)
    a, k = treedef.unflatten([next(it) if flag else x for x, flag in zip(leaves, is_array)])
    variables = {"params": params, **collections}
    out, _ = train.step._apply(
      module,
      variables,
      dtype,
      *a,
      **k,
      rngs={"dropout": jax.random.key(0)},
      mutable=["batch_stats"],
    )
    floats = [x for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.floating)]
    return sum(jnp.sum(x.astype(jnp.float32)) for x in floats)

  return jax.value_and_grad(fwd, argnums=(0, 1), allow_int=True), arrays


def breakdown(config, b, t, frame_shape, body_model, runs, precision):
  """Rows of ``--breakdown``: every part of one step alone, then the whole step."""
  model = build_model(config.model)
  batch = pipeline.random_batch(b, t, frame_shape, feature_dim=FEATURES)
  variables = train.init_variables(model, batch, 0)
  inputs = {k: jnp.asarray(v) for k, v in batch_inputs(model, batch).items()}
  dtype = compute_dtype(precision)
  rng = np.random.default_rng(0)
  calls, pred_shape = _module_calls(model, variables, inputs)
  parts = {}
  for path, module, args, kwargs in calls:
    params = _subtree(variables["params"], path)
    rest = {c: _subtree(variables[c], path) for c in ("batch_stats", CONSTANTS)}
    fn, arrays = _part_fn(module, rest, dtype, args, kwargs)
    parts["  " * (len(path) - 1) + "/".join(path)] = (fn, (params, arrays))
  options = loss_options(config.loss)
  weights = dict(config.loss.weights)
  loss_batch = {k: jnp.asarray(batch[k]) for k in train.step.LOSS_FIELDS if k in batch}
  pred = jax.tree.map(partial(_random_like, rng=rng), pred_shape)

  def loss_part(pred, batch, body_model):
    return losses.total_loss(pred, batch, weights, body_model, **options)[0]

  parts["body model + loss"] = (jax.value_and_grad(loss_part), (pred, loss_batch, body_model))
  optimizer = train.make_optimizer(config.optim, 1000, variables["params"])
  tx = update_rule(optimizer.hyper, optimizer.hyper["learning_rate"], optimizer.frozen)
  opt_state = tx.init(variables["params"])

  def update(grads, opt_state, params):
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state

  params = variables["params"]
  parts["optimizer update"] = (update, (params, opt_state, params))
  compiled, rows = {}, []
  for name, (fn, args) in parts.items():
    c, compile_s = compile_jitted(fn, *args)
    compiled[name] = (c, args, compile_s)
  timed = time_round_robin(
    {name: jitted_call(c, *args) for name, (c, args, _) in compiled.items()}, runs=runs
  )
  whole = bench("step", config, b, t, frame_shape, body_model, runs, precision)
  total_s = whole["step_ms"] / 1e3
  for name, (c, _, compile_s) in compiled.items():
    seconds, flops = timed[name]["median_s"], flops_of(c)
    rows.append(
      {
        "part": name,
        "ms": 1e3 * seconds,
        "of_step": seconds / total_s,
        "gflop": None if flops is None else flops / 1e9,
        "gflop_per_s": None if flops is None else flops / seconds / 1e9,
        "mfu": _mfu(flops, seconds),
        "memory_gb": step_memory_gb(c),
        "compile_s": compile_s,
      }
    )
  rows.append(
    {
      "part": "whole step",
      "ms": whole["step_ms"],
      "of_step": 1.0,
      "gflop": whole["gflop"],
      "gflop_per_s": None if whole["gflop"] is None else whole["tflop_per_s"] * 1e3,
      "mfu": whole["mfu"],
      "memory_gb": whole["memory_gb"],
      "compile_s": whole["compile_s"],
    }
  )
  return rows, whole


def breakdown_config(quick):
  """The ``--breakdown`` shapes: issue 15's FRAPPE (published widths, D 256), 2 x 20 on 160 x
  120, or with ``quick`` the smoke row."""
  if quick:
    return smoke.get_config(), 4, 8, (40, 30)
  config = base_config("frappe", "published")
  config.model.update(feature_dim=256, gru_hidden=128, fcam_ff_dim=256)
  return config, 2, 20, (160, 120)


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
  parser.add_argument(
    "--breakdown",
    action="store_true",
    help="time the step's parts alone, with FLOPs and memory (issue 15's shapes; --quick: smoke's)",
  )
  parser.add_argument("--precision", default="float32", choices=list(train.step.PRECISIONS))
  args = parser.parse_args(argv)
  accelerator = jax.default_backend() != "cpu"
  body_model = builtin_body_model()
  if args.breakdown:
    config, b, t, shape = breakdown_config(args.quick)
    rows, whole = breakdown(config, b, t, shape, body_model, args.runs, args.precision)
    print(
      f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}), {config.model.kind} "
      f"{whole['params']:,} parameters, batch {b}x{t} on {shape[0]}x{shape[1]}, "
      f"{args.precision}, median of {args.runs}, load {machine()['load_avg_1min']:.1f}"
    )
    print_records(rows)
    emit_json(
      "bench_train_breakdown",
      {
        "backend": jax.default_backend(),
        "device": jax.devices()[0].device_kind,
        "precision": args.precision,
        "step": whole,
        "parts": rows,
      },
    )
    return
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
    bench(
      *r[:5],
      body_model=body_model,
      runs=r[5] if len(r) > 5 else args.runs,
      precision=args.precision,
    )
    for r in rows
  ]
  print(
    f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}), "
    f"{len(jax.devices())} device(s), median of {args.runs} steps"
  )
  print_records(results)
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
