"""The train step against a plain PyTorch implementation of the same published architecture.

Optional: runs only when torch and smplx are installed (never a dependency of the project), and
prints a skip line otherwise. The PyTorch side is what a user would write from the paper (issue
15): a ResNet-18 with the small stem on one-channel frames (3 x 3 stride-2 convolution, 2 x 2
stride-1 max-pool), a linear head to D; per stream two bidirectional GRU layers (D / 2 per
direction) and 4-head self-attention, each with a residual; FCAM (pressure as Query, image
features as Key/Value, residuals from both, LayerNorm, a feed-forward block, concatenation and a
projection to D); a VIBE-like regressor (3 iterations of fc 1024 -> fc 1024 with dropout 0.5 on
``[feature, pose6d, trans]``); smplx's SMPL with a random SMPL-layout model (6,890 vertices,
pose blend shapes; ``bench_body.random_smpl_arrays``) inside a pose + 3D joint + 2D + translation
loss; AdamW. Its BatchNorm counts every frame (torch has no masked BatchNorm); the batches here
have no padding, so both sides normalise the same frames.

The JAX side is ``bench_train.compiled_step`` on issue 15's shapes (FRAPPE, ResNet-18 widths,
D = 256, batch 2 x 20 on 160 x 120, ``bench_train.breakdown_config``) with the same body model.
Both steps run in this process, alternating (``time_round_robin``), so a change in the machine's
load hits both alike; ``ratio`` is torch's median step time over JAX's (> 1: JAX is faster).

Run: ``python benchmarks/bench_train_torch.py [--runs 5] [--quick]`` (``--quick``: the smoke
row's shapes).
"""

import argparse
import contextlib
import io
import os
import tempfile

from frappe_jax import _env

_env.apply_speed_settings()

import numpy as np  # noqa: E402
from _common import emit_json, machine, print_table, time_round_robin  # noqa: E402
from bench_body import import_smplx, random_smpl_arrays, write_smpl_pkl  # noqa: E402
from bench_train import FEATURES, breakdown_config, compiled_step  # noqa: E402

from frappe_jax.body import load_body_model  # noqa: E402
from frappe_jax.models import param_counts  # noqa: E402


def torch_model(torch, config, frame_shape):
  """The PyTorch FRAPPE of ``config.model``'s widths (see the module docstring)."""
  nn = torch.nn
  m = config.model
  d, width = m.feature_dim, m.encoder_width

  class Block(nn.Module):
    def __init__(self, cin, cout, stride):
      super().__init__()
      self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
      self.b1 = nn.BatchNorm2d(cout)
      self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
      self.b2 = nn.BatchNorm2d(cout)
      self.down = None
      if stride != 1 or cin != cout:
        self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
      y = self.b2(self.c2(torch.relu(self.b1(self.c1(x)))))
      return torch.relu(y + (x if self.down is None else self.down(x)))

  class Encoder(nn.Module):
    def __init__(self):
      super().__init__()
      layers = [nn.Conv2d(1, width, 3, 2, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU()]
      layers.append(nn.MaxPool2d(2, 1))
      cin = width
      for stage in range(4):
        cout = width * 2**stage
        layers += [Block(cin, cout, 2 if stage else 1), Block(cout, cout, 1)]
        cin = cout
      self.body = nn.Sequential(*layers)
      self.head = nn.Linear(cin, d)

    def forward(self, x):  # (B, T, H, W) uint8
      b, t = x.shape[:2]
      y = self.body(x.reshape(b * t, 1, *x.shape[2:]).float() / 255.0)
      return self.head(y.mean((2, 3))).reshape(b, t, d)

  class LSAM(nn.Module):
    def __init__(self):
      super().__init__()
      self.grus = nn.ModuleList(
        nn.GRU(d, d // 2, batch_first=True, bidirectional=True) for _ in range(2)
      )
      self.att = nn.MultiheadAttention(d, m.num_heads, batch_first=True)

    def forward(self, x):
      for gru in self.grus:
        x = x + gru(x)[0]
      return x + self.att(x, x, x, need_weights=False)[0]

  class FRAPPE(nn.Module):
    def __init__(self):
      super().__init__()
      self.encoder = Encoder()
      # As the JAX model: a projection of the image features only when their width is not D.
      self.image_proj = nn.Identity() if FEATURES == d else nn.Linear(FEATURES, d)
      self.p_lsam, self.i_lsam = LSAM(), LSAM()
      self.cross = nn.MultiheadAttention(d, m.num_heads, batch_first=True)
      self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
      self.ffn = nn.Sequential(nn.Linear(d, m.fcam_ff_dim), nn.ReLU(), nn.Linear(m.fcam_ff_dim, d))
      self.proj = nn.Linear(2 * d, d)
      h = m.regressor_hidden
      self.fc = nn.Sequential(
        nn.Linear(d + 147, h), nn.ReLU(), nn.Dropout(m.dropout), nn.Linear(h, h), nn.Dropout(0.5)
      )
      self.dec_pose, self.dec_trans = nn.Linear(h, 144), nn.Linear(h, 3)
      self.register_buffer("init", torch.zeros(147))

    def forward(self, pressure, image):
      p, i = self.p_lsam(self.encoder(pressure)), self.i_lsam(self.image_proj(image))
      x = self.norm1(p + i + self.cross(p, i, i, need_weights=False)[0])
      x = self.norm2(x + self.ffn(x))
      f = self.proj(torch.cat([x, p], -1))
      state = self.init.expand(*f.shape[:2], 147)
      for _ in range(m.regressor_iterations):
        h = self.fc(torch.cat([f, state], -1))
        state = state + torch.cat([self.dec_pose(h), self.dec_trans(h)], -1)
      return state[..., :144].reshape(*f.shape[:2], 24, 6), state[..., 144:]

  return FRAPPE()


def rot6d_to_matrix(torch, x):
  """Gram-Schmidt of two columns (Zhou et al.), ``(..., 6)`` -> ``(..., 3, 3)``."""
  a, b = x[..., :3], x[..., 3:]
  c1 = torch.nn.functional.normalize(a, dim=-1)
  c2 = torch.nn.functional.normalize(b - (c1 * b).sum(-1, keepdim=True) * c1, dim=-1)
  return torch.stack([c1, c2, torch.cross(c1, c2, dim=-1)], -1)


def torch_step(torch, smplx, config, b, t, frame_shape, pkl):
  """A no-argument callable: one AdamW step of the PyTorch FRAPPE on a fixed random batch."""
  torch.manual_seed(0)
  model = torch_model(torch, config, frame_shape)
  with contextlib.redirect_stdout(io.StringIO()):  # smplx warns about 10 shape directions
    body = smplx.create(pkl, model_type="smpl", gender="neutral", batch_size=b * t)
  body.requires_grad_(False)
  opt = torch.optim.AdamW(
    model.parameters(), lr=config.optim.learning_rate, weight_decay=config.optim.weight_decay
  )
  rng = np.random.default_rng(0)
  pressure = torch.from_numpy(rng.integers(0, 255, (b, t, *frame_shape), dtype=np.uint8))
  image = torch.from_numpy(rng.normal(size=(b, t, FEATURES)).astype(np.float32))
  target_rot = rot6d_to_matrix(torch, torch.randn(b * t, 24, 6))
  target_joints = torch.randn(b * t, 24, 3)
  target_trans = torch.randn(b * t, 3)
  betas = torch.zeros(b * t, 10)
  w = config.loss.weights

  def step():
    model.train()
    pose6d, trans = model(pressure, image)
    rot = rot6d_to_matrix(torch, pose6d.reshape(b * t, 24, 6))
    out = body(
      betas=betas,
      global_orient=rot[:, :1],
      body_pose=rot[:, 1:],
      transl=trans.reshape(b * t, 3),
      pose2rot=False,
    )
    joints = out.joints[:, :24]
    rel = joints[:, 1:22] - joints[:, :1]
    target_rel = target_joints[:, 1:22] - target_joints[:, :1]
    loss = (
      w["pose"] * (rot - target_rot).square().mean()
      + w["joints3d"] * (rel - target_rel).square().mean()
      + w["proj2d"] * (rel[..., :2] - target_rel[..., :2]).square().mean()
      + w["trans"] * (trans.reshape(b * t, 3) - target_trans).square().mean()
    )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()

  return step, sum(p.numel() for p in model.parameters())


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument("--quick", action="store_true", help="the smoke row's shapes")
  args = parser.parse_args(argv)
  libs = import_smplx()  # sets torch's threads to the cores
  if libs is None:
    print("SKIP: bench_train_torch needs torch and smplx (optional; never a project dependency)")
    return
  torch, smplx = libs
  import jax

  config, b, t, shape = breakdown_config(args.quick)
  with tempfile.TemporaryDirectory() as tmp:
    pkl = write_smpl_pkl(random_smpl_arrays(), tmp)
    body_model = load_body_model(pkl)
    theirs, torch_params = torch_step(torch, smplx, config, b, t, shape, pkl)
  compiled, state, batch, key, info = compiled_step(config, b, t, shape, body_model)
  holder = {"state": state}

  def ours():
    holder["state"], m = compiled(holder["state"], batch, key, body_model)
    jax.block_until_ready(m)

  timed = time_round_robin({"jax": ours, "torch": theirs}, runs=args.runs)
  ratio = timed["torch"]["median_s"] / timed["jax"]["median_s"]
  params = param_counts(holder["state"].params)["total"]
  load = machine()["load_avg_1min"]
  print(
    f"FRAPPE, batch {b}x{t} on {shape[0]}x{shape[1]}, D {config.model.feature_dim}, "
    f"torch {torch.__version__} ({torch.get_num_threads()} threads), {os.cpu_count()} cores, "
    f"load {load:.1f}, median of {args.runs} alternating steps"
  )
  rows = [
    ["jax", params, 1e3 * timed["jax"]["median_s"], 1e3 * timed["jax"]["cpu_median_s"], ratio],
    ["torch", torch_params, 1e3 * timed["torch"]["median_s"], 1e3 * timed["torch"]["cpu_median_s"]]
    + [1.0],
  ]
  print_table(["impl", "params", "step_ms", "cpu_ms", "speed_vs_torch"], rows)
  emit_json(
    "bench_train_torch",
    {
      "batch": f"{b}x{t}",
      "mat": f"{shape[0]}x{shape[1]}",
      "jax": {"params": params, **timed["jax"], "compile_s": info["compile_s"]},
      "torch": {"params": torch_params, **timed["torch"], "version": torch.__version__},
      "ratio_torch_over_jax": ratio,
    },
  )


if __name__ == "__main__":
  main()
