"""HRNet, the image-classification network, in Flax Linen: CLIFF's HRNet-W48 image encoder.

The layers, in order (Wang et al., "Deep High-Resolution Representation Learning", the
HRNet-Image-Classification release; CLIFF keeps it whole but for the ImageNet classifier):

- stem: two 3 x 3 stride-2 convolutions to 64 channels, each with BatchNorm and ReLU (1/4 size);
- stage 1 (``layer1``): ``num_blocks`` Bottleneck blocks of 64 planes (256 channels out);
- stages 2, 3, 4: 2, 3, 4 parallel branches of ``W, 2W, 4W, 8W`` channels at 1/4 .. 1/32 of the
  input size, each stage ``num_modules`` high-resolution modules. A module runs ``num_blocks``
  BasicBlocks on every branch, then fuses: output branch ``i`` is the ReLU of the sum over input
  branches ``j`` of branch ``j`` brought to branch ``i`` (identity for ``j = i``; a 1 x 1
  convolution + BN + nearest upsampling by ``2^(j-i)`` from a lower resolution; ``i - j`` 3 x 3
  stride-2 convolutions + BN, with ReLU between but not after, from a higher one). Before a stage,
  a transition adds its new lowest-resolution branch by a 3 x 3 stride-2 convolution + BN + ReLU
  of the previous lowest one (stage 2's branches both come from ``layer1``'s output, branch 0 by a
  stride-1 convolution to ``W`` channels);
- head: one Bottleneck per branch to ``4 x head_channels`` (128, 256, 512, 1024) channels
  (``incre_modules``), summed from the highest resolution down, each step a 3 x 3 stride-2
  convolution with bias + BN + ReLU (``downsamp_modules``); a 1 x 1 convolution with bias + BN +
  ReLU to ``feature_dim`` (2048) channels (``final_layer``); the average over the whole map.

Every 3 x 3 convolution pads one pixel on each side, as torch's ``padding=1`` (Flax's ``"SAME"``
pads stride-2 convolutions asymmetrically, which would shift every lower-resolution map), so the
input's height and width must be multiples of 32. BatchNorm uses torch's epsilon (1e-5); its
momentum 0.9 is torch's 0.1 (Flax weighs the old running value, torch the new batch).

Submodules are named after the torch state dict's module paths (``stage3.1.branches.2.0``,
``fuse_layers.3.0.2``, ...), so a torch key is a Flax path joined with dots; ``weights.py`` maps
the leaves (``weight`` <-> ``kernel`` / ``scale``, ``running_mean`` <-> ``batch_stats/mean``).
"""

import functools
from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

STEM_CHANNELS = 64
BOTTLENECK_EXPANSION = 4
NUM_STAGES = 4
DOWNSAMPLING = 32  # the input size must divide by the lowest branch's 1/32 scale
BN_EPSILON = 1e-5
BN_MOMENTUM = 0.9  # torch's momentum 0.1


def _conv(features, kernel, *, stride=1, bias=False, name, precision):
  pad = kernel // 2
  return nn.Conv(
    features,
    (kernel, kernel),
    strides=stride,
    padding=((pad, pad), (pad, pad)),
    use_bias=bias,
    precision=precision,
    name=name,
  )


def _bn(train, name):
  return nn.BatchNorm(
    use_running_average=not train, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, name=name
  )


class BasicBlock(nn.Module):
  """Two 3 x 3 convolutions with a residual (a branch's block; it keeps the branch's channels)."""

  features: int
  precision: str | None = None

  @nn.compact
  def __call__(self, x, train: bool = False):
    y = nn.relu(
      _bn(train, "bn1")(_conv(self.features, 3, name="conv1", precision=self.precision)(x))
    )
    y = _bn(train, "bn2")(_conv(self.features, 3, name="conv2", precision=self.precision)(y))
    return nn.relu(x + y)


class Bottleneck(nn.Module):
  """1 x 1, 3 x 3, 1 x 1 convolutions to ``4 planes`` channels with a residual."""

  planes: int
  precision: str | None = None

  @nn.compact
  def __call__(self, x, train: bool = False):
    out = self.planes * BOTTLENECK_EXPANSION
    conv = functools.partial(_conv, precision=self.precision)
    y = nn.relu(_bn(train, "bn1")(conv(self.planes, 1, name="conv1")(x)))
    y = nn.relu(_bn(train, "bn2")(conv(self.planes, 3, name="conv2")(y)))
    y = _bn(train, "bn3")(conv(out, 1, name="conv3")(y))
    if x.shape[-1] != out:
      x = _bn(train, "downsample.1")(conv(out, 1, name="downsample.0")(x))
    return nn.relu(x + y)


class HighResolutionModule(nn.Module):
  """BasicBlocks on each branch, then every branch fused into every other (see the module doc)."""

  channels: tuple[int, ...]
  num_blocks: int
  precision: str | None = None

  @nn.compact
  def __call__(self, xs: Sequence, train: bool = False) -> list:
    conv = functools.partial(_conv, precision=self.precision)
    xs = list(xs)
    for i, c in enumerate(self.channels):
      for b in range(self.num_blocks):
        xs[i] = BasicBlock(c, self.precision, name=f"branches.{i}.{b}")(xs[i], train)
    fused = []
    for i, c in enumerate(self.channels):
      total = None
      for j, x in enumerate(xs):
        if j > i:
          x = _bn(train, f"fuse_layers.{i}.{j}.1")(conv(c, 1, name=f"fuse_layers.{i}.{j}.0")(x))
          x = jnp.repeat(jnp.repeat(x, 2 ** (j - i), axis=1), 2 ** (j - i), axis=2)
        elif j < i:
          for k in range(i - j):
            last = k == i - j - 1
            name = f"fuse_layers.{i}.{j}.{k}"
            x = conv(c if last else self.channels[j], 3, stride=2, name=f"{name}.0")(x)
            x = _bn(train, f"{name}.1")(x)
            if not last:
              x = nn.relu(x)
        total = x if total is None else total + x
      fused.append(nn.relu(total))
    return fused


class HRNet(nn.Module):
  """The HRNet image-classification network without its classifier: images -> pooled features.

  The defaults are HRNet-W48 as CLIFF (and so MotionPRO's released ``feature_hrnet.pth``) uses
  it; smaller ``width`` (18, 32), ``num_blocks``, ``num_modules``, ``head_channels`` and
  ``feature_dim`` give the other published widths or small test networks.

  Attributes:
    width: ``W``, the channels of the highest-resolution branch (branches: W, 2W, 4W, 8W).
    num_blocks: blocks per branch in every module, and Bottlenecks in stage 1.
    num_modules: high-resolution modules in stages 2, 3 and 4.
    head_channels: the head's Bottleneck planes per branch (output 4x these).
    feature_dim: channels of the final 1 x 1 convolution, the feature size.
    precision: passed to every convolution (e.g. ``"highest"`` for full float32 on GPUs and
      TPUs, whose default float32 convolutions may round operands to TF32 / bfloat16).
  """

  width: int = 48
  num_blocks: int = 4
  num_modules: tuple[int, int, int] = (1, 4, 3)
  head_channels: tuple[int, int, int, int] = (32, 64, 128, 256)
  feature_dim: int = 2048
  precision: str | None = None

  @nn.compact
  def __call__(self, images, train: bool = False):
    """Features of normalised crops.

    Args:
      images: ``(..., H, W, 3)`` float crops, ImageNet-normalised RGB (``normalize``); ``H`` and
        ``W`` multiples of 32 (256 x 192 for CLIFF's crops).
      train: update the BatchNorm statistics (``mutable=["batch_stats"]``); the features for a
        frozen encoder use the stored running statistics (the default).

    Returns:
      ``(..., feature_dim)`` float32 features.

    Raises:
      ValueError: for images that are not ``(..., H, W, 3)`` with sides multiples of 32.
    """
    if images.ndim < 3 or images.shape[-1] != 3:
      raise ValueError(f"images must have shape (..., H, W, 3), got {images.shape}")
    h, w = images.shape[-3:-1]
    if h % DOWNSAMPLING or w % DOWNSAMPLING or h == 0 or w == 0:
      raise ValueError(
        f"images of {h} x {w} pixels: HRNet needs sides that are multiples of {DOWNSAMPLING}"
      )
    lead = images.shape[:-3]
    x = jnp.asarray(images, jnp.float32).reshape(-1, h, w, 3)
    conv = functools.partial(_conv, precision=self.precision)
    x = nn.relu(_bn(train, "bn1")(conv(STEM_CHANNELS, 3, stride=2, name="conv1")(x)))
    x = nn.relu(_bn(train, "bn2")(conv(STEM_CHANNELS, 3, stride=2, name="conv2")(x)))
    for b in range(self.num_blocks):
      x = Bottleneck(STEM_CHANNELS, self.precision, name=f"layer1.{b}")(x, train)

    xs = [x]
    for stage, modules in zip(range(2, NUM_STAGES + 1), self.num_modules):
      channels = tuple(self.width * 2**i for i in range(stage))
      prefix = f"transition{stage - 1}"
      inputs = []
      for i, c in enumerate(channels):
        if i < len(xs) and xs[i].shape[-1] == c:
          inputs.append(xs[i])
          continue
        if i < len(xs):  # only stage 2's branch 0: layer1's 256 channels to W
          y = conv(c, 3, name=f"{prefix}.{i}.0")(xs[i])
          inputs.append(nn.relu(_bn(train, f"{prefix}.{i}.1")(y)))
          continue
        y = conv(c, 3, stride=2, name=f"{prefix}.{i}.0.0")(xs[-1])
        inputs.append(nn.relu(_bn(train, f"{prefix}.{i}.0.1")(y)))
      xs = inputs
      for m in range(modules):
        xs = HighResolutionModule(
          channels, self.num_blocks, self.precision, name=f"stage{stage}.{m}"
        )(xs, train)

    ys = [
      Bottleneck(planes, self.precision, name=f"incre_modules.{i}.0")(x, train)
      for i, (planes, x) in enumerate(zip(self.head_channels, xs))
    ]
    y = ys[0]
    for i, planes in enumerate(self.head_channels[1:]):
      down = conv(
        planes * BOTTLENECK_EXPANSION, 3, stride=2, bias=True, name=f"downsamp_modules.{i}.0"
      )
      y = ys[i + 1] + nn.relu(_bn(train, f"downsamp_modules.{i}.1")(down(y)))
    y = conv(self.feature_dim, 1, bias=True, name="final_layer.0")(y)
    y = nn.relu(_bn(train, "final_layer.1")(y))
    return jnp.mean(y, axis=(1, 2)).reshape(*lead, self.feature_dim)
