"""The wheel ships every package: pyproject's explicit list matches the source tree."""

import pathlib
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
  config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
  listed = set(config["packages"])
  found = {
    ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "frappe_jax").rglob("__init__.py")
  }
  found.add("frappe_jax.configs")
  assert found <= listed, f"packages missing from pyproject.toml: {sorted(found - listed)}"
  assert listed <= found, (
    f"pyproject.toml lists packages that do not exist: {sorted(listed - found)}"
  )
  assert config["package-dir"]["frappe_jax.configs"] == "configs"
  assert (ROOT / "configs" / "__init__.py").exists()
