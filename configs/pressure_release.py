"""The release's network without its image branch (``frappe_release``'s switches and protocol on
``pressure_only``). The authors released no pressure-only code: this is their FRAPPE's pressure
path, ``TE`` twice, the self-attention and the regressor, trained like ``pressure_only``."""

from frappe_jax.configs import pressure_only
from frappe_jax.configs.frappe_release import release_protocol


def get_config():
  return release_protocol(pressure_only.get_config())
