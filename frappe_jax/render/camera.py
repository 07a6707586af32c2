"""Pinhole cameras: extrinsics, intrinsics, projection, ``look_at`` and ``camera.json`` I/O.

Conventions (docs/conventions.md#cameras): world z-up, metres. Extrinsics map world to camera,
``x_c = R x_w + T``, with OpenCV camera axes (x right, y down, z forward). Pixel coordinates are
``(u, v)`` = (column, row) in pixels; pixel ``(row i, column j)`` covers ``[j, j + 1) x [i, i + 1)``
so its centre is ``(j + 0.5, i + 0.5)``, and ``K`` holds the focal lengths and principal point in
those coordinates.
"""

import os

import jax.numpy as jnp
import numpy as np
from flax import struct

from frappe_jax import _checks
from frappe_jax._pickle import read_json

# The default frontal camera (docs/conventions.md#cameras): at (0, -3.5, 1.0) looking along world
# +y. The focal length, as a multiple of the image size, makes the vertical field of view 2.24 m at
# 3.5 m: a 2 m person standing at the origin fits with a 12 % margin, so the near edge of the feet
# (z = 0, about 0.15 m in front of the origin) stays inside the bottom row of the image.
DEFAULT_EYE = (0.0, -3.5, 1.0)
DEFAULT_FOCAL_PER_PIXEL = 3.5 / 2.24


@struct.dataclass
class Camera:
  """A pinhole camera; the arrays may carry leading batch dims that broadcast against points.

  Attributes:
    R: ``(..., 3, 3)`` world-to-camera rotation.
    T: ``(..., 3)`` world-to-camera translation in metres (``x_c = R x_w + T``).
    K: ``(..., 3, 3)`` intrinsics in pixels (``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``).
    width: static image width in pixels.
    height: static image height in pixels.
  """

  R: jnp.ndarray
  T: jnp.ndarray
  K: jnp.ndarray
  width: int = struct.field(pytree_node=False, default=128)
  height: int = struct.field(pytree_node=False, default=128)


def _check_size(width, height):
  return _checks.integer(width, "width"), _checks.integer(height, "height")


def intrinsics(width: int, height: int, focal: float | None = None) -> np.ndarray:
  """``(3, 3)`` float32 intrinsics with the principal point at the image centre.

  Args:
    width, height: image size in pixels.
    focal: focal length in pixels (square pixels); default ``DEFAULT_FOCAL_PER_PIXEL x
      min(width, height)``.
  """
  width, height = _check_size(width, height)
  f = DEFAULT_FOCAL_PER_PIXEL * min(width, height) if focal is None else float(focal)
  if not f > 0:
    raise ValueError(f"focal must be > 0 pixels, got {focal!r}")
  return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], np.float32)


def look_at(
  eye,
  target,
  up=(0.0, 0.0, 1.0),
  *,
  width: int = 128,
  height: int = 128,
  focal: float | None = None,
) -> Camera:
  """A camera at ``eye`` whose optical axis points at ``target``, image "up" along ``up``.

  Args:
    eye: ``(3,)`` camera centre, world frame, metres.
    target: ``(3,)`` point on the optical axis.
    up: ``(3,)`` world direction that appears upwards in the image (camera -y).
    width, height: image size in pixels.
    focal: focal length in pixels, see ``intrinsics``.

  Raises:
    ValueError: when ``eye == target`` or ``up`` is parallel to the viewing direction.
  """
  eye, target, up = (np.asarray(a, np.float64).reshape(3) for a in (eye, target, up))
  forward = target - eye
  if np.linalg.norm(forward) < 1e-9:
    raise ValueError(f"look_at: eye and target coincide at {eye.tolist()}")
  z = forward / np.linalg.norm(forward)
  x = np.cross(z, up)
  if np.linalg.norm(x) < 1e-9 * max(np.linalg.norm(up), 1e-30):
    raise ValueError(f"look_at: up {up.tolist()} is parallel to the viewing direction")
  x /= np.linalg.norm(x)
  y = np.cross(z, x)  # camera y points down the image: -up projected
  rot = np.stack([x, y, z])
  return Camera(
    R=jnp.asarray(rot, jnp.float32),
    T=jnp.asarray(-rot @ eye, jnp.float32),
    K=jnp.asarray(intrinsics(width, height, focal)),
    width=width,
    height=height,
  )


def default_camera(width: int = 128, height: int = 128) -> Camera:
  """The frontal camera at ``(0, -3.5, 1.0)`` looking along world +y (world +z = image up)."""
  eye = np.asarray(DEFAULT_EYE)
  return look_at(eye, eye + np.array([0.0, 1.0, 0.0]), width=width, height=height)


def to_camera_frame(camera: Camera, points):
  """``(..., N, 3)`` world points in metres -> ``(..., N, 3)`` camera-frame points."""
  points = jnp.asarray(points)
  if points.ndim < 2 or points.shape[-1] != 3:
    raise ValueError(f"points must have shape (..., N, 3), got {points.shape}")
  return jnp.stack(camera_coordinates(camera.R, camera.T, *jnp.moveaxis(points, -1, 0)), axis=-1)


def camera_coordinates(rot, trans, x, y, z):
  """World coordinates ``(..., N)`` each -> camera coordinates ``(xc, yc, zc)``, ``(..., N)`` each.

  Written per coordinate (structure of arrays) rather than as a ``(N, 3) @ (3, 3)`` product: on
  CPU, XLA runs elementwise code over a long last axis several times faster than a matmul with a
  trailing axis of 3, and the renderer calls this on every frame.

  Args:
    rot: ``(..., 3, 3)`` world-to-camera rotation; trans: ``(..., 3)`` translation in metres.
    x, y, z: world coordinates in metres, leading dims broadcasting against those of ``rot``.
  """
  r = rot[..., None, :, :]
  t = trans[..., None, :]
  return tuple(r[..., i, 0] * x + r[..., i, 1] * y + r[..., i, 2] * z + t[..., i] for i in range(3))


def pixel_coordinates(k, xc, yc, zc, eps: float = 1e-6):
  """Camera coordinates ``(..., N)`` -> pixel coordinates ``(u, v)``, ``(..., N)`` each.

  Args:
    k: ``(..., 3, 3)`` intrinsics; xc, yc, zc: camera-frame coordinates in metres.
    eps: depths below this are clamped for the division only.
  """
  k = k[..., None, :, :]
  inv = 1.0 / jnp.maximum(zc, eps)
  xn, yn = xc * inv, yc * inv
  return k[..., 0, 0] * xn + k[..., 0, 1] * yn + k[..., 0, 2], k[..., 1, 1] * yn + k[..., 1, 2]


def project(camera: Camera, points, *, eps: float = 1e-6):
  """Pinhole projection of world points.

  Args:
    camera: the camera; its leading dims broadcast against those of ``points``.
    points: ``(..., N, 3)`` world points in metres.
    eps: depths below this (at or behind the camera centre) are clamped for the division only.

  Returns:
    ``(pixels (..., N, 2), depth (..., N))``: ``(u, v)`` pixel coordinates (column, row) and the
    camera-frame depth ``z_c`` in metres (``<= 0`` behind the camera, where ``pixels`` is
    meaningless).
  """
  points = jnp.asarray(points)
  if points.ndim < 2 or points.shape[-1] != 3:
    raise ValueError(f"points must have shape (..., N, 3), got {points.shape}")
  xc, yc, zc = camera_coordinates(camera.R, camera.T, *jnp.moveaxis(points, -1, 0))
  u, v = pixel_coordinates(camera.K, xc, yc, zc, eps)
  return jnp.stack([u, v], axis=-1), zc


def camera_to_json(camera: Camera) -> dict:
  """``{"R", "T", "K", "width", "height"}`` with nested lists, for ``camera.json`` (one camera)."""
  if np.shape(camera.R) != (3, 3):
    raise ValueError(f"camera_to_json takes one camera, got R of shape {np.shape(camera.R)}")
  return {
    "R": np.asarray(camera.R, np.float64).tolist(),
    "T": np.asarray(camera.T, np.float64).tolist(),
    "K": np.asarray(camera.K, np.float64).tolist(),
    "width": camera.width,
    "height": camera.height,
  }


def _field(data, key, shape, source):
  if key not in data:
    raise ValueError(f"{source}: missing field {key!r}")
  try:
    a = np.asarray(data[key], dtype=np.float64)
  except (TypeError, ValueError) as e:
    raise ValueError(f"{source}: field {key!r} must be numeric, got {data[key]!r}") from e
  if a.shape != shape:
    raise ValueError(f"{source}: field {key!r} must have shape {shape}, got {a.shape}")
  if not np.all(np.isfinite(a)):
    raise ValueError(f"{source}: field {key!r} contains NaN or inf")
  return a


def camera_from_json(data, source: str = "camera.json") -> Camera:
  """Build a ``Camera`` from a ``camera.json`` dict, a JSON string or a path to such a file.

  Args:
    data: a dict with ``R (3, 3)``, ``T (3,)``, ``K (3, 3)``, ``width``, ``height``; or a path.
    source: the file name used in error messages (the path itself when ``data`` is a path).

  Raises:
    TypeError: naming ``source`` when the JSON is not an object.
    ValueError: naming ``source`` and the field when a field is missing, mis-shaped, not finite,
      ``R`` is not a rotation, ``K`` is not an upper-triangular intrinsic matrix, or a size is
      not a positive int.
  """
  if isinstance(data, (str, os.PathLike)):
    source = os.fspath(data)
    data = read_json(source)
  if not isinstance(data, dict):
    raise TypeError(f"{source}: expected a JSON object, got {type(data).__name__}")
  rot = _field(data, "R", (3, 3), source)
  if not (np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) and np.linalg.det(rot) > 0):
    raise ValueError(f"{source}: field 'R' must be a rotation matrix (orthonormal, det +1)")
  t = _field(data, "T", (3,), source)
  k = _field(data, "K", (3, 3), source)
  if not (
    k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[1:, 0], 0) and k[2, 1] == 0 and k[2, 2] == 1
  ):
    raise ValueError(
      f"{source}: field 'K' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0"
    )
  size = []
  for key in ("width", "height"):
    if key not in data:
      raise ValueError(f"{source}: missing field {key!r}")
    size.append(_checks.integer(data[key], f"{source}: field {key!r}"))
  return Camera(
    R=jnp.asarray(rot, jnp.float32),
    T=jnp.asarray(t, jnp.float32),
    K=jnp.asarray(k, jnp.float32),
    width=size[0],
    height=size[1],
  )
