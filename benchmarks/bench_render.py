"""Renderer and frozen-encoder throughput on the built-in body (docs/design.md#benchmarks).

``render`` (128 x 128 frames of randomly posed bodies from the default camera) and ``encode``
(256 features) at a batch of 64 frames, and the synthetic generator's unit of work: 1800 frames
rendered and encoded. Target: >= 500 rendered frames/s on 2 cores, so that 1800 frames with all
streams take at most 10 s warm.

Run: ``python benchmarks/bench_render.py [--batch 64] [--frames 1800] [--runs 5]``.
"""

import argparse

from frappe_jax import _env

_env.apply_speed_settings()

import jax.numpy as jnp
import numpy as np
from _common import emit_json, print_table, time_jitted

from frappe_jax.body import builtin_body_model, forward
from frappe_jax.render import default_camera, encode, encoder_params, render

RENDER_TARGET_FPS = 500.0


def posed_vertices(model, frames: int, seed: int = 0):
  """``(frames, V, 3)`` world vertices: standing, random joint rotations (0.3 rad), feet on the floor."""
  rng = np.random.default_rng(seed)
  pose = rng.normal(0.0, 0.3, (frames, 24, 3)).astype(np.float32)
  pose[:, 0] = [np.pi / 2, 0.0, 0.0]
  vertices = forward(model, jnp.zeros(10), jnp.asarray(pose)).vertices
  return vertices - jnp.asarray([0.0, 0.0, 1.0]) * jnp.min(vertices[..., 2], -1)[:, None, None]


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--frames", type=int, default=1800)
  parser.add_argument("--runs", type=int, default=5)
  args = parser.parse_args(argv)

  model = builtin_body_model()
  camera = default_camera()
  params = encoder_params()
  rows, figures = [], {}
  for frames in (args.batch, args.frames):
    vertices = posed_vertices(model, frames)
    images = render(vertices, model.faces, camera)
    cases = {
      "render": (lambda v: render(v, model.faces, camera), vertices),
      "encode": (lambda f: encode(params, f), images),
      "render+encode": (lambda v: encode(params, render(v, model.faces, camera)), vertices),
    }
    for name, (fn, x) in cases.items():
      t = time_jitted(fn, x, runs=args.runs)
      fps = frames / t["median_s"]
      rows.append([name, frames, t["compile_s"], t["median_s"], fps])
      figures[f"{name}_{frames}_fps"] = fps
      figures[f"{name}_{frames}_median_s"] = t["median_s"]
  print_table(["case", "frames", "compile s", "median s", "frames/s"], rows)
  figures["render_target_fps"] = RENDER_TARGET_FPS
  figures["render_meets_target"] = figures[f"render_{args.batch}_fps"] >= RENDER_TARGET_FPS
  emit_json("bench_render", figures)


if __name__ == "__main__":
  main()
