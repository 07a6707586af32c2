"""Live prediction: one pressure frame (and FRAPPE's image features) in, the newest pose out.

``Streaming`` keeps the last ``window`` frames in a ring buffer and runs the model on them in
time order, so the newest frame is the window's last valid frame: before the buffer is full, the
window holds the frames so far followed by masked zeros, exactly like the single window of an
offline recording that short. Every call runs the same compiled function (fixed shapes; the
newest frame's position is a traced index), so nothing recompiles per frame.
"""

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax.models import batch_inputs

from .trained import as_betas, load_trained, smpl_outputs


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
    # One window of each input the model reads (batch axis dropped), oldest frame anywhere.
    self._buffers = {
      k: np.zeros_like(v[0]) for k, v in trained.example_inputs().items() if k != "mask"
    }
    self.frames_seen = 0
    model, geometry = trained.model, trained.geometry

    def newest(variables, body_model, window, mask, index, betas):
      pred = model.apply(variables, **batch_inputs(model, {**window, "mask": mask}))
      take = lambda x: jax.lax.dynamic_index_in_dim(x[0], index, keepdims=True)  # noqa: E731
      out = smpl_outputs(
        body_model,
        take(pred["rotmat"]),
        take(pred["transl"]),
        take(window["pressure"]),
        betas=betas,
        geometry=geometry,
      )
      return {k: v[0] for k, v in out.items()}

    self._newest = jax.jit(newest)

  def reset(self) -> None:
    """Forget every frame pushed (a new recording)."""
    for buffer in self._buffers.values():
      buffer[:] = 0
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
    slot = self.frames_seen % self.window
    frame = _pressure_frame(pressure_frame, self._trained.geometry.shape)
    if image is None:
      if features is not None:
        raise ValueError("push: field 'features': this pressure-only run reads no image input")
    else:
      self._buffers[image][slot] = _image_frame(features, self._buffers[image], image)
    self._buffers["pressure"][slot] = frame
    self.frames_seen += 1
    n = min(self.frames_seen, self.window)
    # Oldest first: while filling, slots 0 .. n-1 in order; then the slot after the newest.
    order = np.arange(self.window)
    if self.frames_seen > self.window:
      order = (order + slot + 1) % self.window
    window = {k: b[order][None] for k, b in self._buffers.items()}
    mask = (np.arange(self.window) < n)[None]
    t = self._trained
    out = self._newest(t.variables, t.body_model, window, mask, np.int32(n - 1), self._betas)
    out = {k: np.asarray(v) for k, v in out.items()}
    return {"frame": self.frames_seen - 1, **out}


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


def _image_frame(value, buffer, key) -> np.ndarray:
  if value is None:
    raise ValueError(f"push: field 'features' is missing: this FRAPPE run reads {key} per frame")
  a = np.asarray(value)
  if a.shape != buffer.shape[1:]:
    raise ValueError(f"push: field 'features' has shape {a.shape}, expected {buffer.shape[1:]}")
  if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
    raise ValueError("push: field 'features' contains NaN or inf")
  return a.astype(buffer.dtype)
