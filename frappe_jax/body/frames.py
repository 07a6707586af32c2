"""Run a jitted body-model function over the frames of a sequence in fixed-size chunks."""

import jax
import numpy as np

from .. import _checks


def map_frames(fn, model, *arrays, chunk: int = 256, **kwargs):
  """``fn(model, *frames, **kwargs)`` over the frames of ``arrays``, ``chunk`` frames at a time.

  Every call sees arrays of exactly ``chunk`` frames: the last chunk is padded by repeating the
  last frame (a valid body, so padding adds no NaN), so one compile of ``fn`` serves sequences of
  any length, and its outputs are trimmed back. Pass ``fn`` jitted (its compile cache then
  lives across calls); ``kwargs`` go to every call whole (constants, static arguments).

  Args:
    fn: ``fn(model, *frames, **kwargs) -> pytree`` of arrays with a leading ``chunk`` axis.
    model: the first argument of every call (a ``BodyModel``; any pytree).
    *arrays: ``(T, ...)`` arrays sharing the frame count ``T >= 1`` (NumPy or JAX).
    chunk: frames per call.

  Returns:
    ``fn``'s output pytree with the leading axis ``T``, as NumPy arrays.
  """
  arrays = [np.asarray(a) for a in arrays]
  if not arrays:
    raise ValueError("map_frames needs at least one (T, ...) array")
  t = arrays[0].shape[0] if arrays[0].ndim else 0
  if t == 0 or any(a.ndim == 0 or a.shape[0] != t for a in arrays):
    raise ValueError(
      f"map_frames needs arrays with the same frame count T >= 1 on axis 0, got shapes "
      f"{[a.shape for a in arrays]}"
    )
  chunk = _checks.integer(chunk, "chunk")
  padded = -(-t // chunk) * chunk
  arrays = [np.concatenate([a, np.repeat(a[-1:], padded - t, 0)]) for a in arrays]
  outs = [
    jax.device_get(fn(model, *(a[s : s + chunk] for a in arrays), **kwargs))
    for s in range(0, padded, chunk)
  ]
  return jax.tree.map(lambda *xs: np.concatenate(xs)[:t], *outs)
