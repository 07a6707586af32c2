"""Ablation (paper Table 5): FRAPPE without the whole-body contact loss."""

from frappe_jax.configs import frappe


def ablate(config):
  """``config`` (any FRAPPE setup) with this ablation."""
  config.loss.weights.contact = 0.0
  return config


def get_config(size: str = "published"):
  return ablate(frappe.get_config(size))
