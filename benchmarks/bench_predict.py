"""Prediction speed: offline frames/s of ``predict`` and the live per-frame latency of ``Streaming``.

For the ``small`` PressureNet and FRAPPE at the paper's 160 x 120 mat (``motionpro_paper``), with
2048-wide image features for FRAPPE (the release's HRNet width) and the ``small`` configs'
windows (20 frames, evaluation stride 10, 64 windows per batch). The weights are untrained (speed
does not depend on them): each work directory holds a step-0 checkpoint, its ``config.json`` and
``run.json``, so ``predict`` and ``Streaming`` load them exactly as a trained run. The recording
is random readings and features (SYNTHETIC, speed only).

- offline: ``predict`` on a folder with one recording of ``--frames`` frames (reading the files,
  sliding and stitching the windows, the body model, writing ``pred_smpl.npz``), median of warm
  runs; frames/s = frames / median.
- live: ``Streaming.push`` one frame at a time after a warm-up; the median and 99th percentile of
  the per-frame wall time over ``--pushes`` frames. The target is 30 fps with a 99th percentile
  under 33 ms.

Run: ``python benchmarks/bench_predict.py [--frames 600] [--pushes 300] [--runs 5]``.
"""

import argparse
import os
import statistics
import tempfile
import time

from frappe_jax import _env

_env.apply_speed_settings()

import numpy as np  # noqa: E402
from _common import emit_json, print_table, time_runs  # noqa: E402
from frappe_jax.configs._base import base_config  # noqa: E402

from frappe_jax import mat, predict, train  # noqa: E402
from frappe_jax.data import pipeline  # noqa: E402
from frappe_jax.models import build_model  # noqa: E402
from frappe_jax.train import runinfo  # noqa: E402

GEOMETRY = mat.get_geometry("motionpro_paper")
FEATURE_DIM = 2048
TARGET_MS = 1000.0 / 30


def untrained_workdir(workdir, kind) -> None:
  """A work directory as ``train`` leaves it, with the step-0 state of the ``small`` model."""
  config = base_config(kind, "small")
  config.init_pose = "fallback"
  model = build_model(config.model)
  inputs = {"pressure": np.zeros((1, *GEOMETRY.shape), np.uint8)}
  if kind == "frappe":
    inputs["image_features"] = np.zeros((1, FEATURE_DIM), np.float32)
  example = pipeline.random_batch(
    1, config.data.window, GEOMETRY.shape, feature_dim=FEATURE_DIM if kind == "frappe" else None
  )
  variables = train.init_variables(model, example, config.train.seed)
  optimizer = train.make_optimizer(config.optim, config.train.num_steps, variables["params"])
  state = train.create_state(variables, optimizer, train.data_mesh(), config.loss.weights)
  with train.Checkpoints(workdir, config.train.best_metric) as checkpoints:
    checkpoints.save(0, state)
  train.save_config(config, workdir)
  dataset = pipeline.InMemoryDataset([inputs], GEOMETRY)  # what run_info reads: the inputs
  runinfo.save_run_info(workdir, runinfo.run_info(config, dataset, train.load_body("builtin")))


def recording(folder, frames, kind, rng) -> tuple[np.ndarray, np.ndarray | None]:
  os.makedirs(folder)
  pressure = rng.integers(0, 256, (frames, *GEOMETRY.shape), dtype=np.uint8)
  np.savez(os.path.join(folder, "pressure.npz"), pressure=pressure)
  features = None
  if kind == "frappe":
    features = rng.normal(size=(frames, FEATURE_DIM)).astype(np.float32)
    np.save(os.path.join(folder, "feature_hrnet.npy"), features)
  return pressure, features


def bench(kind, args, tmp, rng) -> dict:
  work = os.path.join(tmp, f"run_{kind}")
  untrained_workdir(work, kind)
  data = os.path.join(tmp, f"rec_{kind}")
  pressure, features = recording(os.path.join(data, "seq"), args.frames, kind, rng)
  out = os.path.join(tmp, f"out_{kind}")
  quiet = dict(betas=np.zeros(10), progress=False, log=lambda _: None)
  start = time.perf_counter()
  predict.predict(work, data, out, **quiet)  # loads, compiles
  first_s = time.perf_counter() - start
  offline = time_runs(lambda: predict.predict(work, data, out, **quiet), runs=args.runs, warmup=0)

  stream = predict.Streaming(work)
  image = None if features is None else features
  start = time.perf_counter()
  stream.push(pressure[0], None if image is None else image[0])
  stream_compile_s = time.perf_counter() - start
  for f in range(1, 2 * stream.window):  # warm: through the filling phase and past it
    stream.push(pressure[f], None if image is None else image[f])
  times = []
  for i in range(args.pushes):
    f = (2 * stream.window + i) % args.frames
    start = time.perf_counter()
    stream.push(pressure[f], None if image is None else image[f])
    times.append(time.perf_counter() - start)
  ms = np.array(times) * 1000
  return {
    "kind": kind,
    "frames": args.frames,
    "offline_first_call_s": first_s,
    "offline_median_s": offline["median_s"],
    "offline_frames_per_s": args.frames / offline["median_s"],
    "stream_first_push_s": stream_compile_s,
    "stream_median_ms": float(statistics.median(ms)),
    "stream_p99_ms": float(np.percentile(ms, 99)),
    "stream_fps": 1000.0 / float(statistics.median(ms)),
    "live_target_met": bool(np.percentile(ms, 99) < TARGET_MS),
  }


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--frames", type=int, default=600, help="frames of the offline recording")
  parser.add_argument("--pushes", type=int, default=300, help="timed streaming frames")
  parser.add_argument("--runs", type=int, default=5, help="timed offline runs")
  parser.add_argument("--kinds", default="pressure,frappe")
  args = parser.parse_args()
  rng = np.random.default_rng(0)
  with tempfile.TemporaryDirectory() as tmp:
    results = [bench(kind, args, tmp, rng) for kind in args.kinds.split(",")]
  print(
    f"small models, {GEOMETRY.rows} x {GEOMETRY.cols} frames, window 20, untrained weights "
    "(SYNTHETIC inputs, speed only); target live: 30 fps with p99 < 33 ms"
  )
  print_table(
    [
      "model",
      "offline frames/s",
      "offline s",
      "first call s",
      "live median ms",
      "live p99 ms",
      "live fps",
      "target met",
    ],
    [
      [
        r["kind"],
        r["offline_frames_per_s"],
        r["offline_median_s"],
        r["offline_first_call_s"],
        r["stream_median_ms"],
        r["stream_p99_ms"],
        r["stream_fps"],
        "yes" if r["live_target_met"] else "no",
      ]
      for r in results
    ],
  )
  emit_json("bench_predict", {"results": results})


if __name__ == "__main__":
  main()
