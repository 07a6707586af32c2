"""Live prediction: one pressure frame (and FRAPPE's image features) in, the newest pose out.

``Streaming`` keeps the last ``window`` frames in a ring buffer and runs the model on them in
time order, so the newest frame is the window's last valid frame: before the buffer is full, the
window holds the frames so far followed by masked frames, like the single window of an offline
recording that short (masked frames reach no valid output). The buffer holds each frame's
per-frame features (the model's ``encode`` stage, run once per frame) rather than the frames:
the encoder is nearly all of a window's cost, so each push encodes one frame and runs only the
temporal stage (``decode``) on the window. Every push runs the same compiled function (fixed
shapes; the slot, the time order and the newest frame's position are traced arrays), so nothing
recompiles per frame.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .trained import as_betas, encode_frames, load_trained, smpl_outputs


class Streaming:
  """A trained run fed frame by frame (``push``).

  Args:
    workdir: a trained run (see ``load_trained``).
    checkpoint: ``"best"``, ``"latest"`` or a step number.
    betas: the subject's shape ``(10,)``; None: the neutral shape (zeros).

  Attributes:
    window: frames the model sees (the run's ``data.window``).
    frames_seen: frames pushed since the start or the last ``reset``.
  """

  def __init__(self, workdir, *, checkpoint="best", betas=None):
    self._trained = trained = load_trained(workdir, checkpoint)
    self.window = int(trained.config.data.window)
    self._betas = jnp.asarray(np.zeros(10, np.float32) if betas is None else as_betas(betas))
    model, geometry = trained.model, trained.geometry
    # The shape and dtype of one frame of each input the model reads.
    self._frame_shapes = {
      k: (v.shape[2:], v.dtype) for k, v in trained.example_inputs().items() if k != "mask"
    }
    one = {k: np.zeros((1, *shape), dtype) for k, (shape, dtype) in self._frame_shapes.items()}
    shapes = jax.eval_shape(functools.partial(encode_frames, model), trained.variables, one)
    self._empty = {k: np.zeros((self.window, v.shape[-1]), v.dtype) for k, v in shapes.items()}
    self._encoded = self._empty
    self.frames_seen = 0

    def newest(variables, body_model, encoded, inputs, slot, order, mask, betas):
      new = encode_frames(model, variables, inputs)
      encoded = {k: v.at[slot].set(new[k][0]) for k, v in encoded.items()}
      window = {k: v[order][None] for k, v in encoded.items()}
      pred = model.apply(variables, window, mask[None], method=model.decode)
      out = smpl_outputs(
        body_model,
        _at(pred["rotmat"][0], mask),
        _at(pred["transl"][0], mask),
        inputs["pressure"],
        betas=betas,
        geometry=geometry,
      )
      return {k: v[0] for k, v in out.items()}, encoded

    self._newest = jax.jit(newest)

  def reset(self) -> None:
    """Forget every frame pushed (a new recording)."""
    self._encoded = self._empty
    self.frames_seen = 0

  def push(self, pressure_frame, features=None) -> dict:
    """Add one frame; the pose of that frame.

    Args:
      pressure_frame: ``(H, W)`` readings, integers 0..255, on the run's mat geometry.
      features: FRAPPE's image input of the frame: ``(F,)`` float features (or an ``(h, w)``
        uint8 frame for a run trained on frames); None for a pressure-only run.

    Returns:
      ``{"frame", "global_orient" (3,), "body_pose" (69,), "transl" (3,), "joints" (24, 3),
      "contact" (10,)}``: the frame's index since the start, axis-angle and metres in the world
      frame, contact states by the paper's rule on the frame and the predicted joints.

    Raises:
      ValueError: naming the field: a frame of another shape, NaN, negative or non-integral
        readings, missing or mis-shaped image input.
    """
    image = self._trained.image_input
    inputs = {"pressure": _pressure_frame(pressure_frame, self._trained.geometry.shape)}
    if image is None:
      if features is not None:
        raise ValueError("push: field 'features': this pressure-only run reads no image input")
    else:
      inputs[image] = _image_frame(features, *self._frame_shapes[image])
    inputs = {k: v[None] for k, v in inputs.items()}  # one frame: (1, ...)
    slot = self.frames_seen % self.window
    n = min(self.frames_seen + 1, self.window)
    # Oldest first: while filling, slots 0 .. n-1 in order; then the slot after the newest.
    order = np.arange(self.window, dtype=np.int32)
    if self.frames_seen >= self.window:
      order = (order + slot + 1) % self.window
    mask = np.arange(self.window) < n
    t = self._trained
    out, encoded = self._newest(
      t.variables, t.body_model, self._encoded, inputs, np.int32(slot), order, mask, self._betas
    )
    # Back on the host (a few kB): the next call then sees inputs of the same kind as the first.
    self._encoded = jax.device_get(encoded)
    self.frames_seen += 1
    return {"frame": self.frames_seen - 1, **{k: np.asarray(v) for k, v in out.items()}}


def _at(x, mask):
  """Row ``x[n - 1]`` (kept as a batch of one) of the newest valid frame, ``n = mask.sum()``."""
  return jax.lax.dynamic_index_in_dim(x, jnp.sum(mask) - 1, keepdims=True)


def _pressure_frame(frame, shape) -> np.ndarray:
  a = np.asarray(frame)
  if a.shape != tuple(shape):
    raise ValueError(
      f"push: field 'pressure_frame' has shape {a.shape}, expected {tuple(shape)} (the run's "
      "mat geometry)"
    )
  if a.dtype == np.uint8:
    return a
  if not (np.issubdtype(a.dtype, np.number) and np.all(np.isfinite(a))):
    raise ValueError(f"push: field 'pressure_frame' must hold finite readings, got {a.dtype}")
  if a.min() < 0 or a.max() > 255 or not np.all(a == np.round(a)):
    raise ValueError(
      f"push: field 'pressure_frame' must hold integer readings 0..255, got values in "
      f"[{a.min()}, {a.max()}]"
    )
  return a.astype(np.uint8)


def _image_frame(value, shape, dtype) -> np.ndarray:
  if value is None:
    raise ValueError(
      "push: field 'features' is missing: this FRAPPE run reads an image input per frame"
    )
  a = np.asarray(value)
  if a.shape != tuple(shape):
    raise ValueError(f"push: field 'features' has shape {a.shape}, expected {tuple(shape)}")
  if not np.issubdtype(a.dtype, np.number) or (
    np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a))
  ):
    raise ValueError("push: field 'features' must hold finite numbers")
  return a.astype(dtype)
