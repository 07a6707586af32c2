"""Contact metrics: world-body contact error (WBCE), foot sliding (FS), contact precision/recall.

WBCE and FS return one entry per (frame, point) with a validity mask; only contact entries are
valid, so the pooled mean over all valid entries is exactly the references' ratio of sums
(docs/metrics.md#contact-metrics).
"""

from typing import NamedTuple

import jax.numpy as jnp

from frappe_jax.body import CONTACT_JOINTS

from . import _common as c


@c.jitted("joints", "ground", "return_valid")
def wbce(pred, contact, mask=None, *, joints=CONTACT_JOINTS, ground=0.0, return_valid=False):
  """World-body contact error: height of the predicted contact joints above the floor, mm.

  ``WBCE = sum_{t,j} c_tj |z_pred,tj - ground| / sum c_tj`` (no alignment: the prediction is not
  moved onto the floor first). Each (frame, joint) is an entry, valid where the ground truth
  says contact.

  Args:
    pred: ``(..., T, J, 3)`` predicted world joints (z-up), metres.
    contact: ``(..., T, K)`` ground-truth contact labels (bool or 0/1), ``K = len(joints)``.
    mask: optional ``(..., T)`` frame mask.
    joints: indices into ``pred``'s joints of the ``K`` contact channels (default: the 10 contact
      joints of docs/conventions.md#contact-joints); None if ``pred`` holds exactly the ``K``
      contact joints.
    ground: floor height in metres.
    return_valid: also return the ``(..., T, K)`` validity mask (contact and real frame).

  Returns:
    ``(..., T, K)`` heights in mm (0 where not in contact). With no contact anywhere the pooled
    mean is NaN (no valid entry).
  """
  x = c.points("pred", pred)
  ids = c.joint_ids(joints, x.shape[-2])
  z = c.select(c.components(x)[2], ids)
  lab = jnp.asarray(contact)
  if lab.shape != z.shape:
    raise ValueError(
      f"contact must have shape {z.shape} (..., T, K) for pred {x.shape} and "
      f"{z.shape[-1]} contact joints, got {lab.shape}"
    )
  e = jnp.abs(z - ground) * c.M2MM
  frames = c.frame_mask(mask, x.shape[:-2])
  return c.finish(e, (lab > 0.5) & frames[..., None], return_valid)


@c.jitted("points", "threshold", "return_valid")
def foot_sliding(pred, target, mask=None, *, points=None, threshold=0.01, return_valid=False):
  """Foot sliding: predicted foot displacement where the ground-truth foot is static, mm/frame.

  A (frame pair, point) is a contact entry when the ground-truth point moves less than
  ``threshold`` (strict) between frames ``t`` and ``t + 1``; its value is the predicted point's
  displacement ``1000 |p_{t+1} - p_t|`` (docs/metrics.md#foot-sliding, WHAM).

  Args:
    pred: ``(..., T, P, 3)`` predicted world points (vertices or joints), metres.
    target: ``(..., T, P, 3)`` ground-truth world points.
    mask: optional ``(..., T)`` frame mask; a pair counts only if both frames are real.
    points: indices into the ``P`` points of the feet: the body model's ``foot_ids`` on vertices
      (default use), ``FOOT_JOINTS`` (7, 8, 10, 11) on joints, or None for all given points.
    threshold: ground-truth contact speed limit in metres per frame (0.01).
    return_valid: also return the ``(..., T - 1, P')`` validity mask.

  Returns:
    ``(..., T - 1, P')`` displacements in mm (0 off contact). An empty contact set gives a NaN
    pooled mean.
  """
  p, g = c.pair(pred, target, what="(..., T, P, 3)")
  pairs = c.windows(c.frame_mask(mask, p.shape[:-2]), 2)
  ids = c.joint_ids(points, p.shape[-2], name="points")
  p, g = c.select(c.components(p), ids), c.select(c.components(g), ids)
  still = c.dist(g[..., 1:, :], g[..., :-1, :]) < threshold
  e = c.dist(p[..., 1:, :], p[..., :-1, :]) * c.M2MM
  return c.finish(e, still & pairs[..., None], return_valid)


class ContactPRF(NamedTuple):
  """Contact classification scores; each field ``(...)``. Ratios are NaN when undefined."""

  precision: object
  recall: object
  f1: object
  tp: object
  fp: object
  fn: object


def prf_from_counts(tp, fp, fn) -> ContactPRF:
  """``ContactPRF`` from (pooled) true-positive, false-positive and false-negative counts."""
  tp, fp, fn = (jnp.asarray(x).astype(jnp.result_type(float)) for x in (tp, fp, fn))

  def ratio(a, b):
    return jnp.where(b > 0, a / jnp.where(b > 0, b, 1.0), jnp.nan)

  return ContactPRF(
    ratio(tp, tp + fp), ratio(tp, tp + fn), ratio(2 * tp, 2 * tp + fp + fn), tp, fp, fn
  )


@c.jitted("threshold")
def contact_prf(pred_contact, gt_contact, mask=None, *, threshold=0.5) -> ContactPRF:
  """Precision, recall and F1 of predicted contacts over all (frame, joint) entries.

  Args:
    pred_contact: ``(..., T, K)`` predicted contact probabilities or labels.
    gt_contact: ``(..., T, K)`` ground-truth 0/1 labels.
    mask: optional ``(..., T)`` frame mask.
    threshold: a prediction above it is a contact.

  Returns:
    ``ContactPRF`` with fields of shape ``(...)`` (counts summed over ``T`` and ``K``). Pool
    sequences by summing the counts (``MetricAccumulator.add_prf``); precision (recall) is NaN
    without predicted (ground-truth) contacts.
  """
  pr, gt = jnp.asarray(pred_contact), jnp.asarray(gt_contact)
  if pr.ndim < 2 or pr.shape != gt.shape:
    raise ValueError(
      f"pred_contact and gt_contact must have the same shape (..., T, K), got "
      f"{pr.shape} and {gt.shape}"
    )
  m = c.frame_mask(mask, pr.shape[:-1])[..., None]
  p, g = (pr > threshold) & m, (gt > 0.5) & m
  tp = jnp.sum(p & g, axis=(-2, -1))
  fp = jnp.sum(p & ~g, axis=(-2, -1))
  fn = jnp.sum(~p & g, axis=(-2, -1))
  return prf_from_counts(tp, fp, fn)
