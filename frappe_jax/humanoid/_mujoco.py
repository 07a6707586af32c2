"""The optional MuJoCo dependency, imported on first use."""

import functools


@functools.cache
def mujoco_module():
  """The ``mujoco`` module, or an ImportError that names the extra to install."""
  try:
    import mujoco
  except ImportError as e:
    raise ImportError(
      "frappe_jax.humanoid needs MuJoCo: pip install 'frappe_jax[humanoid]' (mujoco>=3.2)"
    ) from e
  return mujoco
