"""The iterative pose and translation regressor (VIBE/HMR style, docs/design.md#regressor)."""

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

NUM_JOINTS = 24
NUM_BETAS = 10
# The variable collection of the starting point: inputs of the compiled programs, not constants
# baked into them (two datasets' mean poses share one compiled train step), and never trained.
CONSTANTS = "constants"
# The starting point's fields (model config, module attributes, CONSTANTS variables): shapes.
START_SHAPES = {"init_pose6d": (NUM_JOINTS, 6), "init_transl": (3,), "init_betas": (NUM_BETAS,)}
ACTIVATIONS = {None: lambda x: x, "relu": nn.relu}


class Regressor(nn.Module):
  """Features -> 6D pose and translation (and shape) by ``iterations`` residual refinements.

  Each iteration maps ``[feature, pose6d (144), (betas (10),) transl (3)]`` through
  ``fc1 -> activation -> dropout -> fc2 -> activation -> dropout`` and adds the decoded updates to
  the pose, shape and translation, starting from the ``"constants"`` variables ``init_pose6d`` /
  ``init_transl`` (/ ``init_betas`` with ``estimate_shape``): not parameters, and not trained;
  ``init`` fills them from the attributes of the same names. The decoders of pose and shape
  start near zero (Xavier-uniform with gain 0.01, as VIBE), so an untrained network predicts the
  initial pose. By default shape is neither an input nor an output: it is fixed per subject
  (docs/design.md#regressor); ``estimate_shape`` adds it (the release's ``decshape``) and the
  predicted betas are returned.

  Attributes:
    init_pose6d: ``(24, 6)`` nested tuple, the initial per-joint 6D rotation (interleaved layout),
      the value ``init`` gives the variable.
    init_transl: ``(3,)`` tuple, the initial translation in metres (likewise).
    hidden: width of both fully connected layers.
    iterations: refinement steps.
    dropout: dropout rate after each fully connected layer (train mode needs a ``'dropout'`` rng).
    activation: ``"relu"`` or None (affine layers: VIBE's and the release's regressor).
    estimate_shape: iterate and return 10 betas too.
    init_betas: ``(10,)`` tuple, the initial betas (a variable with ``estimate_shape`` only).
  """

  init_pose6d: tuple
  init_transl: tuple
  hidden: int = 1024
  iterations: int = 3
  dropout: float = 0.5
  activation: str | None = "relu"
  estimate_shape: bool = False
  init_betas: tuple = (0.0,) * NUM_BETAS

  def starting_point(self) -> dict:
    """``{name: float32 array}``: the values ``init`` gives the ``"constants"`` variables, from the
    attributes (``init_betas`` with ``estimate_shape`` only)."""
    names = [name for name in START_SHAPES if name != "init_betas" or self.estimate_shape]
    return {name: np.asarray(getattr(self, name), np.float32) for name in names}

  @nn.compact
  def __call__(self, features, train: bool = False):
    """``features`` ``(..., D)`` -> ``(pose6d (..., 24, 6), transl (..., 3), betas)``.

    ``betas`` is ``(..., 10)`` with ``estimate_shape``, else None.
    """
    start = {}
    for name, value in self.starting_point().items():
      value = self.variable(CONSTANTS, name, lambda value=value: jnp.asarray(value)).value
      if value.shape != START_SHAPES[name]:
        raise ValueError(
          f"the regressor's {name} must have shape {START_SHAPES[name]}, got {value.shape}"
        )
      start[name] = value.astype(features.dtype)
    if self.activation not in ACTIVATIONS:
      raise ValueError(
        f"regressor_activation must be one of {tuple(ACTIVATIONS)}, got {self.activation!r}"
      )
    act = ACTIVATIONS[self.activation]
    lead = features.shape[:-1]
    pose = jnp.broadcast_to(start["init_pose6d"].reshape(-1), lead + (NUM_JOINTS * 6,))
    transl = jnp.broadcast_to(start["init_transl"], lead + (3,))
    betas = (
      jnp.broadcast_to(start["init_betas"], lead + (NUM_BETAS,)) if self.estimate_shape else None
    )
    small = nn.initializers.variance_scaling(0.01**2, "fan_avg", "uniform")
    fc1, fc2 = nn.Dense(self.hidden, name="fc1"), nn.Dense(self.hidden, name="fc2")
    dec_pose = nn.Dense(NUM_JOINTS * 6, kernel_init=small, name="dec_pose")
    dec_transl = nn.Dense(3, kernel_init=small, name="dec_transl")
    dec_shape = nn.Dense(NUM_BETAS, kernel_init=small, name="dec_shape")
    drop = nn.Dropout(self.dropout, deterministic=not train)
    for _ in range(self.iterations):
      shape = [betas] if self.estimate_shape else []
      x = jnp.concatenate([features, pose, *shape, transl], axis=-1)
      x = drop(act(fc1(x)))
      x = drop(act(fc2(x)))
      pose = pose + dec_pose(x)
      if self.estimate_shape:
        betas = betas + dec_shape(x)
      transl = transl + dec_transl(x)
    return (
      pose.reshape(lead + (NUM_JOINTS, 6)),
      transl,
      betas if self.estimate_shape else None,
    )
