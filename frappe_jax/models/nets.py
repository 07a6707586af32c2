"""PressureNet, ImageNet and FRAPPE assembled from a config (docs/design.md#models), parameter counts.

The models map a window to per-frame SMPL pose and translation::

  PressureNet: pressure -> PressureEncoder -> LSAM -> Regressor
  ImageNet:    features | frames -> frozen encoder -> [Dense] -> LSAM -> Regressor
  FRAPPE:      pressure -> PressureEncoder -> LSAM ----------------------\\
               features | frames -> frozen encoder -> [Dense] -> LSAM -> FCAM -> Regressor

and return ``{"pose6d": (B, T, 24, 6), "rotmat": (B, T, 24, 3, 3), "transl": (B, T, 3)}`` (local
joint rotations, joint 0 the global orientation; translation in metres, world pelvis =
``J_0(betas) + transl``). Ablations (paper Tab. 5): ``use_lsam=False`` feeds per-frame features to
the regressor; ``fusion="concat"`` replaces FCAM by ``Dense(D)([pressure, image])``;
``temporal="shared"`` runs one LSAM on both streams. ``temporal="release"`` with the switches of
``model_config`` builds the authors' released network exactly (``configs/frappe_release.py``)::

  p = encoder(pressure); p = TE(p) + p; p = TE(p) + p      # one TemporalEncoder, shared
  i = TE(i) + i;  p = SA(p) + p;  i = SA(i) + i             # one self-attention, shared
  FCAM without the LayerNorm after the sum, GELU FFN, dropout 0.1; regressor without activation,
  iterating 10 betas too
"""

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from frappe_jax import body
from frappe_jax._pickle import NpzArchive
from frappe_jax.render import encoder

from .attention import ATTENTION_AXES, FCAM, FFN_ACTIVATIONS, LSAM, attend
from .encoders import PressureEncoder
from .regressor import ACTIVATIONS, CONSTANTS, NUM_BETAS, NUM_JOINTS, START_SHAPES, Regressor
from .temporal import TemporalEncoder

KINDS = ("pressure", "image", "frappe")
FUSIONS = ("fcam", "concat")
TEMPORALS = ("separate", "shared", "release")
RELEASE_GRU_LAYERS = 2
RELEASE_PRESSURE_PASSES = 2  # the release runs its temporal encoder twice on pressure, once on RGB
# docs/design.md#sizes. The published width of FCAM's feed-forward block is not stated; we assume D.
SIZES = {
  "published": {
    "encoder_width": 64,
    "feature_dim": 2048,
    "gru_hidden": 1024,
    "num_heads": 4,
    "regressor_hidden": 1024,
    "fcam_ff_dim": 2048,
  },
  "small": {
    "encoder_width": 8,
    "feature_dim": 64,
    "gru_hidden": 32,
    "num_heads": 2,
    "regressor_hidden": 128,
    "fcam_ff_dim": 64,
  },
}
FALLBACK_PELVIS_HEIGHT = 0.9  # metres


def fallback_init(rest_pelvis=(0.0, 0.0, 0.0)):
  """The fallback initial pose: identity body joints, root Rx(+90 deg), pelvis 0.9 m over (0, 0).

  The world origin is the centre of the default mat (``frappe_jax.mat.DEFAULT_GEOMETRY``).

  Args:
    rest_pelvis: ``J_0(betas)`` of the body in use, canonical frame, metres (the built-in body's is
      the origin); the translation is ``(0, 0, 0.9) - J_0`` so that the pelvis lands at 0.9 m.

  Returns:
    ``(pose6d, transl)`` as nested tuples ``(24, 6)`` and ``(3,)``.
  """
  rest_pelvis = np.asarray(rest_pelvis, np.float64)
  if rest_pelvis.shape != (3,):
    raise ValueError(f"rest_pelvis must have shape (3,), got {rest_pelvis.shape}")
  rot = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
  rot[0] = np.asarray(body.rotation_about_axis("x", np.pi / 2))
  pose6d = np.asarray(body.matrix_to_rot6d(rot))
  transl = np.array([0.0, 0.0, FALLBACK_PELVIS_HEIGHT]) - rest_pelvis
  return _as_tuple(pose6d), _as_tuple(transl)


def load_mean_pose(path):
  """The training-set mean ``(pose6d, transl)`` from ``mean_pose.npz`` (written by data.prepare).

  Returns:
    nested tuples ``(24, 6)`` (6D, interleaved) and ``(3,)`` (metres).
  """
  with NpzArchive(path) as f:  # np.load would allocate what a member's header claims
    missing = {"pose6d", "transl"} - set(f.files)
    if missing:
      raise ValueError(f"{path}: mean_pose.npz lacks {sorted(missing)} (has {sorted(f.files)})")
    pose6d, transl = np.asarray(f["pose6d"], np.float64), np.asarray(f["transl"], np.float64)
  if pose6d.shape != (NUM_JOINTS, 6) or transl.shape != (3,):
    raise ValueError(
      f"{path}: pose6d must be (24, 6) and transl (3,), got {pose6d.shape} and {transl.shape}"
    )
  if not (np.isfinite(pose6d).all() and np.isfinite(transl).all()):
    raise ValueError(f"{path}: pose6d and transl must be finite")
  return _as_tuple(pose6d), _as_tuple(transl)


def _as_tuple(x):
  return tuple(_as_tuple(v) for v in x) if np.ndim(x) else float(x)


def model_config(
  size: str = "small", kind: str = "pressure", **overrides
) -> ml_collections.ConfigDict:
  """The model config for a size and kind: the one place the models' hyper-parameters live.

  ``overrides`` replace any field (ablations included); ``build_model`` turns the config into
  modules, which have no defaults of their own. Fields:

  - ``kind``: "pressure" (PressureNet), "image" (ImageNet: the image branch alone, the fusion
    table's VIBE-like row) or "frappe"; ``size``: the name of the ``SIZES`` row.
  - ``encoder_width`` (ResNet-18 stage-1 channels), ``feature_dim`` (D), ``gru_hidden`` (per
    direction; D / 2 so LSAM's residual adds; any width with ``temporal="release"``, whose
    linear layer maps back to D: the release's is D), ``num_heads``, ``regressor_hidden``,
    ``fcam_ff_dim`` (FCAM's feed-forward width): from ``SIZES[size]``.
  - ``regressor_iterations`` (3), ``dropout`` (0.5), ``pressure_scale`` (1/255: uint8 counts ->
    [0, 1]).
  - Ablations (paper Table 5): ``use_lsam`` (True), ``fusion`` ("fcam" | "concat"),
    ``temporal`` ("separate" | "shared": one LSAM on both streams | "release": the authors'
    ``TemporalEncoder``, one for both streams, twice on pressure, see the module docstring).
  - The release's switches (today's behaviour by default; ``configs/frappe_release.py`` sets
    them all): ``shared_self_attention`` (False: one self-attention per stream; True: one for
    both, FRAPPE only; implied by ``temporal="shared"``, whose one LSAM holds it),
    ``attention_axis`` ("time": over a window's frames | "windows": the release's attention
    over the batch's windows, per frame index, see ``attention.attend``), ``ffn_activation``
    ("relu" | "gelu") and ``ffn_dropout`` (0.0) of FCAM's feed-forward block, ``fusion_norm``
    (True: the LayerNorm after FCAM's cross-attention sum), ``regressor_activation`` ("relu" |
    None), ``estimate_shape`` (False; True iterates 10 betas in the regressor and the outputs
    carry ``betas``), ``stem_padding`` (1; the release's 0).
  - ``encoder_init``: None, or the path of a torchvision ResNet-18 state dict (ImageNet weights
    the user downloaded) that a run's initial pressure encoder starts from (stem BatchNorm and
    the four stages; the one-channel stem convolution and the head stay fresh, as the release's);
    ``torch_import.encoder_from_torchvision``.
  - ``image_encoder_seed`` / ``image_encoder_features``: the frozen encoder of
    ``frappe_jax.render.encoder`` for frames (match the generator's).
  - ``init_pose6d`` ``(24, 6)`` / ``init_transl`` ``(3,)``: the regressor's starting point as
    nested tuples (None: ``fallback_init``; a run fills them with the training-set mean pose);
    ``init_betas`` ``(10,)`` (None: zeros, the mean shape), read with ``estimate_shape`` only.
    ``import_torch_state_dict`` fills all three from a release checkpoint's buffers. ``init``
    copies them into the ``"constants"`` variables the regressor reads, so they are inputs of
    the compiled steps, not constants in them: one compiled step serves every dataset.
  """
  if size not in SIZES:
    raise ValueError(f"size must be one of {sorted(SIZES)}, got {size!r}")
  if kind not in KINDS:
    raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
  config = ml_collections.ConfigDict(
    dict(
      kind=kind,
      size=size,
      **SIZES[size],
      regressor_iterations=3,
      dropout=0.5,
      pressure_scale=1.0 / 255.0,
      use_lsam=True,
      fusion="fcam",
      temporal="separate",
      shared_self_attention=False,
      attention_axis="time",
      ffn_activation="relu",
      ffn_dropout=0.0,
      fusion_norm=True,
      regressor_activation=ml_collections.FieldReference("relu", field_type=str),
      estimate_shape=False,
      stem_padding=1,
      encoder_init=ml_collections.config_dict.placeholder(str),
      image_encoder_seed=0,
      image_encoder_features=256,
      init_pose6d=ml_collections.config_dict.placeholder(tuple),
      init_transl=ml_collections.config_dict.placeholder(tuple),
      init_betas=ml_collections.config_dict.placeholder(tuple),
    )
  )
  unknown = set(overrides) - set(config.keys())
  if unknown:
    raise ValueError(
      f"unknown model config fields {sorted(unknown)}; known: {sorted(config.keys())}"
    )
  config.update(overrides)
  return config


def _check(config) -> None:
  """The constraints between a model config's fields (types are the config's own)."""
  for field, choices in (
    ("kind", KINDS),
    ("fusion", FUSIONS),
    ("temporal", TEMPORALS),
    ("attention_axis", ATTENTION_AXES),
    ("ffn_activation", tuple(FFN_ACTIVATIONS)),
    ("regressor_activation", tuple(ACTIVATIONS)),
  ):
    if config[field] not in choices:
      raise ValueError(f"model.{field} must be one of {choices}, got {config[field]!r}")
  if not 0.0 <= config.ffn_dropout < 1.0:
    raise ValueError(f"model.ffn_dropout must be in [0, 1), got {config.ffn_dropout}")
  if config.stem_padding < 0:
    raise ValueError(f"model.stem_padding must be >= 0, got {config.stem_padding}")
  d = config.feature_dim
  if config.use_lsam and config.temporal != "release" and d != 2 * config.gru_hidden:
    raise ValueError(
      f"model.feature_dim ({d}) must be 2 * gru_hidden ({config.gru_hidden}) for LSAM's residual"
    )
  if d % config.num_heads:
    raise ValueError(f"model.feature_dim ({d}) must divide by num_heads ({config.num_heads})")
  for field, shape in START_SHAPES.items():
    if config[field] is not None and np.shape(config[field]) != shape:
      raise ValueError(f"model.{field} must be {shape}, got {np.shape(config[field])}")


def build_model(config) -> nn.Module:
  """``PressureNet``, ``ImageNet`` or ``FRAPPE`` (by ``config.kind``) from a ``model_config``.

  Every module attribute is the config field of the same name; ``init_pose6d`` / ``init_transl``
  left None take ``fallback_init()``, ``init_betas`` zeros.
  """
  _check(config)
  cls = {"pressure": PressureNet, "image": ImageNet, "frappe": FRAPPE}[config.kind]
  default_pose, default_transl = fallback_init()
  betas = config.init_betas
  values = {
    **config,
    "init_pose6d": _as_tuple(default_pose if config.init_pose6d is None else config.init_pose6d),
    "init_transl": _as_tuple(default_transl if config.init_transl is None else config.init_transl),
    "init_betas": _as_tuple(np.zeros(NUM_BETAS) if betas is None else betas),
  }
  names = [f.name for f in dataclasses.fields(cls) if f.name not in ("parent", "name")]
  return cls(**{name: values[name] for name in names})


def model_variables(variables) -> dict:
  """The collections of a ``model.init`` result (or of its shapes) that a run keeps:
  ``{"params", "batch_stats", "constants"}``, ``batch_stats`` empty without BatchNorm."""
  return {
    "params": variables["params"],
    "batch_stats": variables.get("batch_stats", {}),
    CONSTANTS: variables[CONSTANTS],
  }


def _outputs(pose6d, transl, betas):
  out = {"pose6d": pose6d, "rotmat": body.rot6d_to_matrix(pose6d), "transl": transl}
  return out if betas is None else {**out, "betas": betas}


def _image_branch(module, image_features, frames, mask):
  """The image branch's per-frame ``(B, T, D)`` features of ``module`` (ImageNet or FRAPPE):
  precomputed features (``module.image_proj`` to D when of another width) or frames through the
  frozen encoder."""
  if (image_features is None) == (frames is None):
    raise ValueError(
      f"{type(module).__name__} needs exactly one of image_features (B, T, F) and frames "
      "(B, T, h, w)"
    )
  if frames is not None:
    if frames.ndim != 4 or frames.shape[:2] != mask.shape:
      raise ValueError(
        f"frames must have shape (B, T, h, w) with B, T = {mask.shape}, got {frames.shape}"
      )
    params = encoder.encoder_params(module.image_encoder_seed, module.image_encoder_features)
    image_features = jax.lax.stop_gradient(encoder.encode(params, frames))
  if image_features.ndim != 3 or image_features.shape[:2] != mask.shape:
    raise ValueError(
      f"image_features must have shape (B, T, F) with B, T = {mask.shape}, "
      f"got {image_features.shape}"
    )
  x = image_features.astype(jnp.float32)
  return module.image_proj(x) if x.shape[-1] != module.feature_dim else x


class PressureNet(nn.Module):
  """Pressure-only estimator: encoder -> LSAM -> regressor (paper §4.1).

  With ``temporal="release"``: encoder -> the release's ``TemporalEncoder`` twice (``TE(x) + x``)
  -> self-attention (``SA(x) + x``) -> regressor. Attributes are those of ``model_config``
  (build it with ``build_model``).
  """

  init_pose6d: tuple
  init_transl: tuple
  init_betas: tuple
  encoder_width: int
  feature_dim: int
  gru_hidden: int
  num_heads: int
  regressor_hidden: int
  regressor_iterations: int
  dropout: float
  pressure_scale: float
  use_lsam: bool
  temporal: str
  attention_axis: str
  regressor_activation: str | None
  estimate_shape: bool
  stem_padding: int

  def _top_level_attention(self) -> bool:
    """Whether self-attention is a module of the model (``self_attention``, shared by the
    streams, or one per stream) rather than part of each LSAM."""
    return self.temporal == "release"

  def setup(self):
    self.pressure_encoder = PressureEncoder(
      self.encoder_width, self.feature_dim, self.pressure_scale, self.stem_padding
    )
    if self.use_lsam:
      own_attention = self._top_level_attention()
      if self.temporal == "release":
        self.temporal_encoder = TemporalEncoder(self.gru_hidden, RELEASE_GRU_LAYERS)
      else:
        self.pressure_lsam = self._lsam(not own_attention)
      if own_attention:
        self.self_attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads)
    self.regressor = self._regressor()

  def constants(self) -> dict:
    """The ``"constants"`` collection ``init`` makes (the regressor's starting point) as NumPy
    float32 arrays, without initialising anything (the model need not be bound)."""
    return {"regressor": self._regressor(parent=None).starting_point()}

  def at_fallback_start(self) -> nn.Module:
    """This model with the fallback starting point (``fallback_init``): the same parameters from
    the same key, and one ``init`` program for every starting point (``train.init_variables``
    compiles this one's and puts ``constants()`` in afterwards)."""
    pose, transl = fallback_init()
    zeros = _as_tuple(np.zeros(NUM_BETAS))
    return self.clone(init_pose6d=_as_tuple(pose), init_transl=_as_tuple(transl), init_betas=zeros)

  def _regressor(self, **kwargs) -> Regressor:
    return Regressor(
      self.init_pose6d,
      self.init_transl,
      self.regressor_hidden,
      self.regressor_iterations,
      self.dropout,
      self.regressor_activation,
      self.estimate_shape,
      self.init_betas,
      **kwargs,
    )

  def _lsam(self, self_attend: bool) -> LSAM:
    return LSAM(
      self.gru_hidden,
      self.num_heads,
      attention_axis=self.attention_axis,
      self_attend=self_attend,
    )

  def _stream(self, x, mask, lsam, attention, passes):
    """One stream's temporal block: its LSAM, or ``passes`` x ``TE(x) + x``, then ``attention``
    (None: the LSAM's own) as ``SA(x) + x``."""
    if self.temporal == "release":
      for _ in range(passes):
        x = self.temporal_encoder(x, mask) + x
    else:
      x = lsam(x, mask)
    if attention is not None:
      x = x + attend(attention, x, x, mask, self.attention_axis)
    return x

  def _pressure_stream(self, x, mask):
    if not self.use_lsam:
      return x
    attention = self.self_attention if self._top_level_attention() else None
    lsam = None if self.temporal == "release" else self.pressure_lsam
    return self._stream(x, mask, lsam, attention, RELEASE_PRESSURE_PASSES)

  def encode(self, pressure, mask, *, train: bool = False) -> dict:
    """The per-frame stage: ``{"pressure": (B, T, D)}`` encoder features.

    In eval mode a frame's features depend on that frame alone, so a live caller encodes each
    frame once and runs ``decode`` on a window of them (``__call__`` is ``decode(encode(...))``).
    """
    mask = jnp.asarray(mask).astype(bool)
    return {"pressure": self.pressure_encoder(pressure, mask, train)}

  def decode(self, encoded, mask, *, train: bool = False) -> dict:
    """The temporal stage on ``encode``'s features of a window: the outputs of ``__call__``."""
    mask = jnp.asarray(mask).astype(bool)
    return _outputs(*self.regressor(self._pressure_stream(encoded["pressure"], mask), train))

  def __call__(self, pressure, mask, *, train: bool = False):
    """Per-frame pose and translation.

    Args:
      pressure: ``(B, T, H, W)`` pressure frames (uint8 counts).
      mask: ``(B, T)`` bool prefix mask, True on valid frames.
      train: BatchNorm batch statistics (call with ``mutable=["batch_stats"]``) and dropout (a
        ``'dropout'`` rng) when True.

    Returns:
      ``{"pose6d": (B, T, 24, 6), "rotmat": (B, T, 24, 3, 3), "transl": (B, T, 3)}``, and
      ``"betas": (B, T, 10)`` with ``estimate_shape``.
    """
    return self.decode(self.encode(pressure, mask, train=train), mask, train=train)


class ImageNet(PressureNet):
  """The image branch alone (the fusion table's image-only, VIBE-like row): per-frame image
  features -> LSAM -> regressor, no pressure input and no pressure parameters.

  Image inputs as ``FRAPPE``'s (the same ``image_proj``, ``image_lsam`` and frozen encoder);
  ``temporal="release"`` gives one ``TE(x) + x`` pass and ``SA(x) + x``, FRAPPE's image stream
  ("shared" is "separate": there is one stream). It trains with FRAPPE's losses, contact and 2D
  terms included: both supervise the predicted joints with the dataset's labels and need no
  pressure input. The pressure encoder's attributes (``encoder_width``, ``pressure_scale``,
  ``stem_padding``) are carried for a uniform config and unused.
  """

  image_encoder_seed: int
  image_encoder_features: int

  def setup(self):
    self.image_proj = nn.Dense(self.feature_dim)
    if self.use_lsam:
      if self.temporal == "release":
        self.temporal_encoder = TemporalEncoder(self.gru_hidden, RELEASE_GRU_LAYERS)
        self.self_attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads)
      else:
        self.image_lsam = self._lsam(True)
    self.regressor = self._regressor()

  def _image_stream(self, x, mask):
    if not self.use_lsam:
      return x
    if self.temporal == "release":
      return self._stream(x, mask, None, self.self_attention, 1)
    return self._stream(x, mask, self.image_lsam, None, 1)

  def encode(self, mask, image_features=None, frames=None, *, train: bool = False) -> dict:
    """The per-frame stage: ``{"image": (B, T, D)}`` (see ``PressureNet.encode``)."""
    mask = jnp.asarray(mask).astype(bool)
    return {"image": _image_branch(self, image_features, frames, mask)}

  def decode(self, encoded, mask, *, train: bool = False) -> dict:
    """The temporal stage and the regressor on ``encode``'s features of a window."""
    mask = jnp.asarray(mask).astype(bool)
    return _outputs(*self.regressor(self._image_stream(encoded["image"], mask), train))

  def __call__(self, mask, image_features=None, frames=None, *, train: bool = False):
    """Per-frame pose and translation from one image input (``FRAPPE``'s, without pressure)."""
    return self.decode(self.encode(mask, image_features, frames, train=train), mask, train=train)


class FRAPPE(PressureNet):
  """Pressure and RGB fused by FCAM (paper §4.2); attributes of ``model_config(kind="frappe")``.

  The image branch takes precomputed per-frame features ``(B, T, F)`` of any width ``F`` (projected
  to ``D`` by a ``Dense`` only when ``F != D``), or grayscale frames ``(B, T, h, w)`` through the
  frozen encoder of ``frappe_jax.render.encoder`` (its weights come from ``image_encoder_seed`` and
  ``image_encoder_features``, are no parameters of this model and get no gradient). The image
  stream gets one ``TE(x) + x`` pass with ``temporal="release"``.
  """

  fusion: str
  fcam_ff_dim: int
  shared_self_attention: bool
  ffn_activation: str
  ffn_dropout: float
  fusion_norm: bool
  image_encoder_seed: int
  image_encoder_features: int

  def _top_level_attention(self) -> bool:
    return self.temporal == "release" or (
      self.shared_self_attention and self.temporal == "separate"
    )

  def setup(self):
    super().setup()
    self.image_proj = nn.Dense(self.feature_dim)
    if self.use_lsam:
      if self.temporal == "separate":
        self.image_lsam = self._lsam(not self._top_level_attention())
      if self._top_level_attention() and not self.shared_self_attention:
        self.image_attention = nn.MultiHeadDotProductAttention(num_heads=self.num_heads)
    self.fusion_block = (
      FCAM(
        self.num_heads,
        self.fcam_ff_dim,
        attention_axis=self.attention_axis,
        activation=self.ffn_activation,
        dropout=self.ffn_dropout,
        norm=self.fusion_norm,
      )
      if self.fusion == "fcam"
      else nn.Dense(self.feature_dim)
    )

  def _image_stream(self, x, mask):
    if not self.use_lsam:
      return x
    attention = lsam = None
    if self._top_level_attention():
      attention = self.self_attention if self.shared_self_attention else self.image_attention
    if self.temporal == "separate":
      lsam = self.image_lsam
    elif self.temporal == "shared":
      lsam = self.pressure_lsam
    return self._stream(x, mask, lsam, attention, 1)

  def encode(self, pressure, mask, image_features=None, frames=None, *, train: bool = False):
    """The per-frame stage: ``{"pressure", "image"}`` ``(B, T, D)`` features of both streams
    (see ``PressureNet.encode``)."""
    mask = jnp.asarray(mask).astype(bool)
    return {
      "pressure": self.pressure_encoder(pressure, mask, train),
      "image": _image_branch(self, image_features, frames, mask),
    }

  def decode(self, encoded, mask, *, train: bool = False) -> dict:
    """The temporal stage (temporal blocks, fusion, regressor) on ``encode``'s features."""
    mask = jnp.asarray(mask).astype(bool)
    p = self._pressure_stream(encoded["pressure"], mask)
    i = self._image_stream(encoded["image"], mask)
    if self.fusion == "fcam":
      fused = self.fusion_block(p, i, mask, train)
    else:
      fused = self.fusion_block(jnp.concatenate([p, i], axis=-1))
    return _outputs(*self.regressor(fused, train))

  def __call__(self, pressure, mask, image_features=None, frames=None, *, train: bool = False):
    """Per-frame pose and translation from pressure and one image input.

    Args:
      pressure: ``(B, T, H, W)`` pressure frames.
      mask: ``(B, T)`` bool prefix mask.
      image_features: ``(B, T, F)`` precomputed image features, or None when ``frames`` is given.
      frames: ``(B, T, h, w)`` uint8 grayscale frames for the frozen encoder, or None.
      train: as ``PressureNet`` (FCAM's feed-forward dropout too).

    Returns:
      as ``PressureNet``.
    """
    encoded = self.encode(pressure, mask, image_features, frames, train=train)
    return self.decode(encoded, mask, train=train)


def batch_inputs(model: nn.Module, batch) -> dict:
  """The keyword arguments of ``model`` taken from a docs/data.md#the-batch batch.

  FRAPPE and ImageNet take ``image_features`` when the batch has them, else ``frames``; ImageNet
  takes no ``pressure``.
  """
  inputs = {"mask": batch["mask"]}
  if not isinstance(model, ImageNet):
    inputs["pressure"] = batch["pressure"]
  if isinstance(model, (FRAPPE, ImageNet)):
    key = "image_features" if "image_features" in batch else "frames"
    if key not in batch:
      raise ValueError(f"a {type(model).__name__} batch needs 'image_features' or 'frames'")
    inputs[key] = batch[key]
  return inputs


def param_counts(params, depth: int = 1) -> dict:
  """Parameter counts per block: ``{"a/b": n, ..., "total": n}`` for paths ``depth`` levels deep.

  Works on arrays and on ``jax.ShapeDtypeStruct`` leaves (from ``jax.eval_shape``).
  """
  counts = {}
  for path, leaf in jax.tree_util.tree_leaves_with_path(params):
    keys = [getattr(k, "key", str(k)) for k in path]
    name = "/".join(str(k) for k in keys[:depth])
    counts[name] = counts.get(name, 0) + math.prod(leaf.shape)
  counts["total"] = sum(counts.values())
  return counts


def abstract_variables(config, frame_shape=(160, 120), feature_dim=2048, window=(1, 2)):
  """Shapes of the model's variables (``jax.eval_shape``: nothing is materialised or compiled).

  Counts do not depend on ``frame_shape`` (the encoder pools) nor on ``window``; FRAPPE's and
  ImageNet's depend on the image feature width ``feature_dim`` (a projection exists only when it
  differs from D).
  """
  model = build_model(config)
  b, t = window
  inputs = {"mask": jax.ShapeDtypeStruct((b, t), jnp.bool_)}
  if config.kind != "image":
    inputs["pressure"] = jax.ShapeDtypeStruct((b, t) + tuple(frame_shape), jnp.uint8)
  if config.kind != "pressure":
    inputs["image_features"] = jax.ShapeDtypeStruct((b, t, feature_dim), jnp.float32)
  return jax.eval_shape(lambda k, x: model.init(k, **x), jax.random.key(0), inputs)


def param_table(config, frame_shape=(160, 120), feature_dim=2048, depth: int = 2) -> str:
  """A printable table of per-block parameter counts of ``config``'s model, with its assumptions."""
  counts = param_counts(abstract_variables(config, frame_shape, feature_dim)["params"], depth)
  width = max(len(k) for k in counts)
  lines = [
    f"{config.kind} / {config.size}: D={config.feature_dim}, "
    f"ResNet-18 width {config.encoder_width}, GRU {config.gru_hidden} per direction, "
    f"{config.num_heads} heads, regressor {config.regressor_hidden}"
    + (
      f", image features F={feature_dim}, fusion {config.fusion}, temporal {config.temporal}"
      if config.kind == "frappe"
      else f", image features F={feature_dim}"
      if config.kind == "image"
      else ""
    )
  ]
  lines += [f"  {k.ljust(width)}  {v:>12,d}" for k, v in counts.items()]
  return "\n".join(lines)
