"""Metric throughput: frappe_jax.metrics against NumPy vectorised over frames
(docs/design.md#benchmarks).

Three parts, float32 on both sides:

1. every joint-based column of the tables (MPJPE, LMPJPE, PMPJPE, LPMPJPE, GTraj, GMPJPE, Accel,
   WMPJPE, WAMPJPE, RTE, Jitter, WBCE) on ``--sequences`` x ``--frames`` x 24 joints (default
   50 x 20,000: a million frames). JAX runs ``joint_metrics``, one fused jitted pass per sequence;
   NumPy runs each metric vectorised over frames (batched ``np.linalg.svd`` for the per-frame
   Procrustes; a Python loop over the 100-frame segments for W/WA-MPJPE, as the references loop).
   Each metric is also timed alone on both sides (per-metric ratios); the NumPy total is the sum
   of its per-metric medians;
2. PVE and FS from SMPL parameters on ``--pve-sequences`` x ``--pve-frames`` (5 x 2,000) with the
   built-in body model: both sides run the forward pass (rotations, kinematics, skinning) and the
   two metrics;
3. discrete Fréchet distance on ``--frechet-segments`` 100-frame segments x 24 joints: JAX's
   anti-diagonal ``lax.scan`` against the same recurrence in NumPy, vectorised over the curves
   and along each anti-diagonal (the reference ``frdist`` is recursive Python and can't do 100
   points per curve in reasonable time).

Target: JAX >= 10x NumPy overall on part 1. Figures are medians of >= 5 warm runs (JAX is warmed
by its compile-time measurement; NumPy needs no warm-up); compile times are reported apart. Wall
times on a shared machine are noisy: the JSON line carries JAX's CPU times and the load average.

Run: ``python benchmarks/bench_metrics.py [--sequences 50] [--frames 20000] [--runs 5] [--quick]``.
"""

import argparse
import statistics
import time

from frappe_jax import _env

_env.apply_speed_settings()  # before JAX is imported (docs/design.md#speed-settings)

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit_json, print_table, time_runs

import frappe_jax.metrics as M
from frappe_jax.body import SMPL_PARENTS, builtin_body_model, forward

TARGET = 10.0
LOWER = list(M.LOWER_BODY)
CONTACT = list(M.CONTACT_JOINTS)


# --------------------------------------------------------------------------- NumPy baselines


def np_dist(a, b):
  return np.sqrt(np.sum(np.square(a - b), axis=-1))


def np_mpjpe(p, g, joints=None):
  p, g = p - p[:, :1], g - g[:, :1]
  if joints is not None:
    p, g = p[:, joints], g[:, joints]
  return np_dist(p, g).mean(-1) * 1000


def np_pa_mpjpe(p, g, joints=None):
  if joints is not None:
    p, g = p[:, joints], g[:, joints]
  mu_p, mu_g = p.mean(1, keepdims=True), g.mean(1, keepdims=True)
  x0, y0 = p - mu_p, g - mu_g
  c = np.einsum("tji,tjk->tik", y0, x0)
  u, _, vh = np.linalg.svd(c)
  sign = np.where(np.linalg.det(u) * np.linalg.det(vh) < 0, -1.0, 1.0).astype(p.dtype)
  u[:, :, 2] *= sign[:, None]
  r = u @ vh
  s = np.sum(r * c, axis=(1, 2)) / np.sum(x0 * x0, axis=(1, 2))
  aligned = s[:, None, None] * np.einsum("tik,tjk->tji", r, x0)
  return np_dist(aligned, y0).mean(-1) * 1000


def np_gtraj(p, g):
  return np_dist(p[:, 0], g[:, 0]) * 1000


def np_gmpjpe(p, g):
  return np_dist(p, g).mean(-1) * 1000


def np_accel(p, g):
  d = (p - p[:, :1]) - (g - g[:, :1])
  a = d[:-2] - 2 * d[1:-1] + d[2:]
  return np.sqrt(np.sum(a * a, -1)).mean(-1)[1:-1] * 900


def np_align(y, x, scale=True):
  """The ``align_pcl`` of docs/metrics.md#similarity-alignment-umeyama on ``(N, 3)``: ``s, R, t``
  with ``s R x + t ~ y``."""
  mu_y, mu_x = y.mean(0), x.mean(0)
  y0, x0 = y - mu_y, x - mu_x
  c = y0.T @ x0
  u, d, vh = np.linalg.svd(c)
  sign = np.array([1.0, 1.0, -1.0 if np.linalg.det(u) * np.linalg.det(vh) < 0 else 1.0], c.dtype)
  r = (u * sign) @ vh
  s = np.sum(d * sign) / np.sum(x0 * x0) if scale else 1.0
  return s, r, mu_y - s * r @ mu_x


def np_segments(p, g, first):
  out = []
  for s in range(0, len(g), 100):
    e = min(len(g), s + 100)
    fit = slice(s, min(s + 2, e)) if first else slice(s, e)
    sc, r, t = np_align(g[fit].reshape(-1, 3), p[fit].reshape(-1, 3))
    out.append(np_dist(sc * p[s:e] @ r.T + t, g[s:e]).mean(-1) * 1000)
  return np.concatenate(out)


def np_rte(p, g):
  _, r, t = np_align(g[:, 0], p[:, 0], scale=False)
  return np_dist(p[:, 0] @ r.T + t, g[:, 0]) * 1000


def np_jitter(p):
  j = p[3:] - 3 * p[2:-1] + 3 * p[1:-2] - p[:-3]
  return np.sqrt(np.sum(j * j, -1)).mean(-1) * (30.0**3 / 10)


def np_wbce(p, contact):
  return np.abs(p[:, CONTACT, 2])[contact] * 1000


NUMPY = {
  "mpjpe": lambda p, g, c: np_mpjpe(p, g),
  "lower_mpjpe": lambda p, g, c: np_mpjpe(p, g, LOWER),
  "pa_mpjpe": lambda p, g, c: np_pa_mpjpe(p, g),
  "lower_pa_mpjpe": lambda p, g, c: np_pa_mpjpe(p, g, LOWER),
  "gtraj": lambda p, g, c: np_gtraj(p, g),
  "gmpjpe": lambda p, g, c: np_gmpjpe(p, g),
  "accel": lambda p, g, c: np_accel(p, g),
  "wmpjpe": lambda p, g, c: np_segments(p, g, True),
  "wampjpe": lambda p, g, c: np_segments(p, g, False),
  "rte": lambda p, g, c: np_rte(p, g),
  "jitter": lambda p, g, c: np_jitter(p),
  "wbce": lambda p, g, c: np_wbce(p, c),
}
JAX = {
  "mpjpe": lambda p, g, c: M.mpjpe(p, g),
  "lower_mpjpe": lambda p, g, c: M.lower_body_mpjpe(p, g),
  "pa_mpjpe": lambda p, g, c: M.pa_mpjpe(p, g),
  "lower_pa_mpjpe": lambda p, g, c: M.lower_body_pa_mpjpe(p, g),
  "gtraj": lambda p, g, c: M.gtraj(p, g),
  "gmpjpe": lambda p, g, c: M.gmpjpe(p, g),
  "accel": lambda p, g, c: M.accel_error(p, g),
  "wmpjpe": lambda p, g, c: M.wmpjpe(p, g),
  "wampjpe": lambda p, g, c: M.wampjpe(p, g),
  "rte": lambda p, g, c: M.rte(p[:, 0], g[:, 0]),
  "jitter": lambda p, g, c: M.jitter(p),
  "wbce": lambda p, g, c: M.wbce(p, c, return_valid=True),
}


def np_rodrigues(aa):
  theta = np.linalg.norm(aa, axis=-1, keepdims=True)
  k = aa / np.maximum(theta, 1e-8)
  zero = np.zeros_like(k[..., 0])
  kx = np.stack(
    [zero, -k[..., 2], k[..., 1], k[..., 2], zero, -k[..., 0], -k[..., 1], k[..., 0], zero], -1
  ).reshape(k.shape[:-1] + (3, 3))
  s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
  return np.eye(3, dtype=aa.dtype) + s * kx + (1 - c) * (kx @ kx)


def np_forward(arrays, betas, pose, transl):
  """SMPL forward in NumPy, vectorised over frames (the kinematic chain loops over joints)."""
  v_shaped = arrays["v_template"] + np.einsum("vcl,l->vc", arrays["shapedirs"], betas)
  j_rest = arrays["J_regressor"] @ v_shaped
  rot = np_rodrigues(pose)  # (T, 24, 3, 3)
  t = len(pose)
  g_r, g_t = np.zeros((t, 24, 3, 3), pose.dtype), np.zeros((t, 24, 3), pose.dtype)
  for j, p in enumerate(SMPL_PARENTS):
    if p < 0:
      g_r[:, j], g_t[:, j] = rot[:, j], j_rest[j]
    else:
      g_r[:, j] = g_r[:, p] @ rot[:, j]
      g_t[:, j] = np.einsum("tik,k->ti", g_r[:, p], j_rest[j] - j_rest[p]) + g_t[:, p]
  a = np.concatenate([g_r, (g_t - np.einsum("tjik,jk->tji", g_r, j_rest))[..., None]], -1)
  # One GEMM blends every frame's 24 transforms; the 3 x 4 products are written per component
  # (a broadcast einsum over (T, V, 3, 4) is several times slower in NumPy).
  v = len(v_shaped)
  blended = (arrays["weights"] @ a.transpose(1, 0, 2, 3).reshape(24, -1)).reshape(v, t, 3, 4)
  blended = blended.transpose(1, 0, 2, 3)
  verts = blended[..., 3] + sum(blended[..., k] * v_shaped[:, None, k] for k in range(3))
  return verts + transl[:, None], g_t + transl[:, None]


# --------------------------------------------------------------------------- data


def motion(rng, t, j=24):
  """A random walking body in float32: world joints in metres, smooth enough to be realistic."""
  body = rng.normal(size=(j, 3)).astype(np.float32) * 0.3
  path = np.cumsum(rng.normal(size=(t, 1, 3)).astype(np.float32) * 0.02, axis=0)
  wobble = np.cumsum(rng.normal(size=(t, j, 3)).astype(np.float32) * 0.002, axis=0)
  return body + path + wobble


def median_over(fn, items, runs, warmup=0):
  """``time_runs`` of ``fn`` applied to every item in turn (JAX: warm it up first)."""

  def run():
    out = None
    for item in items:
      out = fn(*item)
    jax.block_until_ready(out)

  return time_runs(run, runs=runs, warmup=warmup)


def numpy_pass_times(items, runs):
  """Median seconds per NumPy metric over ``runs`` passes over all items, and of the pass total.

  One pass runs every metric on every sequence, timing each call, so the per-metric figures and
  the total come from the same runs (NumPy needs no warm-up).
  """
  per = {name: [] for name in NUMPY}
  for _ in range(runs):
    spent = dict.fromkeys(NUMPY, 0.0)
    for item in items:
      for name, fn in NUMPY.items():
        start = time.perf_counter()
        fn(*item)
        spent[name] += time.perf_counter() - start
    for name, s in spent.items():
      per[name].append(s)
  totals = [sum(run) for run in zip(*per.values())]
  return {name: statistics.median(v) for name, v in per.items()}, statistics.median(totals)


def rel_err(a, truth):
  """Largest relative error against ``truth`` (values near 0 measured against 0.01)."""
  return float(np.max(np.abs(a - truth) / (1e-2 + np.abs(truth))))


def compile_time(fn, *args):
  """First call minus a warm call: tracing and compiling (a persistent-cache hit makes it small)."""
  start = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - start
  start = time.perf_counter()
  jax.block_until_ready(fn(*args))
  return max(first - (time.perf_counter() - start), 0.0)


def bench_joints(args, rng):
  seqs = []
  for _ in range(args.sequences):
    gt = motion(rng, args.frames)
    pred = gt + rng.normal(size=gt.shape).astype(np.float32) * 0.03
    seqs.append((pred, gt, rng.random((args.frames, len(CONTACT))) > 0.7))
  dev = [tuple(jnp.asarray(x) for x in s) for s in seqs]

  def fused(p, g, c):
    return M.joint_metrics(p, g, contact=c)

  comp = compile_time(fused, *dev[0])
  fused_t = median_over(fused, dev, args.runs, warmup=1)
  np_per, np_total = numpy_pass_times(seqs, args.runs)
  rows, per = [], {}
  for name, t_np in np_per.items():
    c_j = compile_time(JAX[name], *dev[0])
    t_j = median_over(JAX[name], dev, args.runs)
    per[name] = {
      "numpy_s": t_np,
      "jax_s": t_j["median_s"],
      "compile_s": c_j,
      "speedup": t_np / t_j["median_s"],
      "jax_cpu_s": t_j["cpu_median_s"],
    }
    rows.append([name, t_np, t_j["median_s"], per[name]["speedup"], c_j])
  speed = np_total / fused_t["median_s"]
  rows.append(["ALL (fused pass)", np_total, fused_t["median_s"], speed, comp])
  # Both sides against float64 NumPy on the first sequence: the same numbers, and how far each
  # float32 implementation is from them (relative, on values above 0.01).
  got = M.joint_metrics(*dev[0][:2], contact=dev[0][2])
  p64, g64 = (x.astype(np.float64) for x in seqs[0][:2])
  for name, np_fn in NUMPY.items():
    truth = np_fn(p64, g64, seqs[0][2])
    vals, valid = (np.asarray(x, np.float64) for x in got[name])
    per[name]["jax_rel_err"] = rel_err(vals[valid.astype(bool)], truth)
    per[name]["numpy_rel_err"] = rel_err(np_fn(*seqs[0]), truth)
    assert per[name]["jax_rel_err"] < 1e-3, (name, per[name]["jax_rel_err"])
  for row in rows[:-1]:
    row += [per[row[0]]["jax_rel_err"], per[row[0]]["numpy_rel_err"]]
  rows[-1] += [None, None]
  print(f"\n1. joint metrics: {args.sequences} x {args.frames} frames x 24 joints, float32")
  print_table(
    ["metric", "numpy s", "jax s", "speedup", "jax compile s", "jax rel err", "numpy rel err"], rows
  )
  return {
    "per_metric": per,
    "numpy_s": np_total,
    "jax_s": fused_t["median_s"],
    "jax_cpu_s": fused_t["cpu_median_s"],
    "compile_s": comp,
    "speedup": speed,
  }


def bench_vertices(args, rng):
  model = builtin_body_model()
  arrays = {
    k: np.asarray(getattr(model, k)) for k in ("v_template", "shapedirs", "J_regressor", "weights")
  }
  assert not model.has_posedirs  # the NumPy forward below has no pose correctives
  feet = list(model.foot_ids)
  seqs = []
  for _ in range(args.pve_sequences):
    t = args.pve_frames
    pose = (rng.normal(size=(t, 24, 3)) * 0.2).astype(np.float32)
    gt = (
      np.zeros(10, np.float32),
      pose,
      np.cumsum(rng.normal(size=(t, 3)) * 0.003, 0).astype(np.float32),
    )
    pr = (gt[0] + 0.1, pose + (rng.normal(size=pose.shape) * 0.02).astype(np.float32), gt[2] + 0.01)
    seqs.append((pr, gt))

  def np_run(pr, gt):
    pv, pj = np_forward(arrays, *pr)
    gv, gj = np_forward(arrays, *gt)
    e = np_dist(pv - pj[:, :1], gv - gj[:, :1]).mean(-1) * 1000
    still = np_dist(gv[1:, feet], gv[:-1, feet]) < 0.01
    return e, np_dist(pv[1:, feet], pv[:-1, feet])[still] * 1000

  @jax.jit
  def jax_run(pr, gt):
    po, go = forward(model, *pr), forward(model, *gt)
    e = M.pve(po.vertices, go.vertices, pred_joints=po.joints, target_joints=go.joints)
    return e, M.foot_sliding(po.vertices, go.vertices, points=model.foot_ids, return_valid=True)

  dev = [tuple(tuple(jnp.asarray(x) for x in body) for body in s) for s in seqs]
  comp = compile_time(jax_run, *dev[0])
  t_j = median_over(jax_run, dev, args.runs)
  t_np = median_over(np_run, seqs, args.runs)  # (NumPy needs no warm-up)
  e_np, fs_np = np_run(*seqs[0])
  e_j, (fs_j, ok) = jax_run(*dev[0])
  np.testing.assert_allclose(np.asarray(e_j), e_np, rtol=1e-3, atol=1e-2)
  np.testing.assert_allclose(np.asarray(fs_j)[np.asarray(ok)], fs_np, rtol=1e-3, atol=1e-2)
  print(
    f"\n2. PVE + FS from SMPL parameters: {args.pve_sequences} x {args.pve_frames} frames, "
    f"{model.num_vertices} vertices (forward of both bodies included)"
  )
  speed = t_np["median_s"] / t_j["median_s"]
  print_table(
    ["part", "numpy s", "jax s", "speedup", "jax compile s"],
    [["forward + PVE + FS", t_np["median_s"], t_j["median_s"], speed, comp]],
  )
  return {
    "numpy_s": t_np["median_s"],
    "jax_s": t_j["median_s"],
    "speedup": speed,
    "compile_s": comp,
    "vertices": model.num_vertices,
  }


def np_frechet_batch(p, q):
  """Discrete Fréchet over leading dims of ``(..., n, d)`` curves, one anti-diagonal per step."""
  n, m = p.shape[-2], q.shape[-2]
  i = np.arange(n)
  inf = np.full(p.shape[:-1], np.inf, p.dtype)
  prev1, prev2 = inf.copy(), inf.copy()
  for k in range(n + m - 1):
    j = k - i
    inside = (j >= 0) & (j < m)
    d = np_dist(p, np.take(q, np.clip(j, 0, m - 1), axis=-2))
    shift1 = np.concatenate([inf[..., :1], prev1[..., :-1]], -1)
    shift2 = np.concatenate([inf[..., :1], prev2[..., :-1]], -1)
    best = np.minimum(np.minimum(shift1, shift2), prev1)
    if k == 0:
      best[..., 0] = -np.inf
    prev1, prev2 = np.where(inside, np.maximum(best, d), np.inf), prev1
  return prev1[..., n - 1]


def bench_frechet(args, rng):
  s = args.frechet_segments
  human = motion(rng, s * 100).reshape(s, 100, 24, 3).transpose(0, 2, 1, 3)
  robot = human + rng.normal(size=human.shape).astype(np.float32) * 0.02
  dev = (jnp.asarray(robot), jnp.asarray(human))
  comp = compile_time(M.frechet, *dev)
  t_j = time_runs(lambda: jax.block_until_ready(M.frechet(*dev)), runs=args.runs, warmup=0)
  t_np = time_runs(lambda: np_frechet_batch(robot, human), runs=args.runs, warmup=0)
  np.testing.assert_allclose(np.asarray(M.frechet(*dev)), np_frechet_batch(robot, human), rtol=1e-6)
  speed = t_np["median_s"] / t_j["median_s"]
  print(f"\n3. discrete Fréchet: {s} segments x 24 joints, 100 x 100 points per pair")
  print_table(
    ["part", "numpy s", "jax s", "speedup", "jax compile s"],
    [["frechet", t_np["median_s"], t_j["median_s"], speed, comp]],
  )
  return {
    "numpy_s": t_np["median_s"],
    "jax_s": t_j["median_s"],
    "speedup": speed,
    "compile_s": comp,
    "pairs": s * 24,
  }


def main():
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--sequences", type=int, default=50)
  ap.add_argument("--frames", type=int, default=20000)
  ap.add_argument("--pve-sequences", type=int, default=5)
  ap.add_argument("--pve-frames", type=int, default=2000)
  ap.add_argument("--frechet-segments", type=int, default=100)
  ap.add_argument("--runs", type=int, default=5)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--quick", action="store_true", help="a smoke run on small sizes")
  args = ap.parse_args()
  if args.quick:
    args.sequences, args.frames = 2, 2000
    args.pve_sequences, args.pve_frames, args.frechet_segments = 1, 200, 4
  rng = np.random.default_rng(args.seed)
  print(f"backend {jax.default_backend()}, {jax.device_count()} device(s)")
  joints = bench_joints(args, rng)
  vertices = bench_vertices(args, rng)
  fre = bench_frechet(args, rng)
  verdict = "meets" if joints["speedup"] >= TARGET else "falls short of"
  print(
    f"\noverall joint metrics: {joints['speedup']:.1f}x NumPy ({verdict} the {TARGET:.0f}x target)"
  )
  emit_json(
    "bench_metrics",
    {
      "sizes": {
        "sequences": args.sequences,
        "frames": args.frames,
        "joints": 24,
        "pve_sequences": args.pve_sequences,
        "pve_frames": args.pve_frames,
        "frechet_segments": args.frechet_segments,
        "runs": args.runs,
      },
      "backend": jax.default_backend(),
      "dtype": "float32",
      "joint_metrics": joints,
      "pve_fs": vertices,
      "frechet": fre,
      "target_speedup": TARGET,
      "meets_target": joints["speedup"] >= TARGET,
    },
  )


if __name__ == "__main__":
  main()
