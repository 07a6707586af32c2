"""Data parallelism: 8 simulated CPU devices give the same loss and update as one device.

The device count is fixed when JAX starts, so the comparison runs in a fresh interpreter with
``--xla_force_host_platform_device_count=8``; both meshes (1 device and 8) live in that process.
The update is compared as the gradient (what sharding the batch changes: only the order of the
sums) and as the parameters after three AdamW steps. Adam divides each coordinate by its own
gradient scale, so a coordinate whose gradient is summation noise (~1e-9) moves by up to the
learning rate either way; parameters are compared where the gradient is real.
"""

import json
import os
import subprocess
import sys

SCRIPT = r"""
import json
from frappe_jax import _env
_env.apply_speed_settings()
import jax, jax.numpy as jnp, numpy as np
from frappe_jax import train
from frappe_jax.train.step import replicated
from frappe_jax.body import builtin_body_model
from frappe_jax.configs import smoke
from frappe_jax.data import pipeline
from frappe_jax.models import build_model

assert len(jax.devices()) == 8, jax.devices()
config = smoke.get_config()
model = build_model(config.model)
batch = pipeline.random_batch(8, 4, (16, 12), feature_dim=10,
                             lengths=[4, 4, 3, 4, 2, 4, 4, 1])
body_model = builtin_body_model()
variables = train.init_variables(model, batch, 0)
out = {}
loss_config = config.loss.to_dict()
for n in (1, 8):
  mesh = train.data_mesh(jax.devices()[:n])
  opt = train.make_optimizer(config.optim, 10, variables["params"])
  state = train.create_state(jax.tree.map(jnp.copy, variables), opt, mesh, config.loss.weights)
  step = train.make_train_step(model, opt, loss_config, mesh)
  sharded = train.shard_batch(batch, mesh)
  grad = jax.jit(jax.grad(lambda p: train.loss_fn(model, p, variables["batch_stats"], sharded,
                                                  jax.random.key(2), body_model,
                                                  constants=variables["constants"],
                                                  loss_config=loss_config)[0]))
  grads = [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(jax.device_get(grad(
    jax.device_put(variables["params"], replicated(mesh)))))]
  losses = []
  for i in range(3):
    state, m = step(state, train.shard_batch(batch, mesh), jax.random.key(1), body_model)
    losses.append(float(m["loss"]))
  leaves = jax.tree.leaves(jax.device_get(state.params))
  shardings = {str(x.sharding.spec) for x in jax.tree.leaves(state.params)}
  out[n] = {"losses": losses, "params": [np.asarray(x).ravel().tolist() for x in leaves],
            "grads": grads,
            "devices": len(jax.tree.leaves(state.params)[0].sharding.device_set),
            "specs": sorted(shardings)}
print("RESULT" + json.dumps(out))
"""


def test_eight_devices_match_one():
  env = dict(os.environ)
  flags = env.get("XLA_FLAGS", "")
  env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=8".strip()
  r = subprocess.run(
    [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600
  )
  assert r.returncode == 0, r.stderr[-4000:]
  line = next(x for x in r.stdout.splitlines() if x.startswith("RESULT"))
  out = json.loads(line[len("RESULT") :])
  one, eight = out["1"], out["8"]
  assert one["devices"] == 1 and eight["devices"] == 8
  assert eight["specs"] == ["P()"]  # parameters stay replicated
  import numpy as np

  np.testing.assert_allclose(eight["losses"], one["losses"], rtol=1e-5, atol=1e-6)
  assert one["losses"][-1] < one["losses"][0]
  g1 = np.concatenate([np.asarray(g) for g in one["grads"]])
  g8 = np.concatenate([np.asarray(g) for g in eight["grads"]])
  scale = np.abs(g1).max()
  assert scale > 0
  np.testing.assert_allclose(g8, g1, rtol=1e-5, atol=1e-5 * scale)
  p1 = np.concatenate([np.asarray(p) for p in one["params"]])
  p8 = np.concatenate([np.asarray(p) for p in eight["params"]])
  # Most of the 65k coordinates see a gradient of ~0 on an 8-window batch; one in ten is real.
  real = np.abs(g1) > 1e-4 * scale
  assert real.mean() > 0.05
  np.testing.assert_allclose(p8[real], p1[real], rtol=1e-5, atol=1e-5)
