"""Write the HRNet fixtures of tests/test_vision.py with torch (never a frappe_jax dependency).

Run from the repository root with a torch venv (the CPU build: ``pip install torch==2.13.0 numpy``):

  /path/to/torch-venv/bin/python tests/data/make_hrnet_fixture.py

It builds the HRNet image-classification network in torch, written here from the architecture
(module names as the state dict of CLIFF's ``HighResolutionNet`` has them), and writes:

- ``hrnet_tiny.pth``: a small HRNet (W4, 2 blocks, 1/1/2 modules, a narrow head to 64 features)
  with random weights and BatchNorm statistics, saved the way CLIFF saves its HRNet-W48
  checkpoint: ``{"model": state_dict}`` with the backbone under ``module.encoder.`` (the
  ``DataParallel`` prefix) beside a (small) stand-in of CLIFF's regressor;
- ``hrnet_tiny_io.npz``: ``inputs`` (3, 96, 64, 3) float32 normalised crops (NHWC) and the
  network's ``features`` (3, 64) on them, in eval mode;
- ``hrnet_w48_keys.json``: every backbone key of the full HRNet-W48 and its shape (from a
  meta-device model: no weights are made), for the structure test at full size.

The weights are random (seeded): SYNTHETIC, not CLIFF's.
"""

import json
import pathlib
from collections import OrderedDict

import numpy as np
import torch
from torch import nn

OUT = pathlib.Path(__file__).resolve().parent
TINY = dict(
  width=4, num_blocks=2, num_modules=(1, 1, 2), head_channels=(4, 8, 8, 16), feature_dim=64
)
CROP = (96, 64)  # (H, W): multiples of 32, not square, so a transposed axis shows


def conv_bn(cin, cout, kernel, stride=1, *, bias=False, relu=True):
  layers = [nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=bias), nn.BatchNorm2d(cout)]
  return nn.Sequential(*layers, nn.ReLU()) if relu else nn.Sequential(*layers)


class Basic(nn.Module):
  def __init__(self, channels):
    super().__init__()
    self.conv1 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(channels)
    self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(channels)

  def forward(self, x):
    y = torch.relu(self.bn1(self.conv1(x)))
    return torch.relu(x + self.bn2(self.conv2(y)))


class Bottle(nn.Module):
  def __init__(self, cin, planes):
    super().__init__()
    out = 4 * planes
    self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(planes)
    self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(planes)
    self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
    self.bn3 = nn.BatchNorm2d(out)
    self.downsample = conv_bn(cin, out, 1, relu=False) if cin != out else None

  def forward(self, x):
    y = torch.relu(self.bn1(self.conv1(x)))
    y = torch.relu(self.bn2(self.conv2(y)))
    y = self.bn3(self.conv3(y))
    return torch.relu(y + (x if self.downsample is None else self.downsample(x)))


class Module(nn.Module):
  def __init__(self, channels, num_blocks):
    super().__init__()
    self.branches = nn.ModuleList(
      nn.Sequential(*(Basic(c) for _ in range(num_blocks))) for c in channels
    )
    fuse = []
    for i, ci in enumerate(channels):
      row = []
      for j, cj in enumerate(channels):
        if j > i:
          row.append(
            nn.Sequential(*conv_bn(cj, ci, 1, relu=False), nn.Upsample(scale_factor=2 ** (j - i)))
          )
        elif j == i:
          row.append(None)
        else:
          steps = [conv_bn(cj, cj, 3, 2) for _ in range(i - j - 1)]
          row.append(nn.Sequential(*steps, conv_bn(cj, ci, 3, 2, relu=False)))
      fuse.append(nn.ModuleList(row))
    self.fuse_layers = nn.ModuleList(fuse)

  def forward(self, xs):
    xs = [branch(x) for branch, x in zip(self.branches, xs)]
    out = []
    for row in self.fuse_layers:
      total = 0
      for layer, x in zip(row, xs):
        total = total + (x if layer is None else layer(x))
      out.append(torch.relu(total))
    return out


class HRNet(nn.Module):
  def __init__(
    self,
    width=48,
    num_blocks=4,
    num_modules=(1, 4, 3),
    head_channels=(32, 64, 128, 256),
    feature_dim=2048,
  ):
    super().__init__()
    self.conv1 = nn.Conv2d(3, 64, 3, 2, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(64)
    self.conv2 = nn.Conv2d(64, 64, 3, 2, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(64)
    self.layer1 = nn.Sequential(*(Bottle(64 if b == 0 else 256, 64) for b in range(num_blocks)))
    previous = [256]
    for stage, modules in zip((2, 3, 4), num_modules):
      channels = [width * 2**i for i in range(stage)]
      transition = []
      for i, c in enumerate(channels):
        if i < len(previous):
          transition.append(None if previous[i] == c else conv_bn(previous[i], c, 3))
        else:
          transition.append(nn.Sequential(conv_bn(previous[-1], c, 3, 2)))
      setattr(self, f"transition{stage - 1}", nn.ModuleList(transition))
      setattr(
        self,
        f"stage{stage}",
        nn.Sequential(*(Module(channels, num_blocks) for _ in range(modules))),
      )
      previous = channels
    self.incre_modules = nn.ModuleList(
      nn.Sequential(Bottle(c, planes)) for c, planes in zip(previous, head_channels)
    )
    self.downsamp_modules = nn.ModuleList(
      conv_bn(4 * a, 4 * b, 3, 2, bias=True) for a, b in zip(head_channels, head_channels[1:])
    )
    self.final_layer = conv_bn(4 * head_channels[-1], feature_dim, 1, bias=True)

  def forward(self, x):
    x = torch.relu(self.bn1(self.conv1(x)))
    x = self.layer1(torch.relu(self.bn2(self.conv2(x))))
    xs = [x]
    for stage in (2, 3, 4):
      transition = getattr(self, f"transition{stage - 1}")
      xs = [
        (xs[i] if layer is None else layer(xs[i])) if i < len(xs) else layer(xs[-1])
        for i, layer in enumerate(transition)
      ]
      for module in getattr(self, f"stage{stage}"):
        xs = module(xs)
    y = self.incre_modules[0](xs[0])
    for i, down in enumerate(self.downsamp_modules):
      y = self.incre_modules[i + 1](xs[i + 1]) + down(y)
    return self.final_layer(y).mean(dim=(2, 3))


class CliffStandIn(nn.Module):
  """CLIFF's module names around the encoder (its regressor made tiny: only the names matter)."""

  def __init__(self, **config):
    super().__init__()
    self.encoder = HRNet(**config)
    self.fc1 = nn.Linear(4, 4)
    self.fc2 = nn.Linear(4, 4)
    self.decpose = nn.Linear(4, 6)
    self.decshape = nn.Linear(4, 2)
    self.deccam = nn.Linear(4, 3)
    self.register_buffer("init_pose", torch.zeros(1, 6))
    self.register_buffer("init_shape", torch.zeros(1, 2))
    self.register_buffer("init_cam", torch.zeros(1, 3))


def main():
  torch.manual_seed(0)
  model = CliffStandIn(**TINY)
  encoder = model.encoder
  # Running statistics from a few batches (cumulative average), so activations stay O(1) through
  # the depth, then affine BN parameters away from (1, 0) so that every field's mapping matters.
  for m in encoder.modules():
    if isinstance(m, nn.BatchNorm2d):
      m.momentum = None
  encoder.train()
  with torch.no_grad():
    for _ in range(4):
      encoder(torch.randn(4, 3, *CROP))
    for m in encoder.modules():
      if isinstance(m, nn.BatchNorm2d):
        m.weight.uniform_(0.8, 1.2)
        m.bias.normal_(0.0, 0.1)
        m.running_var.mul_(torch.empty_like(m.running_var).uniform_(0.8, 1.2))
  encoder.eval()
  inputs = torch.randn(3, 3, *CROP)
  with torch.no_grad():
    features = encoder(inputs)
  state = OrderedDict(("module." + k, v) for k, v in model.state_dict().items())
  torch.save({"model": state}, OUT / "hrnet_tiny.pth")
  np.savez(
    OUT / "hrnet_tiny_io.npz",
    inputs=inputs.permute(0, 2, 3, 1).numpy().astype(np.float32),
    features=features.numpy().astype(np.float32),
  )
  with torch.device("meta"):
    full = HRNet()
  keys = [
    [k, list(v.shape)]
    for k, v in full.state_dict().items()
    if not k.endswith("num_batches_tracked")
  ]
  (OUT / "hrnet_w48_keys.json").write_text(json.dumps(keys, separators=(",", ":")) + "\n")
  params = sum(v.numel() for v in full.parameters())
  print(
    f"tiny: {sum(v.numel() for v in encoder.parameters())} parameters; W48: {params} parameters, {len(keys)} keys"
  )


if __name__ == "__main__":
  main()
