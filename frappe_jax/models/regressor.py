"""The iterative pose and translation regressor (VIBE/HMR style, DESIGN.md §4)."""

import flax.linen as nn
import jax.numpy as jnp

NUM_JOINTS = 24


class Regressor(nn.Module):
  """Features -> 6D pose and translation by ``iterations`` residual refinements.

  Each iteration maps ``[feature, pose6d (144), transl (3)]`` through ``fc1 -> relu -> dropout ->
  fc2 -> relu -> dropout`` and adds the decoded updates to the pose and translation, starting from
  ``init_pose6d`` / ``init_transl`` (constants, not parameters). The decoders start near zero
  (Xavier-uniform with gain 0.01, as VIBE), so an untrained network predicts the initial pose.
  Shape (betas) is neither an input nor an output: it is fixed per subject (DESIGN.md §4).

  Attributes:
    init_pose6d: ``(24, 6)`` nested tuple, the initial per-joint 6D rotation (interleaved layout).
    init_transl: ``(3,)`` tuple, the initial translation in metres.
    hidden: width of both fully connected layers.
    iterations: refinement steps.
    dropout: dropout rate after each fully connected layer (train mode needs a ``'dropout'`` rng).
  """

  init_pose6d: tuple
  init_transl: tuple
  hidden: int = 1024
  iterations: int = 3
  dropout: float = 0.5

  @nn.compact
  def __call__(self, features, train: bool = False):
    """``features`` ``(..., D)`` -> ``(pose6d (..., 24, 6), transl (..., 3))``."""
    init_pose = jnp.asarray(self.init_pose6d, features.dtype)
    init_transl = jnp.asarray(self.init_transl, features.dtype)
    if init_pose.shape != (NUM_JOINTS, 6) or init_transl.shape != (3,):
      raise ValueError(
        f"init_pose6d must be (24, 6) and init_transl (3,), "
        f"got {init_pose.shape} and {init_transl.shape}"
      )
    lead = features.shape[:-1]
    pose = jnp.broadcast_to(init_pose.reshape(-1), lead + (NUM_JOINTS * 6,))
    transl = jnp.broadcast_to(init_transl, lead + (3,))
    small = nn.initializers.variance_scaling(0.01**2, "fan_avg", "uniform")
    fc1, fc2 = nn.Dense(self.hidden, name="fc1"), nn.Dense(self.hidden, name="fc2")
    dec_pose = nn.Dense(NUM_JOINTS * 6, kernel_init=small, name="dec_pose")
    dec_transl = nn.Dense(3, kernel_init=small, name="dec_transl")
    drop = nn.Dropout(self.dropout, deterministic=not train)
    for _ in range(self.iterations):
      x = jnp.concatenate([features, pose, transl], axis=-1)
      x = drop(nn.relu(fc1(x)))
      x = drop(nn.relu(fc2(x)))
      pose = pose + dec_pose(x)
      transl = transl + dec_transl(x)
    return pose.reshape(lead + (NUM_JOINTS, 6)), transl
