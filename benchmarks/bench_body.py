"""Body-model throughput: ``joints_only`` and full ``forward``, forward and forward+backward.

Batch 1280 frames (64 windows x 20 frames, FRAPPE's training step) on the built-in model and on a
6890-vertex SMPL-layout model of random arrays; with torch and smplx installed, the same bodies
(written to a temporary ``SMPL_NEUTRAL.pkl``) and the same batch through ``smplx.SMPL``, float32
on both sides. Backward is the gradient with respect to pose and transl of a scalar loss: the sum
of squared joints for ``joints_only``, of squared vertices plus squared 45 joints for the full path.

Targets: full forward+backward >= 3x smplx's frames/s on the same CPU (aim 5x); ``joints_only``
forward+backward >= 50x the full forward+backward.

Run: ``python benchmarks/bench_body.py [--batch 1280] [--runs 5] [--quick]``.
"""

import argparse
import contextlib
import io
import os
import pickle
import sys
import tempfile

from frappe_jax import _env

_env.apply_speed_settings()  # before JAX is imported (docs/design.md#speed-settings)

import jax
import jax.numpy as jnp
import numpy as np
from _common import (
  compile_jitted,
  emit_json,
  import_torch,
  jitted_call,
  print_table,
  time_round_robin,
)

from frappe_jax.body import (
  SMPL_PARENTS,
  builtin_body_model,
  forward,
  joints_only,
  load_body_model,
)

INSTALL_HINT = (
  "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu && pip install smplx"
)
FULL_VS_SMPLX_TARGET, FULL_VS_SMPLX_AIM = 3.0, 5.0
JOINTS_VS_FULL_TARGET = 50.0
# smplx's vertex_ids keys in the order of its 21 extra joints (= BodyModel.landmark_ids order).
SMPLX_LANDMARK_KEYS = (
  "nose",
  "reye",
  "leye",
  "rear",
  "lear",
  "LBigToe",
  "LSmallToe",
  "LHeel",
  "RBigToe",
  "RSmallToe",
  "RHeel",
  "lthumb",
  "lindex",
  "lmiddle",
  "lring",
  "lpinky",
  "rthumb",
  "rindex",
  "rmiddle",
  "rring",
  "rpinky",
)


def random_smpl_arrays(seed: int = 0, num_vertices: int = 6890) -> dict:
  """SMPL ``.pkl`` contents of random arrays (SMPL's keys, shapes and tree; not a body)."""
  rng = np.random.default_rng(seed)
  v = num_vertices
  weights = rng.random((v, 24)) ** 8  # a few dominant joints per vertex, like skin weights
  jreg = rng.random((24, v)) * (rng.random((24, v)) < 0.01)
  return {
    "v_template": rng.normal(scale=0.3, size=(v, 3)),
    "shapedirs": rng.normal(scale=0.01, size=(v, 3, 10)),
    "posedirs": rng.normal(scale=0.01, size=(v, 3, 207)),
    "J_regressor": jreg / jreg.sum(1, keepdims=True),
    "weights": weights / weights.sum(1, keepdims=True),
    "kintree_table": np.stack([np.array((2**32 - 1,) + SMPL_PARENTS[1:]), np.arange(24)]),
    "f": rng.integers(0, v, size=(2 * v, 3)).astype(np.uint32),
  }


def model_arrays(model) -> dict:
  """A ``BodyModel`` as SMPL ``.pkl`` contents, so smplx runs the very same body."""
  return {
    "v_template": np.asarray(model.v_template),
    "shapedirs": np.asarray(model.shapedirs),
    "posedirs": np.asarray(model.posedirs),
    "J_regressor": np.asarray(model.J_regressor),
    "weights": np.asarray(model.weights),
    "kintree_table": np.stack([np.array(model.parents), np.arange(24)]),
    "f": np.asarray(model.faces).astype(np.uint32),
  }


def write_smpl_pkl(arrays: dict, directory: str) -> str:
  path = os.path.join(directory, "SMPL_NEUTRAL.pkl")
  with open(path, "wb") as f:
    pickle.dump(arrays, f, protocol=2)
  return path


def import_smplx():
  """``(torch, smplx)``, or None (with the install hint printed) when either is missing."""
  try:
    torch = import_torch()  # first: it sets how torch's threads wait before smplx loads torch
    import smplx
  except ImportError as e:
    print(f"torch/smplx not importable ({e}); skipping the smplx rows. Install: {INSTALL_HINT}")
    return None
  return torch, smplx


def inputs(batch: int, num_betas: int, seed: int = 1):
  rng = np.random.default_rng(seed)
  return (
    rng.normal(size=(batch, num_betas)).astype(np.float32),
    rng.normal(scale=0.4, size=(batch, 24, 3)).astype(np.float32),
    rng.normal(size=(batch, 3)).astype(np.float32),
  )


def joints_loss(model, betas, pose, transl):
  return jnp.sum(joints_only(model, betas, pose, transl) ** 2)


def full_loss(model, betas, pose, transl):
  out = forward(model, betas, pose, transl, num_joints=45)
  return jnp.sum(out.vertices**2) + jnp.sum(out.joints**2)


def our_cases(model, args_np) -> tuple[dict, dict]:
  """``(calls, compile_s)`` keyed by ``(path, pass)``: warm compiled calls and their compile times."""
  args = (model,) + tuple(jnp.asarray(a) for a in args_np)
  grad = jax.value_and_grad  # gradient w.r.t. pose and transl (argnums 2, 3)
  fns = {
    ("joints_only", "fwd"): lambda m, b, p, t: joints_only(m, b, p, t),
    ("joints_only", "fwd+bwd"): grad(joints_loss, argnums=(2, 3)),
    ("full", "fwd"): lambda m, b, p, t: forward(m, b, p, t, num_joints=45),
    ("full", "fwd+bwd"): grad(full_loss, argnums=(2, 3)),
  }
  calls, compile_s = {}, {}
  for key, fn in fns.items():
    compiled, compile_s[key] = compile_jitted(fn, *args)
    calls[key] = jitted_call(compiled, *args)
  return calls, compile_s


def smplx_cases(torch, smplx, arrays: dict, landmark_ids, args_np) -> dict:
  """smplx's full forward and forward+backward of the same body, keyed by ``(path, pass)``."""
  betas, pose, transl = (torch.from_numpy(a) for a in args_np)
  batch = pose.shape[0]
  with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
    # smplx prints a warning for files with 10 shape directions; the body is what counts.
    body = smplx.create(
      write_smpl_pkl(arrays, tmp),
      model_type="smpl",
      gender="neutral",
      batch_size=batch,
      vertex_ids=dict(zip(SMPLX_LANDMARK_KEYS, landmark_ids)),
    )
  body.requires_grad_(False)
  orient, body_pose = pose[:, 0].contiguous(), pose[:, 1:].reshape(batch, 69).contiguous()

  def fwd():
    with torch.no_grad():
      body(betas=betas, global_orient=orient, body_pose=body_pose, transl=transl)

  def fwd_bwd():
    o, p, t = (x.detach().requires_grad_(True) for x in (orient, body_pose, transl))
    out = body(betas=betas, global_orient=o, body_pose=p, transl=t)
    (out.vertices.square().sum() + out.joints.square().sum()).backward()

  return {("full", "fwd"): fwd, ("full", "fwd+bwd"): fwd_bwd}


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--batch", type=int, default=1280, help="frames per batch (64 windows x 20)")
  parser.add_argument("--runs", type=int, default=5, help="timed warm runs per row (>= 5)")
  parser.add_argument("--quick", action="store_true", help="smoke run: batch 40")
  args = parser.parse_args(argv)
  if args.runs < 5 or args.batch < 1:
    parser.error("--runs must be >= 5 and --batch >= 1")
  batch = 40 if args.quick else args.batch
  libs = import_smplx()
  builtin = builtin_body_model()
  rows, figures = [], {"batch": batch, "runs": args.runs, "dtype": "float32", "models": {}}
  with tempfile.TemporaryDirectory() as tmp:
    random_model = load_body_model(write_smpl_pkl(random_smpl_arrays(), tmp))
  models = {"builtin": builtin, "random6890": random_model}
  for name, model in models.items():
    print(f"{name}: {model.num_vertices} vertices ...", file=sys.stderr, flush=True)
    args_np = inputs(batch, model.num_betas)
    ours, compile_s = our_cases(model, args_np)
    calls = {(p, d, "frappe_jax"): fn for (p, d), fn in ours.items()}
    if libs is not None:
      theirs = smplx_cases(*libs, model_arrays(model), model.landmark_ids, args_np)
      calls.update({(p, d, "smplx"): fn for (p, d), fn in theirs.items()})
    # Alternating the rows makes the ratios fair when other users load the machine.
    results = time_round_robin(calls, runs=args.runs)
    for (p, d, lib), r in results.items():
      r["compile_s"] = compile_s.get((p, d)) if lib == "frappe_jax" else None
    fig = {}
    for (path, direction, lib), r in results.items():
      ref = results.get(("full", direction, "smplx"))
      ratio = None if ref is None or lib == "smplx" else ref["median_s"] / r["median_s"]
      fps = batch / r["median_s"]
      ms, cpu_ms = 1e3 * r["median_s"], 1e3 * r["cpu_median_s"]
      rows.append([name, path, direction, lib, ms, cpu_ms, fps, r["compile_s"], ratio])
      fig[f"{lib}/{path}/{direction}"] = {
        "ms_per_batch": ms,
        "frames_per_s": fps,
        "compile_s": r["compile_s"],
        "ms_runs": [1e3 * t for t in r["runs_s"]],
        "cpu_ms": cpu_ms,
        "ratio_vs_smplx_full": ratio,
      }
    full_bwd = results[("full", "fwd+bwd", "frappe_jax")]["median_s"]
    speedup = full_bwd / results[("joints_only", "fwd+bwd", "frappe_jax")]["median_s"]
    fig["joints_only_speedup_vs_full_fwd_bwd"] = speedup
    fig["joints_only_speedup_target_met"] = speedup >= JOINTS_VS_FULL_TARGET
    if libs is not None:
      ratio = results[("full", "fwd+bwd", "smplx")]["median_s"] / full_bwd
      fig["ratio_full_fwd_bwd_vs_smplx"] = ratio
      fig["ratio_full_fwd_bwd_vs_smplx_target_met"] = ratio >= FULL_VS_SMPLX_TARGET
      fig["ratio_full_fwd_bwd_vs_smplx_aim_met"] = ratio >= FULL_VS_SMPLX_AIM
    fig["num_vertices"] = model.num_vertices
    figures["models"][name] = fig
  print()
  # "cpu ms": the process's CPU time per batch (all threads), steadier than wall time when others
  # share the machine; the targets are judged on wall time (frames/s).
  headers = ["model", "path", "pass", "library", "ms/batch", "cpu ms", "frames/s", "compile s"]
  print_table(headers + ["x smplx full"], rows)
  for name, fig in figures["models"].items():
    line = f"{name}: joints_only fwd+bwd = {fig['joints_only_speedup_vs_full_fwd_bwd']:.1f}x full"
    line += f" fwd+bwd (target >= {JOINTS_VS_FULL_TARGET:g}x)"
    if "ratio_full_fwd_bwd_vs_smplx" in fig:
      line += f"; full fwd+bwd = {fig['ratio_full_fwd_bwd_vs_smplx']:.2f}x smplx"
      line += f" (target >= {FULL_VS_SMPLX_TARGET:g}x, aim {FULL_VS_SMPLX_AIM:g}x)"
    print(line)
  figures["smplx"] = "measured" if libs is not None else f"skipped: {INSTALL_HINT}"
  emit_json("bench_body", figures)


if __name__ == "__main__":
  main()
