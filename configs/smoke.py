"""A seconds-long run for tests and a first look: tiny FRAPPE, tiny batches, a few steps.

Point ``data.path`` at a (synthetic) dataset, e.g. ``frappe-jax train --config smoke --data D``.
"""

from frappe_jax.configs._base import base_config

TINY = dict(
  encoder_width=4, feature_dim=16, gru_hidden=8, num_heads=2, regressor_hidden=32, fcam_ff_dim=16
)


def tiny(config):
  """``config`` (a ``small`` one) with tiny models and batches."""
  config.model.update(TINY)
  config.data.update(window=8, stride=8, batch_size=4, eval_stride=4, eval_batch_size=8)
  config.optim.learning_rate = 1e-3
  return config


def get_config(kind: str = "frappe"):
  config = tiny(base_config(kind or "frappe", "small"))
  config.train.update(num_steps=6, eval_every=3, log_every=1)
  return config
