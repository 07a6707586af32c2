"""The pressure encoder's convolution: XLA's kernel, except where shifted slices + a matmul win on CPU.

On CPU, with YNNPACK's fusions off (``frappe_jax._env.XLA_WORKAROUND``: with them on, XLA's CPU
convolutions at the encoder's shapes are 2-5x slower still), XLA's kernel is the fastest choice
for most of the encoder (``benchmarks/bench_conv.py --sweep``), but not for three kinds of
convolution, which are written as shifted slices of the padded input concatenated along channels
and one matmul with the reshaped kernel:

- 1 x 1 strided projections (a strided slice and a matmul, 1.3-2.7x faster);
- strided 3 x 3 convolutions on up to 64 input channels (1.2-2.4x; about even on the published
  one-channel stem);
- stride-1 convolutions whose output has under 16 positions, such as the quickstart's last stage
  on 3 x 2 cells, where XLA's kernel has a large fixed cost (6x).

Elsewhere XLA's kernel is faster (stride-1 3 x 3 convolutions on larger maps: 1.1-3.9x) or
about even (strided ones on 128 or more channels). ``conv_general_dilated`` takes that choice per
convolution (static shapes), and only when the default backend is the CPU, at trace time
(``lax.platform_dependent`` would defer it to lowering, but its conditional costs a fifth of the
encoder's speed on CPU). The results agree with XLA's convolution to float32 rounding
(tests/test_conv.py).
"""

import jax
import jax.numpy as jnp

NHWC = ("NHWC", "HWIO", "NHWC")
# The choice rule's thresholds (measured, above): strided convolutions on up to this many input
# channels, and stride-1 ones with fewer output positions than this, take the slices.
MAX_STRIDED_SLICE_CHANNELS = 64
MIN_XLA_POSITIONS = 16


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
  strides, padding = window(lhs.shape, rhs.shape, window_strides, padding)
  if jax.default_backend() == "cpu" and _slices_win(lhs.shape, rhs.shape, strides, padding):
    return _slice_conv(lhs, rhs, strides, padding, precision)
  return _lax_conv(lhs, rhs, strides, padding, precision)


def window(x_shape, kernel_shape, window_strides, padding):
  """``(strides, padding)`` as int tuples, ``"SAME"`` / ``"VALID"`` resolved for these NHWC / HWIO
  shapes: the form ``_slices_win``, ``_slice_conv`` and ``_lax_conv`` take."""
  strides = tuple(int(s) for s in window_strides)
  if isinstance(padding, str):
    padding = jax.lax.padtype_to_pads(x_shape[1:3], kernel_shape[:2], strides, padding)
  return strides, tuple((int(lo), int(hi)) for lo, hi in padding)


def _slices_win(x_shape, kernel_shape, strides, padding):
  kh, kw, cin, _ = kernel_shape
  if kh * kw == 1:
    return True
  if strides != (1, 1):
    return cin <= MAX_STRIDED_SLICE_CHANNELS
  positions = 1
  for size, k, (lo, hi) in zip(x_shape[1:3], (kh, kw), padding):
    positions *= size + lo + hi - k + 1
  return positions < MIN_XLA_POSITIONS
