"""Synthetic generator speed: one 1800-frame (60 s) sequence with all streams, written to disk.

"All streams" = pressure, SMPL parameters, keypoints, contact labels, rendered frames and encoder
features, through ``generate_dataset`` (1 subject, 1 motion), files included. Cold = the first run
in a fresh process with an empty compilation cache (imports, model build and every compile
included), measured in a subprocess; warm = later runs in this process (median of ``--runs``).
Also timed warm: the same without frames and features (what the generator itself costs), and the
render and encode steps alone.

Targets (issue 3, item 4): all streams <= 10 s warm and <= 25 s cold on 2 cores.

Run: ``python benchmarks/bench_synth.py [--seconds 60] [--runs 5] [--motion walk]``.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

from frappe_jax import _env

_env.apply_speed_settings()

import numpy as np
from _common import emit_json, print_table, time_runs

WARM_TARGET_S, COLD_TARGET_S = 10.0, 25.0
TARGET_FRAMES = 1800  # the targets hold for this length; other lengths report no verdict


def run_once(seconds, motion, frames, features):
  """Generate one sequence into a temporary folder; returns the wall time (s)."""
  from frappe_jax.data import synthetic

  with tempfile.TemporaryDirectory() as tmp:
    start = time.perf_counter()
    synthetic.generate_dataset(
      tmp,
      num_subjects=1,
      seconds=seconds,
      motions=[motion],
      seed=0,
      frames=frames,
      features=features,
    )
    return time.perf_counter() - start


def cold(seconds, motion) -> float:
  """Wall time of a fresh interpreter with an empty compilation cache doing one full run."""
  with tempfile.TemporaryDirectory() as cache:
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache)
    here = os.path.dirname(os.path.abspath(__file__))
    code = (
      "import time; t = time.perf_counter()\n"
      "from frappe_jax import _env; _env.apply_speed_settings()\n"
      f"import sys; sys.path.insert(0, {here!r})\n"
      "import bench_synth\n"
      f"bench_synth.run_once({seconds!r}, {motion!r}, True, True)\n"
      "print(time.perf_counter() - t)\n"
    )
    out = subprocess.run(
      [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def main():
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--seconds", type=float, default=60.0)
  ap.add_argument("--runs", type=int, default=5)
  ap.add_argument("--motion", default="walk")
  args = ap.parse_args()
  frames = round(args.seconds * 30)

  cold_s = cold(args.seconds, args.motion)
  all_streams = time_runs(lambda: run_once(args.seconds, args.motion, True, True), runs=args.runs)
  pressure_only = time_runs(
    lambda: run_once(args.seconds, args.motion, False, False), runs=args.runs
  )

  from frappe_jax import body, render
  from frappe_jax.data import synthetic

  model = body.builtin_body_model()
  subject = synthetic.sample_subject(np.random.default_rng(0), model)
  motion = synthetic.MOTIONS[args.motion]
  params = motion.sample(np.random.default_rng(1))
  seq = synthetic.generate_sequence(
    subject, motion, params, seed=0, body_model=model, seconds=args.seconds, frames=True
  )
  enc = render.encoder_params(0)
  chunk = synthetic.CHUNK
  encode = time_runs(
    lambda: [
      np.asarray(render.encode(enc, seq["frames"][i : i + chunk])) for i in range(0, frames, chunk)
    ],
    runs=args.runs,
  )

  warm = all_streams["median_s"]
  rows = [
    (
      "all streams, cold (fresh process, empty cache)",
      frames,
      cold_s,
      frames / cold_s,
      COLD_TARGET_S,
    ),
    ("all streams, warm", frames, warm, frames / warm, WARM_TARGET_S),
    (
      "no frames/features, warm",
      frames,
      pressure_only["median_s"],
      frames / pressure_only["median_s"],
      None,
    ),
    (
      "render = all - no-frames - encode, warm",
      frames,
      warm - pressure_only["median_s"] - encode["median_s"],
      None,
      None,
    ),
    ("encode only, warm", frames, encode["median_s"], frames / encode["median_s"], None),
  ]
  print_table(["case", "frames", "seconds", "frames/s", "target s"], rows)
  emit_json(
    "synth",
    {
      "frames": frames,
      "motion": args.motion,
      "cold_s": cold_s,
      "warm_s": warm,
      "warm_no_frames_s": pressure_only["median_s"],
      "encode_s": encode["median_s"],
      "warm_target_s": WARM_TARGET_S,
      "cold_target_s": COLD_TARGET_S,
      "warm_ok": warm <= WARM_TARGET_S if frames == TARGET_FRAMES else None,
      "cold_ok": cold_s <= COLD_TARGET_S if frames == TARGET_FRAMES else None,
    },
  )


if __name__ == "__main__":
  main()
