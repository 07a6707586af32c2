"""Seeds trained together against the same seeds trained apart: wall time with compile.

``frappe-jax reproduce`` used to train every seed of a row in its own process, each compiling
its own programs; ``train --seeds K`` (and ``reproduce`` now) trains the K seeds in one process by
one compiled program (``train.train_seeds``: the train step vmapped over a seed axis). For K = 1,
2, 4 (``--ks``) this times, from outside, each as a user runs it:

- ``apart``: K ``frappe-jax train --config reproduce:ROW,small,SEED,STEPS`` processes one after
  another (``reproduce --jobs 1`` before), sharing a persistent compilation cache that starts
  empty, so the first compiles and the others are served by it;
- ``together``: one ``frappe-jax train --config reproduce:ROW,small,0,STEPS --seeds K`` process
  with its own empty cache.

Both include the interpreter's start, the data, compiling, the steps and every evaluation; the
data are the quickstart's (``configs/quickstart.py``: SYNTHETIC, 6 subjects on its 40 x 30 mat,
``--seconds`` per motion), generated once. ``speedup`` is apart over together.

Run: ``python benchmarks/bench_seeds.py [--row pressure_only] [--steps 60] [--ks 1,2,4]``.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

from frappe_jax import _env

_env.apply_speed_settings()

from _common import emit_json, machine, print_table  # noqa: E402
from frappe_jax.configs import quickstart as experiment  # noqa: E402

from frappe_jax import body, mat  # noqa: E402
from frappe_jax.data import prepare  # noqa: E402
from frappe_jax.data.synthetic import generate_dataset  # noqa: E402


def quickstart_data(root, seconds) -> str:
  """The quickstart's SYNTHETIC dataset, prepared: ``root/prepared``."""
  rows, cols, cell = experiment.GEOMETRY
  model = body.builtin_body_model()
  generate_dataset(
    os.path.join(root, "raw"),
    num_subjects=experiment.SUBJECTS,
    seconds=seconds,
    geometry=mat.centered_geometry(rows, cols, cell, name=f"quickstart_{rows}x{cols}"),
    body_model=model,
    frames=False,
    features=True,
  )
  prepared = os.path.join(root, "prepared")
  prepare(os.path.join(root, "raw"), prepared, body_model=model, out=lambda *_: None)
  return prepared


def timed_train(args, cache, workdir) -> float:
  """Seconds of one ``frappe-jax train ARGS`` process with the persistent cache at ``cache``."""
  env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
  start = time.perf_counter()
  proc = subprocess.run(
    [sys.executable, "-m", "frappe_jax.cli", "train", "--workdir", workdir, *args],
    env=env,
    capture_output=True,
    text=True,
  )
  seconds = time.perf_counter() - start
  if proc.returncode:
    raise RuntimeError(f"frappe-jax train {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
  return seconds


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--row", default="pressure_only", help="a configs/reproduce.py row")
  parser.add_argument("--steps", type=int, default=60, help="training steps per seed")
  parser.add_argument("--ks", default="1,2,4", help="seed counts, comma-separated")
  parser.add_argument("--seconds", type=float, default=1.5, help="seconds per synthetic motion")
  args = parser.parse_args()
  ks = [int(k) for k in args.ks.split(",")]

  def config(seed):
    return f"reproduce:{args.row},small,{seed},{args.steps}"

  with tempfile.TemporaryDirectory(prefix="bench_seeds_") as root:
    data = quickstart_data(root, args.seconds)
    rows = []
    for k in ks:
      cache = os.path.join(root, f"cache-apart-{k}")
      apart = sum(
        timed_train(
          ["--config", config(seed), "--data", data], cache, os.path.join(root, f"apart-{k}-{seed}")
        )
        for seed in range(k)
      )
      together = timed_train(
        ["--config", config(0), "--data", data, "--seeds", str(k)],
        os.path.join(root, f"cache-together-{k}"),
        os.path.join(root, f"together-{k}"),
      )
      rows.append({"K": k, "apart_s": apart, "together_s": together, "speedup": apart / together})
      print(f"K = {k}: apart {apart:.1f} s, together {together:.1f} s", flush=True)
  load = machine()["load_avg_1min"]
  print(f"{args.row} at size small, {args.steps} steps per seed, quickstart data (load {load:.1f})")
  print_table(
    ["K", "apart (s)", "together (s)", "speedup"],
    [[r["K"], r["apart_s"], r["together_s"], f"{r['speedup']:.2f}x"] for r in rows],
  )
  emit_json("bench_seeds", {"row": args.row, "steps": args.steps, "rows": rows})


if __name__ == "__main__":
  main()
