"""A trained run loaded for prediction: its stored config and ``run.json``, the model with the
stored initial pose, the restored variables. No dataset is opened (prediction needs none)."""

import dataclasses
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from frappe_jax import body, mat, train
from frappe_jax.models import batch_inputs, build_model, model_variables
from frappe_jax.train import runinfo
from frappe_jax.train.step import replicated


@dataclasses.dataclass
class Trained:
  """A run ready to predict (``load_trained``).

  Attributes:
    workdir: the run's directory (absolute).
    config: its ``config.json`` (the model section holds the initial pose it was trained from).
    info: its ``run.json`` (``geometry`` as a ``MatGeometry``, ``body_model``, ``image``).
    model: the Flax module.
    variables: ``{"params", "batch_stats", "constants"}`` of the chosen checkpoint (replicated
      on ``mesh``).
    step: that checkpoint's step.
    body_model: the run's body model (checked against ``run.json``).
    mesh: the one-axis data mesh over every device.
  """

  workdir: str
  config: ml_collections.ConfigDict
  info: dict
  model: nn.Module
  variables: dict
  step: int
  body_model: body.BodyModel
  mesh: object

  @property
  def geometry(self) -> mat.MatGeometry:
    return self.info["geometry"]

  @property
  def image_input(self) -> str | None:
    """``"image_features"``, ``"frames"`` or None (a pressure-only run)."""
    image = self.info.get("image")
    return None if image is None else image["input"]

  def example_inputs(self, batch: int = 1) -> dict:
    """Zero inputs of one batch of windows (shapes and dtypes of the run's data)."""
    t, (h, w) = self.config.data.window, self.geometry.shape
    out = {"pressure": np.zeros((batch, t, h, w), np.uint8), "mask": np.ones((batch, t), bool)}
    image = self.info.get("image")
    if image is not None and image["input"] == "image_features":
      out["image_features"] = np.zeros((batch, t, image["feature_dim"]), np.float32)
    elif image is not None:
      out["frames"] = np.zeros((batch, t, *image["frame_shape"]), np.uint8)
    return out


def load_trained(workdir, checkpoint="best") -> Trained:
  """Load a trained work directory for prediction.

  The model is built from ``config.json`` (its stored initial pose and translation: the prepared
  data it was trained on are not needed and not read); the body model named there must be the
  one ``run.json`` records.

  Args:
    workdir: a directory ``frappe-jax train`` wrote.
    checkpoint: ``"best"``, ``"latest"`` or a step number.

  Raises:
    FileNotFoundError: no ``config.json``, no ``run.json`` or no complete checkpoint.
    ValueError: a malformed ``run.json``, another body model, a bad ``checkpoint``.
  """
  workdir = os.path.abspath(workdir)
  config = train.stored_config(workdir)
  info = runinfo.load_run_info(workdir, required=True)
  body_model = train.load_body(config.body_model)
  runinfo.check_body_model(info, body_model, workdir=workdir)
  model = build_model(config.model)
  mesh = train.data_mesh()
  trained = Trained(workdir, config, info, model, {}, -1, body_model, mesh)
  trained.variables, trained.step = _restore(trained, checkpoint)
  trained.body_model = jax.device_put(body_model, replicated(mesh))
  return trained


def _restore(trained: Trained, checkpoint) -> tuple[dict, int]:
  """The variables of a checkpoint, restored against shapes from ``jax.eval_shape`` (nothing is
  initialised or compiled to learn them)."""
  config, model = trained.config, trained.model
  inputs = trained.example_inputs()
  keys = {"params": jax.random.key(0), "dropout": jax.random.key(1)}
  shapes = jax.eval_shape(lambda: model.init(keys, **batch_inputs(model, inputs)))
  variables = model_variables(shapes)
  optimizer = train.make_optimizer(config.optim, config.train.num_steps, variables["params"])
  state = jax.eval_shape(lambda v: train.create_state(v, optimizer), variables)
  sharding = replicated(trained.mesh)
  state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state)
  with train.Checkpoints(trained.workdir, config.train.best_metric) as checkpoints:
    restored, step = checkpoints.restore(checkpoints.candidates(checkpoint), state)
  return train.variables_of(restored), int(step)


def encode_frames(model, variables, inputs: dict) -> dict:
  """The model's per-frame stage on ``C`` frames: inputs ``{name: (C, ...)}`` (``pressure`` and
  the image input the run reads) -> ``{stream: (C, D)}`` (``model.encode``, eval mode)."""
  batch = {k: v[None] for k, v in inputs.items()}
  batch["mask"] = jnp.ones((1, next(iter(inputs.values())).shape[0]), bool)
  out = model.apply(variables, **batch_inputs(model, batch), method=model.encode)
  return {k: v[0] for k, v in out.items()}


def smpl_outputs(body_model, rotmat, transl, pressure, *, betas, geometry):
  """Per frame, the release's SMPL fields, the joints and the contact states of predictions.

  Args:
    body_model: the run's body model.
    rotmat: ``(N, 24, 3, 3)`` predicted local joint rotations (joint 0: world orientation).
    transl: ``(N, 3)`` metres, world frame.
    pressure: ``(N, H, W)`` the frames' readings.
    betas: ``(10,)`` the subject's shape.
    geometry: the mat geometry (static under jit).

  Returns:
    ``{"global_orient" (N, 3), "body_pose" (N, 69)`` (axis-angle), ``"transl" (N, 3)``,
    ``"joints" (N, 24, 3)`` (world, metres) and ``"contact" (N, 10)`` (bool, the paper's rule on
    the readings and the predicted joints, ``CONTACT_JOINTS`` order)``}``.
  """
  aa = body.matrix_to_axis_angle(rotmat)
  joints = body.joints_only(body_model, betas, rotmat, transl)
  contact = mat.contact_labels(pressure, joints[:, list(body.CONTACT_JOINTS)], geometry)
  return {
    "global_orient": aa[:, 0],
    "body_pose": aa[:, 1:].reshape(aa.shape[0], -1),
    "transl": transl,
    "joints": joints,
    "contact": contact,
  }


smpl_outputs_jit = jax.jit(smpl_outputs, static_argnames="geometry")


def as_betas(value, source="betas") -> np.ndarray:
  """``(10,)`` float32 betas from a sequence of numbers (fewer than 10 are zero-padded, a
  warning-free convenience for short shape vectors; more than 10 is an error)."""
  a = np.asarray(value, np.float64).reshape(-1)
  if a.size > 10 or a.size == 0 or not np.all(np.isfinite(a)):
    raise ValueError(f"{source}: expected 1 to 10 finite shape coefficients, got {a.size}")
  return np.pad(a, (0, 10 - a.size)).astype(np.float32)
