"""Element-wise batched 3 x 3 SVD and Kabsch rotation (a leaf: no frappe_jax imports).

Why: ``jnp.linalg.svd`` on a million 3 x 3 matrices (per-frame Procrustes over long sequences)
calls a general LAPACK / cuSOLVER routine per matrix and dominates the cost of evaluation. Here the
decomposition is written with element-wise arithmetic only, so XLA fuses it into one loop over the
leading dims, vectorised, on every backend.

Method (one-sided Jacobi, Hestenes 1958):

1. scale ``A`` by its largest absolute entry (the factors are scale invariant; this keeps every
   intermediate O(1), far from overflow and underflow);
2. a fixed number of cyclic sweeps over the column pairs (0, 1), (1, 2), (2, 0): each plane
   rotation ``J`` makes two columns of ``B = A V`` orthogonal, ``B <- B J``, ``V <- V J``. The
   rotation angle comes from the current columns, not from ``A^T A``, so small singular values
   keep their relative accuracy (the squared matrix would lose half the digits). Convergence is
   quadratic: 4 sweeps reach float32 rounding and 5 float64 rounding on generic input;
3. a sorting network orders the column norms ``|b_i|`` (the singular values) descending; a swap
   negates one column so that ``V`` stays a proper rotation;
4. ``U`` by Gram-Schmidt on the sorted columns with ``u_2 = u_0 x u_1``, so ``U`` is a proper
   rotation even where ``B`` has zero columns (rank 2, 1 or 0: a fixed orthogonal completion is
   used); the last singular value is then signed, ``sigma_2 = u_2 . b_2``.

The result ``A = U diag(sigma_0, sigma_1, sigma_2) V^T`` with ``U, V`` in SO(3), ``sigma_0 >=
sigma_1 >= |sigma_2|`` is the "proper" SVD, from which the Kabsch rotation is simply ``U V^T``.
No gradient is defined (the consumers are metrics); use ``frappe_jax.body.alignment`` to
differentiate.
"""

import math

import jax
import jax.numpy as jnp

# On CPU the Jacobi loop state of a few thousand matrices stays in cache; over a whole large batch
# each step streams ~25 arrays through memory and runs ~2x slower. Elsewhere one block is best.
_CPU_BLOCK_SIZE = 4096


def _sweeps(sweeps, dtype) -> int:
  if sweeps is None:
    return 4 if jnp.finfo(dtype).bits <= 32 else 5
  if int(sweeps) < 1:
    raise ValueError(f"sweeps must be a positive integer, got {sweeps}")
  return int(sweeps)


def _dot(a, b):
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
  return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _scale(a, k):
  return tuple(x * k for x in a)


def _rotate(cols, p, q, c, s):
  """Columns ``p, q`` of a list of 3-vectors times the plane rotation ``[[c, s], [-s, c]]``."""
  a, b = cols[p], cols[q]
  cols[p] = tuple(c * x - s * y for x, y in zip(a, b))
  cols[q] = tuple(s * x + c * y for x, y in zip(a, b))


def _jacobi_rotation(bp, bq):
  """``(c, s)`` of the plane rotation that makes the columns ``bp, bq`` orthogonal.

  ``tan(theta)`` of the smaller of the two such rotations, computed without dividing by
  ``bp . bq`` (0 for orthogonal columns gives ``c = 1, s = 0``). 1 / sqrt rather than rsqrt:
  XLA's CPU rsqrt is several times slower.
  """
  alpha, beta, gamma = _dot(bp, bp), _dot(bq, bq), _dot(bp, bq)
  diff = beta - alpha
  den = jnp.abs(diff) + jnp.sqrt(diff * diff + 4.0 * gamma * gamma)
  sgn = jnp.where(diff < 0, -1.0, 1.0).astype(diff.dtype)
  t = jnp.where(den > 0, 2.0 * gamma * sgn / jnp.where(den > 0, den, 1.0), 0.0)
  c = 1.0 / jnp.sqrt(1.0 + t * t)
  return c, t * c


def _swap(b, v, i, j, cond):
  """Swap columns ``i, j`` of ``b`` and ``v`` where ``cond``, negating the new column ``j``.

  The negation keeps ``det V = +1`` (a bare swap is a reflection) and ``A V = B`` unchanged.
  """
  for cols in (b, v):
    ci, cj = cols[i], cols[j]
    cols[i] = tuple(jnp.where(cond, y, x) for x, y in zip(ci, cj))
    cols[j] = tuple(jnp.where(cond, -x, y) for x, y in zip(ci, cj))


def _orthonormal_to(d, u):
  """A unit vector orthogonal to the unit vector ``u = d / |d|``: ``u x e_k``, ``k = argmin |d_k|``.

  The axis is chosen from ``d`` (a loop output, see ``_proper_svd``) rather than from ``u``, so the
  choice is the same in every consumer even where components tie.
  """
  ax, ay, az = (jnp.abs(x) for x in d)
  use_x = (ax <= ay) & (ax <= az)
  use_y = ~use_x & (ay <= az)
  e = tuple(jnp.where(m, 1.0, 0.0).astype(u[0].dtype) for m in (use_x, use_y, ~use_x & ~use_y))
  w = _cross(u, e)
  return _scale(w, 1.0 / jnp.sqrt(_dot(w, w)))


def _proper_svd(a, sweeps):
  """``(U, sigma, V)`` as component tuples: ``a = U diag(sigma) V^T``, U and V proper rotations."""
  dtype = a.dtype
  m = jnp.max(jnp.abs(a), axis=(-2, -1))
  m = jnp.where(m > 0, m, 1.0)
  an = a / m[..., None, None]
  zero, one = jnp.zeros(an.shape[:-2], dtype), jnp.ones(an.shape[:-2], dtype)
  b = [tuple(an[..., r, k] for r in range(3)) for k in range(3)]  # columns of B = A V
  v = [tuple(one if r == k else zero for r in range(3)) for k in range(3)]

  # Every discrete decision below (rotation sign, sort, rank fallbacks, reflection) is taken from
  # values that leave the loop as carries, because XLA may recompute an expression inside each
  # consumer fusion with different rounding (FMA contraction); a decision recomputed that way can
  # differ between the components of one column (a tie of two column norms, an orthogonal input)
  # and break A V = B. Loop carries are materialised once, so every consumer reads the same bits.
  # For the same reason each rotation (c, s) is carried from the step that computes it to the
  # step that applies it to both B and V. Each step rotates columns (0, 1) and then shifts the
  # columns cyclically, so 3 steps visit the pairs (0, 1), (1, 2), (2, 0) and restore the order
  # (a cyclic shift is a proper rotation). Rolled, not unrolled: unrolled, XLA's CPU fusion
  # duplicates work and runs ~4x slower.
  def step(_, carry):
    b, v, c, s, _, _ = carry
    b, v = list(b), list(v)
    _rotate(b, 0, 1, c, s)
    _rotate(v, 0, 1, c, s)
    b, v = (b[1], b[2], b[0]), (v[1], v[2], v[0])
    c, s = _jacobi_rotation(b[0], b[1])
    return b, v, c, s, tuple(_dot(x, x) for x in b), _dot(b[0], _cross(b[1], b[2]))

  c, s = _jacobi_rotation(b[0], b[1])
  carry = (tuple(b), tuple(v), c, s, (zero, zero, zero), zero)
  b, v, _, _, norms, det = jax.lax.fori_loop(0, 3 * sweeps, step, carry)
  b, v, norms = list(b), list(v), list(norms)
  for i, j in ((0, 1), (1, 2), (0, 1)):
    cond = norms[i] < norms[j]
    _swap(b, v, i, j, cond)
    norms[i], norms[j] = jnp.where(cond, norms[j], norms[i]), jnp.where(cond, norms[i], norms[j])
  # Columns below this norm (relative to the scaled matrix, where sigma_0 >= 1) carry no direction;
  # a fixed completion of U is used instead, which cannot change U diag(sigma) V^T by more than it.
  tiny2 = jnp.asarray(jnp.finfo(dtype).eps ** 4, dtype)
  has0, has1 = norms[0] > tiny2, norms[1] > tiny2
  d0 = tuple(jnp.where(has0, x, e) for x, e in zip(b[0], (one, zero, zero)))
  u0 = _scale(d0, 1.0 / jnp.sqrt(_dot(d0, d0)))
  w = tuple(x - _dot(u0, b[1]) * y for x, y in zip(b[1], u0))
  nw = jnp.sqrt(_dot(w, w))
  u1 = _scale(w, 1.0 / jnp.where(nw > 0, nw, 1.0))
  u1 = tuple(jnp.where(has1, x, y) for x, y in zip(u1, _orthonormal_to(d0, u0)))
  u2 = _cross(u0, u1)
  sigma = (jnp.sqrt(norms[0]) * m, jnp.abs(_dot(u1, b[1])) * m, _dot(u2, b[2]) * m)
  # det B = det A / m^3 (det V = 1) has the sign of the signed sigma_2.
  return (u0, u1, u2), sigma, tuple(v), det < 0


def _check(name, a):
  """``a`` as ``(..., 3, 3)`` floats of at least 32 bits, and its own dtype for the results (the
  Jacobi rotations lose several ulps in an 8- or 11-bit mantissa)."""
  a = jnp.asarray(a)
  if a.ndim < 2 or a.shape[-2:] != (3, 3):
    raise ValueError(f"{name} must have shape (..., 3, 3), got {a.shape}")
  if not jnp.issubdtype(a.dtype, jnp.floating):
    raise TypeError(f"{name} must be a floating-point array, got dtype {a.dtype}")
  return (a.astype(jnp.float32) if jnp.finfo(a.dtype).bits < 32 else a), a.dtype


def _blocked(fn, a, block_size):
  """``fn`` on ``(..., 3, 3)`` -> arrays with the same leading dims, over blocks of matrices."""
  lead = a.shape[:-2]
  n = math.prod(lead)
  if block_size is None:
    block_size = _CPU_BLOCK_SIZE if jax.default_backend() == "cpu" else 0
  if block_size < 0:
    raise ValueError(f"block_size must be >= 0 or None, got {block_size}")
  if not block_size or n <= 2 * block_size:
    return fn(a)
  count = -(-n // block_size)
  flat = jnp.pad(a.reshape(n, 3, 3), ((0, count * block_size - n), (0, 0), (0, 0)))
  out = jax.lax.map(fn, flat.reshape(count, block_size, 3, 3))
  return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:])[:n].reshape(lead + x.shape[2:]), out)


def _columns_to_matrix(cols):
  """Column tuples ``cols[k][r]`` -> ``(..., 3, 3)`` with entry ``[r, k]``."""
  return jnp.stack([jnp.stack([cols[k][r] for k in range(3)], axis=-1) for r in range(3)], axis=-2)


def svd3(a, *, sweeps: int | None = None, block_size: int | None = None):
  """Singular value decomposition of ``(..., 3, 3)`` matrices, like ``jnp.linalg.svd``.

  Args:
    a: ``(..., 3, 3)`` real matrices, any float dtype (float16 and bfloat16 are decomposed in
      float32 and the factors returned in their dtype).
    sweeps: Jacobi sweeps; the default (4 in float32, 5 in float64) reaches the dtype's rounding.
    block_size: matrices per block of a sequential loop over the flattened leading dims; ``None``
      picks 4096 on CPU (cache-sized) and one block elsewhere, 0 forces one block. Results agree
      across block sizes to rounding (the compiled code differs).

  Returns:
    ``(U, S, Vh)``: ``U (..., 3, 3)`` and ``Vh (..., 3, 3)`` orthogonal, ``S (..., 3)`` singular
    values, non-negative and descending, with ``a = U diag(S) Vh``. ``Vh`` is always a proper
    rotation; ``det U = -1`` exactly when ``det a < 0``. For rank-deficient input the columns of
    ``U`` that belong to zero singular values are an arbitrary orthonormal completion.

  Raises:
    ValueError: if ``a`` is not ``(..., 3, 3)``.
  """
  a, dtype = _check("a", a)
  sweeps = _sweeps(sweeps, a.dtype)

  def one(a):
    (u0, u1, u2), (s0, s1, s2), v, neg = _proper_svd(a, sweeps)
    u2 = tuple(jnp.where(neg, -x, x) for x in u2)
    u = _columns_to_matrix((u0, u1, u2))
    vh = jnp.swapaxes(_columns_to_matrix(v), -1, -2)
    return u, jnp.stack([s0, s1, jnp.abs(s2)], axis=-1), vh

  return tuple(x.astype(dtype) for x in _blocked(one, a, block_size))


def kabsch_rotation3(
  c, *, allow_reflection: bool = False, sweeps: int | None = None, block_size: int | None = None
):
  """The rotation ``R`` maximising ``trace(R^T C)`` for ``(..., 3, 3)`` matrices ``C``.

  With ``C = sum_i y_i x_i^T`` the cross-covariance of centred target points ``y`` and source
  points ``x``, ``R`` is the rotation of the least-squares fit ``R x ~ y`` (Kabsch), equal to
  the references' ``U diag(1, 1, -1 if det(U) det(Vh) < 0 else 1) Vh``.

  Args:
    c: ``(..., 3, 3)`` cross-covariance, any float dtype (float16 and bfloat16 are decomposed in
      float32 and the rotation returned in their dtype).
    allow_reflection: return the orthogonal maximiser instead (``det R = -1`` where ``det C < 0``).
    sweeps: Jacobi sweeps (see ``svd3``).
    block_size: see ``svd3``.

  Returns:
    ``(..., 3, 3)`` rotation, ``det R = +1`` (unless ``allow_reflection``), also for rank-deficient
    ``C``, where it is unique for rank 2 and one of the maximisers for rank 1 or 0.

  Raises:
    ValueError: if ``c`` is not ``(..., 3, 3)``.
  """
  c, dtype = _check("c", c)
  sweeps = _sweeps(sweeps, c.dtype)

  def one(c):
    (u0, u1, u2), _, v, neg = _proper_svd(c, sweeps)
    if allow_reflection:
      u2 = tuple(jnp.where(neg, -x, x) for x in u2)
    u = (u0, u1, u2)
    # R = U V^T: R[r, k] = sum_i U[r, i] V[k, i], with U[., i] = u[i] and V[., i] = v[i].
    rows = [
      jnp.stack([u[0][r] * v[0][k] + u[1][r] * v[1][k] + u[2][r] * v[2][k] for k in range(3)], -1)
      for r in range(3)
    ]
    return jnp.stack(rows, axis=-2)

  return _blocked(one, c, block_size).astype(dtype)
