"""Input-pipeline throughput: training windows per second at batch 64 from a prepared dataset.

A generated 200-frame sequence is tiled into a temporary prepared dataset of ``--frames`` frames
(default 50,000, in sequences of 500 frames, one in ten in the val split) at the real mat shape,
160 x 120 uint8 pressure, and read back through ``make_train_iterator`` (windows of 20, stride
20, shuffled, endless) for several reader-thread counts and with worker processes, then with
2048-d float32 image features (fusion training) and through ``make_eval_windows`` (stride 10).
The page cache is warmed first: the figures are for data in memory, not for the disk.

Each run pulls ``--batches`` batches; the figure is the median over ``--runs`` warm runs (after
one warm-up run) of the windows per second of a run. Target: at least 2000 windows/s on 2 cores.

Run: ``python benchmarks/bench_pipeline.py [--frames 50000] [--batches 100] [--runs 5]
[--workers 2] [--quick]``.
"""

import argparse
import inspect
import json
import os
import tempfile

from frappe_jax import _env

_env.apply_speed_settings()

import numpy as np  # noqa: E402
from _common import emit_json, print_table, time_runs  # noqa: E402

from frappe_jax.data import pipeline  # noqa: E402
from frappe_jax.mat import get_geometry  # noqa: E402

TARGET_WINDOWS_S = 2000.0
BATCH = 64
SEQ_LEN, BASE_LEN = 500, 200
DEFAULT_THREADS = inspect.signature(pipeline.make_train_dataset).parameters["read_threads"].default


def _write(root, name, shape, dtype, fill) -> None:
  """``<root>/<name>.npy`` of ``shape``, rows filled chunk by chunk by ``fill(first, n)``."""
  out = np.lib.format.open_memmap(os.path.join(root, f"{name}.npy"), "w+", dtype, shape)
  for first in range(0, shape[0], 10_000):
    n = min(10_000, shape[0] - first)
    out[first : first + n] = fill(first, n)
  out.flush()
  del out


def write_dataset(root, num_frames, feature_dim=None, share=None) -> None:
  """A prepared dataset (docs/data.md#the-prepared-form) tiling one generated sequence to
  ``num_frames``.

  ``share``: a dataset directory whose arrays are linked instead of written again.
  """
  rng = np.random.default_rng(0)
  geometry = get_geometry("motionpro_paper")
  num_seq = -(-num_frames // SEQ_LEN)
  num_frames = num_seq * SEQ_LEN
  os.makedirs(root, exist_ok=True)

  def tiled(base):
    return lambda first, n: base[(first + np.arange(n)) % BASE_LEN]

  frame_arrays = {
    "pressure": rng.integers(0, 256, (BASE_LEN, *geometry.shape), dtype=np.uint8),
    "theta": rng.normal(size=(BASE_LEN, 24, 3)).astype(np.float32),
    "transl": rng.normal(size=(BASE_LEN, 3)).astype(np.float32),
    "joints": rng.normal(size=(BASE_LEN, 24, 3)).astype(np.float32),
    "contact": rng.integers(0, 2, (BASE_LEN, 10), dtype=np.uint8),
  }
  if feature_dim:
    frame_arrays["image_features"] = rng.normal(size=(BASE_LEN, feature_dim)).astype(np.float32)
  for name, base in frame_arrays.items():
    if share and name != "image_features":
      os.symlink(os.path.join(share, f"{name}.npy"), os.path.join(root, f"{name}.npy"))
    else:
      _write(root, name, (num_frames, *base.shape[1:]), base.dtype, tiled(base))
  for name, tail in (("betas", (10,)), ("mass", ()), ("cam_R", (3, 3)), ("cam_T", (3,))):
    np.save(os.path.join(root, f"{name}.npy"), rng.normal(size=(num_seq, *tail)).astype(np.float32))
  index = {
    "format": pipeline.FORMAT,
    "version": pipeline.VERSION,
    "num_frames": num_frames,
    "sequences": [
      {
        "name": f"bench/{i:04d}",
        "subject": f"p{i % 10}",
        "motion": f"m{i}",
        "split": "val" if i % 10 == 9 else "train",
        "offset": i * SEQ_LEN,
        "length": SEQ_LEN,
      }
      for i in range(num_seq)
    ],
    "geometry": geometry.to_dict(),
    "body_model": {"name": "builtin", "sha256": ""},
    "synthetic": True,
    "model_mismatch": False,
    "feature_dim": feature_dim,
    "frame_shape": None,
    "max_keypoint_deviation_m": None,
    "source": "bench_pipeline (tiled)",
  }
  with open(os.path.join(root, "index.json"), "w") as f:
    json.dump(index, f)


def warm_page_cache(root) -> None:
  for name in sorted(os.listdir(root)):
    with open(os.path.join(root, name), "rb") as f:
      while f.read(1 << 24):
        pass


def measure(batches_iter, num_batches, runs) -> dict:
  """Windows/s of ``runs`` warm runs of ``num_batches`` batches each (plus one warm-up run)."""

  def pull():
    for _ in range(num_batches):
      b = next(batches_iter)
    assert b["pressure"].dtype == np.uint8 and b["pressure"].shape[0] == BATCH

  timing = time_runs(pull, runs=runs, warmup=1)
  per_run = sorted(num_batches * BATCH / t for t in timing["runs_s"])
  return {
    "windows_s": num_batches * BATCH / timing["median_s"],
    "min_windows_s": per_run[0],
    "max_windows_s": per_run[-1],
  }


def endless(ds):
  """Batches of a finite ``MapDataset`` over and over (evaluation passes back to back)."""
  while True:
    yield from ds


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--frames", type=int, default=50_000)
  parser.add_argument("--batches", type=int, default=100, help="batches per timed run")
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument(
    "--threads",
    type=int,
    nargs="+",
    default=[1, 2, 4, 8],
    help="reader-thread counts to time (read ahead: 8 batches or the count)",
  )
  parser.add_argument("--workers", type=int, default=2, help="also time this many processes")
  parser.add_argument("--features", type=int, default=2048, help="0: skip the fusion row")
  parser.add_argument("--quick", action="store_true", help="10,000 frames, 20 batches per run")
  args = parser.parse_args()
  if args.quick:
    args.frames, args.batches = 10_000, 20

  rows, figures = [], {}
  with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
    plain = os.path.join(tmp, "pressure")
    write_dataset(plain, args.frames)
    datasets = {"pressure": plain}
    if args.features:
      fused = os.path.join(tmp, "fusion")
      write_dataset(fused, args.frames, feature_dim=args.features, share=plain)
      datasets["fusion"] = fused
    for root in datasets.values():
      warm_page_cache(root)
    ds = pipeline.PreparedDataset(plain)
    num_windows = len(pipeline.WindowSource(ds))
    print(
      f"{ds.num_frames} frames, {len(ds.sequences)} sequences, {num_windows} train windows "
      f"of 20 at stride 20; batch {BATCH}; {args.runs} runs of {args.batches} batches"
    )

    configs = [("pressure", "train", t, 0) for t in args.threads]
    if args.workers:
      configs.append(("pressure", "train", DEFAULT_THREADS, args.workers))
    if args.features:
      configs.append(("fusion", "train", DEFAULT_THREADS, 0))
    configs.append(("pressure", "eval", None, 0))
    for data, mode, threads, workers in configs:
      if mode == "train":
        it = pipeline.make_train_iterator(
          datasets[data],
          batch_size=BATCH,
          read_threads=threads,
          read_buffer=max(8, threads),
          worker_count=workers,
        )
      else:
        it = endless(pipeline.make_eval_windows(datasets[data], batch_size=BATCH))
      try:
        out = measure(it, args.batches, args.runs)
      finally:
        if hasattr(it, "close"):
          it.close()
      label = f"{data}_{mode}" + (f"_t{threads}_w{workers}" if mode == "train" else "")
      figures[label] = out
      rows.append(
        [
          data,
          mode,
          threads if threads is not None else "default",
          workers,
          out["windows_s"],
          out["min_windows_s"],
          out["max_windows_s"],
          out["windows_s"] / BATCH,
        ]
      )

  print_table(
    ["data", "mode", "threads", "workers", "windows/s (median)", "min", "max", "batches/s"], rows
  )
  best = max(v["windows_s"] for k, v in figures.items() if k.startswith("pressure_train"))
  print(
    f"best pressure-only training rate {best:.0f} windows/s; target >= {TARGET_WINDOWS_S:.0f}: "
    f"{'met' if best >= TARGET_WINDOWS_S else 'NOT met'}"
  )
  emit_json(
    "pipeline",
    {
      "frames": ds.num_frames,
      "batch": BATCH,
      "batches_per_run": args.batches,
      "runs": args.runs,
      "results": figures,
      "best_windows_s": best,
      "target_windows_s": TARGET_WINDOWS_S,
      "cpu_count": os.cpu_count(),
    },
  )


if __name__ == "__main__":
  main()
