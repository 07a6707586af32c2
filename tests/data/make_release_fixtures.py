"""Write the fixtures of tests/test_release.py with torch (never a frappe_jax dependency).

Run from the repository root with a torch venv (the CPU build: ``pip install torch==2.13.0 numpy``):

  /path/to/torch-venv/bin/python tests/data/make_release_fixtures.py

It builds, in torch, the authors' released FRAPPE as the forward pass of their
``lib/model/FRAPPE.py`` (written here from that description, at a reduced width: D = 16, a
ResNet-18 of stage widths 2/4/8/16, regressor width 32), with the module names of its state
dict, and writes:

- ``release_tiny.pth``: its state dict the way the release's training script saves it:
  ``{"epoch", "model_state_dict", "eval_loss"}`` with ``DataParallel``'s ``state_dict()`` (every
  key under ``module.``, torch's ``_metadata`` attribute on the ``OrderedDict``);
- ``release_tiny_pressure.pth``: the pressure path alone (resnet, gru, self_attention,
  regressor, the same tensors), a bare state dict without prefix;
- ``release_tiny_io.npz``: fixed inputs (``pressure`` (5, 6, 24, 20) counts, ``image_features``
  (5, 6, 16)) and the eval-mode outputs of both networks on them (``pose6d``, ``rotmat``,
  ``betas``, ``transl``, and ``pressure_*`` for the pressure path);
- ``torchvision_resnet18_tiny.pth``: a torchvision-layout ResNet-18 (``conv1`` 3-channel 7 x 7,
  ``bn1``, ``layer1`` - ``layer4``, ``fc`` to 10 classes) of stage width 2, its ``state_dict()``
  saved as torchvision's weight files are.

As the release does, attention modules are sequence-first ``nn.MultiheadAttention`` fed
batch-first ``(B, T, D)`` tensors, so they attend across the batch's windows; the temporal
encoder is applied twice to pressure and once to the image, each time with an outer residual;
pressure is divided by 255 before the network. Every parameter and BatchNorm statistic is drawn
at random (seeded) at a scale where each block changes the outputs: SYNTHETIC weights.
"""

import pathlib

import numpy as np
import torch
from torch import nn

OUT = pathlib.Path(__file__).resolve().parent
D, WIDTH, HIDDEN, HEADS = 16, 2, 32, 4
B, T, H, W = 5, 6, 24, 20
NPOSE, NSHAPE = 24 * 6, 10
NAMES = (
  "release_tiny.pth",
  "release_tiny_pressure.pth",
  "release_tiny_io.npz",
  "torchvision_resnet18_tiny.pth",
)


class Block(nn.Module):
  """torchvision's BasicBlock: names conv1, bn1, conv2, bn2, downsample.{0, 1}."""

  def __init__(self, cin, cout, stride):
    super().__init__()
    self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(cout)
    self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(cout)
    self.downsample = None
    if stride != 1 or cin != cout:
      self.downsample = nn.Sequential(
        nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
      )

  def forward(self, x):
    y = torch.relu(self.bn1(self.conv1(x)))
    y = self.bn2(self.conv2(y))
    return torch.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet18(nn.Module):
  """torchvision's resnet18 layout; ``release=True`` swaps in the release's stem and head."""

  def __init__(self, width, release, classes=10):
    super().__init__()
    if release:  # 1 channel, 3 x 3, stride 2, no padding; a 2 x 2 stride-1 max-pool; head to D
      self.conv1 = nn.Conv2d(1, width, 3, 2, 0, bias=False)
      self.maxpool = nn.MaxPool2d(2, stride=1)
    else:
      self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
      self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
    self.bn1 = nn.BatchNorm2d(width)
    chans = [width, width, 2 * width, 4 * width, 8 * width]
    for s in range(1, 5):
      stride = 1 if s == 1 else 2
      layer = nn.Sequential(Block(chans[s - 1], chans[s], stride), Block(chans[s], chans[s], 1))
      setattr(self, f"layer{s}", layer)
    self.fc = nn.Linear(8 * width, D if release else classes)

  def forward(self, x):
    x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
    for s in range(1, 5):
      x = getattr(self, f"layer{s}")(x)
    return self.fc(x.mean(dim=(2, 3)))


class TemporalEncoder(nn.Module):
  """2-layer bidirectional GRU (D per direction) -> ReLU -> Linear(2D, D), plus the input."""

  def __init__(self):
    super().__init__()
    self.gru = nn.GRU(D, D, num_layers=2, bidirectional=True)
    self.linear = nn.Linear(2 * D, D)

  def forward(self, x):  # (N, T, F), the GRU sequence-first over T
    y, _ = self.gru(x.permute(1, 0, 2))
    y = self.linear(torch.relu(y)).permute(1, 0, 2)
    return y + x


class Regressor(nn.Module):
  """3 iterations over [x, pose6d, shape, trans]: fc1 -> dropout -> fc2 -> dropout, no activation."""

  def __init__(self):
    super().__init__()
    self.fc1 = nn.Linear(D + NPOSE + NSHAPE + 3, HIDDEN)
    self.fc2 = nn.Linear(HIDDEN, HIDDEN)
    self.drop = nn.Dropout()
    self.decpose = nn.Linear(HIDDEN, NPOSE)
    self.decshape = nn.Linear(HIDDEN, NSHAPE)
    self.dectrans = nn.Linear(HIDDEN, 3)
    self.register_buffer("init_pose", torch.zeros(1, NPOSE))
    self.register_buffer("init_shape", torch.zeros(1, NSHAPE))
    self.register_buffer("init_trans", torch.zeros(1, 3))

  def forward(self, x):
    n = x.shape[0]
    pose, shape, trans = (
      b.expand(n, -1) for b in (self.init_pose, self.init_shape, self.init_trans)
    )
    for _ in range(3):
      h = self.drop(self.fc2(self.drop(self.fc1(torch.cat([x, pose, shape, trans], 1)))))
      pose = self.decpose(h) + pose
      shape = self.decshape(h) + shape
      trans = self.dectrans(h) + trans
    return pose, shape, trans


class FFN(nn.Module):
  def __init__(self):
    super().__init__()
    self.w_1 = nn.Linear(D, D)
    self.w_2 = nn.Linear(D, D)
    self.layer_norm = nn.LayerNorm(D, eps=1e-6)
    self.dropout = nn.Dropout(0.1)

  def forward(self, x):
    return self.layer_norm(self.dropout(self.w_2(nn.functional.gelu(self.w_1(x)))) + x)


class Release(nn.Module):
  def __init__(self):
    super().__init__()
    self.resnet = ResNet18(WIDTH, release=True)
    self.cross_attention = nn.MultiheadAttention(D, HEADS)
    self.self_attention = nn.MultiheadAttention(D, HEADS)
    self.ffn = FFN()
    self.gru = TemporalEncoder()
    self.regressor = Regressor()
    self.fc_output = nn.Linear(2 * D, D)

  def pressure_path(self, pressure):
    b, t, h, w = pressure.shape
    p = self.resnet(pressure.reshape(b * t, 1, h, w)).reshape(b, t, -1)
    p = self.gru(p) + p
    p = self.gru(p) + p
    return self.self_attention(p, p, p)[0] + p  # (B, T, D) given to a sequence-first MHA

  def forward(self, image, pressure):
    i = self.gru(image) + image
    p = self.pressure_path(pressure)
    i = self.self_attention(i, i, i)[0] + i
    f = self.cross_attention(p, i, i)[0] + i + p
    f = self.fc_output(torch.cat([self.ffn(f), p], dim=2))
    return self.regressor(f.reshape(-1, D))

  def pressure_only(self, pressure):
    return self.regressor(self.pressure_path(pressure).reshape(-1, D))


def rot6d_to_rotmat(x):
  """Interleaved 6D -> rotation matrices by Gram-Schmidt (columns b1, b2, b3)."""
  x = x.reshape(-1, 3, 2)
  b1 = nn.functional.normalize(x[:, :, 0], dim=1, eps=1e-6)
  a2 = x[:, :, 1]
  b2 = nn.functional.normalize(a2 - (b1 * a2).sum(1, keepdim=True) * b1, dim=1, eps=1e-6)
  return torch.stack([b1, b2, torch.cross(b1, b2, dim=1)], dim=-1)


def randomise(module, gen):
  """Every parameter and buffer drawn at a scale where it matters (torch's defaults leave the
  norms at identity and the attention biases at zero): weights U(+-1/sqrt(fan_in)) (``gain``
  times that for convolutions, which keeps the ResNet's activations from fading), biases
  U(+-1/sqrt(D)), norm scales 1 + 0.2 N(0, 1), running statistics around 0 and 1."""
  with torch.no_grad():
    for sub in module.modules():
      norm = isinstance(sub, (nn.BatchNorm2d, nn.LayerNorm))
      for name, p in sub.named_parameters(recurse=False):
        if norm:
          p.copy_((1.0 if name == "weight" else 0.0) + 0.2 * torch.randn(p.shape, generator=gen))
          continue
        fan_in = p[0].numel() if p.ndim > 1 else D
        gain = 2.0 if p.ndim == 4 else 1.0
        p.copy_(gain * (torch.rand(p.shape, generator=gen) * 2 - 1) / fan_in**0.5)
      for name, buf in sub.named_buffers(recurse=False):
        if name == "running_mean":
          buf.copy_(0.1 * torch.randn(buf.shape, generator=gen))
        elif name == "running_var":
          buf.copy_(0.5 + torch.rand(buf.shape, generator=gen))
        elif name.startswith("init_"):
          buf.copy_(0.5 * torch.randn(buf.shape, generator=gen))


def main():
  torch.manual_seed(0)
  gen = torch.Generator().manual_seed(0)
  model = Release()
  randomise(model, gen)
  model.eval()
  rng = np.random.default_rng(0)
  pressure = rng.integers(0, 256, (B, T, H, W)).astype(np.float32)
  pressure[..., : H // 3, :] = 0  # sparse rows, as contacts are
  image = rng.normal(size=(B, T, D)).astype(np.float32)
  out = {"pressure": pressure, "image_features": image}
  with torch.no_grad():
    scaled = torch.from_numpy(pressure) / 255.0  # the release's data loader scales pressure
    for prefix, result in (
      ("", model(torch.from_numpy(image), scaled)),
      ("pressure_", model.pressure_only(scaled)),
    ):
      pose, shape, trans = result
      out[f"{prefix}pose6d"] = pose.reshape(B, T, 24, 6).numpy()
      out[f"{prefix}rotmat"] = rot6d_to_rotmat(pose).reshape(B, T, 24, 3, 3).numpy()
      out[f"{prefix}betas"] = shape.reshape(B, T, NSHAPE).numpy()
      out[f"{prefix}transl"] = trans.reshape(B, T, 3).numpy()
  state = model.state_dict()
  # As the release's script saves it: DataParallel's state_dict() (an OrderedDict with torch's
  # _metadata attribute, every key under module.) inside its checkpoint dict.
  torch.save(
    {
      "epoch": 3,
      "model_state_dict": nn.DataParallel(model).state_dict(),
      "eval_loss": {"loss": 1.5},
    },
    OUT / "release_tiny.pth",
  )
  pressure_keys = ("resnet.", "gru.", "self_attention.", "regressor.")
  torch.save(
    {k: v for k, v in state.items() if k.startswith(pressure_keys)},
    OUT / "release_tiny_pressure.pth",
  )
  np.savez_compressed(OUT / "release_tiny_io.npz", **out)

  torchvision = ResNet18(WIDTH, release=False)
  randomise(torchvision, gen)
  torch.save(torchvision.state_dict(), OUT / "torchvision_resnet18_tiny.pth")
  with torch.no_grad():
    p0 = model.resnet(scaled.reshape(B * T, 1, H, W))
  print(f"pressure features: std {p0.std():.3f}, std over the batch {p0.std(0).mean():.3f}")
  for name in NAMES:
    print(f"wrote {OUT / name} ({(OUT / name).stat().st_size:,d} bytes)")


if __name__ == "__main__":
  main()
