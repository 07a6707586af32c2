"""The release's temporal encoder: a torch-layout GRU cell and the shared bidirectional GRU block.

The authors' code runs one ``TemporalEncoder`` (a 2-layer bidirectional GRU with ``H`` per
direction, ReLU, a linear map ``2H -> D`` and a residual) on both streams. Its GRU is torch's
``nn.GRU``: gates in the order (r, z, n), an input and a recurrent bias for every gate, and the
candidate's recurrent bias inside the reset product, ``n = tanh(W_in x + b_in + r (W_hn h +
b_hn))``. ``TorchGRUCell`` keeps exactly that parametrisation (Flax's ``GRUCell`` folds the
redundant biases away), so a torch state dict imports without loss and the parameter count is the
release's. Masks are prefix masks as everywhere: the GRUs take ``seq_lengths``, so valid outputs
never see padded frames (the release runs its GRU over the zero padding).
"""

import flax.linen as nn
import jax
import jax.numpy as jnp

GATES = 3  # r, z, n (torch's order)


def _orthogonal_gates(key, shape, dtype=jnp.float32):
  """``(H, 3H)``: an orthogonal ``H x H`` block per gate (Flax's ``GRUCell`` recurrence init)."""
  h = shape[0]
  keys = jax.random.split(key, GATES)
  return jnp.concatenate([nn.initializers.orthogonal()(k, (h, h), dtype) for k in keys], axis=-1)


class TorchGRUCell(nn.RNNCellBase):
  """One direction of one layer of torch's ``nn.GRU``, torch's parameters and gate order.

  ``ih``: ``Dense(3H)`` of the input (kernel = torch ``weight_ih.T``, bias ``bias_ih``); ``hh``:
  ``Dense(3H)`` of the state (``weight_hh.T``, ``bias_hh``); the ``3H`` axis is (r, z, n)::

    r = sigmoid(x_r + h_r),  z = sigmoid(x_z + h_z),  n = tanh(x_n + r * h_n),
    h' = (1 - z) * n + z * h

  Attributes:
    features: ``H``, the state width.
  """

  features: int

  @nn.compact
  def __call__(self, carry, inputs):
    """``(h (..., H), x (..., I)) -> (h', h')``."""
    h = self.features
    x_r, x_z, x_n = jnp.split(nn.Dense(GATES * h, name="ih")(inputs), GATES, axis=-1)
    h_r, h_z, h_n = jnp.split(
      nn.Dense(GATES * h, kernel_init=_orthogonal_gates, name="hh")(carry), GATES, axis=-1
    )
    r = nn.sigmoid(x_r + h_r)
    z = nn.sigmoid(x_z + h_z)
    n = jnp.tanh(x_n + r * h_n)
    new = (1.0 - z) * n + z * carry
    return new, new

  @nn.nowrap
  def initialize_carry(self, rng, input_shape):
    """Zeros ``(..., H)`` for inputs ``(..., I)`` (torch's default ``h_0``)."""
    del rng
    return jnp.zeros(tuple(input_shape[:-1]) + (self.features,), jnp.float32)

  @property
  def num_feature_axes(self) -> int:
    return 1


class TemporalEncoder(nn.Module):
  """``x + Dense(D)(relu(BiGRU_L(x)))``: the release's temporal encoder, ``(B, T, D) -> (B, T, D)``.

  ``BiGRU_L`` stacks ``num_layers`` bidirectional layers of ``TorchGRUCell`` (layer ``l + 1``
  reads ``[forward, backward]`` of layer ``l``, as torch's ``num_layers``); the cells are named
  ``gru_l<l>`` and ``gru_l<l>_reverse`` after torch's parameter suffixes. The release applies it
  with a second, outer residual, ``TE(x) + x = L(x) + 2x``, which is the caller's (``FRAPPE``).

  Attributes:
    hidden: ``H`` per direction (the release: ``D``).
    num_layers: stacked bidirectional layers (the release: 2).
  """

  hidden: int
  num_layers: int

  @nn.compact
  def __call__(self, x, mask):
    """``x`` ``(B, T, D)`` and a ``(B, T)`` bool prefix ``mask`` -> ``(B, T, D)``."""
    if x.ndim != 3 or mask.shape != x.shape[:2]:
      raise ValueError(
        f"TemporalEncoder input must have shape (B, T, D) with mask (B, T), got {x.shape} and "
        f"mask {mask.shape}"
      )
    lengths = mask.astype(bool).sum(-1)
    y = x
    for layer in range(self.num_layers):
      forward = nn.RNN(TorchGRUCell(self.hidden, name=f"gru_l{layer}"))
      backward = nn.RNN(TorchGRUCell(self.hidden, name=f"gru_l{layer}_reverse"))
      y = nn.Bidirectional(forward, backward)(y, seq_lengths=lengths)
    return x + nn.Dense(x.shape[-1], name="linear")(nn.relu(y))
