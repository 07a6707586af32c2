"""The training state and the one jitted train step: AdamW, plateau, freezing, the non-finite
guard, data parallel over a one-axis mesh."""

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import AxisType, NamedSharding, PartitionSpec

from frappe_jax import losses
from frappe_jax.models import CONSTANTS, batch_inputs, model_variables

LOSS_FIELDS = ("theta", "transl", "contact", "betas", "cam_R", "mask")
LOSS_OPTIONS = ("rho", "pose_representation", "betas")  # config.loss fields total_loss takes
DATA_AXIS = "data"
PLATEAU_EVERY = ("eval", "epoch")
# train.precision -> the compute dtype of the models' layers (parameters stay float32).
PRECISIONS = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# The layers whose inputs a reduced precision casts: the matrix products and convolutions.
_CAST_LAYERS = (nn.Dense, nn.DenseGeneral, nn.Conv, nn.Einsum)


@struct.dataclass
class TrainState:
  """Everything a step changes (a pytree; orbax saves and restores it as is).

  Attributes:
    step: int32 scalar, steps taken (skipped non-finite ones included).
    params: the model's parameters.
    batch_stats: BatchNorm running statistics.
    constants: the regressor's starting point (``models.CONSTANTS``: the dataset's mean pose and
      translation), an input of the step rather than a constant compiled into it; never changed.
    opt_state: the optax state of ``Optimizer.tx``.
    plateau: ``optax.contrib`` reduce-on-plateau state (its ``scale`` multiplies the learning
      rate; fed a validation loss once per evaluation or per epoch, ``optim.plateau_every``).
    nonfinite: int32 scalar, steps whose loss or gradient was not finite (their update skipped).
  """

  step: jax.Array
  params: Any
  batch_stats: Any
  constants: Any
  opt_state: Any
  plateau: Any
  nonfinite: jax.Array


class Optimizer(NamedTuple):
  """AdamW (+ clipping, freezing), the plateau rule and the learning-rate schedule of a config."""

  tx: optax.GradientTransformation
  plateau: optax.GradientTransformation
  schedule: Callable
  frozen: tuple = ()  # top-level parameter blocks that are not trained


def _schedule(optim, num_steps):
  lr, kind = optim.learning_rate, optim.schedule
  warmup = optim.warmup_steps
  if kind == "constant":
    if warmup:
      return optax.linear_schedule(0.0, lr, warmup)  # holds lr after the warmup
    return optax.constant_schedule(lr)
  if kind in ("cosine", "warmup_cosine"):
    end = lr * optim.final_lr_factor
    return optax.warmup_cosine_decay_schedule(
      0.0 if warmup else lr, lr, max(warmup, 0), max(num_steps, warmup + 1), end
    )
  raise ValueError(f"optim.schedule must be 'constant', 'cosine' or 'warmup_cosine', got {kind!r}")


def make_optimizer(optim, num_steps: int, params) -> Optimizer:
  """The optimizer of ``config.optim`` for ``params`` (whose top-level blocks ``freeze`` names).

  AdamW with decoupled weight decay; ``clip_norm`` clips the global gradient norm first; frozen
  blocks get a zero update (no decay either) and keep their BatchNorm statistics. The plateau
  rule multiplies the learning rate by ``plateau_factor`` after more than ``plateau_patience``
  validation losses without a relative improvement of ``plateau_rtol`` (torch's
  ``ReduceLROnPlateau`` semantics); it is fed one per evaluation, or one per epoch
  (``plateau_every``; the loop feeds it).
  """
  if optim.plateau_every not in PLATEAU_EVERY:
    raise ValueError(
      f"optim.plateau_every must be one of {PLATEAU_EVERY}, got {optim.plateau_every!r}"
    )
  schedule = _schedule(optim, num_steps)
  tx = optax.adamw(schedule, weight_decay=optim.weight_decay)
  if optim.clip_norm is not None:
    tx = optax.chain(optax.clip_by_global_norm(optim.clip_norm), tx)
  freeze = tuple(optim.freeze or ())
  if freeze:
    unknown = sorted(set(freeze) - set(params))
    if unknown:
      raise ValueError(
        f"optim.freeze names {unknown}, which are no parameter blocks; the "
        f"model has {sorted(params)}"
      )
    labels = {k: ("frozen" if k in freeze else "train") for k in params}
    tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
  # torch's ReduceLROnPlateau (the published code) tolerates ``patience`` evaluations without
  # improvement and cuts at the next one; optax cuts at the ``patience``-th.
  plateau = optax.contrib.reduce_on_plateau(
    factor=optim.plateau_factor,
    patience=optim.plateau_patience + 1,
    rtol=optim.plateau_rtol,
  )
  return Optimizer(tx, plateau, schedule, freeze)


def loss_config_of(loss) -> dict:
  """``config.loss`` (a ConfigDict or a mapping) as the plain dict the steps close over:
  ``weights`` and the ``total_loss`` options it sets (``LOSS_OPTIONS``; an absent one keeps
  ``total_loss``'s default); ``rho`` stays a string or becomes a dict term -> rho."""
  out = {"weights": dict(loss["weights"])}
  out.update({k: loss[k] for k in LOSS_OPTIONS if k in loss})
  if not isinstance(out.get("rho", ""), str):
    out["rho"] = dict(out["rho"])
  return out


def compute_dtype(precision):
  """The compute dtype of ``train.precision`` (``"float32"`` or ``"bfloat16"``)."""
  if precision not in PRECISIONS:
    raise ValueError(f"train.precision must be one of {tuple(PRECISIONS)}, got {precision!r}")
  return PRECISIONS[precision]


def _cast_floats(tree, dtype):
  return jax.tree.map(
    lambda x: x.astype(dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree
  )


def _apply(model, variables, dtype, *args, **kwargs):
  """``model.apply`` with the layers computing in ``dtype`` (the flax ``dtype`` / ``param_dtype``
  convention, without a dtype attribute on every module): float32 parameters are cast to
  ``dtype`` on the way in (their gradient comes back float32), the inputs of every matrix
  product and convolution too; norms reduce in float32 (flax's own rule), the running
  statistics and the outputs come back float32, so the body model and the losses are float32."""
  if dtype == jnp.float32:
    return model.apply(variables, *args, **kwargs)

  def cast_inputs(next_fun, args, kwargs, context):
    if isinstance(context.module, _CAST_LAYERS) and context.method_name == "__call__":
      args, kwargs = _cast_floats((args, kwargs), dtype)
    return next_fun(*args, **kwargs)

  low = {**variables, "params": _cast_floats(variables["params"], dtype)}
  with nn.intercept_methods(cast_inputs):
    out = model.apply(low, *args, **kwargs)
  return _cast_floats(out, jnp.float32)


def loss_fn(
  model: nn.Module,
  params,
  batch_stats,
  batch,
  rng,
  body_model,
  *,
  constants,
  loss_config,
  train: bool = True,
  precision: str = "float32",
):
  """The training objective of one batch.

  Args:
    model: ``PressureNet``, ``ImageNet`` or ``FRAPPE``.
    params, batch_stats: the model's variables.
    constants: its ``models.CONSTANTS`` collection (not differentiated).
    batch: a docs/data.md#the-batch batch (pressure stays uint8: the model scales it).
    rng: the dropout key (unused when ``train`` is False).
    body_model: the ``BodyModel`` of the loss's joints (an argument, not a baked-in constant).
    loss_config: ``weights`` and the options ``LOSS_OPTIONS`` (``loss_config_of(config.loss)``).
    train: train mode (dropout, BatchNorm batch statistics over the valid frames).
    precision: the layers' compute dtype, ``PRECISIONS`` (``_apply``).

  Returns:
    ``(total, (terms, new_batch_stats, pred))``.
  """
  variables = {"params": params, "batch_stats": batch_stats, CONSTANTS: constants}
  inputs = batch_inputs(model, batch)
  dtype = compute_dtype(precision)
  if train:
    pred, updates = _apply(
      model, variables, dtype, **inputs, train=True, rngs={"dropout": rng}, mutable=["batch_stats"]
    )
    batch_stats = updates["batch_stats"]
  else:
    pred = _apply(model, variables, dtype, **inputs)
  options = loss_config_of(loss_config)
  weights = options.pop("weights")
  total, terms = losses.total_loss(pred, batch, weights, body_model, **options)
  return total, (terms, batch_stats, pred)


def data_mesh(devices=None) -> jax.sharding.Mesh:
  """A one-axis ``"data"`` mesh over ``devices`` (default: all), axis type Auto
  (docs/design.md#speed-settings)."""
  devices = jax.devices() if devices is None else list(devices)
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(AxisType.Auto,), devices=devices)


def replicated(mesh):
  return NamedSharding(mesh, PartitionSpec())


def shard_batch(batch: Mapping, mesh, keys=None) -> dict:
  """This process's part of a global batch -> global arrays sharded along ``B`` over ``mesh``.

  Args:
    batch: NumPy arrays with leading axis ``B / process_count`` (this process's windows).
    mesh: from ``data_mesh``; ``B`` must divide by its size.
    keys: the fields to keep, where present (default: all).
  """
  sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  keys = list(batch) if keys is None else [k for k in keys if k in batch]
  out = {}
  for k in keys:
    x = np.asarray(batch[k])
    if (x.shape[0] * jax.process_count()) % mesh.size:
      raise ValueError(
        f"the global batch ({x.shape[0] * jax.process_count()} windows) must divide"
        f" by the number of devices ({mesh.size})"
      )
    out[k] = jax.make_array_from_process_local_data(sharding, x)
  return out


def shard_global_batch(batch: Mapping, mesh, keys=None) -> dict:
  """A global batch that every process holds whole -> arrays sharded along ``B`` over ``mesh``.

  Each device takes its own rows, wherever the mesh puts it (evaluation: every process reads
  the same windows).
  """
  sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  keys = list(batch) if keys is None else [k for k in keys if k in batch]
  out = {}
  for k in keys:
    x = np.asarray(batch[k])
    if x.shape[0] % mesh.size:
      raise ValueError(
        f"the batch ({x.shape[0]} windows) must divide by the number of devices ({mesh.size})"
      )
    out[k] = jax.make_array_from_callback(x.shape, sharding, lambda index, x=x: x[index])
  return out


def step_keys(model) -> tuple[str, ...]:
  """The batch fields ``train_step`` reads for ``model`` (the rest stay on the host)."""
  image = ("image_features", "frames") if type(model).__name__ in ("FRAPPE", "ImageNet") else ()
  return ("pressure",) + image + LOSS_FIELDS


def make_train_step(model, optimizer: Optimizer, loss_config, mesh=None, precision="float32"):
  """``train_step(state, batch, rng, body_model) -> (state, metrics)``, jitted, state donated.

  ``rng`` is the run's dropout key: each step folds in ``state.step``, so a resumed run draws
  the same dropout masks as an uninterrupted one. A non-finite loss or gradient norm, or an
  update that would make a parameter, an optimizer moment or a running statistic non-finite
  (a learning rate past float32's range, a damaged optimizer state), leaves params, optimizer
  state and batch statistics unchanged and counts in ``state.nonfinite`` (``step`` still
  advances). ``metrics``: ``loss``,
  ``loss/<term>`` for every term of ``losses.TERMS``, ``grad_norm`` (before clipping, frozen
  blocks excluded), ``lr`` (the schedule at the updates applied so far times the plateau scale)
  and ``finite``.

  With ``mesh``, the batch is sharded along ``B`` and everything else replicated.
  ``precision`` (``train.precision``): the layers' compute dtype (``loss_fn``); parameters,
  gradients, optimizer state and the loss stay float32.
  """
  loss_config = loss_config_of(loss_config)
  compute_dtype(precision)

  def train_step(state, batch, rng, body_model):
    key = jax.random.fold_in(rng, state.step)
    grad_fn = jax.value_and_grad(loss_fn, argnums=1, has_aux=True)
    (total, (terms, batch_stats, _)), grads = grad_fn(
      model,
      state.params,
      state.batch_stats,
      batch,
      key,
      body_model,
      constants=state.constants,
      loss_config=loss_config,
      precision=precision,
    )
    # Frozen blocks: a zero gradient (so XLA prunes their backward pass and a NaN there cannot
    # veto the update), and their running statistics stay as they are.
    grads = {
      k: jax.tree.map(jnp.zeros_like, g) if k in optimizer.frozen else g for k, g in grads.items()
    }
    batch_stats = {
      k: state.batch_stats[k] if k in optimizer.frozen else v for k, v in batch_stats.items()
    }
    grad_norm = optax.tree.norm(grads)
    # The schedule counts the updates applied (skipped non-finite steps hold its count back).
    scale = state.plateau.scale
    lr = optimizer.schedule(state.step - state.nonfinite) * scale
    updates, opt_state = optimizer.tx.update(grads, state.opt_state, state.params)
    updates = jax.tree.map(lambda u: (u * scale).astype(u.dtype), updates)
    params = optax.apply_updates(state.params, updates)
    finite = (
      jnp.isfinite(total)
      & jnp.isfinite(grad_norm)
      & tree_finite(params)
      & tree_finite(opt_state)
      & tree_finite(batch_stats)
    )

    def keep(new, old):
      return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)

    state = state.replace(
      step=state.step + 1,
      params=keep(params, state.params),
      opt_state=keep(opt_state, state.opt_state),
      batch_stats=keep(batch_stats, state.batch_stats),
      nonfinite=state.nonfinite + (~finite).astype(jnp.int32),
    )
    out = {
      "loss": total,
      **{f"loss/{k}": v for k, v in terms.items()},
      "grad_norm": grad_norm,
      "lr": lr,
      "finite": finite,
    }
    return state, out

  if mesh is None:
    return jax.jit(train_step, donate_argnums=(0,))
  repl, data = replicated(mesh), NamedSharding(mesh, PartitionSpec(DATA_AXIS))
  return jax.jit(
    train_step,
    donate_argnums=(0,),
    in_shardings=(repl, data, repl, repl),
    out_shardings=(repl, repl),
  )


@jax.jit
def tree_finite(tree) -> jax.Array:
  """Whether every float leaf of ``tree`` is finite everywhere (a bool scalar)."""
  leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
  return (
    jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(True)
  )


def init_variables(model, example_batch, seed: int) -> dict:
  """``model.init`` (jitted) on one window of ``example_batch`` with ``jax.random.key(seed)``:
  ``{"params", "batch_stats", "constants"}`` (``batch_stats`` empty without BatchNorm).

  No parameter depends on the regressor's starting point, so the program initialises the model
  at the fallback one and the model's own (``model.constants()``) is put in afterwards: one
  compiled ``init`` serves every dataset's mean pose, as one train step does.
  """
  one = {k: np.asarray(v)[:1] for k, v in batch_inputs(model, example_batch).items()}
  params_key, dropout_key = jax.random.split(jax.random.key(seed))
  init = jax.jit(model.at_fallback_start().init)
  variables = model_variables(init({"params": params_key, "dropout": dropout_key}, **one))
  return {**variables, CONSTANTS: jax.tree.map(jnp.asarray, model.constants())}


def create_state(variables, optimizer: Optimizer, mesh=None) -> TrainState:
  """A step-0 ``TrainState`` from ``init_variables``' output (replicated over ``mesh``).

  The state holds copies of ``variables``, so a step that donates it leaves them intact. It is
  built by one jitted program: eagerly, every leaf's zeros and copy was a compile of its own.
  """

  def build(variables):
    variables = jax.tree.map(jnp.copy, variables)
    params = variables["params"]
    return TrainState(
      step=jnp.zeros((), jnp.int32),
      params=params,
      batch_stats=variables["batch_stats"],
      constants=variables[CONSTANTS],
      opt_state=optimizer.tx.init(params),
      plateau=optimizer.plateau.init(params),
      nonfinite=jnp.zeros((), jnp.int32),
    )

  if mesh is None:
    return jax.jit(build)(variables)
  return jax.jit(build, out_shardings=replicated(mesh))(variables)


def plateau_update(state: TrainState, optimizer: Optimizer, value) -> TrainState:
  """Feed one validation loss to the reduce-on-plateau rule (patience counts these calls)."""
  _, plateau = optimizer.plateau.update(
    updates=state.params, state=state.plateau, value=jnp.asarray(value, jnp.float32)
  )
  return state.replace(plateau=plateau)
