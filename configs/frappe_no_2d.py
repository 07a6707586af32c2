"""Ablation (paper Table 5): FRAPPE without the orthographic 2D loss."""

from frappe_jax.configs import frappe


def get_config():
  config = frappe.get_config()
  config.loss.weights.proj2d = 0.0
  return config
