"""Image-feature throughput: CLIFF's HRNet-W48 backbone on 256 x 192 crops, and the crop step.

``backbone``: ``HRNet().apply`` on a batch of normalised 256 x 192 crops (random weights of the
real W48 shapes: the speed does not depend on the values). ``crop``: ``normalize(crop(frames,
boxes))`` from uint8 frames of ``--frame`` size. ``frappe-jax features`` runs both per batch, so
its crops/s is about ``1 / (1 / backbone + 1 / crop)``. On the project's shared 2-core CPU the
figures are under load; on an accelerator use a larger ``--batch`` (e.g. 64).

Run: ``python benchmarks/bench_vision.py [--batch 2] [--runs 5] [--frame 720x1280]
[--precision highest] [--width 48]``.
"""

import argparse

from frappe_jax import _env

_env.apply_speed_settings()

import jax
import numpy as np
from _common import emit_json, print_table, time_jitted
from flax import traverse_util

from frappe_jax import vision


def random_variables(model: vision.HRNet, seed: int = 0) -> dict:
  """He-normal kernels, small biases, unit BatchNorm statistics, made in NumPy (no init compile)."""
  rng = np.random.default_rng(seed)
  flat = {}
  for path, shape in vision.torch_layout(model).values():
    if path[-1] == "kernel":
      shape = (shape[2], shape[3], shape[1], shape[0])  # OIHW -> HWIO
      fan_in = shape[0] * shape[1] * shape[2]
      value = rng.normal(0.0, np.sqrt(2.0 / fan_in), shape)
    elif path[-1] in ("scale", "var"):
      value = np.ones(shape)
    else:
      value = rng.normal(0.0, 0.01, shape)
    flat[path] = value.astype(np.float32)
  return traverse_util.unflatten_dict(flat)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=2, help="crops per call")
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument("--frame", default="720x1280", help="ROWSxCOLS of the frames to crop")
  parser.add_argument("--precision", default=None, help="convolution precision (e.g. highest)")
  parser.add_argument("--width", type=int, default=48, help="HRNet width (48: CLIFF's)")
  args = parser.parse_args(argv)
  rows_px, cols_px = (int(n) for n in args.frame.lower().split("x"))

  model = vision.HRNet(width=args.width, precision=args.precision)
  variables = jax.device_put(random_variables(model))
  rng = np.random.default_rng(1)
  crops = rng.normal(0.0, 1.0, (args.batch, *vision.CROP_SIZE, 3)).astype(np.float32)
  frames = rng.integers(0, 256, (args.batch, rows_px, cols_px, 3), dtype=np.uint8)
  size = rng.uniform(100, 400, (args.batch, 1))
  corner = rng.uniform(-50, min(rows_px, cols_px) - 100, (args.batch, 2))
  boxes = np.concatenate([corner, corner + size * [0.6, 1.0]], axis=1).astype(np.float32)

  cases = {
    "backbone": (model.apply, (variables, crops)),
    "crop": (lambda f, b: vision.normalize(vision.crop(f, b)), (frames, boxes)),
  }
  rows, figures = [], {}
  for name, (fn, inputs) in cases.items():
    t = time_jitted(fn, *inputs, runs=args.runs)
    rate = args.batch / t["median_s"]
    rows.append([name, args.batch, t["compile_s"], t["median_s"], t["cpu_median_s"], rate])
    figures[f"{name}_crops_per_s"] = rate
    figures[f"{name}_median_s"] = t["median_s"]
    figures[f"{name}_compile_s"] = t["compile_s"]
  print(
    f"HRNet-W{args.width} at {vision.CROP_SIZE[0]} x {vision.CROP_SIZE[1]}, frames "
    f"{rows_px} x {cols_px}, on {jax.devices()[0].device_kind} (precision {args.precision})"
  )
  print_table(["case", "batch", "compile s", "median s", "cpu s", "crops/s"], rows)
  pipeline = 1 / (1 / figures["backbone_crops_per_s"] + 1 / figures["crop_crops_per_s"])
  print(f"features pipeline (crop + backbone): about {pipeline:.3g} crops/s")
  figures.update(
    pipeline_crops_per_s=pipeline,
    batch=args.batch,
    width=args.width,
    device=jax.devices()[0].device_kind,
    precision=args.precision,
  )
  emit_json("bench_vision", figures)


if __name__ == "__main__":
  main()
