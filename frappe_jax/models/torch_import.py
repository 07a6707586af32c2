"""Weights of the authors' PyTorch release, read without torch (``frappe_jax._pickle.load_pth``).

``import_torch_state_dict`` maps a state dict of the release's ``FRAPPE`` (``lib/model/FRAPPE.py``)
onto ``build_model(config)`` for a config with ``temporal="release"`` (``configs/frappe_release``,
or ``pressure_release`` for the same network without its image branch); the import is exact: the
GRU keeps torch's parametrisation (``temporal.TorchGRUCell``) and attention torch's packed
projections. ``encoder_from_torchvision`` starts a pressure encoder from a torchvision ResNet-18
state dict (ImageNet weights the user downloaded), as the release's ``resnet18(pretrained=True)``.

Torch names of the release, below an optional ``module.`` (``DataParallel``)::

  resnet.{conv1, bn1, layer<s>.<b>.{conv1, bn1, conv2, bn2, downsample.0, downsample.1}, fc}
  gru.gru.{weight_ih, weight_hh, bias_ih, bias_hh}_l<l>[_reverse], gru.linear
  self_attention / cross_attention.{in_proj_weight, in_proj_bias, out_proj.weight, out_proj.bias}
  ffn.{w_1, w_2, layer_norm}, fc_output
  regressor.{fc1, fc2, decpose, decshape, dectrans}, buffers regressor.{init_pose, init_shape,
  init_trans}

Conversions: a linear ``weight`` ``(O, I)`` is a Dense ``kernel`` ``(I, O)``; a convolution's
``(O, I, kh, kw)`` is ``(kh, kw, I, O)``; Batch/LayerNorm ``weight`` is ``scale`` and
``running_mean`` / ``running_var`` are the ``batch_stats``; an attention's ``in_proj_weight``
``(3D, D)`` stacks the query, key and value projections (heads are consecutive blocks of
``D / num_heads`` rows, as Flax's ``(D, heads, D / heads)`` kernels). torch's
``num_batches_tracked`` counters are dropped. Modules of a config that the release does not have
(``fusion_norm``, a second self-attention, ``image_proj``) take their Flax path with dots as the
torch name, so a state dict never fits a network other than its own.
"""

import copy
import os
import re
from collections.abc import Mapping

import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import traverse_util

from frappe_jax._pickle import load_pth
from frappe_jax._torch import LEAF_NAMES, float_weight, quote_keys, state_dict_of

from .nets import _check, abstract_variables, model_variables
from .regressor import CONSTANTS

WRAPPERS = ("model_state_dict", "state_dict", "model")  # the release's train script: the first
# The regressor's constants (``CONSTANTS``) <- the release's buffers, each of torch shape (1, n).
REGRESSOR_BUFFERS = {
  "init_pose6d": "init_pose",
  "init_betas": "init_shape",
  "init_transl": "init_trans",
}
_TOP = {
  "pressure_encoder": "resnet",
  "temporal_encoder": "gru",
  "regressor": "regressor",
}
_FUSION = {
  "cross_attention": "cross_attention",
  "ff_in": "ffn.w_1",
  "ff_out": "ffn.w_2",
  "norm_ff": "ffn.layer_norm",
  "project": "fc_output",
  "norm_attention": "fusion_norm",
}
_ENCODER = {"stem_conv": "conv1", "stem_norm": "bn1", "head": "fc"}
_BLOCK = {
  "Conv_0": "conv1",
  "BatchNorm_0": "bn1",
  "Conv_1": "conv2",
  "BatchNorm_1": "bn2",
  "Conv_2": "downsample.0",
  "BatchNorm_2": "downsample.1",
}
_REGRESSOR = {"dec_pose": "decpose", "dec_shape": "decshape", "dec_transl": "dectrans"}
_ATTENTION_PARTS = ("query", "key", "value")


def _module_name(path: tuple[str, ...]) -> str:
  """The torch module name of a Flax module path (its parameters' path without the leaf)."""
  top, rest = path[0], list(path[1:])
  if top == "fusion_block":
    return ".".join([_FUSION.get(rest[0], f"fusion_block.{rest[0]}"), *rest[1:]])
  if top == "pressure_encoder":
    if rest[0] in _ENCODER:
      rest[0] = _ENCODER[rest[0]]
    elif m := re.fullmatch(r"stage(\d)_block(\d)", rest[0]):
      rest = [f"layer{m[1]}", str(int(m[2]) - 1), _BLOCK[rest[1]]]
  elif top == "regressor":
    rest = [_REGRESSOR.get(rest[0], rest[0])]
  return ".".join([_TOP.get(top, top), *rest])


def _torch_entries(config) -> dict[str, tuple[tuple[int, ...], list]]:
  """``{torch key: (torch shape, [(flax path, convert), ...])}`` for ``build_model(config)``.

  ``convert`` maps the torch tensor to the value of that Flax leaf; an attention's packed
  ``in_proj_*`` feeds three leaves. Shapes come from ``jax.eval_shape`` (nothing is allocated).
  """
  shapes = abstract_variables(config, feature_dim=config.feature_dim)
  flat = traverse_util.flatten_dict(shapes)
  attention = {path[1:-2] for path in flat if path[-2] == "query"}
  entries: dict[str, tuple[tuple[int, ...], list]] = {}

  def add(key, shape, flax_path, convert):
    entries.setdefault(key, (tuple(shape), []))[1].append((flax_path, convert))

  for path, leaf in flat.items():
    module = path[1:-1]
    if path[0] == CONSTANTS:
      key = f"regressor.{REGRESSOR_BUFFERS[path[-1]]}"
      add(key, (1, leaf.size), path, lambda x, shape=leaf.shape: x.reshape(shape))
    elif module[:-1] in attention:
      _attention_entry(add, path, leaf.shape)
    elif len(module) > 2 and re.fullmatch(r"gru_l\d+(_reverse)?", module[-2]):
      # TorchGRUCell ``gru_l<l>[_reverse]/{ih, hh}`` -> ``gru.{weight, bias}_{ih, hh}_l<l>[...]``.
      cell, part = module[-2], module[-1]
      kind = "weight" if path[-1] == "kernel" else "bias"
      key = f"{_module_name(module[:-2])}.gru.{kind}_{part}{cell[len('gru') :]}"
      add(key, leaf.shape[::-1], path, _transpose)
    else:
      add(*_plain_entry(path, leaf.shape))
  return entries


def _plain_entry(path, shape):
  """``(torch key, torch shape, flax path, convert)`` of a Dense, Conv or norm leaf."""
  key = f"{_module_name(path[1:-1])}.{LEAF_NAMES[(path[0], path[-1])]}"
  if len(shape) == 4:  # HWIO <- OIHW
    return key, (shape[3], shape[2], shape[0], shape[1]), path, _from_oihw
  return key, shape[::-1], path, _transpose


def _attention_entry(add, path, shape) -> None:
  """A leaf of ``MultiHeadDotProductAttention`` as part of torch's ``MultiheadAttention``."""
  module, name, part = path[1:-2], path[-1], path[-2]
  base = _module_name(module)
  if part == "out":
    if name == "kernel":  # (H, d, D) <- out_proj.weight (D, H d)
      h, d, out = shape
      add(f"{base}.out_proj.weight", (out, h * d), path, lambda w: w.T.reshape(h, d, out))
    else:
      add(f"{base}.out_proj.bias", shape, path, np.asarray)
    return
  i = _ATTENTION_PARTS.index(part)
  if name == "kernel":  # (D, H, d) <- rows [i H d, (i + 1) H d) of in_proj_weight (3 H d, D)
    dim, h, d = shape
    rows = slice(i * h * d, (i + 1) * h * d)
    add(f"{base}.in_proj_weight", (3 * h * d, dim), path, lambda w: w[rows].T.reshape(dim, h, d))
  else:
    h, d = shape
    rows = slice(i * h * d, (i + 1) * h * d)
    add(f"{base}.in_proj_bias", (3 * h * d,), path, lambda b: b[rows].reshape(h, d))


def _transpose(x):
  return np.asarray(x).T


def _from_oihw(x):
  return np.asarray(x).transpose(2, 3, 1, 0)


def _state_dict(obj, source: str) -> dict[str, np.ndarray]:
  """The ``{name: array}`` inside ``obj``: wrappers and a common ``module.`` prefix peeled off."""
  obj = state_dict_of(
    obj, source, wrappers=WRAPPERS, wrapped="the release's {'model_state_dict': ...}"
  )
  prefix = "module." if all(k.startswith("module.") for k in obj) else ""
  return {k[len(prefix) :]: v for k, v in obj.items() if not k.endswith(".num_batches_tracked")}


def _load(path_or_mapping) -> tuple[dict, str]:
  if isinstance(path_or_mapping, Mapping):
    return path_or_mapping, "state dict"
  return load_pth(path_or_mapping), os.fspath(path_or_mapping)


def _fill(state, entries, source, what) -> dict:
  """The Flax leaves of ``entries`` from ``state`` (every key used, each tensor checked by
  ``float_weight``)."""
  flat = {}
  for key, (shape, targets) in entries.items():
    value = float_weight(state[key], shape, source=source, key=key, what=what)
    for flax_path, convert in targets:
      flat[flax_path] = jnp.asarray(np.ascontiguousarray(convert(value)))
  return flat


def _check_keys(have, need, source, what) -> None:
  missing = [k for k in need if k not in have]
  unexpected = [k for k in have if k not in need]
  if missing or unexpected:
    parts = []
    if missing:
      parts.append(
        f"it lacks {len(missing)} of the {len(need)} keys it needs: {quote_keys(missing)}"
      )
    if unexpected:
      parts.append(f"{len(unexpected)} of its keys are not in it: {quote_keys(unexpected)}")
    hint = " (a state dict of another architecture?)" if 2 * len(missing) > len(need) else ""
    raise ValueError(f"{source}: not the weights of {what}: {'; '.join(parts)}{hint}")


def torch_layout(config) -> dict[str, tuple[int, ...]]:
  """The torch state dict ``build_model(config)`` imports: ``{key: shape}``, buffers included."""
  return {k: shape for k, (shape, _) in _torch_entries(config).items()}


def import_torch_state_dict(
  path_or_mapping, model_config
) -> tuple[ml_collections.ConfigDict, dict]:
  """The release's weights as ``(model_config, variables)`` for ``build_model``.

  Args:
    path_or_mapping: a ``.pth`` file (torch's zip format, read by the restricted unpickler:
      nothing in it runs) or the loaded object: a bare state dict, the release's training
      checkpoint ``{'model_state_dict': ..., 'optimizer_state_dict': ..., ...}``, keys with or
      without ``DataParallel``'s ``module.``.
    model_config: a ``model_config`` with ``temporal="release"`` whose widths are the file's
      (``configs/frappe_release`` at published size for the authors' checkpoints).

  Returns:
    ``(config, variables)``: a copy of ``model_config`` with the regressor's initial pose,
    translation (and, with ``estimate_shape``, shape) from the buffers ``regressor.init_pose`` /
    ``init_trans`` / ``init_shape``, and ``{"params", "batch_stats", "constants"}`` float32
    arrays (the constants hold the same starting point), so that
    ``build_model(config).apply(variables, pressure, mask, image_features=..., train=False)``
    gives the release's eval-mode outputs (with ``attention_axis="windows"`` on the same batch).

  Raises:
    UnsafePickleError: the file's pickle names anything but tensors and containers.
    ValueError: naming the file and the keys: not a state dict; keys missing or unexpected (the
      first of each, so a state dict of another architecture names the keys that do not fit);
      a tensor whose shape differs (the key and both shapes), that is not floating point, or that
      holds NaN or infinite weights (the first such tensor, in the network's order).
  """
  _check(model_config)
  if model_config.temporal != "release":
    raise ValueError(
      f"import_torch_state_dict reads the release's network: model.temporal must be 'release', "
      f"got {model_config.temporal!r} (use configs frappe_release or pressure_release)"
    )
  obj, source = _load(path_or_mapping)
  state = _state_dict(obj, source)
  entries = _torch_entries(model_config)
  what = f"the release's {model_config.kind} network at D={model_config.feature_dim}"
  _check_keys(state, list(entries), source, what)
  flat = _fill(state, entries, source, what)
  config = copy.deepcopy(model_config)
  for path, value in flat.items():
    if path[0] == CONSTANTS:  # the config says what the run starts from, as a stored run's does
      config[path[-1]] = _nested(np.asarray(value, np.float64))
  _check(config)
  return config, model_variables(traverse_util.unflatten_dict(flat))


def _nested(x):
  return tuple(_nested(v) for v in x) if np.ndim(x) else float(x)


# --------------------------------------------------------------------------- torchvision start

TORCHVISION_FRESH = ("conv1.", "fc.")  # re-initialised by the release: 1 channel, a new head


def encoder_from_torchvision(variables, path_or_mapping, *, where="model.encoder_init") -> dict:
  """``variables`` with the pressure encoder started from a torchvision ResNet-18 state dict.

  As the release's ``torchvision.models.resnet18(pretrained=True)`` with its ``conv1`` and
  ``fc`` replaced: the stem BatchNorm (``bn1``) and the four stages (``layer1`` - ``layer4``:
  convolutions, BatchNorm scales, biases and running statistics) come from the file; the
  one-channel stem convolution and the head keep their fresh values (the file's ``conv1`` is
  RGB 7 x 7 and its ``fc`` ImageNet's 1000 classes, both ignored). Any stage width works (the
  file's must be the encoder's: 64 for ResNet-18).

  Args:
    variables: ``{"params", "batch_stats", "constants"}`` of a model with a ``pressure_encoder``.
    path_or_mapping: the torchvision ``resnet18-*.pth`` (read without torch) or its state dict.
    where: the name of the setting in errors.

  Returns:
    new variables (the input is not modified).

  Raises:
    ValueError: naming ``where``, the file and the keys, as ``import_torch_state_dict``.
  """
  obj, source = _load(path_or_mapping)
  source = f"{where}: {source}"
  state = _state_dict(obj, source)
  params = variables["params"].get("pressure_encoder")
  if params is None:
    raise ValueError(f"{where}: the model has no pressure_encoder")
  encoder = {
    "params": {"pressure_encoder": params},
    "batch_stats": {"pressure_encoder": variables["batch_stats"]["pressure_encoder"]},
  }
  entries = {}
  for path, leaf in traverse_util.flatten_dict(encoder).items():
    if path[2] not in ("stem_conv", "head"):
      key, shape, flax_path, convert = _plain_entry(path, leaf.shape)
      entries[key[len("resnet.") :]] = (shape, [(flax_path, convert)])
  kept = {k: v for k, v in state.items() if not k.startswith(TORCHVISION_FRESH)}
  _check_keys(kept, list(entries), source, "a torchvision ResNet-18 of this encoder's width")
  flat = _fill(kept, entries, source, "the pressure encoder")
  out = traverse_util.flatten_dict(dict(variables))
  out.update(flat)
  return traverse_util.unflatten_dict(out)
