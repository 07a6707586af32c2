"""``frappe-jax body``: a report on a body model: size, volume, mass, centre of mass and speed."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import body
from frappe_jax.body import BODY_DENSITY

WINDOW_BATCH = 64 * 20  # 64 windows x 20 frames, the training batch


def _median_seconds(fn, *args, runs):
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(runs):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  return float(np.median(times))


def _standing_pose():
  """Root Rx(+90 deg): SMPL's canonical y-up body stands up in the z-up world, facing -y."""
  pose = np.zeros((24, 3), np.float32)
  pose[0] = [np.pi / 2, 0, 0]
  return pose


def _walking_pose():
  pose = _standing_pose()
  names = body.SMPL_JOINT_NAMES
  for joint, aa in (
    ("left_hip", [-0.4, 0, 0]),
    ("right_hip", [0.3, 0, 0]),
    ("left_knee", [0.5, 0, 0]),
    ("left_shoulder", [0, 0, -1.2]),
    ("right_shoulder", [0, 0, 1.2]),
    ("right_elbow", [0, -0.5, 0]),
  ):
    pose[names.index(joint)] = aa
  return pose


def body_report(
  model: body.BodyModel, *, batch: int = WINDOW_BATCH, runs: int = 5, out=print
) -> dict:
  """Print and return a report on ``model``: geometry, mass, centre of mass and speed."""
  t0 = time.perf_counter()
  zero = jnp.zeros(model.num_betas)
  v = np.asarray(model.v_template)
  stature = float(np.ptp(v[:, 1]))
  volume = float(body.mesh_volume(model, zero))
  mass = volume * BODY_DENSITY
  out(
    f"body model {model.name!r}: {model.num_vertices} vertices, {model.faces.shape[0]} faces, "
    f"{model.num_betas} betas, pose blend shapes: {'yes' if model.has_posedirs else 'no'}"
  )
  out(
    f"  rest stature {stature:.3f} m, mesh volume {volume * 1000:.1f} L -> {mass:.1f} kg at "
    f"{BODY_DENSITY:.0f} kg/m^3"
  )
  com_fn = jax.jit(body.center_of_mass)
  joints_fn = jax.jit(body.joints_only)
  report = {
    "model": model.name,
    "vertices": model.num_vertices,
    "stature_m": stature,
    "volume_m3": volume,
    "mass_kg": mass,
  }
  for label, pose in (("standing", _standing_pose()), ("walking step", _walking_pose())):
    pose = jnp.asarray(pose)
    # Put the lowest vertex on the floor (z = 0), as a supported body stands.
    lowest = float(jnp.min(body.forward(model, zero, pose).vertices[:, 2]))
    transl = jnp.array([0.0, 0.0, -lowest])
    com = np.asarray(com_fn(model, zero, pose, transl))
    pelvis = np.asarray(joints_fn(model, zero, pose, transl))[0]
    out(
      f"  {label:>12}: centre of mass ({com[0]:+.3f}, {com[1]:+.3f}, {com[2]:.3f}) m "
      f"({100 * com[2] / stature:.1f} % of stature), pelvis at {pelvis[2]:.3f} m"
    )
    report[f"com_{label.replace(' ', '_')}_m"] = com.tolist()
  masses = np.asarray(body.segment_masses(model, zero, mass))
  out(
    "  segment masses (de Leva 1996): "
    + ", ".join(
      f"{n} {m_:.1f}" for n, m_ in zip(body.SEGMENT_NAMES, masses) if not n.startswith("right_")
    )
    + " kg (right side equal)"
  )
  t_setup = time.perf_counter() - t0

  key = jax.random.split(jax.random.key(0), 2)
  poses = jnp.asarray(_standing_pose()) + 0.3 * jax.random.normal(key[0], (batch, 24, 3))
  betas = jax.random.normal(key[1], (batch, model.num_betas))

  # The model and betas are arguments, not closed-over constants, so XLA does not fold them in.
  def vertices_loss(p, m, b):
    return jnp.mean(body.forward(m, b, p).vertices ** 2)

  def joints_loss(p, m, b):
    return jnp.mean(body.joints_only(m, b, p) ** 2)

  t0 = time.perf_counter()
  timings = {
    name: _median_seconds(jax.jit(fn), poses, model, betas, runs=runs)
    for name, fn in (
      ("joints_only", joints_loss),
      ("joints_only fwd+bwd", jax.value_and_grad(joints_loss)),
      ("forward", vertices_loss),
      ("forward fwd+bwd", jax.value_and_grad(vertices_loss)),
    )
  }
  out(f"  speed at batch {batch} on {jax.devices()[0].platform} (median of {runs}):")
  for name, sec in timings.items():
    out(f"    {name:>20}: {sec * 1000:8.2f} ms  {batch / sec:12,.0f} frames/s")
    report[f"{name.replace(' ', '_').replace('+', '_')}_frames_per_s"] = batch / sec
  out(f"  phases: report {t_setup:.1f} s, speed {time.perf_counter() - t0:.1f} s")
  return report
