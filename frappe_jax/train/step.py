"""The training state and the one jitted train step: AdamW, plateau, freezing, the non-finite
guard, data parallel over a one-axis mesh.

The config's numbers (the schedule's, weight decay, clip norm, the loss weights) are inputs of the
compiled steps (``TrainState.hyper``), so changing one reuses the compiled program; what changes
the program's structure (the frozen blocks, the loss's penalties and options, the precision, the
model, the shapes) is static, and one jitted step is kept per structure (``make_train_step``).
"""

import functools
import json
from collections.abc import Mapping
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
SCHEDULES = ("constant", "cosine", "warmup_cosine")
# train.precision -> the compute dtype of the models' layers (parameters stay float32).
PRECISIONS = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# The layers whose inputs a reduced precision casts: the matrix products and convolutions.
_CAST_LAYERS = (nn.Dense, nn.DenseGeneral, nn.Conv, nn.Einsum)
# Jitted steps kept per static structure (each holds its compiled programs).
STEPS_KEPT = 16


@struct.dataclass
class TrainState:
  """Everything a step changes or reads (a pytree; orbax saves and restores it as is).

  Attributes:
    step: int32 scalar, steps taken (skipped non-finite ones included).
    params: the model's parameters.
    batch_stats: BatchNorm running statistics.
    constants: the regressor's starting point (``models.CONSTANTS``: the dataset's mean pose and
      translation), an input of the step rather than a constant compiled into it; never changed.
    hyper: the config's numbers, inputs of the step rather than constants compiled into it
      (``hyperparameters``): ``learning_rate``, ``warmup_steps``, ``total_steps``,
      ``final_lr_factor``, ``weight_decay``, ``clip_norm`` (``Optimizer.hyper``) and
      ``loss_weights`` (term -> weight, every term of ``losses.TERMS``); float32 scalars, the
      step counts int32; never changed by a step.
    opt_state: the optax state of ``update_rule``.
    plateau: ``optax.contrib`` reduce-on-plateau state (its ``scale`` multiplies the learning
      rate; fed a validation loss once per evaluation or per epoch, ``optim.plateau_every``).
    nonfinite: int32 scalar, steps whose loss or gradient was not finite (their update skipped).
  """

  step: jax.Array
  params: Any
  batch_stats: Any
  constants: Any
  hyper: Any
  opt_state: Any
  plateau: Any
  nonfinite: jax.Array


class Optimizer(NamedTuple):
  """The optimizer of a config: its structure (what the compiled step is built from) and its
  numbers (``hyper``, which reach the step as inputs through ``TrainState.hyper``).

  Attributes:
    plateau: the reduce-on-plateau rule (``plateau_update``, outside the train step).
    hyper: NumPy scalars: ``learning_rate``, ``weight_decay``, ``clip_norm`` (infinite for none),
      ``final_lr_factor`` (1 for the constant schedule) float32; ``warmup_steps``,
      ``total_steps`` int32 (``learning_rate``).
    frozen: top-level parameter blocks that are not trained.
  """

  plateau: optax.GradientTransformation
  hyper: dict
  frozen: tuple = ()


def _optimizer_numbers(optim, num_steps) -> dict:
  if optim.schedule not in SCHEDULES:
    raise ValueError(
      f"optim.schedule must be 'constant', 'cosine' or 'warmup_cosine', got {optim.schedule!r}"
    )
  return {
    "learning_rate": np.float32(optim.learning_rate),
    "warmup_steps": np.int32(optim.warmup_steps),
    "total_steps": np.int32(num_steps),
    # The constant schedule is the cosine that ends where it starts: one program for all three.
    "final_lr_factor": np.float32(1.0 if optim.schedule == "constant" else optim.final_lr_factor),
    "weight_decay": np.float32(optim.weight_decay),
    # No clipping is clipping at infinity: the same program, and for a finite gradient norm the
    # same updates (a non-finite one skips the step either way).
    "clip_norm": np.float32(np.inf if optim.clip_norm is None else optim.clip_norm),
  }


def learning_rate(hyper, count) -> jax.Array:
  """The schedule's learning rate after ``count`` applied updates (int32, a scalar or an array).

  A linear warmup from 0 over ``warmup_steps``, then a cosine from ``learning_rate`` down to
  ``final_lr_factor`` times it at ``total_steps`` (held after; the decay spans at least one
  step): optax's ``linear_schedule`` joined to its ``cosine_decay_schedule``
  (``warmup_cosine_decay_schedule``), op for op, but with ``hyper``'s numbers as arrays, so one
  program serves every value. ``final_lr_factor`` 1 is the constant schedule (after its warmup).
  """
  lr, warmup, factor = hyper["learning_rate"], hyper["warmup_steps"], hyper["final_lr_factor"]
  frac = 1 - jnp.clip(count, 0, warmup) / jnp.maximum(warmup, 1)
  warming = lr - lr * frac
  decay_steps = jnp.maximum(hyper["total_steps"], warmup + 1) - warmup
  cosine = 0.5 * (1 + jnp.cos(jnp.pi * jnp.minimum(count - warmup, decay_steps) / decay_steps))
  return jnp.where(count < warmup, warming, lr * ((1 - factor) * cosine + factor))


def update_rule(hyper, rate, frozen=()) -> optax.GradientTransformation:
  """The update at learning rate ``rate`` (a scalar, or a traced array): the global gradient norm
  clipped to ``hyper["clip_norm"]``, then AdamW with decoupled weight decay
  ``hyper["weight_decay"]``; the top-level blocks ``frozen`` get a zero update (no decay
  either). The structure of its state depends on ``frozen`` only, so the state ``create_state``
  initialises fits the rule a step builds from the state's own numbers."""
  tx = optax.chain(
    optax.clip_by_global_norm(hyper["clip_norm"]),
    optax.adamw(rate, weight_decay=hyper["weight_decay"]),
  )
  if not frozen:
    return tx

  def labels(params):
    return {k: ("frozen" if k in frozen else "train") for k in params}

  return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


def make_optimizer(optim, num_steps: int, params) -> Optimizer:
  """The optimizer of ``config.optim`` for ``params`` (whose top-level blocks ``freeze`` names).

  ``update_rule``: AdamW with decoupled weight decay, ``clip_norm`` clipping the global gradient
  norm first, at the schedule's rate (``learning_rate``; ``num_steps`` is the cosine's length);
  frozen blocks get a zero update and keep their BatchNorm statistics. The plateau rule
  multiplies the learning rate by ``plateau_factor`` after more than ``plateau_patience``
  validation losses without a relative improvement of ``plateau_rtol`` (torch's
  ``ReduceLROnPlateau`` semantics); it is fed one per evaluation, or one per epoch
  (``plateau_every``; the loop feeds it).

  Raises:
    ValueError: an unknown ``schedule`` or ``plateau_every``, or ``freeze`` naming no block.
  """
  if optim.plateau_every not in PLATEAU_EVERY:
    raise ValueError(
      f"optim.plateau_every must be one of {PLATEAU_EVERY}, got {optim.plateau_every!r}"
    )
  hyper = _optimizer_numbers(optim, num_steps)
  freeze = tuple(optim.freeze or ())
  unknown = sorted(set(freeze) - set(params))
  if unknown:
    raise ValueError(
      f"optim.freeze names {unknown}, which are no parameter blocks; the model has {sorted(params)}"
    )
  # torch's ReduceLROnPlateau (the published code) tolerates ``patience`` evaluations without
  # improvement and cuts at the next one; optax cuts at the ``patience``-th.
  plateau = optax.contrib.reduce_on_plateau(
    factor=optim.plateau_factor,
    patience=optim.plateau_patience + 1,
    rtol=optim.plateau_rtol,
  )
  return Optimizer(plateau, hyper, freeze)


def hyperparameters(optimizer: Optimizer, loss_weights=None) -> dict:
  """A state's ``hyper``: ``optimizer.hyper`` and ``loss_weights`` (term -> weight, e.g.
  ``config.loss.weights``; a missing term weighs 0, and None weighs every term 0: a state to
  restore into, which trains nothing), as NumPy scalars.

  Raises:
    ValueError: ``loss_weights`` names a term not in ``losses.TERMS``.
  """
  weights = losses.term_weights(dict(loss_weights or {}))
  return {**optimizer.hyper, "loss_weights": {t: np.float32(w) for t, w in weights.items()}}


def loss_options(loss) -> dict:
  """The options ``losses.total_loss`` takes from ``config.loss`` (a ConfigDict or a mapping):
  those of ``LOSS_OPTIONS`` it sets (an absent one keeps ``total_loss``'s default), plain;
  ``rho`` stays a string or becomes a dict term -> rho. They shape the compiled program; the
  weights are not among them (they are inputs: ``TrainState.hyper``)."""
  out = {k: loss[k] for k in LOSS_OPTIONS if k in loss}
  if not isinstance(out.get("rho", ""), str):
    out["rho"] = dict(out["rho"])
  return out


def loss_options_key(loss) -> str:
  """``loss_options(loss)`` as canonical JSON: part of the key of the steps kept per structure
  (hashable, where ``rho`` may be a dict); ``json.loads`` gives the options back."""
  return json.dumps(loss_options(loss), sort_keys=True)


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
    loss_config: ``weights`` (term -> weight: numbers, or float32 arrays as the steps pass the
      state's ``hyper["loss_weights"]``) and the options ``LOSS_OPTIONS`` (``loss_options``),
      e.g. ``config.loss``.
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
  weights = dict(loss_config["weights"])
  total, terms = losses.total_loss(pred, batch, weights, body_model, **loss_options(loss_config))
  return total, (terms, batch_stats, pred)


def data_mesh(devices=None) -> jax.sharding.Mesh:
  """A one-axis ``"data"`` mesh over ``devices`` (default: all), axis type Auto
  (docs/design.md#speed-settings)."""
  devices = jax.devices() if devices is None else list(devices)
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(AxisType.Auto,), devices=devices)


def replicated(mesh):
  return NamedSharding(mesh, PartitionSpec())


def _batch_spec(seeds: bool) -> PartitionSpec:
  """A batch's partition: along ``B``, the leading axis, or the second behind a seed axis."""
  return PartitionSpec(None, DATA_AXIS) if seeds else PartitionSpec(DATA_AXIS)


def shard_batch(batch: Mapping, mesh, keys=None, seeds: bool = False) -> dict:
  """This process's part of a global batch -> global arrays sharded along ``B`` over ``mesh``.

  Args:
    batch: NumPy arrays with leading axis ``B / process_count`` (this process's windows), or
      with ``seeds``, ``(K, B / process_count, ...)``: one batch per seed trained together.
    mesh: from ``data_mesh``; ``B`` must divide by its size.
    keys: the fields to keep, where present (default: all).
  """
  sharding = NamedSharding(mesh, _batch_spec(seeds))
  keys = list(batch) if keys is None else [k for k in keys if k in batch]
  out = {}
  for k in keys:
    x = np.asarray(batch[k])
    if (x.shape[int(seeds)] * jax.process_count()) % mesh.size:
      raise ValueError(
        f"the global batch ({x.shape[int(seeds)] * jax.process_count()} windows) must divide"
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


def make_train_step(
  model, optimizer: Optimizer, loss_config, mesh=None, precision="float32", seeds: bool = False
):
  """``train_step(state, batch, rng, body_model) -> (state, metrics)``, jitted, state donated.

  ``rng`` is the run's dropout key: each step folds in ``state.step``, so a resumed run draws
  the same dropout masks as an uninterrupted one. The learning rate, weight decay, clip norm and
  loss weights are read from ``state.hyper`` (inputs, not compiled in); the program depends
  only on the structure: the model (its starting point aside, ``state.constants``), the frozen
  blocks, the options of ``loss_config`` (``loss_options``; its weights are not read), ``mesh``
  and ``precision``. Calls with the same structure return the same jitted function, so a config
  that differs in numbers only reuses its compiled program. A non-finite loss or gradient norm,
  or an update that would make a parameter, an optimizer moment or a running statistic
  non-finite (a learning rate past float32's range, a damaged optimizer state), leaves params,
  optimizer state and batch statistics unchanged and counts in ``state.nonfinite`` (``step``
  still advances). ``metrics``: ``loss``, ``loss/<term>`` for every term of ``losses.TERMS``,
  ``grad_norm`` (before clipping, frozen blocks excluded), ``lr`` (the schedule at the updates
  applied so far times the plateau scale) and ``finite``.

  With ``mesh``, the batch is sharded along ``B`` and everything else replicated.
  ``precision`` (``train.precision``): the layers' compute dtype (``loss_fn``); parameters,
  gradients, optimizer state and the loss stay float32.

  ``seeds``: the step of several seeds trained together (``loop.train_seeds``), one program for
  all: ``state``, ``batch`` (``(K, B, ...)``), ``rng`` (``(K,)`` keys) and every metric carry a
  leading seed axis, ``body_model`` is shared; each seed's state evolves as it would alone.
  """
  compute_dtype(precision)
  options = loss_options_key(loss_config)
  return _train_step(model.at_fallback_start(), optimizer.frozen, options, mesh, precision, seeds)


@functools.lru_cache(maxsize=STEPS_KEPT)
def _train_step(model, frozen, options, mesh, precision, seeds=False):
  options = json.loads(options)

  def train_step(state, batch, rng, body_model):
    key = jax.random.fold_in(rng, state.step)
    hyper = state.hyper
    grad_fn = jax.value_and_grad(loss_fn, argnums=1, has_aux=True)
    (total, (terms, batch_stats, _)), grads = grad_fn(
      model,
      state.params,
      state.batch_stats,
      batch,
      key,
      body_model,
      constants=state.constants,
      loss_config={**options, "weights": hyper["loss_weights"]},
      precision=precision,
    )
    # Frozen blocks: a zero gradient (so XLA prunes their backward pass and a NaN there cannot
    # veto the update), and their running statistics stay as they are.
    grads = {k: jax.tree.map(jnp.zeros_like, g) if k in frozen else g for k, g in grads.items()}
    batch_stats = {k: state.batch_stats[k] if k in frozen else v for k, v in batch_stats.items()}
    grad_norm = optax.tree.norm(grads)
    # The schedule counts the updates applied (skipped non-finite steps hold its count back).
    rate = learning_rate(hyper, state.step - state.nonfinite)
    scale = state.plateau.scale
    tx = update_rule(hyper, rate, frozen)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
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
      "lr": rate * scale,
      "finite": finite,
    }
    return state, out

  if seeds:
    train_step = jax.vmap(train_step, in_axes=(0, 0, 0, None))
  if mesh is None:
    return jax.jit(train_step, donate_argnums=(0,))
  repl, data = replicated(mesh), NamedSharding(mesh, _batch_spec(seeds))
  return jax.jit(
    train_step,
    donate_argnums=(0,),
    in_shardings=(repl, data, repl, repl),
    out_shardings=(repl, repl),
  )


@functools.partial(jax.jit, static_argnums=1)
def unstack_seeds(tree, count: int) -> list:
  """The ``count`` states (any pytree) stacked along a leading seed axis, apart; one program."""
  return [jax.tree.map(lambda x, k=k: x[k], tree) for k in range(count)]


@jax.jit
def stack_seeds(trees: list):
  """Pytrees of one structure stacked along a new leading seed axis (``make_train_step``'s
  ``seeds``); one program."""
  return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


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
  init = _jitted_init(model.at_fallback_start())
  variables = model_variables(init({"params": params_key, "dropout": dropout_key}, **one))
  return {**variables, CONSTANTS: jax.tree.map(jnp.asarray, model.constants())}


@functools.lru_cache(maxsize=STEPS_KEPT)
def _jitted_init(model):
  # One jitted init per model: a new jit wrapper per call would trace and compile it again.
  return jax.jit(model.init)


def create_state(variables, optimizer: Optimizer, mesh=None, loss_weights=None) -> TrainState:
  """A step-0 ``TrainState`` from ``init_variables``' output (replicated over ``mesh``), its
  ``hyper`` from ``hyperparameters(optimizer, loss_weights)`` (``loss_weights`` None: all 0, a
  state to restore into).

  The state holds copies of ``variables``, so a step that donates it leaves them intact. It is
  built by one jitted program: eagerly, every leaf's zeros and copy was a compile of its own.
  """

  hyper = hyperparameters(optimizer, loss_weights)
  # The plateau rule's state holds no parameter-shaped leaf (its scale, best value, counts), so
  # it is built outside: the builder stays one program per structure, whatever its numbers.
  plateau = jax.device_get(optimizer.plateau.init(variables["params"]))
  return _state_builder(optimizer.frozen, mesh)(variables, hyper, plateau)


@functools.lru_cache(maxsize=STEPS_KEPT)
def _state_builder(frozen, mesh):
  # One jitted builder per structure: a new jit wrapper per call would trace and compile again.
  def build(variables, hyper, plateau):
    variables, plateau = jax.tree.map(jnp.copy, (variables, plateau))
    params = variables["params"]
    return TrainState(
      step=jnp.zeros((), jnp.int32),
      params=params,
      batch_stats=variables["batch_stats"],
      constants=variables[CONSTANTS],
      hyper=hyper,
      opt_state=update_rule(hyper, hyper["learning_rate"], frozen).init(params),
      plateau=plateau,
      nonfinite=jnp.zeros((), jnp.int32),
    )

  if mesh is None:
    return jax.jit(build)
  return jax.jit(build, out_shardings=replicated(mesh))


def plateau_update(state: TrainState, optimizer: Optimizer, value) -> TrainState:
  """Feed one validation loss to the reduce-on-plateau rule (patience counts these calls)."""
  _, plateau = optimizer.plateau.update(
    updates=state.params, state=state.plateau, value=jnp.asarray(value, jnp.float32)
  )
  return state.replace(plateau=plateau)
