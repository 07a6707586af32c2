"""The frozen image encoder: a small convolutional network with fixed, seeded weights.

It stands in for the paper's frozen HRNet backbone on synthetic frames
(docs/design.md#frames-and-features): ``frames (..., h, w) uint8 -> (..., F) float32``.
Architecture: pixels / 255, three 3 x 3 or 5 x 5 stride-2 convolutions with ReLU, average pooling of
the last feature map onto a coarse ``grid x grid`` layout (so the features keep where in the image
things are, not only what), then a fixed linear projection to ``F`` features.

The weights are random (He-uniform) but deterministic across machines and JAX settings: they come
from ``jax.random`` with a fixed key under the non-partitionable threefry implementation, and a
uniform draw is exact bit arithmetic. The encoder has no trainable state: ``encode`` applies
``stop_gradient`` to its parameters, so no gradient or optimizer update reaches them.
"""

import functools

import jax
import jax.numpy as jnp

from frappe_jax import _checks

# (kernel size, output channels) of the stride-2 convolutions.
LAYERS = ((5, 16), (3, 32), (3, 64))
DEFAULT_FEATURES = 256
DEFAULT_GRID = 4


@functools.lru_cache(maxsize=8)
def _params(seed: int, features: int, grid: int):
  # Drawn on the CPU whatever the default device, so that no backend's rounding of the scaling
  # step can differ; eagerly even inside a jit trace (FRAPPE's frames path calls this while
  # tracing), so the cache never holds tracers and no step recomputes the weights.
  with (
    jax.ensure_compile_time_eval(),
    jax.threefry_partitionable(False),
    jax.default_device(jax.devices("cpu")[0]),
  ):
    keys = jax.random.split(jax.random.key(seed), len(LAYERS) + 1)
    params = {}
    channels = 1
    for n, ((size, out), key) in enumerate(zip(LAYERS, keys)):
      bound = (6.0 / (size * size * channels)) ** 0.5
      params[f"conv{n}"] = jax.random.uniform(
        key, (size, size, channels, out), jnp.float32, -bound, bound
      )
      channels = out
    pooled = channels * grid * grid
    bound = (3.0 / pooled) ** 0.5  # unit-variance projection of unit-scale inputs
    params["proj"] = jax.random.uniform(keys[-1], (pooled, features), jnp.float32, -bound, bound)
  return params


def encoder_params(
  seed: int = 0, features: int = DEFAULT_FEATURES, grid: int = DEFAULT_GRID
) -> dict:
  """The fixed encoder weights: ``{"conv0", "conv1", "conv2": HWIO kernels, "proj": (P, F)}``.

  Args:
    seed: the weight seed (the generator records it; every machine gets the same weights).
    features: ``F``, the output feature size.
    grid: the pooled feature map is ``grid x grid`` cells of 64 channels (``P = 64 grid^2``).

  Raises:
    ValueError: for a non-positive ``features`` or ``grid``, or a negative ``seed``.
  """
  for name, value, low in (("seed", seed, 0), ("features", features, 1), ("grid", grid, 1)):
    _checks.integer(value, name, minimum=low)
  return dict(_params(seed, features, grid))


def _conv(x, kernel):
  return jax.lax.conv_general_dilated(
    x, kernel, window_strides=(2, 2), padding="SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
  )


def _features(params, frames, grid):
  """``(n, h, w)`` uint8 -> ``(n, F)`` features (one vectorised chunk)."""
  x = frames[..., None].astype(jnp.float32) / 255.0
  for n in range(len(LAYERS)):
    x = jax.nn.relu(_conv(x, params[f"conv{n}"]))
  n, fh, fw, c = x.shape
  x = x.reshape(n, grid, fh // grid, grid, fw // grid, c).mean(axis=(2, 4))
  return x.reshape(n, -1) @ params["proj"]


def encode(params: dict, frames, *, chunk: int = 32):
  """Features of grey-level frames.

  Args:
    params: ``encoder_params(...)``.
    frames: ``(..., h, w)`` uint8 frames (``h`` and ``w`` multiples of ``8 x grid``).
    chunk: frames per vectorised step (static): activations stay ``O(chunk)`` for any batch.

  Returns:
    ``(..., F)`` float32 features.

  Raises:
    TypeError: when ``frames`` is not uint8.
    ValueError: when the frame size does not divide into the pooling grid, or ``chunk < 1``.
  """
  frames = jnp.asarray(frames)
  if frames.dtype != jnp.uint8:
    raise TypeError(f"frames must be uint8 (0..255 grey levels), got {frames.dtype}")
  if frames.ndim < 2:
    raise ValueError(f"frames must have shape (..., h, w), got {frames.shape}")
  _checks.integer(chunk, "chunk")
  params = jax.lax.stop_gradient(params)
  pooled_size, _ = params["proj"].shape
  channels = params[f"conv{len(LAYERS) - 1}"].shape[-1]
  grid = round((pooled_size // channels) ** 0.5)
  h, w = frames.shape[-2:]
  stride = 2 ** len(LAYERS)
  if h % (stride * grid) or w % (stride * grid):
    raise ValueError(
      f"frames of {h} x {w} pixels do not divide into the encoder's {grid} x {grid} "
      f"grid after {stride}x downsampling: use multiples of {stride * grid}"
    )
  lead = frames.shape[:-2]
  return _encode_flat(params, frames.reshape(-1, h, w), grid, chunk).reshape(*lead, -1)


@functools.partial(jax.jit, static_argnames=("grid", "chunk"))
def _encode_flat(params, flat, grid, chunk):
  # Jitted with the weights as an argument, so that eager callers (the synthetic generator, a
  # chunk of frames at a time) compile once per frame count instead of once per call.
  n = flat.shape[0]
  if n <= chunk:
    return _features(params, flat, grid)
  # Whole chunks through one batched network (padding the last), rather than lax.map's per-frame
  # vmap, which lowers to slower convolutions on CPU.
  steps = -(-n // chunk)
  padded = jnp.pad(flat, ((0, steps * chunk - n), (0, 0), (0, 0))).reshape(
    steps, chunk, *flat.shape[1:]
  )
  out = jax.lax.map(lambda x: _features(params, x, grid), padded)
  return out.reshape(steps * chunk, -1)[:n]
