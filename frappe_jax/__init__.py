"""frappe_jax: MotionPRO / FRAPPE in JAX.

Human pose and global trajectory estimation from a whole-body pressure mat, alone or fused with
monocular RGB. The public API lives in the subpackages (``frappe_jax.body`` first); importing this
package itself does not import JAX, so entry points can apply their speed settings first
(``frappe_jax._env``).

Conventions (docs/conventions.md): metres, seconds, kilograms; world frame z-up with the floor at
z = 0; SMPL's canonical body frame y-up, facing +z, body left = +x; batch-first arrays with
arbitrary leading dimensions.
"""

__version__ = "0.1.0"
