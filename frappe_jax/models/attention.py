"""Temporal modules: LSAM (pressure or image stream) and FCAM (pressure x image fusion).

By default both attend over time within each window, batch-first, with the padding mask: the
published code hands ``(B, T, F)`` tensors to attention layers built sequence-first, so it attends
across the batch; here batch items never mix (tests/test_models.py checks it by permuting the
batch). ``attention_axis="windows"`` reproduces the published behaviour on purpose (``attend``).
Masks are prefix masks (valid frames first, as the data pipeline pads at the tail): the GRUs take
``seq_lengths = mask.sum(-1)``, so their valid outputs never see padded frames; attention takes the
full mask, so a padded frame is never a key. Outputs at padded frames are finite and meaningless
(losses and metrics mask them).
"""

import flax.linen as nn
import jax.numpy as jnp

ATTENTION_AXES = ("time", "windows")
FFN_ACTIVATIONS = {"relu": nn.relu, "gelu": lambda x: nn.gelu(x, approximate=False)}  # torch's


def attend(attention: nn.Module, query, value, mask, axis: str):
  """``attention(query, value)`` of ``(B, T, D)`` streams along ``axis``, padded keys masked.

  ``"time"``: each window attends over its own frames. ``"windows"``: the release's behaviour
  (its sequence-first attention fed batch-first tensors): for every in-window frame index ``t``
  separately, the ``B`` windows of the batch attend to each other. Outputs then depend on which
  windows share a batch (and, in a data-parallel run, on the global batch: the release's is the
  16 windows of one GPU); in the release's unshuffled order a batch holds consecutive windows, so
  frame ``t`` attends to frames ``t + 20 k`` of its neighbourhood, across sequence boundaries.

  Args:
    attention: a ``MultiHeadDotProductAttention`` (query, key = value).
    query, value: ``(B, T, D)``.
    mask: ``(B, T)`` bool, True on valid frames.
    axis: ``"time"`` or ``"windows"``.
  """
  if axis == "time":
    return attention(query, value, mask=nn.make_attention_mask(mask, mask))
  if axis != "windows":
    raise ValueError(f"attention_axis must be one of {ATTENTION_AXES}, got {axis!r}")
  m = _swap(mask)
  return _swap(attention(_swap(query), _swap(value), mask=nn.make_attention_mask(m, m)))


def _swap(x):
  return jnp.swapaxes(x, 0, 1)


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
    attention_axis: ``"time"`` or ``"windows"`` (``attend``).
    self_attend: False leaves out the self-attention (a model that shares one between streams
      applies it itself).
  """

  hidden: int
  num_heads: int
  num_gru_layers: int = 2
  attention_axis: str = "time"
  self_attend: bool = True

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
    if not self.self_attend:
      return x
    attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="self_attention")
    return x + attend(attention, x, x, mask, self.attention_axis)


class FCAM(nn.Module):
  """Fusion cross-attention: pressure features query the image features.

  ``a = MHA(q = pressure, k = v = image)``; ``x = LN(pressure + image + a)`` (residuals from both
  streams; the release has no LayerNorm there: ``norm=False``); ``x = LN(x + Dropout(FF(x)))``
  with ``FF = Dense(ff_dim) -> activation -> Dense(D)``; the output is ``Dense(D)([x, pressure])``
  (docs/design.md#fcam). LayerNorms use Flax's epsilon 1e-6, the release's FFN's.

  Attributes:
    num_heads: attention heads.
    ff_dim: hidden width of the feed-forward block.
    attention_axis: ``"time"`` or ``"windows"`` (``attend``).
    activation: ``"relu"`` or ``"gelu"`` (exact, torch's ``F.gelu``).
    dropout: dropout rate on the feed-forward output (train mode needs a ``'dropout'`` rng).
    norm: the LayerNorm after the cross-attention sum.
  """

  num_heads: int
  ff_dim: int
  attention_axis: str = "time"
  activation: str = "relu"
  dropout: float = 0.0
  norm: bool = True

  @nn.compact
  def __call__(self, pressure, image, mask, train: bool = False):
    """``pressure``, ``image`` ``(B, T, D)``, ``mask`` ``(B, T)`` bool -> fused ``(B, T, D)``."""
    _check_sequence("FCAM pressure", pressure, mask)
    if image.shape != pressure.shape:
      raise ValueError(
        f"FCAM image features must have the pressure shape {pressure.shape}, got {image.shape}"
      )
    mask = mask.astype(bool)
    d = pressure.shape[-1]
    attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, name="cross_attention")
    if self.activation not in FFN_ACTIVATIONS:
      raise ValueError(
        f"ffn_activation must be one of {tuple(FFN_ACTIVATIONS)}, got {self.activation!r}"
      )
    x = pressure + image + attend(attention, pressure, image, mask, self.attention_axis)
    if self.norm:
      x = nn.LayerNorm(name="norm_attention")(x)
    f = nn.Dense(d, name="ff_out")(
      FFN_ACTIVATIONS[self.activation](nn.Dense(self.ff_dim, name="ff_in")(x))
    )
    f = nn.Dropout(self.dropout, deterministic=not train)(f)
    x = nn.LayerNorm(name="norm_ff")(x + f)
    return nn.Dense(d, name="project")(jnp.concatenate([x, pressure], axis=-1))
