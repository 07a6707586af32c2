"""The pressure-only estimator (paper eq. 2): FRAPPE's settings, no image branch, 2D weight 0."""

from frappe_jax.configs._base import base_config


def get_config(size: str = "published"):
  """``pressure_only:small`` gives the same setup at the CPU-sized ``small`` model size."""
  return base_config("pressure", size)
