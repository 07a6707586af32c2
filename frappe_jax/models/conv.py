"""The pressure encoder's convolution: XLA's kernel on accelerators, shifted slices + matmul on CPU.

XLA's CPU convolution is far from the hardware at the encoder's shapes (``benchmarks/bench_conv.py``):
forward + backward of a 3 x 3, 64 -> 64 convolution on 79 x 59 cells takes about twice as long as
the same product written as nine shifted slices of the padded input, concatenated along channels
and multiplied by the reshaped kernel, and 6x as long on the 3 x 2 cells of the quickstart's last
stage; a 1 x 1 stride-2 projection is 4x slower. The one case XLA's kernel wins is a stride-1
convolution with few input channels (under 32, e.g. the quickstart's first stages), where the
slices' matmul is too thin. ``conv_general_dilated`` takes that choice per convolution (static
shapes) and only when the default backend is the CPU, at trace time (``lax.platform_dependent``
would defer it to lowering, but its conditional costs a fifth of the encoder's speed on CPU). The
price is memory: XLA keeps the slices of the large early maps for the backward pass (about 3x
the encoder's memory at the published widths; ``jax.checkpoint`` does not change that). The
results agree with XLA's convolution to float32 rounding (tests/test_conv.py).
"""

import jax
import jax.numpy as jnp

NHWC = ("NHWC", "HWIO", "NHWC")
# Below this many input channels a stride-1 convolution stays with XLA's kernel (measured, above).
MIN_SLICE_CHANNELS = 32


def _lax_conv(x, kernel, strides, padding, precision):
  return jax.lax.conv_general_dilated(
    x, kernel, strides, padding, dimension_numbers=NHWC, precision=precision
  )


def _slice_conv(x, kernel, strides, padding, precision):
  kh, kw, cin, cout = kernel.shape
  sh, sw = strides
  xp = jnp.pad(x, ((0, 0), *padding, (0, 0)))
  ho = (xp.shape[1] - kh) // sh + 1
  wo = (xp.shape[2] - kw) // sw + 1
  cols = [
    xp[:, i : i + sh * (ho - 1) + 1 : sh, j : j + sw * (wo - 1) + 1 : sw, :]
    for i in range(kh)
    for j in range(kw)
  ]
  # Channel order (row, column, input channel): the HWIO kernel's own order, so it reshapes flat.
  patches = jnp.concatenate(cols, -1) if len(cols) > 1 else cols[0]
  return jnp.einsum(
    "nhwp,po->nhwo", patches, kernel.reshape(kh * kw * cin, cout), precision=precision
  )


def conv_general_dilated(
  lhs,
  rhs,
  window_strides,
  padding,
  lhs_dilation=None,
  rhs_dilation=None,
  dimension_numbers=None,
  feature_group_count=1,
  precision=None,
):
  """``lax.conv_general_dilated``'s signature (flax's ``nn.Conv(conv_general_dilated=...)`` hook).

  Args:
    lhs: ``(N, H, W, Cin)`` input.
    rhs: ``(kh, kw, Cin, Cout)`` kernel.
    window_strides: ``(sh, sw)``.
    padding: ``"SAME"``, ``"VALID"`` or ``((top, bottom), (left, right))``.
    lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count, precision: as for
      ``lax.conv_general_dilated``; anything but NHWC / HWIO without dilation or groups goes to
      it unchanged.

  Returns:
    ``(N, H', W', Cout)``, equal to ``lax.conv_general_dilated``'s to float32 rounding.
  """
  plain = (
    lhs.ndim == 4
    and dimension_numbers is not None
    and jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
    == jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, NHWC)
    and feature_group_count == 1
    and all(d in (None, 1) or tuple(d) == (1, 1) for d in (lhs_dilation, rhs_dilation))
  )
  if not plain:
    return jax.lax.conv_general_dilated(
      lhs,
      rhs,
      window_strides,
      padding,
      lhs_dilation=lhs_dilation,
      rhs_dilation=rhs_dilation,
      dimension_numbers=dimension_numbers,
      feature_group_count=feature_group_count,
      precision=precision,
    )
  kh, kw, cin, _ = rhs.shape
  strides = tuple(int(s) for s in window_strides)
  if isinstance(padding, str):
    padding = jax.lax.padtype_to_pads(lhs.shape[1:3], (kh, kw), strides, padding)
  padding = tuple((int(lo), int(hi)) for lo, hi in padding)
  thin = strides == (1, 1) and kh * kw > 1 and cin < MIN_SLICE_CHANNELS
  if thin or jax.default_backend() != "cpu":
    return _lax_conv(lhs, rhs, strides, padding, precision)
  return _slice_conv(lhs, rhs, strides, padding, precision)
