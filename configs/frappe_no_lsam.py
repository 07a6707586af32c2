"""Ablation (paper Table 5): FRAPPE without LSAM (per-frame features go to the regressor)."""

from frappe_jax.configs import frappe


def get_config():
  config = frappe.get_config()
  config.model.use_lsam = False
  return config
