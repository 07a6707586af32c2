"""Ablation (paper Table 5): FRAPPE without the whole-body contact loss."""

from frappe_jax.configs import frappe


def get_config():
  config = frappe.get_config()
  config.loss.weights.contact = 0.0
  return config
