"""FRAPPE with the published hyper-parameters (paper §5, docs/design.md#sizes,
docs/design.md#the-train-step): published size, AdamW 5e-5 / 1e-3, batch 64 x 20, loss weights
1 / 10 / 5 / 1 / 5, reduce-on-plateau 0.5 / 5."""

from frappe_jax.configs._base import base_config


def get_config(size: str = "published"):
  """``frappe:small`` gives the same setup at the CPU-sized ``small`` model size."""
  return base_config("frappe", size)
