"""The pressure-only estimator (paper eq. 2): FRAPPE's settings, no image branch, 2D weight 0."""

from frappe_jax.configs._base import base_config


def get_config():
  return base_config("pressure", "published")
