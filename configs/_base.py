"""The one full config every experiment config starts from (the defaults of docs/design.md#losses
and docs/design.md#the-train-step).

Fields (a ``ml_collections.ConfigDict``):
  model: ``frappe_jax.models.model_config(size, kind)`` (kind, widths, ablation switches).
  init_pose: ``"mean"`` (the training-set mean pose of ``prepare``'s ``mean_pose.npz``) or
    ``"fallback"`` (identity joints, root Rx(+90 deg), pelvis 0.9 m over the origin).
  body_model: ``"builtin"`` or the path of an SMPL ``.pkl`` / ``.npz``.
  data: ``path`` (a prepared dataset, or a raw MotionPRO-layout root that ``train`` prepares into
    ``<workdir>/prepared``), ``window`` / ``stride`` (training windows), ``batch_size`` (global,
    windows), ``eval_stride`` / ``eval_batch_size``, ``shuffle`` (a new window order every
    epoch; False: sequence then start, the release's), ``seed`` (shuffle), ``worker_count`` /
    ``read_threads`` (Grain), ``geometry`` (None: as recorded), ``layout`` (which path level of
    a raw root is the participant: ``"auto"``, ``"subject/date/motion"`` or
    ``"date/subject/motion"``; ``frappe_jax.data.find_sequences``).
  loss: ``weights`` (term -> weight, ``frappe_jax.losses.TERMS``), ``rho`` (term -> "squared" |
    "huber", every term), ``pose_representation`` ("chordal" | "axis_angle"), ``betas``
    ("subject" | "predicted": the shape of the predicted joints, for a model that estimates it).
  optim: AdamW ``learning_rate`` / ``weight_decay``, ``clip_norm`` (None: no clipping),
    ``schedule`` ("constant" | "cosine" | "warmup_cosine"), ``warmup_steps``, ``final_lr_factor``
    (the cosine's end, a fraction of the peak), reduce-on-plateau ``plateau_factor`` /
    ``plateau_patience`` (evaluations) / ``plateau_rtol`` / ``plateau_every`` ("eval": fed each
    evaluation's validation loss; "epoch": fed once per epoch of training windows, the
    release's cadence), ``freeze`` (top-level parameter blocks that get no update, e.g.
    ``("pressure_encoder",)``).
  train: ``num_steps``, ``eval_every`` / ``log_every`` / ``checkpoint_every`` (steps; a
    checkpoint is also written at every evaluation and when a run is interrupted by SIGINT or
    SIGTERM), ``seed`` (init and dropout), ``max_skipped_fraction`` (a run whose steps with a
    non-finite loss, gradient or update exceed this fraction of ``num_steps`` fails),
    ``best_metric`` (an eval-log key, e.g. ``"val/loss"`` or ``"val/mpjpe"``, lower is better),
    ``keep_best`` (best checkpoints kept besides the latest), ``eval_tables`` (tables computed at
    each evaluation during training; the final evaluation computes every table), ``precision``
    (``"float32"`` | ``"bfloat16"``: the compute dtype of the models' layers in the train
    step; parameters, optimizer state, the body model, the losses and evaluation stay float32).
  distributed: ``coordinator_address`` / ``num_processes`` / ``process_id`` for
    ``jax.distributed.initialize`` (None: a single-host run).
"""

import ml_collections

from frappe_jax import losses
from frappe_jax.models import model_config


def base_config(kind: str = "frappe", size: str = "published") -> ml_collections.ConfigDict:
  """The published setup (paper §5, docs/design.md#the-train-step) for a model kind and size."""
  # The image-only model trains like FRAPPE (2D and contact terms supervise its joints).
  weights = losses.PRESSURE_WEIGHTS if kind == "pressure" else losses.FRAPPE_WEIGHTS
  config = ml_collections.ConfigDict()
  config.model = model_config(size, kind)
  config.init_pose = "mean"
  config.body_model = "builtin"
  config.data = ml_collections.ConfigDict(
    dict(
      path="",
      window=20,
      stride=20,
      batch_size=64,
      eval_stride=10,
      eval_batch_size=64,
      shuffle=True,
      seed=0,
      worker_count=0,
      read_threads=4,
      geometry=ml_collections.config_dict.placeholder(str),
      layout="auto",
    )
  )
  config.loss = ml_collections.ConfigDict(
    dict(
      weights=dict(weights),
      rho=dict.fromkeys(losses.TERMS, "squared"),
      pose_representation="chordal",
      betas="subject",
    )
  )
  config.optim = ml_collections.ConfigDict(
    dict(
      learning_rate=5e-5,
      weight_decay=1e-3,
      clip_norm=ml_collections.config_dict.placeholder(float),
      schedule="constant",
      warmup_steps=0,
      final_lr_factor=0.0,
      plateau_factor=0.5,
      plateau_patience=5,
      plateau_rtol=1e-4,
      plateau_every="eval",
      freeze=(),
    )
  )
  config.train = ml_collections.ConfigDict(
    dict(
      num_steps=100_000,
      eval_every=1_000,
      log_every=50,
      checkpoint_every=250,
      seed=0,
      max_skipped_fraction=0.05,
      best_metric="val/loss",
      keep_best=1,
      eval_tables=("pressure_only",),
      precision="float32",
    )
  )
  config.distributed = ml_collections.ConfigDict(
    dict(
      coordinator_address=ml_collections.config_dict.placeholder(str),
      num_processes=ml_collections.config_dict.placeholder(int),
      process_id=ml_collections.config_dict.placeholder(int),
    )
  )
  return config
