"""Experiment configs: ``frappe_jax.configs`` by name or ``.py`` files, overrides, a run's
``config.json``."""

import ast
import copy
import difflib
import importlib
import importlib.util
import math
import numbers
import os

import jax
import ml_collections

from frappe_jax import _checks, _files
from frappe_jax._pickle import read_json

from .step import compute_dtype

CONFIG = "config.json"  # a work directory's resolved config


def load_config(name_or_path: str) -> ml_collections.ConfigDict:
  """A config from ``frappe_jax.configs`` by name, or from a ``.py`` file with ``get_config()``.

  ``NAME:ARG`` passes ``ARG`` (a string) to ``get_config`` (ml_collections' convention), e.g.
  ``quickstart:frappe,notebook``.
  """
  name, _, arg = str(name_or_path).partition(":")
  if name.endswith(".py"):
    if not os.path.isfile(name):
      raise FileNotFoundError(f"config file {name!r} does not exist")
    spec = importlib.util.spec_from_file_location(f"_frappe_config_{abs(hash(name))}", name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
  else:
    if name.startswith("_") or not name.isidentifier():
      raise ValueError(_unknown_config(name, name_or_path))
    try:
      module = importlib.import_module(f"frappe_jax.configs.{name}")
    except ModuleNotFoundError as e:
      if e.name != f"frappe_jax.configs.{name}":
        raise  # the config exists but imports something missing
      raise ValueError(_unknown_config(name, name_or_path)) from None
  if not callable(getattr(module, "get_config", None)):
    raise ValueError(f"config {name_or_path!r} defines no get_config()")
  config = module.get_config(arg) if arg else module.get_config()
  if not isinstance(config, ml_collections.ConfigDict):
    raise TypeError(f"get_config() of {name_or_path!r} must return a ConfigDict")
  return config


def _unknown_config(name, given) -> str:
  """The error for a config name that is not shipped: the closest names first."""
  known = config_names()
  close = difflib.get_close_matches(name.replace("-", "_").lower(), known, n=3, cutoff=0.5)
  hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
  return f"unknown config {given!r}; {hint}known: {', '.join(known)} (or a path to a .py file)"


def config_names() -> list[str]:
  """The configs shipped in ``frappe_jax.configs``."""
  from frappe_jax import configs

  folder = os.path.dirname(configs.__file__)
  return sorted(f[:-3] for f in os.listdir(folder) if f.endswith(".py") and f[0] != "_")


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
  """``["train.num_steps=10", "optim.learning_rate=1e-3", ...]`` applied to a copy of config.

  Values are Python literals (``10``, ``1e-3``, ``"fcam"``, ``(1, 2)``, ``None``); anything else is
  taken as a string. The field must exist and the value must fit its type (``set_field``), so
  downstream code reads typed values.
  """
  config = copy.deepcopy(config)
  for item in overrides or ():
    key, sep, text = item.partition("=")
    if not sep:
      raise ValueError(f"override {item!r} must look like KEY=VALUE, e.g. train.num_steps=10")
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = text
    set_field(config, key, value, where=f"override {item!r}")
  return config


def set_field(config: ml_collections.ConfigDict, key: str, value, *, where: str) -> None:
  """Assign ``config.<key> = value`` keeping the field's type.

  An int is accepted for a float field, a list for a tuple field (nested lists become nested
  tuples) and ``"nan"`` / ``"inf"`` for a float field; None only where the field may be None (a
  placeholder, or a field that holds None). A bool is never taken for a number.

  Raises:
    ValueError: naming ``where`` and the field when it does not exist, is a section, or the value
      does not fit its type.
  """
  *path, leaf = key.split(".")
  parent = config
  for i, part in enumerate(path):
    if not isinstance(parent, ml_collections.ConfigDict) or part not in parent:
      raise ValueError(f"{where}: no config field {'.'.join(path[: i + 1])!r} (in {key!r})")
    parent = parent[part]
  if not isinstance(parent, ml_collections.ConfigDict) or leaf not in parent:
    raise ValueError(f"{where}: no config field {key!r}")
  current, kind = parent[leaf], parent.get_type(leaf)
  if isinstance(current, ml_collections.ConfigDict):
    raise ValueError(
      f"{where}: {key!r} is a section; set one of its fields ({', '.join(sorted(current))}), "
      f"e.g. {key}.{sorted(current)[0]}=..."
    )
  if value is None:
    nullable = current is None or isinstance(
      parent._fields.get(leaf), ml_collections.FieldReference
    )
    if not nullable:
      raise ValueError(f"{where}: {key} cannot be None (it is a {kind.__name__})")
  elif kind is float and isinstance(value, str):
    try:
      value = float(value)
    except ValueError:
      raise ValueError(f"{where}: {key} must be a number, got {value!r}") from None
  elif kind in (int, float) and isinstance(value, bool):
    raise ValueError(f"{where}: {key} must be a {kind.__name__}, got the bool {value}")
  elif kind is tuple and isinstance(value, (list, tuple)):
    value = _as_tuples(value)
  try:
    parent[leaf] = value
  except TypeError:
    raise ValueError(
      f"{where}: {key} must be a {kind.__name__}, got {type(value).__name__} {value!r}"
    ) from None


# Fields that count something: (key, smallest value).
_COUNTS = (
  ("train.num_steps", 1),
  ("train.eval_every", 1),
  ("train.log_every", 1),
  ("train.checkpoint_every", 1),
  ("train.keep_best", 1),
  ("data.window", 1),
  ("data.stride", 1),
  ("data.batch_size", 1),
  ("data.eval_stride", 1),
  ("data.eval_batch_size", 1),
  ("data.read_threads", 1),
  ("data.worker_count", 0),
  ("optim.warmup_steps", 0),
  ("optim.plateau_patience", 0),
)
# Real-valued fields: (key, low, high, whether low itself is allowed, whether None is allowed).
_REALS = (
  ("optim.learning_rate", 0.0, math.inf, False, False),
  ("optim.weight_decay", 0.0, math.inf, True, False),
  ("optim.clip_norm", 0.0, math.inf, False, True),
  ("optim.final_lr_factor", 0.0, math.inf, True, False),
  ("optim.plateau_factor", 0.0, 1.0, False, False),
  ("optim.plateau_rtol", 0.0, math.inf, True, False),
  ("train.max_skipped_fraction", 0.0, 1.0, True, False),
)


def validate_config(config: ml_collections.ConfigDict) -> None:
  """Refuse values no run can train with, before anything expensive starts.

  Counts (steps, intervals, batch and window sizes) must be ints of at least 1 (0 where zero
  means none: ``worker_count``, ``warmup_steps``, ``plateau_patience``); the learning rate a
  finite float > 0; weight decay, ``final_lr_factor``, ``plateau_rtol`` and every loss weight
  finite and >= 0; ``clip_norm`` None or finite > 0; ``plateau_factor`` in (0, 1];
  ``max_skipped_fraction`` in [0, 1]; ``train.precision`` one of ``step.PRECISIONS``. (Names and types are ``set_field``'s job; which strings a
  field takes, the code that reads it.)

  Raises:
    ValueError: naming the first bad field, what it must be and what it holds.
  """
  compute_dtype(_get(config, "train.precision"))
  for key, low in _COUNTS:
    _checks.integer(_get(config, key), f"config: {key}", minimum=low)
  reals = [
    *_REALS,
    *((f"loss.weights.{t}", 0.0, math.inf, True, False) for t in config.loss.weights),
  ]
  for key, low, high, closed, nullable in reals:
    value = _get(config, key)
    if value is None and nullable:
      continue
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (low <= value <= high) or (value == low and not closed):
      bound = f"{'>=' if closed else '>'} {low:g}" + (
        f" and <= {high:g}" if high < math.inf else ""
      )
      none = " (or None)" if nullable else ""
      raise ValueError(f"config: {key} must be a finite number {bound}{none}, got {value!r}")


def _get(config, key):
  node = config
  for part in key.split("."):
    node = node.get(part) if isinstance(node, ml_collections.ConfigDict) else None
  return node


def _as_tuples(x):
  return tuple(_as_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def resolve_config(config, data_path=None) -> ml_collections.ConfigDict:
  """A copy of ``config`` with ``data.path`` replaced by ``data_path`` (when given), absolute."""
  resolved = copy.deepcopy(config)
  path = data_path or resolved.data.path
  resolved.data.path = os.path.abspath(path) if path else path
  return resolved


def save_config(config, workdir) -> None:
  """Write ``config`` to ``<workdir>/config.json`` (atomically; process 0 of a multi-host run)."""
  if jax.process_index() == 0:
    _files.atomic_write_bytes(os.path.join(workdir, CONFIG), config.to_json(indent=2).encode())


def stored_config(workdir) -> ml_collections.ConfigDict:
  """The ``config.json`` a run wrote into ``workdir``, with the types of the full config.

  JSON keeps no tuples and no field types, so the values are set into ``base_config`` of the
  stored model kind and size (fields it does not know are kept as read).
  """
  from frappe_jax.configs._base import base_config

  path = os.path.join(workdir, CONFIG)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{workdir!r} holds no config.json: not a frappe-jax work directory")
  raw = read_json(path)
  if not isinstance(raw, dict) or not isinstance(raw.get("model"), dict):
    raise ValueError(f"{path}: not a frappe-jax config (no 'model' section)")
  model = raw["model"]
  kind, size = model.get("kind", "frappe"), model.get("size", "published")
  for field, value in (("kind", kind), ("size", size)):
    if not isinstance(value, str):
      raise ValueError(f"{path}: field model.{field} must be a string, got {type(value).__name__}")
  try:
    config = base_config(kind, size)
    loss = raw.get("loss")
    if isinstance(loss, dict) and isinstance(loss.get("rho"), str):
      # Runs written before loss.rho became a per-term section held one penalty for every term.
      loss["rho"] = dict.fromkeys(config.loss.rho, loss["rho"])
    _merge(config, raw, "", path)
  except (TypeError, ValueError) as e:  # ml_collections' and the model config's own words
    raise ValueError(str(e) if str(e).startswith(path) else f"{path}: {e}") from None
  return config


def _merge(config, raw: dict, prefix: str, path: str) -> None:
  for key, value in raw.items():
    if key not in config:
      with config.unlocked():
        config[key] = value
    elif isinstance(config[key], ml_collections.ConfigDict) and isinstance(value, dict):
      _merge(config[key], value, f"{prefix}{key}.", path)
    else:
      set_field(config, key, value, where=f"{path}: field {prefix}{key}")
