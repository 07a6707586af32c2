"""The quickstart experiment: synthetic data on a coarse mat and ``small`` models trained briefly.

Everything the quickstart (``frappe-jax quickstart``) varies is defined here: ``SIZES`` (per size,
the training steps and the synthetic data), ``SUBJECTS``, ``GEOMETRY`` and the training config.

``get_config("KIND,SIZE")``: KIND ``pressure`` or ``frappe``; SIZE ``default`` (the README's
run), ``notebook`` (shorter) or ``smoke`` (tiny models, seconds; tests). A short run wants a
larger learning rate than the published 5e-5 (which assumes 100k+ steps): 1e-3 with a warmup
and a cosine decay, gradients clipped at norm 1.
"""

from frappe_jax.configs import smoke
from frappe_jax.configs._base import base_config

# size -> training steps, seconds per synthetic sequence, motion types (None: all 13).
SIZES = {
  "default": {"steps": 400, "seconds": 4.0, "motions": None},
  "notebook": {"steps": 90, "seconds": 1.5, "motions": None},
  "smoke": {"steps": 4, "seconds": 1.0, "motions": ("walk", "squat", "prone_swim")},
}
SUBJECTS = 6  # split 5 train / 1 validation by participant
GEOMETRY = (40, 30, 0.05)  # rows, cols, cell (m): a coarse 2.0 m x 1.5 m mat


def short_run(config):
  """``config`` trained for hundreds of steps on a CPU: small batches of overlapping windows and
  the larger, decaying learning rate such a run wants."""
  config.data.update(window=20, stride=5, batch_size=16, eval_stride=10, eval_batch_size=32)
  config.optim.update(
    learning_rate=1e-3,
    schedule="warmup_cosine",
    warmup_steps=20,
    final_lr_factor=0.05,
    clip_norm=1.0,
  )
  return config


def get_config(arg: str = "pressure,default"):
  kind, _, size = arg.partition(",")
  size = size or "default"
  if kind not in ("pressure", "frappe") or size not in SIZES:
    raise ValueError(
      f"quickstart config wants 'KIND,SIZE' with KIND pressure|frappe and SIZE "
      f"{'|'.join(SIZES)}, got {arg!r}"
    )
  if size == "smoke":
    config = smoke.get_config(kind)
  else:
    config = short_run(base_config(kind, "small"))
  steps = SIZES[size]["steps"]
  config.train.update(num_steps=steps, eval_every=max(steps // 2, 1), log_every=max(steps // 40, 1))
  return config
