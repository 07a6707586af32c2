"""Ablation (paper Table 5): FRAPPE without FCAM (the streams are concatenated, projected to D)."""

from frappe_jax.configs import frappe


def ablate(config):
  """``config`` (any FRAPPE setup) with this ablation."""
  config.model.fusion = "concat"
  return config


def get_config(size: str = "published"):
  return ablate(frappe.get_config(size))
