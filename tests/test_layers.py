"""The import graph follows the layers: leaves, then middle modules, then train, then the apps and
the CLI."""

import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "frappe_jax"
# configs/ sits at the repository root and installs as frappe_jax.configs.
CONFIGS = PKG.parent / "configs"

# Each top-level unit of the package and the units it may import (besides itself).
LEAVES = {"body", "mat", "render", "vision"}
MIDDLE = {"data", "models", "losses", "metrics", "viz"}
ALLOWED = {
  **{leaf: set() for leaf in LEAVES},
  **{mid: set(LEAVES) for mid in MIDDLE},
  "train": LEAVES | MIDDLE | {"configs"},
  # The simulated humanoid sits beside train; its workdir command reads trained runs through it.
  "humanoid": LEAVES | MIDDLE | {"train"},
  # Applications on top of training (the quickstart, reports), beside the CLI.
  "apps": LEAVES | MIDDLE | {"train", "configs"},
  # Prediction with trained runs (files, live), beside the apps.
  "predict": LEAVES | MIDDLE | {"train"},
  "cli": LEAVES | MIDDLE | {"train", "apps", "humanoid", "predict", "configs"},
  # Configs name the models' and losses' defaults; they never reach data, metrics or training.
  "configs": LEAVES | {"models", "losses"},
}


def _parts(path: pathlib.Path) -> list[str]:
  """The module path below frappe_jax: ``configs/x.py`` -> ``["configs", "x"]``."""
  if path.is_relative_to(CONFIGS):
    return ["configs", *path.relative_to(CONFIGS).with_suffix("").parts]
  return list(path.relative_to(PKG).with_suffix("").parts)


def _unit(path: pathlib.Path) -> str:
  return _parts(path)[0]


def _imported_units(path: pathlib.Path) -> set[str]:
  """Top-level frappe_jax units imported by a module, relative imports resolved."""
  tree = ast.parse(path.read_text(), filename=str(path))
  module_parts = ["frappe_jax", *_parts(path)]
  if module_parts[-1] == "__init__":
    module_parts = module_parts[:-1]
  package = module_parts if path.name == "__init__.py" else module_parts[:-1]
  found = set()
  for node in ast.walk(tree):
    names = []
    if isinstance(node, ast.Import):
      names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
      if node.level:
        base = package[: len(package) - node.level + 1]
        mod = ".".join(base + ([node.module] if node.module else []))
        names = [mod] if node.module else [f"{mod}.{a.name}" for a in node.names]
      elif node.module:
        names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    for name in names:
      parts = name.split(".")
      if parts[0] == "frappe_jax" and len(parts) > 1:
        found.add(parts[1])
  return found


def _modules():
  return sorted(PKG.rglob("*.py")) + sorted(CONFIGS.rglob("*.py"))


def _check(path):
  unit = _unit(path)
  if unit.startswith("_") or unit == "__init__":
    # Private helpers (frappe_jax._env) and the package root are importable by every layer and
    # may themselves import no other unit.
    allowed = set()
  else:
    assert unit in ALLOWED, f"{path}: unit {unit!r} has no layer in docs/design.md#layers"
    allowed = ALLOWED[unit]
  bad = {u for u in _imported_units(path) if u != unit and not u.startswith("_")} - allowed
  return bad


@pytest.mark.parametrize("path", _modules(), ids=lambda p: "/".join(_parts(p)))
def test_module_imports_only_lower_layers(path):
  bad = _check(path)
  assert not bad, f"{'/'.join(_parts(path))} imports {sorted(bad)} (upward, docs/design.md#layers)"


def test_checker_catches_a_violation(tmp_path, monkeypatch):
  """The checker itself: a leaf importing a middle module is reported."""
  fake = tmp_path / "frappe_jax"
  (fake / "body").mkdir(parents=True)
  bad_mod = fake / "body" / "bad.py"
  bad_mod.write_text("from frappe_jax.metrics import mpjpe\nfrom ..losses import x\n")
  monkeypatch.setattr(__import__(__name__), "PKG", fake)
  assert _check(bad_mod) == {"metrics", "losses"}
