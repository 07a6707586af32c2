"""Temporal modules: LSAM (pressure or image stream) and FCAM (pressure x image fusion).

Both attend over time within each window, batch-first, with the padding mask: the published code
hands ``(B, T, F)`` tensors to attention layers built sequence-first, so it attends across the
batch; here batch items never mix (tests/test_models.py checks it by permuting the batch).
Masks are prefix masks (valid frames first, as the data pipeline pads at the tail): the GRUs take
``seq_lengths = mask.sum(-1)``, so their valid outputs never see padded frames; attention takes the
full mask, so a padded frame is never a key. Outputs at padded frames are finite and meaningless
(losses and metrics mask them).
"""

import flax.linen as nn
import jax.numpy as jnp


def _check_sequence(name, x, mask):
  if x.ndim != 3 or mask.shape != x.shape[:2]:
    raise ValueError(
      f"{name} must have shape (B, T, D) with mask (B, T), got {x.shape} and mask {mask.shape}"
    )


class LSAM(nn.Module):
  """Long and short term attention module: bidirectional GRUs, then self-attention over time.

  Attributes:
    hidden: GRU width per direction; the input width must be ``2 * hidden`` so the residuals add.
    num_heads: attention heads (the input width must divide by it).
    num_gru_layers: stacked bidirectional GRU layers (2 in the paper), each with a residual.
  """

  hidden: int
  num_heads: int
  num_gru_layers: int = 2

  @nn.compact
  def __call__(self, x, mask):
    """``x`` ``(B, T, 2 hidden)`` and a ``(B, T)`` bool prefix ``mask`` -> ``(B, T, 2 hidden)``."""
    _check_sequence("LSAM input", x, mask)
    if x.shape[-1] != 2 * self.hidden:
      raise ValueError(
        f"LSAM input width must be 2 * hidden = {2 * self.hidden}, got {x.shape[-1]}"
      )
    mask = mask.astype(bool)
    lengths = mask.sum(-1)
    for i in range(self.num_gru_layers):
      forward = nn.RNN(nn.GRUCell(self.hidden, name=f"gru{i + 1}_forward"))
      backward = nn.RNN(nn.GRUCell(self.hidden, name=f"gru{i + 1}_backward"))
      x = x + nn.Bidirectional(forward, backward)(x, seq_lengths=lengths)
    attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="self_attention")
    return x + attention(x, x, mask=nn.make_attention_mask(mask, mask))


class FCAM(nn.Module):
  """Fusion cross-attention: pressure features query the image features.

  ``a = MHA(q = pressure, k = v = image)``; ``x = LN(pressure + image + a)`` (residuals from both
  streams); ``x = LN(x + FF(x))`` with ``FF = Dense(ff_dim) -> relu -> Dense(D)``; the output is
  ``Dense(D)([x, pressure])`` (DESIGN.md §4).

  Attributes:
    num_heads: attention heads.
    ff_dim: hidden width of the feed-forward block.
  """

  num_heads: int
  ff_dim: int

  @nn.compact
  def __call__(self, pressure, image, mask):
    """``pressure``, ``image`` ``(B, T, D)``, ``mask`` ``(B, T)`` bool -> fused ``(B, T, D)``."""
    _check_sequence("FCAM pressure", pressure, mask)
    if image.shape != pressure.shape:
      raise ValueError(
        f"FCAM image features must have the pressure shape {pressure.shape}, got {image.shape}"
      )
    mask = mask.astype(bool)
    d = pressure.shape[-1]
    attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="cross_attention")
    a = attention(pressure, image, mask=nn.make_attention_mask(mask, mask))
    x = nn.LayerNorm(name="norm_attention")(pressure + image + a)
    f = nn.Dense(d, name="ff_out")(nn.relu(nn.Dense(self.ff_dim, name="ff_in")(x)))
    x = nn.LayerNorm(name="norm_ff")(x + f)
    return nn.Dense(d, name="project")(jnp.concatenate([x, pressure], axis=-1))
