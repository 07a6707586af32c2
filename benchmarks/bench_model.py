"""Model throughput: PressureNet and FRAPPE, forward and forward+backward, compile time apart.

Batch 64 windows x 20 frames (FRAPPE's training step) of 160 x 120 pressure frames (the paper's
mat) and 2048-wide precomputed image features (the HRNet features' assumed width). Forward is the
eval-mode ``apply``; forward+backward is the gradient of ``losses.total_loss`` (FRAPPE weights,
built-in body model) with respect to all parameters in train mode (BatchNorm batch statistics,
dropout). The ``small`` size runs everywhere; ``published`` runs only on an accelerator (about 6.4
TFLOP per forward of a 64 x 20 batch: docs/design.md#speed-settings). Parameter counts are printed first.

Run: ``python benchmarks/bench_model.py [--sizes small,published] [--batch 64] [--window 20]
[--runs 5] [--quick]``.
"""

import argparse
import time

from frappe_jax import _env

_env.apply_speed_settings()

import jax  # noqa: E402  (after the speed settings, on purpose)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit_json, print_records, time_jitted  # noqa: E402

from frappe_jax import losses, train  # noqa: E402
from frappe_jax.body import builtin_body_model  # noqa: E402
from frappe_jax.data import pipeline  # noqa: E402
from frappe_jax.models import (  # noqa: E402
  batch_inputs,
  build_model,
  model_config,
  param_counts,
  param_table,
)

FRAME_SHAPE = (160, 120)
FEATURE_DIM = 2048


def bench(size, kind, batch, body_model, runs):
  config = model_config(size, kind)
  model = build_model(config)
  inputs = batch_inputs(model, batch)
  start = time.perf_counter()
  variables = jax.block_until_ready(jax.jit(model.init)(jax.random.key(0), **inputs))
  init_s = time.perf_counter() - start
  weights = losses.FRAPPE_WEIGHTS if kind == "frappe" else losses.PRESSURE_WEIGHTS

  def forward(variables, inputs):
    return model.apply(variables, **inputs)

  loss_config = {"weights": weights, "rho": "squared", "pose_representation": "chordal"}

  def loss(params, batch_stats, batch, key):
    constants = variables["constants"]
    return train.loss_fn(
      model,
      params,
      batch_stats,
      batch,
      key,
      body_model,
      constants=constants,
      loss_config=loss_config,
    )

  grad = jax.value_and_grad(loss, has_aux=True)
  fwd = time_jitted(forward, variables, inputs, runs=runs)
  bwd = time_jitted(
    grad, variables["params"], variables["batch_stats"], batch, jax.random.key(1), runs=runs
  )
  frames = int(np.prod(batch["mask"].shape))
  return {
    "size": size,
    "kind": kind,
    "params": param_counts(variables["params"])["total"],
    "init_s": init_s,
    "fwd_compile_s": fwd["compile_s"],
    "fwd_ms": 1e3 * fwd["median_s"],
    "fwd_frames_per_s": frames / fwd["median_s"],
    "train_compile_s": bwd["compile_s"],
    "train_ms": 1e3 * bwd["median_s"],
    "train_frames_per_s": frames / bwd["median_s"],
  }


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "--sizes", default=None, help="comma list; default small (+ published on GPU)"
  )
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--window", type=int, default=20)
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument("--quick", action="store_true", help="batch 4 x 20 (a smoke run)")
  args = parser.parse_args(argv)
  accelerator = jax.default_backend() != "cpu"
  sizes = (
    args.sizes.split(",") if args.sizes else ["small"] + (["published"] if accelerator else [])
  )
  if "published" in sizes and not accelerator:
    raise SystemExit("the published size is benchmarked only on an accelerator (26 TFLOP/forward)")
  b = 4 if args.quick else args.batch
  for size in sizes:
    for kind in ("pressure", "frappe"):
      print(param_table(model_config(size, kind), FRAME_SHAPE, FEATURE_DIM, depth=1), "\n")
  batch = {
    k: jnp.asarray(v)
    for k, v in pipeline.random_batch(b, args.window, FRAME_SHAPE, feature_dim=FEATURE_DIM).items()
  }
  body_model = builtin_body_model()
  rows = [bench(s, k, batch, body_model, args.runs) for s in sizes for k in ("pressure", "frappe")]
  print(
    f"batch {b} x {args.window} frames of {FRAME_SHAPE}, features {FEATURE_DIM}, "
    f"backend {jax.default_backend()} ({jax.devices()[0].device_kind})"
  )
  print_records(rows)
  emit_json(
    "bench_model",
    {
      "batch": b,
      "window": args.window,
      "backend": jax.default_backend(),
      "device": jax.devices()[0].device_kind,
      "results": rows,
    },
  )


if __name__ == "__main__":
  main()
