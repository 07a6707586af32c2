"""The rows of the paper's tables that ``frappe-jax reproduce`` trains, each a config at a size.

``ROWS``: row -> (model kind, the change that makes the row from its kind's setup: an ablation
of ``frappe_no_*`` or the release's protocol, None for the plain model). ``SIZES``: ``smoke``
(tiny models, a few steps: tests), ``small`` (the quickstart's ``small`` models and short-run
training, 400 steps by default) and ``published`` (the published setup and its 100k steps).
Every row of a size shares the data settings, the budget and the seeds; a seed sets the
initialisation, the dropout masks and the window order.

``get_config("ROW,SIZE[,SEED[,STEPS]]")`` is the run ``reproduce`` trains, for
``frappe-jax train --config reproduce:frappe_no_lsam,small,1``.
"""

from frappe_jax.configs import (
  frappe_no_2d,
  frappe_no_contact,
  frappe_no_fcam,
  frappe_no_lsam,
  frappe_release,
  smoke,
)
from frappe_jax.configs._base import base_config
from frappe_jax.configs.quickstart import short_run

ROWS = {
  "pressure_only": ("pressure", None),
  "image_only": ("image", None),
  "frappe": ("frappe", None),
  "frappe_no_lsam": ("frappe", frappe_no_lsam.ablate),
  "frappe_no_fcam": ("frappe", frappe_no_fcam.ablate),
  "frappe_no_contact": ("frappe", frappe_no_contact.ablate),
  "frappe_no_2d": ("frappe", frappe_no_2d.ablate),
  "frappe_release": ("frappe", frappe_release.release_protocol),
}
# size -> default training steps (None: the published config's).
SIZES = {"smoke": 4, "small": 400, "published": None}
EVALUATIONS = 8  # per run (smoke: 1): the points of its learning curves


def row_config(row: str, size: str = "small", seed: int = 0, steps: int | None = None):
  """The config of ``row`` at ``size`` with ``seed``, trained ``steps`` (None: the size's)."""
  if row not in ROWS:
    raise ValueError(f"row must be one of {', '.join(ROWS)}, got {row!r}")
  if size not in SIZES:
    raise ValueError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
  if steps is not None and steps < 1:
    raise ValueError(f"steps must be >= 1, got {steps}")
  kind, change = ROWS[row]
  config = base_config(kind, "published" if size == "published" else "small")
  if size == "small":
    config = short_run(config)
  elif size == "smoke":
    config = smoke.tiny(config)
  if change is not None:
    config = change(config)
  steps = steps or SIZES[size] or config.train.num_steps
  # A smoke run is evaluated once, at its end.
  evaluations = 1 if size == "smoke" else EVALUATIONS
  config.train.update(
    num_steps=steps,
    seed=seed,
    eval_every=min(config.train.eval_every, max(steps // evaluations, 1)),
    log_every=min(config.train.log_every, max(steps // 40, 1)),
  )
  config.data.seed = seed
  return config


def get_config(arg: str = "frappe,small"):
  row, size, seed, steps = (arg.split(",") + [None] * 4)[:4]
  try:
    return row_config(row, size or "small", int(seed or 0), int(steps) if steps else None)
  except ValueError as e:
    raise ValueError(f"reproduce config wants 'ROW,SIZE[,SEED[,STEPS]]': {e}") from None
