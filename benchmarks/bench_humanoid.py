"""Humanoid simulation speed: simulated seconds per wall second (MuJoCo on CPU, optional MJX).

Rows: ``humanoid.track`` of synthetic motions (the built-in body at betas 0, 600 Hz, open-loop PD
tracking with per-frame recording of joints, CoM, contact CoP and support polygon) run one at a
time and two at a time in threads (MuJoCo releases the GIL while it steps; 2 cores); the bare
``mj_step`` rate of the same model standing. With ``mujoco-mjx`` installed (``pip install
mujoco-mjx`` matching the mujoco version; it is not on this project's local package index), a
batch of humanoids stepped by ``jax.vmap(mjx.step)`` under ``jax.jit``, holding their pose with the
same PD law, and its compile time.

Run: ``python benchmarks/bench_humanoid.py [--seconds 4] [--runs 5] [--mjx-batch 64]``.
"""

import argparse
import concurrent.futures
import time

from frappe_jax import _env

_env.apply_speed_settings()  # before JAX is imported (docs/design.md#speed-settings)

import jax.numpy as jnp
import numpy as np
from _common import emit_json, print_table, time_round_robin

from frappe_jax import body, humanoid
from frappe_jax.data.synthetic import motions
from frappe_jax.humanoid import tracking

MOTIONS = ("stand", "squat", "walk")


def _motions(model, seconds):
  joints = np.asarray(body.rest_joints(model, jnp.zeros(model.num_betas)), np.float64)
  rng = np.random.default_rng(0)
  out = {}
  for name in MOTIONS:
    mo = motions.MOTIONS[name]
    rot = mo.build(np.arange(round(seconds * 30)) / 30, mo.sample(rng), joints)["rot"]
    out[name] = {"rotmat": rot, "transl": np.zeros((rot.shape[0], 3))}
  return out


def _standing_data(mj, m, hum):
  d = mj.MjData(m)
  idx = tracking._Indices(mj, m, hum.orders)
  stand = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
  d.qpos[:] = tracking._qpos(m, idx, stand, np.zeros(3), np.zeros((23, 3)))
  mj.mj_kinematics(m, d)
  d.qpos[2] -= tracking._lowest_point(mj, m, d)
  d.ctrl[idx.act.ravel()] = np.repeat(hum.kp, 3) * d.qpos[idx.qpos.ravel()]
  return d, idx


def _mjx(mj, m, hum, batch, steps):
  try:
    import jax
    from mujoco import mjx
  except ImportError:
    return None
  d, _ = _standing_data(mj, m, hum)
  mx = mjx.put_model(m)
  dx = mjx.put_data(m, d)
  dxs = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), dx)

  def run(dxs):
    def body_fn(_, s):
      return jax.vmap(mjx.step, in_axes=(None, 0))(mx, s)

    return jax.lax.fori_loop(0, steps, body_fn, dxs)

  start = time.perf_counter()
  compiled = jax.jit(run).lower(dxs).compile()
  compile_s = time.perf_counter() - start
  t = time_round_robin({"mjx": lambda: jax.block_until_ready(compiled(dxs).qpos)})["mjx"]
  return {
    "compile_s": compile_s,
    "median_s": t["median_s"],
    "sim_per_wall": batch * steps * m.opt.timestep / t["median_s"],
  }


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--seconds", type=float, default=4.0, help="length of each motion")
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument("--mjx-batch", type=int, default=64)
  parser.add_argument("--mjx-steps", type=int, default=60)
  args = parser.parse_args()
  mj = humanoid.mujoco_module()
  model = body.builtin_body_model()
  betas = np.zeros(model.num_betas)
  t0 = time.perf_counter()
  hum = humanoid.build_humanoid(model, betas)
  build_s = time.perf_counter() - t0
  m = hum.compile()
  clips = _motions(model, args.seconds)

  def track(name):
    return humanoid.track(clips[name], betas, model=model, humanoid=hum, stop_at_fall=False)

  simulated = {name: (clips[name]["rotmat"].shape[0] - 1) / 30.0 for name in MOTIONS}
  pool = concurrent.futures.ThreadPoolExecutor(2)

  def two(name):
    list(pool.map(track, [name, name]))

  d, _ = _standing_data(mj, m, hum)
  n_steps = 3000

  def bare():
    for _ in range(n_steps):
      mj.mj_step(m, d)

  fns = {f"track {n}": (lambda n=n: track(n)) for n in MOTIONS}
  fns |= {f"track {n} x2 threads": (lambda n=n: two(n)) for n in MOTIONS}
  fns["mj_step (standing)"] = bare
  times = time_round_robin(fns, runs=args.runs)
  pool.shutdown()
  rows, figures = [], {"build_s": build_s, "rate_hz": hum.rate, "nv": int(m.nv)}
  for name, t in times.items():
    if name.startswith("mj_step"):
      sim = n_steps * m.opt.timestep
    else:
      motion = name.split()[1]
      sim = simulated[motion] * (2 if "x2" in name else 1)
    ratio = sim / t["median_s"]
    rows.append([name, sim, t["median_s"], ratio])
    figures[name.replace(" ", "_").replace("(", "").replace(")", "") + "_sim_per_wall"] = ratio
  mjx_fig = _mjx(mj, m, hum, args.mjx_batch, args.mjx_steps)
  if mjx_fig is None:
    print("mujoco-mjx is not installed (not on the local package index): no MJX figure")
  else:
    rows.append(
      [
        f"mjx.step batch {args.mjx_batch}",
        args.mjx_batch * args.mjx_steps * m.opt.timestep,
        mjx_fig["median_s"],
        mjx_fig["sim_per_wall"],
      ]
    )
    figures["mjx_batch"] = args.mjx_batch
    figures["mjx_compile_s"] = mjx_fig["compile_s"]
    figures["mjx_sim_per_wall"] = mjx_fig["sim_per_wall"]
  print(f"humanoid: {m.nv} DoF, {hum.rate:g} Hz, model generation {build_s:.2f} s")
  print_table(["run", "simulated s", "wall s (median)", "sim s / wall s"], rows)
  emit_json("humanoid", figures)


if __name__ == "__main__":
  main()
