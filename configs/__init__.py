"""Experiment configs: Python modules with ``get_config()``, installed as ``frappe_jax.configs``."""
