"""A z-buffered triangle rasteriser for posed meshes: grey-level frames and silhouettes.

What it computes, exactly:

- Coverage: pixel ``(i, j)`` belongs to a triangle when its centre ``(j + 0.5, i + 0.5)`` lies
  inside or on the edge of the triangle's projection (all three screen-space barycentric
  coordinates ``>= 0``). Both windings are drawn (no back-face culling: a closed mesh's front
  surface wins the depth test anyway, and open test meshes stay visible from both sides).
- Depth: the perspective-correct camera-frame depth at the pixel centre,
  ``1 / z = sum_k w_k / z_k``, quantised as ``1/near - 1/z`` to 22 bits over ``[near, far]``
  (about 30 micrometres at 3.5 m); the nearest covering triangle wins (ties: the darker one).
  Triangles with a vertex nearer than ``near`` (or behind the camera) or farther than ``far``,
  and degenerate (zero-area) projections, are not drawn.
- Shading (flat per face; 0 = background): ``1 + round(254 (0.2 + 0.8 |n . l|) c)``, with ``n``
  the unit face normal, ``l`` a fixed light direction in the camera frame (from the camera's side,
  above and to the right), and ``c`` a depth cue of the face centroid falling linearly from 1 to
  0.5 across the ``depth_cue`` depth range, so that surface orientation and distance both show.
- The one simplification: a face tests only the pixel centres of a square block that starts at
  the top-left corner of its pixel bounding box: every face a ``2 x 2`` block, and up to
  ``max(64, F // 16)`` faces whose bounding box spans more pixel centres (picked with a fixed-size
  ``nonzero``) a ``window x window`` block. Faces wider than ``window``, or beyond that count, are
  clipped. ``required_window`` says what a mesh needs: the built-in body at the default 128 x 128
  camera needs 3 standing and 4 with strongly bent joints (at most 4 % of its faces need more
  than 2), so the default ``window = 4`` reproduces an exact rasterisation pixel for pixel.

The depth test is one integer scatter-min per frame: each candidate's key is its quantised depth
times 256 plus its grey level, so the minimum carries the nearest surface's shade and no shading
pass is needed. Frames go through ``lax.map`` in vectorised chunks of ``chunk`` frames, so memory
stays ``O(chunk x F)`` for any batch (small chunks measured fastest on CPU: the candidate arrays
stay in cache).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from frappe_jax import _checks

from . import camera as camera_lib

DEPTH_BITS = 22
_EMPTY = jnp.iinfo(jnp.int32).max
# Every face tests a SMALL_WINDOW x SMALL_WINDOW block of pixel centres (enough for ~98 % of the
# built-in body's faces at 128 x 128); up to max(MIN_LARGE_FACES, F // LARGE_FACE_DIVISOR) faces
# that span more (4 % at most, measured on random poses) also test the full ``window`` block.
SMALL_WINDOW = 2
# Depths in metres over which the brightness falls from 1 to 0.5: the default camera's distance to
# the near and far ends of the 2 m mat.
DEFAULT_DEPTH_CUE = (2.5, 4.5)
MIN_LARGE_FACES = 64
LARGE_FACE_DIVISOR = 16
# Light direction in the camera frame (x right, y down, z forward), pointing from the surface to
# the light: towards the camera (-z), from above (-y) and from the right (+x); oblique, so that
# turning a surface changes its grey level more than a head-on light would.
_LIGHT = np.array([0.5, -0.6, -0.6]) / np.linalg.norm([0.5, -0.6, -0.6])


def _check_mesh(vertices, faces):
  vertices = jnp.asarray(vertices)
  if vertices.ndim < 2 or vertices.shape[-1] != 3:
    raise ValueError(f"vertices must have shape (..., V, 3), got {vertices.shape}")
  if not jnp.issubdtype(vertices.dtype, jnp.floating):
    raise TypeError(f"vertices must be floating point, got {vertices.dtype}")
  faces = jnp.asarray(faces)
  if faces.ndim != 2 or faces.shape[-1] != 3 or not jnp.issubdtype(faces.dtype, jnp.integer):
    raise ValueError(f"faces must be an integer (F, 3) array, got {faces.dtype} {faces.shape}")
  return vertices, faces.astype(jnp.int32)


def _frame_keys(verts, rot, trans, k, faces, *, width, height, window, near, far, depth_cue):
  """Candidate pixel indices and packed depth/shade keys of one frame (two flat int32 arrays).

  All per-vertex and per-face quantities are separate ``(V,)`` / ``(F,)`` arrays (structure of
  arrays): XLA's CPU code is several times faster on them than on trailing axes of size 3.
  """
  cam = camera_lib.camera_coordinates(rot, trans, verts[:, 0], verts[:, 1], verts[:, 2])
  u, v = camera_lib.pixel_coordinates(k, *cam)
  corners = [faces[:, m] for m in range(3)]
  pc = [[c[f] for c in cam] for f in corners]  # pc[m][axis]: (F,) camera coordinates of corner m
  uv = [(u[f], v[f]) for f in corners]
  tri_z = [p[2] for p in pc]

  # Per-face grey level: orientation against the light, and the depth cue at the face centroid.
  e1 = [pc[1][i] - pc[0][i] for i in range(3)]
  e2 = [pc[2][i] - pc[0][i] for i in range(3)]
  normal = [e1[(i + 1) % 3] * e2[(i + 2) % 3] - e1[(i + 2) % 3] * e2[(i + 1) % 3] for i in range(3)]
  norm = jnp.sqrt(normal[0] ** 2 + normal[1] ** 2 + normal[2] ** 2)
  cos = jnp.abs(sum(float(_LIGHT[i]) * normal[i] for i in range(3))) / jnp.maximum(norm, 1e-20)
  centre = (tri_z[0] + tri_z[1] + tri_z[2]) / 3.0
  cue = 1.0 - 0.5 * jnp.clip((centre - depth_cue[0]) / (depth_cue[1] - depth_cue[0]), 0.0, 1.0)
  grey = 1 + jnp.round(254.0 * (0.2 + 0.8 * cos) * cue).astype(jnp.int32)

  # Barycentrics and 1/z are affine in screen space: evaluate them at the first candidate pixel
  # centre and step by their gradients, so each candidate costs a few multiply-adds.
  (au, av), (bu, bv), (cu, cv) = uv
  area = (bu - au) * (cv - av) - (bv - av) * (cu - au)
  z_min = jnp.minimum(jnp.minimum(tri_z[0], tri_z[1]), tri_z[2])
  z_max = jnp.maximum(jnp.maximum(tri_z[0], tri_z[1]), tri_z[2])
  drawable = (z_min > near) & (z_max < far) & (jnp.abs(area) > 1e-12)
  inv_area = jnp.where(drawable, 1.0 / jnp.where(drawable, area, 1.0), 0.0)
  # The buffer has a margin of ``window`` pixels on every side; clamping the window's corner into
  # it sends every candidate outside the image to the margin, so no per-candidate bounds test.
  pitch = width + 2 * window
  j0 = jnp.clip(jnp.ceil(jnp.minimum(jnp.minimum(au, bu), cu) - 0.5), -window, width)
  i0 = jnp.clip(jnp.ceil(jnp.minimum(jnp.minimum(av, bv), cv) - 0.5), -window, height)
  span = (
    jnp.maximum(
      jnp.floor(jnp.maximum(jnp.maximum(au, bu), cu) - 0.5) - j0,
      jnp.floor(jnp.maximum(jnp.maximum(av, bv), cv) - 0.5) - i0,
    )
    + 1
  )
  x0, y0 = j0 + 0.5, i0 + 0.5
  weights = []  # (base, d/dx, d/dy) of the weight of the corner opposite edge (p, q)
  for (pu, pv), (qu, qv) in (((bu, bv), (cu, cv)), ((cu, cv), (au, av)), ((au, av), (bu, bv))):
    base = ((qu - pu) * (y0 - pv) - (qv - pv) * (x0 - pu)) * inv_area
    weights.append((base, -(qv - pv) * inv_area, (qu - pu) * inv_area))
  # Faces that are not drawn get a first weight that is negative everywhere.
  weights[0] = (jnp.where(drawable, weights[0][0], -1.0), *weights[0][1:])
  # Quantised depth: (1/near - 1/z) scaled to DEPTH_BITS, smallest for the nearest surface; it is
  # affine in screen space too, and lies in [0, 2^DEPTH_BITS) inside a drawable face.
  scale = 2**DEPTH_BITS / (1.0 / near - 1.0 / far)
  inv_z = [1.0 / jnp.maximum(z, near) for z in tri_z]
  depth = [sum(w[n] * iz for w, iz in zip(weights, inv_z)) * -scale for n in range(3)]
  depth[0] = depth[0] + scale / near
  corner = ((i0 + window) * pitch + j0 + window).astype(jnp.int32)
  per_face = (*weights, tuple(depth), grey, corner)

  def candidates(size, faces_data):
    """``(size^2 * n,)`` indices and keys of the ``size x size`` windows of ``n`` faces."""
    *affine, shade, first = faces_data
    # Laid out (size, size, n) so that the long face axis is the innermost one.
    step = jnp.arange(size, dtype=u.dtype)
    dx, dy = step[None, :, None], step[:, None, None]
    w0, w1, w2, d = (base + gx * dx + gy * dy for base, gx, gy in affine)
    inside = jnp.minimum(jnp.minimum(w0, w1), w2) >= 0
    key = jnp.where(inside, d.astype(jnp.int32) * 256 + shade, _EMPTY)
    offset = jnp.arange(size, dtype=jnp.int32)
    index = first + (offset[:, None] * pitch + offset[None, :])[:, :, None]
    return index.reshape(-1), key.reshape(-1)

  small = min(window, SMALL_WINDOW)
  index, key = candidates(small, per_face)
  if window > small:
    # Second pass over the few faces that span more pixel centres than the small window.
    num_faces = faces.shape[0]
    count = min(num_faces, max(MIN_LARGE_FACES, num_faces // LARGE_FACE_DIVISOR))
    (pick,) = jnp.nonzero(span > small, size=count, fill_value=num_faces)
    valid = pick < num_faces
    picked = jax.tree.map(lambda x: x[jnp.minimum(pick, num_faces - 1)], per_face)
    w0_base = jnp.where(valid, picked[0][0], -1.0)
    picked = ((w0_base, *picked[0][1:]), *picked[1:])
    big_index, big_key = candidates(window, picked)
    index, key = jnp.concatenate([index, big_index]), jnp.concatenate([key, big_key])
  return index, key


@functools.partial(
  jax.jit, static_argnames=("width", "height", "window", "chunk", "near", "far", "depth_cue")
)
def _zbuffer(verts, rot, trans, k, faces, *, width, height, window, chunk, near, far, depth_cue):
  """``(B, V, 3)`` frames -> ``(B, H, W)`` int32 packed keys (``_EMPTY`` where nothing is drawn)."""
  keys_of = functools.partial(
    _frame_keys,
    faces=faces,
    width=width,
    height=height,
    window=window,
    near=near,
    far=far,
    depth_cue=depth_cue,
  )

  def one(args):
    index, key = keys_of(*args)
    size = (height + 2 * window) * (width + 2 * window)
    buffer = jnp.full((size,), _EMPTY, jnp.int32).at[index].min(key, mode="promise_in_bounds")
    return buffer.reshape(height + 2 * window, width + 2 * window)[window:-window, window:-window]

  return jax.lax.map(one, (verts, rot, trans, k), batch_size=chunk)


def _keys(vertices, faces, camera, window, chunk, near, far, depth_cue):
  vertices, faces = _check_mesh(vertices, faces)
  if not isinstance(camera, camera_lib.Camera):
    raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
  _checks.integer(window, "window"), _checks.integer(chunk, "chunk")
  if not 0 < near < far:
    raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
  if not depth_cue[0] < depth_cue[1]:
    raise ValueError(f"depth_cue must be (start, end) with start < end, got {depth_cue}")
  lead = jnp.broadcast_shapes(
    vertices.shape[:-2], camera.R.shape[:-2], camera.T.shape[:-1], camera.K.shape[:-2]
  )
  n = int(np.prod(lead, dtype=np.int64))
  verts = jnp.broadcast_to(vertices, (*lead, *vertices.shape[-2:])).reshape(n, -1, 3)
  dtype = verts.dtype
  rot = jnp.broadcast_to(camera.R, (*lead, 3, 3)).reshape(n, 3, 3).astype(dtype)
  trans = jnp.broadcast_to(camera.T, (*lead, 3)).reshape(n, 3).astype(dtype)
  k = jnp.broadcast_to(camera.K, (*lead, 3, 3)).reshape(n, 3, 3).astype(dtype)
  keys = _zbuffer(
    verts,
    rot,
    trans,
    k,
    faces,
    width=camera.width,
    height=camera.height,
    window=int(window),
    chunk=max(1, min(int(chunk), n)),
    near=float(near),
    far=float(far),
    depth_cue=tuple(float(d) for d in depth_cue),
  )
  return keys.reshape(*lead, camera.height, camera.width)


def render(
  vertices,
  faces,
  camera,
  *,
  window: int = 4,
  chunk: int = 4,
  near: float = 0.1,
  far: float = 20.0,
  depth_cue=DEFAULT_DEPTH_CUE,
):
  """Grey-level frames of a mesh seen by a camera (see the module docstring for the exact rule).

  Args:
    vertices: ``(..., V, 3)`` world-frame vertices in metres.
    faces: ``(F, 3)`` integer vertex indices.
    camera: a ``Camera``; its array leading dims broadcast against those of ``vertices`` (one
      camera for all frames, or one per frame or sequence).
    window: the most pixel centres a face may span along each axis (static); wider faces are
      clipped, see the module docstring and ``required_window``.
    chunk: frames per vectorised step (static); trades memory for speed.
    near, far: depth range in metres (static); faces with a vertex outside it are not drawn.
    depth_cue: ``(start, end)`` depths in metres over which the brightness falls from 1 to 0.5.

  Returns:
    ``(..., H, W)`` uint8 frames: 0 = background, 1..255 = surface grey level.
  """
  keys = _keys(vertices, faces, camera, window, chunk, near, far, depth_cue)
  return jnp.where(keys == _EMPTY, 0, keys & 255).astype(jnp.uint8)


def silhouette(
  vertices, faces, camera, *, window: int = 4, chunk: int = 4, near: float = 0.1, far: float = 20.0
):
  """``(..., H, W)`` bool mask of the pixels whose centre some drawable triangle covers.

  Arguments as for ``render``.
  """
  keys = _keys(vertices, faces, camera, window, chunk, near, far, DEFAULT_DEPTH_CUE)
  return keys != _EMPTY


def required_window(vertices, faces, camera) -> int:
  """The smallest ``window`` that clips no triangle of these frames (NumPy, not jittable).

  Args:
    vertices: ``(..., V, 3)`` world vertices (one camera for all frames).
    faces: ``(F, 3)`` vertex indices.
    camera: an unbatched ``Camera``.
  """
  vertices, faces = _check_mesh(vertices, faces)
  uv, _ = camera_lib.project(camera, vertices)
  tri = np.asarray(uv)[..., np.asarray(faces), :]  # (..., F, 3, 2)
  first = np.ceil(tri.min(axis=-2) - 0.5)
  last = np.floor(tri.max(axis=-2) - 0.5)
  return int(max(1, (last - first + 1).max()))
