"""The image-only estimator (the fusion table's VIBE-like row): FRAPPE's image branch, temporal
encoder and regressor without pressure, trained with FRAPPE's settings and losses."""

from frappe_jax.configs._base import base_config


def get_config(size: str = "published"):
  """``image_only:small`` gives the same setup at the CPU-sized ``small`` model size."""
  return base_config("image", size)
