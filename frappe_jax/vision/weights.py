"""HRNet weights from a torch checkpoint, read without torch (``frappe_jax._pickle.load_pth``).

The checkpoint layouts read:

- CLIFF's (``hr48-PA43.0_MJE69.0_MVE81.2_3dpw.pt``, the one MotionPRO's features come from):
  ``{"model": state_dict}`` of a ``DataParallel``-wrapped CLIFF model, so the backbone's keys are
  ``module.encoder.<key>`` beside the regressor's ``module.fc1.*``, ``module.decpose.*``, ... and
  buffers ``module.init_pose`` etc., which are dropped;
- a bare HRNet state dict (``<key>``, with or without ``module.``), optionally inside
  ``{"state_dict": ...}``; an ImageNet ``classifier.*`` is dropped.

``<key>`` is the Flax path of the parameter joined with dots (``hrnet.py`` names its submodules
so), plus the leaf: convolution ``weight`` (torch ``(O, I, kh, kw)``, Flax ``(kh, kw, I, O)``) and
``bias``; BatchNorm ``weight`` / ``bias`` (``params/.../scale`` / ``bias``) and ``running_mean`` /
``running_var`` (``batch_stats/.../mean`` / ``var``). torch's ``num_batches_tracked`` counters
mean nothing to inference and are dropped.
"""

import functools
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from frappe_jax._pickle import load_pth
from frappe_jax._torch import LEAF_NAMES, float_weight, quote_keys, state_dict_of

from .hrnet import HRNet

# The module names CLIFF's model has beside its ``encoder``.
CLIFF_REGRESSOR = (
  "fc1",
  "fc2",
  "decpose",
  "decshape",
  "deccam",
  "init_pose",
  "init_shape",
  "init_cam",
)


def torch_layout(model: HRNet) -> dict[str, tuple[tuple[str, ...], tuple[int, ...]]]:
  """The torch state dict ``model`` corresponds to: ``{key: (flax path, torch shape)}``.

  The flax path starts with the collection (``"params"`` or ``"batch_stats"``). Only shapes are
  traced (``jax.eval_shape``, once per configuration): nothing is allocated.
  """
  return dict(_layout(model))


@functools.lru_cache(maxsize=8)
def _layout(model: HRNet):
  shapes = jax.eval_shape(
    model.init, jax.random.key(0), jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32)
  )
  layout = {}
  for path, leaf in traverse_util.flatten_dict(shapes).items():
    name = LEAF_NAMES[(path[0], path[-1])]
    shape = leaf.shape
    if len(shape) == 4:  # HWIO -> OIHW
      shape = (shape[3], shape[2], shape[0], shape[1])
    layout[".".join((*path[1:-1], name))] = (path, tuple(shape))
  return tuple(layout.items())


def _backbone(state: dict[str, np.ndarray], source: str) -> dict[str, tuple[str, np.ndarray]]:
  """``{backbone key: (key in the file, tensor)}``: wrappers and prefixes peeled off."""
  prefix = "module." if all(k.startswith("module.") for k in state) else ""
  keys = {k[len(prefix) :]: k for k in state}
  if any(k.startswith("encoder.") for k in keys):
    others = [k for k in keys if not k.startswith("encoder.")]
    unknown = [k for k in others if k.split(".")[0] not in CLIFF_REGRESSOR]
    if unknown:
      raise ValueError(
        f"{source}: a CLIFF checkpoint holds the HRNet under '{prefix}encoder.' and its "
        f"regressor ({', '.join(CLIFF_REGRESSOR)}); {len(unknown)} keys are neither: "
        f"{quote_keys(keys[k] for k in unknown)}"
      )
    keys = {k[len("encoder.") :]: full for k, full in keys.items() if k.startswith("encoder.")}
  else:
    keys = {k: full for k, full in keys.items() if not k.startswith("classifier.")}
  return {
    k: (full, state[full]) for k, full in keys.items() if not k.endswith(".num_batches_tracked")
  }


def infer_config(shapes: dict[str, tuple[int, ...]]) -> HRNet | None:
  """The ``HRNet`` whose torch state dict has these ``{backbone key: shape}``, or None.

  Read from: ``transition1.0.0.weight`` (W), the ``layer1.<b>`` blocks, the ``stage<s>.<m>``
  modules, the ``incre_modules.<i>.0.conv1.weight`` planes and ``final_layer.0.weight``; None
  when a key it needs is absent (the checkpoint then fails against the default network, naming
  the keys that do not fit).
  """

  def count(pattern):
    return len({m.group(1) for k in shapes if (m := re.match(pattern, k))})

  try:
    head = tuple(shapes[f"incre_modules.{i}.0.conv1.weight"][0] for i in range(4))
    return HRNet(
      width=shapes["transition1.0.0.weight"][0],
      num_blocks=count(r"layer1\.(\d+)\."),
      num_modules=tuple(count(rf"stage{s}\.(\d+)\.") for s in (2, 3, 4)),
      head_channels=head,
      feature_dim=shapes["final_layer.0.weight"][0],
    )
  except (KeyError, IndexError):
    return None


def _describe(model: HRNet) -> str:
  return (
    f"HRNet(width={model.width}, num_blocks={model.num_blocks}, "
    f"num_modules={model.num_modules}, head_channels={model.head_channels}, "
    f"feature_dim={model.feature_dim})"
  )


def import_hrnet(path, model: HRNet | None = None) -> tuple[HRNet, dict]:
  """Read HRNet weights from a torch checkpoint (CLIFF's or a bare state dict) into Flax.

  Args:
    path: the ``.pt`` / ``.pth`` file (torch's zip format; the user downloads CLIFF's
      ``hr48-PA43.0_MJE69.0_MVE81.2_3dpw.pt`` themselves: nothing is fetched).
    model: the network the weights must fit exactly; by default the one the checkpoint's
      shapes describe (``infer_config``), HRNet-W48 for CLIFF's checkpoint.

  Returns:
    ``(model, variables)``: ``variables = {"params": ..., "batch_stats": ...}`` float32 arrays,
    ready for ``model.apply(variables, images)``.

  Raises:
    UnsafePickleError: the file's pickle names something other than tensors and containers.
    ValueError: naming the file: not a torch zip checkpoint, and what ``hrnet_variables``
      refuses.
  """
  source = os.fspath(path)
  return hrnet_variables(load_pth(path), model, source=source)


def hrnet_variables(
  state, model: HRNet | None = None, *, source: str = "state dict"
) -> tuple[HRNet, dict]:
  """``import_hrnet`` for a checkpoint already loaded: ``{name: array}`` (or CLIFF's wrapper).

  Raises:
    ValueError: naming ``source`` and the keys: not a state dict, keys the model needs that it
      lacks or keys it has that the model does not (the first of each are named; a checkpoint
      of another network fails here), a tensor of the wrong shape, a non-float dtype or NaN or
      infinite weights (``float_weight``).
  """
  state = state_dict_of(
    state, source, wrappers=("model", "state_dict"), wrapped="CLIFF's {'model': state_dict}"
  )
  weights = _backbone(state, source)
  if model is None:
    model = infer_config({k: v.shape for k, (_, v) in weights.items()}) or HRNet()
  layout = dict(_layout(model))
  missing = [k for k in layout if k not in weights]
  unknown = [full for k, (full, _) in weights.items() if k not in layout]
  if missing or unknown:
    parts = []
    if missing:
      parts.append(
        f"it lacks {len(missing)} of the {len(layout)} keys needed: {quote_keys(missing)}"
      )
    if unknown:
      parts.append(f"it has {len(unknown)} keys the network does not: {quote_keys(unknown)}")
    raise ValueError(
      f"{source}: not the weights of {_describe(model)}: {'; '.join(parts)}"
      + (" (a checkpoint of another network?)" if 2 * len(missing) > len(layout) else "")
    )
  flat = {}
  for key, (flax_path, shape) in layout.items():
    full, tensor = weights[key]
    value = float_weight(tensor, shape, source=source, key=full, what=_describe(model))
    flat[flax_path] = jnp.asarray(value.transpose(2, 3, 1, 0) if value.ndim == 4 else value)
  return model, traverse_util.unflatten_dict(flat)
