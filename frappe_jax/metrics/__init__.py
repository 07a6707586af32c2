"""Evaluation metrics of MotionPRO and the WHAM family: exact, jitted, vmappable (a middle layer).

Every metric is a pure function on arrays with arbitrary leading dims
(docs/metrics.md#project-defaults): ``metric(pred, target, mask=None, **options)`` on
``(..., T, J, 3)`` metres returns per-frame (or per-entry) values in the reported unit;
``return_valid=True`` adds the mask of the entries that enter the mean. Entries outside the metric's
support (padding, neighbours of padding, joints out of contact) are 0 and invalid; undefined entries
are NaN and invalid, and ``MetricAccumulator`` counts them. ``evaluate`` turns SMPL parameters into
the paper's tables.

Modules: ``joints`` (MPJPE, PA-MPJPE, lower-body variants, PVE, Accel), ``trajectory`` (GTraj,
GMPJPE, W-/WA-MPJPE, RTE, Jitter), ``contact`` (WBCE, FS, contact P/R/F1), ``humanoid`` (Fréchet,
E_com, E_cop, completeness), ``accumulate`` (pooling), ``tables`` (the paper's tables,
``EvalReport``, Markdown), ``dataset`` (``evaluate``: whole sequences -> the tables).
"""

from frappe_jax.body import CONTACT_JOINTS

from ._common import FOOT_JOINTS, FPS, HIP_MIDPOINT, LOWER_BODY
from .accumulate import MetricAccumulator, MetricResult
from .contact import ContactPRF, contact_prf, foot_sliding, prf_from_counts, wbce
from .dataset import bucket_length, evaluate, joint_metrics, pad_frames
from .humanoid import com_support_error, completeness, cop_support_error, frechet
from .joints import (
  accel_error,
  heading_alignment,
  lower_body_mpjpe,
  lower_body_pa_mpjpe,
  mpjpe,
  pa_mpjpe,
  pve,
)
from .tables import NAMES, TABLES, UNITS, EvalReport, markdown_tables, report_from
from .trajectory import gmpjpe, gtraj, jitter, rte, wampjpe, wmpjpe

__all__ = [
  "CONTACT_JOINTS",
  "FOOT_JOINTS",
  "FPS",
  "HIP_MIDPOINT",
  "LOWER_BODY",
  "NAMES",
  "TABLES",
  "UNITS",
  "ContactPRF",
  "EvalReport",
  "MetricAccumulator",
  "MetricResult",
  "accel_error",
  "bucket_length",
  "com_support_error",
  "completeness",
  "contact_prf",
  "cop_support_error",
  "evaluate",
  "foot_sliding",
  "frechet",
  "gmpjpe",
  "gtraj",
  "heading_alignment",
  "jitter",
  "joint_metrics",
  "markdown_tables",
  "lower_body_mpjpe",
  "lower_body_pa_mpjpe",
  "mpjpe",
  "pa_mpjpe",
  "pad_frames",
  "prf_from_counts",
  "report_from",
  "pve",
  "rte",
  "wampjpe",
  "wbce",
  "wmpjpe",
]
