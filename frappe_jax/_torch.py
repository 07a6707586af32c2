"""torch checkpoint conventions shared by the weight importers (a private helper, no JAX).

``models.torch_import`` (the authors' FRAPPE) and ``vision.weights`` (CLIFF's HRNet) both read a
``load_pth`` result into Flax variables: the state dict unwrapped and checked, Flax leaves named
as torch names them, each tensor checked (``float_weight``), and the keys that do not fit quoted in
the error.
"""

from collections.abc import Mapping

import numpy as np

from frappe_jax._checks import first_few

# (collection, Flax leaf) -> the torch parameter or buffer name.
LEAF_NAMES = {
  ("params", "kernel"): "weight",
  ("params", "scale"): "weight",
  ("params", "bias"): "bias",
  ("batch_stats", "mean"): "running_mean",
  ("batch_stats", "var"): "running_var",
}
SHOWN = 5  # keys quoted per list in an error


def state_dict_of(obj, source: str, *, wrappers: tuple[str, ...], wrapped: str) -> dict:
  """The ``{name: array}`` state dict in a loaded checkpoint (``_pickle.load_pth``'s result).

  The first of ``wrappers`` under which ``obj`` holds a mapping is peeled off (a training script's
  ``{"model_state_dict": ...}``); what is left must map string names to arrays.

  Raises:
    ValueError: naming ``source``: not a (non-empty) mapping (``wrapped`` says which wrapped form
      was also accepted), or a name or value of another type.
  """
  for wrapper in wrappers:
    if isinstance(obj, Mapping) and isinstance(obj.get(wrapper), Mapping):
      obj = obj[wrapper]
      break
  if not isinstance(obj, Mapping) or not obj:
    raise ValueError(
      f"{source}: expected a torch state dict (or {wrapped}), "
      f"got {type(obj).__name__}{' (empty)' if isinstance(obj, Mapping) else ''}"
    )
  for key, value in obj.items():
    if not isinstance(key, str) or not isinstance(value, np.ndarray):
      raise ValueError(
        f"{source}: a state dict maps names to tensors, but {key!r} holds a {type(value).__name__}"
      )
  return dict(obj)


def float_weight(tensor: np.ndarray, shape, *, source: str, key: str, what: str) -> np.ndarray:
  """``tensor`` as float32, once its shape, dtype and values are checked.

  Non-finite weights are refused here rather than left to surface as NaN predictions: a run
  imported from them would train or evaluate without a word (issue 28).

  Raises:
    ValueError: naming ``source`` and ``key``: a shape other than ``shape`` (``what`` expects it),
      a dtype that is not floating point, or a NaN or infinite entry (how many, and the first).
  """
  if tensor.shape != tuple(shape):
    raise ValueError(f"{source}: field {key!r} has shape {tensor.shape}, {what} expects {shape}")
  if not np.issubdtype(tensor.dtype, np.floating):
    raise ValueError(f"{source}: field {key!r} is {tensor.dtype}, expected floating point")
  with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf: refused below
    value = tensor.astype(np.float32)
  bad = ~np.isfinite(value)
  if bad.any():
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    raise ValueError(
      f"{source}: field {key!r} holds {int(bad.sum()):,d} NaN or infinite weights (first at "
      f"index {first}: {float(tensor[first])}); a damaged or diverged checkpoint?"
    )
  return value


def quote_keys(keys, limit: int = SHOWN) -> str:
  """The first ``limit`` keys, quoted, and how many more there are."""
  return first_few((repr(k) for k in keys), limit)
