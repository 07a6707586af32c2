"""Ablation (paper Table 5): FRAPPE without FCAM (the streams are concatenated, projected to D)."""

from frappe_jax.configs import frappe


def get_config():
  config = frappe.get_config()
  config.model.fusion = "concat"
  return config
