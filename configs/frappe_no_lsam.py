"""Ablation (paper Table 5): FRAPPE without LSAM (per-frame features go to the regressor)."""

from frappe_jax.configs import frappe


def ablate(config):
  """``config`` (any FRAPPE setup) with this ablation."""
  config.model.use_lsam = False
  return config


def get_config(size: str = "published"):
  return ablate(frappe.get_config(size))
