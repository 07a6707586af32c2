"""Experiment configs: ``frappe_jax.configs`` by name or ``.py`` files, overrides, a run's
``config.json``."""

import ast
import importlib
import importlib.util
import json
import os

import jax
import ml_collections

from frappe_jax import _files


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
      raise ValueError(
        f"--config must be a config name ({', '.join(config_names())}) or a "
        f".py file, got {name_or_path!r}"
      )
    try:
      module = importlib.import_module(f"frappe_jax.configs.{name}")
    except ModuleNotFoundError:
      raise ValueError(
        f"unknown config {name!r}; known: {', '.join(config_names())} (or a .py path)"
      ) from None
  if not callable(getattr(module, "get_config", None)):
    raise ValueError(f"config {name_or_path!r} defines no get_config()")
  config = module.get_config(arg) if arg else module.get_config()
  if not isinstance(config, ml_collections.ConfigDict):
    raise TypeError(f"get_config() of {name_or_path!r} must return a ConfigDict")
  return config


def config_names() -> list[str]:
  """The configs shipped in ``frappe_jax.configs``."""
  from frappe_jax import configs

  folder = os.path.dirname(configs.__file__)
  return sorted(f[:-3] for f in os.listdir(folder) if f.endswith(".py") and f[0] != "_")


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
  """``["train.num_steps=10", "optim.learning_rate=1e-3", ...]`` applied to a copy of config.

  Values are Python literals (``10``, ``1e-3``, ``"fcam"``, ``(1, 2)``, ``None``); anything else is
  taken as a string. The field must exist.
  """
  config = ml_collections.ConfigDict(config.to_dict())
  for item in overrides or ():
    key, sep, text = item.partition("=")
    if not sep:
      raise ValueError(f"override {item!r} must look like KEY=VALUE, e.g. train.num_steps=10")
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = text
    *path, leaf = key.split(".")
    parent = config
    for part in path:
      if not isinstance(parent, ml_collections.ConfigDict) or part not in parent:
        raise ValueError(f"override {item!r}: no config field {part!r} (in {key!r})")
      parent = parent[part]
    if leaf not in parent:
      raise ValueError(f"override {item!r}: no config field {key!r}")
    with parent.ignore_type():
      parent[leaf] = value
  return config


def resolve_config(config, data_path=None) -> ml_collections.ConfigDict:
  """A copy of ``config`` with ``data.path`` replaced by ``data_path`` (when given), absolute."""
  resolved = ml_collections.ConfigDict(config.to_dict())
  path = data_path or resolved.data.path
  resolved.data.path = os.path.abspath(path) if path else path
  return resolved


def save_config(config, workdir) -> None:
  """Write ``config`` to ``<workdir>/config.json`` (atomically; process 0 of a multi-host run)."""
  if jax.process_index() == 0:
    _files.atomic_write_bytes(
      os.path.join(workdir, "config.json"), config.to_json(indent=2).encode()
    )


def stored_config(workdir) -> ml_collections.ConfigDict:
  """The ``config.json`` a run wrote into ``workdir``."""
  path = os.path.join(workdir, "config.json")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{workdir!r} holds no config.json: not a frappe-jax work directory")
  with open(path, encoding="utf-8") as f:
    try:
      return ml_collections.ConfigDict(json.load(f))
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not valid JSON ({e})") from None
