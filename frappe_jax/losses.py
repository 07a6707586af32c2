"""Training losses (paper eq. 2-9, docs/design.md#losses): pure, jittable, masked by the padding
mask.

Every term is a masked mean over the valid frames of ``rho(error)``, averaged over the elements of
a frame like torch's ``mean`` (so a term equals torch's ``mean`` over the valid frames' elements),
with ``rho`` squared (``"squared"``: ``e^2``) or Huber (``"huber"``: delta 1, torch's smooth L1,
``0.5 e^2`` for ``|e| <= 1`` and ``|e| - 0.5`` beyond). Divisions are by ``max(count, 1)``, so a
window of padding only gives 0 and a zero gradient. Shapes: ``mask`` ``(..., T)`` bool; per-frame
arrays ``(..., T, ...)``; per-window arrays (``cam_R``) ``(..., 3, 3)``.
"""

from collections.abc import Mapping

import jax.numpy as jnp
import optax

from frappe_jax import body

RHOS = ("squared", "huber")
POSE_REPRESENTATIONS = ("chordal", "axis_angle")
BETAS = ("subject", "predicted")
LOSS_JOINTS = 22  # SMPL's hands (22, 23) are dropped, as published
CONTACT_JOINTS = body.CONTACT_JOINTS  # the order of batch["contact"]
TERMS = ("pose", "joints3d", "proj2d", "trans", "contact")
FRAPPE_WEIGHTS = {"pose": 1.0, "joints3d": 10.0, "proj2d": 5.0, "trans": 1.0, "contact": 5.0}
PRESSURE_WEIGHTS = {**FRAPPE_WEIGHTS, "proj2d": 0.0}  # paper eq. 2 has no 2D term


def rho_fn(kind: str):
  """The elementwise penalty ``"squared"`` (``e^2``) or ``"huber"`` (delta 1)."""
  if kind == "squared":
    return jnp.square
  if kind == "huber":
    return lambda e: optax.huber_loss(e, delta=1.0)
  raise ValueError(f"rho must be one of {RHOS}, got {kind!r}")


def _mask(mask, lead, name):
  mask = jnp.asarray(mask)
  if mask.shape != lead:
    raise ValueError(f"mask must have the leading shape {lead} of {name}, got {mask.shape}")
  return mask.astype(bool)


def _masked_mean(err, mask, rho, frame_ndim, name):
  """Mean of ``rho(err)`` over a frame's ``frame_ndim`` trailing axes, then over valid frames."""
  err = jnp.asarray(err)
  mask = _mask(mask, err.shape[: err.ndim - frame_ndim], name)
  per_frame = jnp.mean(rho_fn(rho)(err), axis=tuple(range(-frame_ndim, 0)))
  # where, not multiply: a padded frame contributes nothing even if its values are not finite.
  total = jnp.sum(jnp.where(mask, per_frame, 0.0))
  return total / jnp.maximum(jnp.sum(mask), 1).astype(per_frame.dtype)


def _same_shape(a, b, names, trailing):
  a, b = jnp.asarray(a), jnp.asarray(b)
  if a.shape != b.shape or a.shape[a.ndim - len(trailing) :] != trailing:
    raise ValueError(
      f"{names[0]} and {names[1]} must both have shape (..., {', '.join(map(str, trailing))}), "
      f"got {a.shape} and {b.shape}"
    )
  return a, b


def pose_loss(
  pred_rotmat, gt_theta, mask, *, representation: str = "chordal", rho: str = "squared"
):
  """L_pose.

  Args:
    pred_rotmat: ``(..., T, 24, 3, 3)`` predicted local joint rotations.
    gt_theta: ``(..., T, 24, 3)`` ground-truth axis-angle pose (radians).
    mask: ``(..., T)`` bool.
    representation: ``"chordal"``, ``rho`` of the rotation-matrix entries averaged over the 9
      entries and 24 joints (squared: ``||R_hat - R||_F^2 / 9``; continuous across yaw +-180 deg),
      or ``"axis_angle"``, the published ``rho`` of the 72 axis-angle values.
    rho: ``"squared"`` or ``"huber"``.

  Returns:
    scalar loss.
  """
  pred_rotmat = jnp.asarray(pred_rotmat)
  gt_theta = jnp.asarray(gt_theta)
  if pred_rotmat.shape[-3:] != (24, 3, 3) or gt_theta.shape != pred_rotmat.shape[:-1]:
    raise ValueError(
      f"pred_rotmat must be (..., T, 24, 3, 3) and gt_theta (..., T, 24, 3), "
      f"got {pred_rotmat.shape} and {gt_theta.shape}"
    )
  if representation == "chordal":
    return _masked_mean(
      pred_rotmat - body.axis_angle_to_matrix(gt_theta), mask, rho, 3, "pred_rotmat"
    )
  if representation == "axis_angle":
    return _masked_mean(
      body.matrix_to_axis_angle(pred_rotmat) - gt_theta, mask, rho, 2, "pred_rotmat"
    )
  raise ValueError(f"representation must be one of {POSE_REPRESENTATIONS}, got {representation!r}")


def _root_relative(joints):
  joints = joints[..., :LOSS_JOINTS, :]
  return joints - joints[..., :1, :]


def joint_loss(pred_joints, gt_joints, mask, *, rho: str = "squared"):
  """L_3d: ``rho`` over the 22 joints x 3 after subtracting joint 0 (the pelvis) from each body.

  Args:
    pred_joints, gt_joints: ``(..., T, 24, 3)`` joints in metres (world frame).
    mask: ``(..., T)`` bool.
  """
  pred_joints, gt_joints = _same_shape(
    pred_joints, gt_joints, ("pred_joints", "gt_joints"), (24, 3)
  )
  return _masked_mean(
    _root_relative(pred_joints) - _root_relative(gt_joints), mask, rho, 2, "pred_joints"
  )


def orthographic(joints, cam_R):
  """World points ``(..., T, N, 3)`` -> ``(..., T, N, 2)``: rotated by ``cam_R``, depth dropped.

  ``cam_R`` ``(..., 3, 3)`` is the world -> camera rotation of each window; the result is on the
  camera's image axes (OpenCV: x right, y down); translation is irrelevant after pelvis alignment.
  With the default frontal camera this is world ``(x, -z)``.
  """
  return jnp.einsum("...ij,...tnj->...tni", cam_R[..., :2, :], joints)


def projection_loss(pred_joints, gt_joints, cam_R, mask, *, rho: str = "squared"):
  """L_2d: ``joint_loss`` on the orthographic projection along the camera axis (22 joints x 2).

  Args:
    pred_joints, gt_joints: ``(..., T, 24, 3)`` world joints in metres.
    cam_R: ``(..., 3, 3)`` world -> camera rotation of each window.
    mask: ``(..., T)`` bool.
  """
  pred_joints, gt_joints = _same_shape(
    pred_joints, gt_joints, ("pred_joints", "gt_joints"), (24, 3)
  )
  cam_R = jnp.asarray(cam_R)
  if cam_R.shape != pred_joints.shape[:-3] + (3, 3):
    raise ValueError(f"cam_R must have shape {pred_joints.shape[:-3] + (3, 3)}, got {cam_R.shape}")
  err = orthographic(_root_relative(pred_joints) - _root_relative(gt_joints), cam_R)
  return _masked_mean(err, mask, rho, 2, "pred_joints")


def translation_loss(pred_transl, gt_transl, mask, *, rho: str = "squared"):
  """L_trans: ``rho`` over the 3 translation values (metres), ``(..., T, 3)`` each."""
  pred_transl, gt_transl = _same_shape(pred_transl, gt_transl, ("pred_transl", "gt_transl"), (3,))
  return _masked_mean(pred_transl - gt_transl, mask, rho, 1, "pred_transl")


def contact_loss(pred_joints, gt_joints, contact, mask, *, rho: str = "squared"):
  """L_contact: ``sum_{valid, c=1} sum_xyz rho(J_hat - J) / max(sum_{valid} c, 1)``, global joints.

  Args:
    pred_joints, gt_joints: ``(..., T, 24, 3)`` world joints in metres (no pelvis alignment).
    contact: ``(..., T, 10)`` 0/1 labels of ``CONTACT_JOINTS``.
    mask: ``(..., T)`` bool.

  Returns:
    scalar loss; exactly 0, with a zero gradient, when no valid frame has a contact.
  """
  pred_joints, gt_joints = _same_shape(
    pred_joints, gt_joints, ("pred_joints", "gt_joints"), (24, 3)
  )
  contact = jnp.asarray(contact)
  lead = pred_joints.shape[:-2]
  if contact.shape != lead + (len(CONTACT_JOINTS),):
    raise ValueError(
      f"contact must have shape {lead + (len(CONTACT_JOINTS),)}, got {contact.shape}"
    )
  mask = _mask(mask, lead, "pred_joints")
  ids = jnp.asarray(CONTACT_JOINTS)
  err = pred_joints[..., ids, :] - gt_joints[..., ids, :]
  on = (contact > 0) & mask[..., None]
  total = jnp.sum(jnp.where(on, jnp.sum(rho_fn(rho)(err), -1), 0.0))
  return total / jnp.maximum(jnp.sum(on), 1).astype(total.dtype)


def _per_term(value, name, default):
  if isinstance(value, Mapping):
    unknown = set(value) - set(TERMS)
    if unknown:
      raise ValueError(f"{name} has unknown terms {sorted(unknown)}; terms are {TERMS}")
    return {t: value.get(t, default) for t in TERMS}
  return dict.fromkeys(TERMS, value)


def term_weights(weights) -> dict:
  """``weights`` (a mapping of ``TERMS`` to numbers or scalar arrays, or one weight for every
  term) as a dict of every term, a missing one weighing 0.

  Raises:
    ValueError: a term not in ``TERMS``.
  """
  return _per_term(weights, "weights", 0.0)


def total_loss(
  pred,
  batch,
  weights,
  body_model,
  *,
  rho="squared",
  pose_representation: str = "chordal",
  betas: str = "subject",
):
  """``L = sum_k weights[k] * L_k`` and every term.

  Predicted and ground-truth joints both come from ``body.joints_only`` of ``body_model`` with the
  subject's betas (the ground truth from ``batch["theta"]``, ``batch["transl"]``), so a body-model
  mismatch between data preparation and training cannot leak into the loss. A model that
  estimates shape (``pred["betas"]``) still gets the subject's betas, as the release's training
  does (its predicted shape is trained only through the regressor's next iteration), unless
  ``betas="predicted"``.

  Args:
    pred: the model output, ``{"rotmat": (B, T, 24, 3, 3), "transl": (B, T, 3), ...}``.
    batch: a docs/data.md#the-batch batch (``theta``, ``transl``, ``contact``, ``betas``, ``cam_R``,
      ``mask`` are read).
    weights: mapping of the terms ``TERMS`` to weights, numbers or float32 scalar arrays (a
      missing term weighs 0; e.g. ``FRAPPE_WEIGHTS``, ``PRESSURE_WEIGHTS``); as arrays they are
      inputs of a compiled loss, a weight of 0 included (no term is left out for it).
    body_model: the ``body.BodyModel`` (a pytree argument, not closed over).
    rho: ``"squared"`` / ``"huber"`` for all terms, or a mapping term -> rho (missing: squared).
    pose_representation: ``"chordal"`` or ``"axis_angle"`` (``pose_loss``).
    betas: ``"subject"`` or ``"predicted"``: the shape of the predicted joints (per frame,
      ``pred["betas"]`` ``(B, T, 10)``).

  Returns:
    ``(total, {"pose", "joints3d", "proj2d", "trans", "contact": scalar})``.
  """
  weights = term_weights(weights)
  rhos = _per_term(rho, "rho", "squared")
  mask = batch["mask"]
  subject = jnp.asarray(batch["betas"])[..., None, :]  # one shape per window, over its frames
  if betas not in BETAS:
    raise ValueError(f"betas must be one of {BETAS}, got {betas!r}")
  if betas == "predicted" and "betas" not in pred:
    raise ValueError("betas='predicted' needs a model that estimates shape (pred['betas'])")
  shape = pred["betas"] if betas == "predicted" else subject
  pred_joints = body.joints_only(body_model, shape, pred["rotmat"], pred["transl"])
  gt_joints = body.joints_only(body_model, subject, batch["theta"], batch["transl"])
  terms = {
    "pose": pose_loss(
      pred["rotmat"], batch["theta"], mask, representation=pose_representation, rho=rhos["pose"]
    ),
    "joints3d": joint_loss(pred_joints, gt_joints, mask, rho=rhos["joints3d"]),
    "proj2d": projection_loss(pred_joints, gt_joints, batch["cam_R"], mask, rho=rhos["proj2d"]),
    "trans": translation_loss(pred["transl"], batch["transl"], mask, rho=rhos["trans"]),
    "contact": contact_loss(pred_joints, gt_joints, batch["contact"], mask, rho=rhos["contact"]),
  }
  total = sum(weights[t] * terms[t] for t in TERMS)
  return total, terms
