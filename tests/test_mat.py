"""frappe_jax.mat: geometry presets, mat <-> world, the contact rule, CoP, load, support polygon."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from frappe_jax import mat

PAPER = mat.get_geometry("motionpro_paper")
HEAD = mat.get_geometry("motionpro_code_head")
S_HEAD = (0.494 / 37 + 1.422 / 110) / 2
# Cells of 1/8 m on a grid from the world origin: every coordinate below is exact in binary.
EXACT = mat.MatGeometry("exact", 16, 16, 0.125)


def paper_center(r, c):
  """docs/data.md#geometry-presets: cell (r, c) of the paper mat."""
  s = 0.0125
  return np.stack([-0.75 + (np.asarray(c) + 0.5) * s, -1.0 + (np.asarray(r) + 0.5) * s], -1)


def head_center(r, c):
  """docs/data.md#geometry-presets: raw cell (row j, col c) of the authors' latest code."""
  s = S_HEAD
  return np.stack([-0.241 + (36 - np.asarray(c) + 0.5) * s, 1.099 - (np.asarray(r) + 0.5) * s], -1)


# --- geometry ------------------------------------------------------------------------------------


def test_paper_preset_cell_centres():
  c = np.asarray(mat.cell_centers(PAPER))
  assert c.shape == (160, 120, 3)
  np.testing.assert_allclose(c[0, 0], [-0.74375, -0.99375, 0.0], atol=1e-7)
  np.testing.assert_allclose(c[0, 119], [0.74375, -0.99375, 0.0], atol=1e-7)
  np.testing.assert_allclose(c[159, 0], [-0.74375, 0.99375, 0.0], atol=1e-7)
  np.testing.assert_allclose(c[159, 119], [0.74375, 0.99375, 0.0], atol=1e-7)
  r, cc = np.meshgrid(np.arange(160), np.arange(120), indexing="ij")
  np.testing.assert_allclose(c[..., :2], paper_center(r, cc), atol=1e-6)
  assert np.all(c[..., 2] == 0)
  assert PAPER.bounds == (-0.75, -1.0, 0.75, 1.0)
  assert PAPER.shape == (160, 120)


def test_code_head_preset_matches_the_authors_mapping():
  c = np.asarray(mat.cell_centers(HEAD))
  assert c.shape == (110, 37, 3)
  r, cc = np.meshgrid(np.arange(110), np.arange(37), indexing="ij")
  np.testing.assert_allclose(c[..., :2], head_center(r, cc), atol=1e-6)
  # docs/data.md#geometry-presets: the mat spans x in [-0.241, 0.245], y in [-0.346, 1.099].
  np.testing.assert_allclose(HEAD.bounds, (-0.241, -0.346, 0.245, 1.099), atol=1e-3)
  assert HEAD.cell == pytest.approx(0.013139, abs=1e-6)


@pytest.mark.parametrize(
  "geometry", [PAPER, HEAD, mat.centered_geometry(5, 7, 0.1, flip_v=True)], ids=lambda g: g.name
)
def test_world_to_cell_inverts_cell_centers(geometry):
  centres = mat.cell_centers(geometry)[..., :2]
  r, c = np.meshgrid(np.arange(geometry.rows), np.arange(geometry.cols), indexing="ij")
  row, col = mat.world_to_cell(geometry, centres)
  np.testing.assert_allclose(row, r, atol=1e-4)
  np.testing.assert_allclose(col, c, atol=1e-4)
  # Nearest cell from anywhere inside a cell (a third of a pitch off its centre).
  jitter = np.array([0.33, -0.33]) * geometry.cell
  row_n, col_n = mat.world_to_cell(geometry, centres + jitter, nearest=True)
  assert row_n.dtype == jnp.int32
  np.testing.assert_array_equal(row_n, r)
  np.testing.assert_array_equal(col_n, c)
  assert bool(jnp.all(mat.in_mat(geometry, centres)))


def test_world_to_cell_off_the_mat_and_in_mat():
  pts = jnp.array([[-0.8, -1.2], [0.9, 0.0], [0.0, 0.0], [0.75, 1.0], [0.7501, 0.0]])
  row, col = mat.world_to_cell(PAPER, pts, nearest=True)
  np.testing.assert_array_equal(row, [0, 80, 80, 159, 80])  # border cells nearest to them
  np.testing.assert_array_equal(col, [0, 119, 60, 119, 119])
  np.testing.assert_array_equal(mat.in_mat(PAPER, pts), [False, False, True, True, False])
  # Leading dims, and the float index of a cell edge.
  row_f, col_f = mat.world_to_cell(PAPER, jnp.zeros((2, 3, 2)))
  assert row_f.shape == (2, 3)
  np.testing.assert_allclose(row_f, 79.5)
  np.testing.assert_allclose(col_f, 59.5)
  with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
    mat.world_to_cell(PAPER, jnp.zeros((4, 3)))


def test_centered_geometry_and_lookup():
  g = mat.centered_geometry(40, 30, 0.05)
  assert g.bounds == pytest.approx((-0.75, -1.0, 0.75, 1.0))
  assert g.origin == pytest.approx((-0.75, -1.0))
  assert mat.get_geometry(g) is g
  assert mat.get_geometry(g.to_dict()) == g
  assert mat.get_geometry() == PAPER
  assert hash(mat.get_geometry(PAPER.to_dict())) == hash(PAPER)
  shifted = mat.centered_geometry(2, 2, 1.0, center=(3.0, -1.0), flip_h=True, name="shifted")
  assert shifted.origin == (2.0, -2.0) and shifted.flip_h and shifted.name == "shifted"
  with pytest.raises(ValueError, match="unknown mat geometry 'nope'"):
    mat.get_geometry("nope")
  with pytest.raises(ValueError, match="colour"):
    mat.get_geometry({**PAPER.to_dict(), "colour": "red"})
  with pytest.raises(ValueError, match="cell"):
    mat.get_geometry({"name": "x", "rows": 2, "cols": 2})
  with pytest.raises(TypeError, match="preset name"):
    mat.get_geometry(3)


@pytest.mark.parametrize(
  "kwargs, field",
  [
    (dict(rows=0), "rows"),
    (dict(rows=2.5), "rows"),
    (dict(rows=True), "rows"),
    (dict(cols=-3), "cols"),
    (dict(cell=0.0), "cell"),
    (dict(cell=-0.01), "cell"),
    (dict(cell=float("nan")), "cell"),
    (dict(cell="big"), "cell"),
    (dict(origin=(0.0, 0.0, 0.0)), "origin"),
    (dict(origin=(0.0, float("inf"))), "origin"),
    (dict(flip_h="yes"), "flip_h"),
    (dict(name=""), "name"),
  ],
)
def test_geometry_validation(kwargs, field):
  args = dict(name="bad", rows=4, cols=3, cell=0.01) | kwargs
  with pytest.raises(ValueError, match=field):
    mat.MatGeometry(**args)


def test_validate_frames_names_the_file():
  mat.validate_frames(PAPER, (7, 160, 120), source="a.npz")
  mat.validate_frames(PAPER, np.zeros((160, 120)))
  with pytest.raises(ValueError, match=r"/data/s01/walk/pressure\.npz.*110x37.*motionpro_paper"):
    mat.validate_frames(PAPER, (5, 110, 37), source="/data/s01/walk/pressure.npz")
  with pytest.raises(ValueError, match="transposed"):
    mat.validate_frames(PAPER, (5, 120, 160), source="x.npz")
  with pytest.raises(ValueError, match="x.npz"):
    mat.validate_frames(PAPER, (160,), source="x.npz")
  with pytest.raises(ValueError, match="pressure"):
    mat.contact_labels(np.zeros((110, 37)), np.zeros((24, 3)), PAPER)


def test_window_cells():
  assert mat.window_cells(PAPER) == 6
  assert mat.window_cells(HEAD) == 6  # 0.075 / 0.01314 = 5.7, the authors' 6 x 6
  assert mat.window_cells(mat.centered_geometry(40, 30, 0.05)) == 2  # 1.5 rounds up
  assert mat.window_cells(PAPER, 0.0125 * 6.4) == 6
  assert mat.window_cells(PAPER, 0.001) == 1
  with pytest.raises(ValueError, match="window"):
    mat.window_cells(PAPER, 0.0)


# --- contact labels ------------------------------------------------------------------------------


def _labels_and_sums(geometry, frames, joints, **kw):
  window = kw.pop("window", 0.075)
  labels = mat.contact_labels(frames, joints, geometry, window=window, **kw)
  sums = mat.window_sum(frames, joints[..., :2], geometry, window=window)
  return np.asarray(labels), np.asarray(sums)


def test_window_is_exactly_6x6_cells_anywhere():
  ones = np.ones((160, 120), np.uint8)
  # Interior projections at centres, edges, quarter cells and random offsets.
  k = np.arange(10, 100, 7)
  frac = np.array([0.0, 0.25, 0.5, 0.75, 0.123, 0.987])
  u = (k[:, None] + frac[None, :]).ravel()
  xy = np.stack([-0.75 + u * 0.0125, -1.0 + (u[::-1] + 30) * 0.0125], -1)
  sums = np.asarray(mat.window_sum(ones, xy[None], PAPER))
  np.testing.assert_array_equal(sums, 36.0)


def test_window_edges_exact():
  """Half-open square: a centre at x - w/2 counts, one at x + w/2 does not (exact binary)."""
  w = 0.75  # 6 cells of 1/8 m
  x = 8 * 0.125 + 0.0625  # above the centre of cell 8 (a window edge falls on a centre)
  y = 4 * 0.125  # on the edge between rows 3 and 4
  frames = np.zeros((4, 16, 16), np.float32)
  frames[0, 4, 5] = 1.0  # centre 0.6875 = x - w/2: inside
  frames[1, 4, 11] = 1.0  # centre 1.4375 = x + w/2: outside
  frames[2, 1, 8] = 1.0  # rows: window [1, 7) around the edge y = 0.5
  frames[3, 7, 8] = 1.0
  joints = np.array([[x, y, 0.05]])[None].repeat(4, 0)
  labels, sums = _labels_and_sums(EXACT, frames, joints, window=w)
  np.testing.assert_array_equal(labels[:, 0], [True, False, True, False])
  np.testing.assert_array_equal(sums[:, 0], [1, 0, 1, 0])
  # Above a centre the window is the authors' [p - 3, p + 3) on both axes.
  ones = np.ones((16, 16), np.float32)
  rows, cols = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
  weights = (rows * 16 + cols).astype(np.float32)
  p = np.array([[8 * 0.125 + 0.0625, 6 * 0.125 + 0.0625]])
  got = float(mat.window_sum(weights, p, EXACT, window=w)[0])
  assert got == weights[3:9, 5:11].sum()
  assert float(mat.window_sum(ones, p, EXACT, window=w)[0]) == 36


def test_contact_rule_hand_cases():
  cases = []  # (frame, joint, expected)
  c = paper_center(80, 60)
  # One loaded cell 37 mm away (inside the 37.5 mm half-window) and 38 mm away (outside).
  for axis, sign, dist, expected in [
    (0, 1, 0.037, True),
    (0, 1, 0.038, False),
    (0, -1, 0.037, True),
    (0, -1, 0.038, False),
    (1, 1, 0.037, True),
    (1, -1, 0.038, False),
  ]:
    f = np.zeros((160, 120), np.uint8)
    f[80, 60] = 5
    j = np.array([c[0], c[1], 0.05])
    j[axis] += sign * dist
    cases.append((f, j, expected))
  loaded = np.zeros((160, 120), np.uint8)
  loaded[80, 60] = 200
  jc = np.array([c[0] + 0.003, c[1] + 0.004, 0.0])
  cases += [
    (loaded, jc + [0, 0, 0.16], False),  # too high
    (loaded, jc + [0, 0, 0.15], True),  # at tau2
    (loaded, jc + [0, 0, -0.02], True),  # a little below the floor still counts
    (np.zeros((160, 120), np.uint8), jc, False),  # nothing loaded
  ]
  frames = np.stack([f for f, _, _ in cases])
  joints = np.stack([j for _, j, _ in cases])[:, None]
  labels, _ = _labels_and_sums(PAPER, frames, joints)
  np.testing.assert_array_equal(labels[:, 0], [e for _, _, e in cases])


def test_contact_threshold_tau1():
  f = np.zeros((3, 160, 120), np.float32)
  f[0, 80, 60] = 0.5  # below tau1 = 1
  f[1, 80, 60], f[1, 81, 61] = 0.5, 0.5  # two cells reach it together
  f[2, 80, 60], f[2, 78, 62] = 3.0, 1.0
  j = np.broadcast_to(np.append(paper_center(80, 60) + 0.001, 0.1), (3, 1, 3))
  labels, sums = _labels_and_sums(PAPER, f, j)
  np.testing.assert_array_equal(labels[:, 0], [False, True, True])
  np.testing.assert_allclose(sums[:, 0], [0.5, 1.0, 4.0])
  labels5 = np.asarray(mat.contact_labels(f, j, PAPER, tau1=4.5))
  np.testing.assert_array_equal(labels5[:, 0], [False, False, False])
  labels4 = np.asarray(mat.contact_labels(f, j, PAPER, tau1=4.0))
  np.testing.assert_array_equal(labels4[:, 0], [False, False, True])


def test_contact_window_clipped_at_the_border_and_off_the_mat():
  ones = np.ones((160, 120), np.uint8)
  joints = np.array(
    [
      [*paper_center(0, 0), 0.0],  # corner cell: rows and cols [-3, 3) -> 3 x 3
      [*paper_center(159, 119), 0.0],  # far corner: [156, 162) -> 4 x 4
      [*paper_center(0, 60), 0.0],  # bottom edge: 3 x 6
      [-0.75, 0.0, 0.0],  # on the mat's edge (closed): 3 x 6
      [0.76, 0.0, 0.0],  # 1 cm off the mat: clipped window still holds 2 x 6 cells
    ]
  )
  labels, sums = _labels_and_sums(PAPER, ones, joints)
  np.testing.assert_array_equal(sums, [9, 16, 18, 18, 12])
  np.testing.assert_array_equal(labels, [True, True, True, True, False])


def _reference_contact(frames, joints, centres, geometry, tau1=1.0, tau2=0.15):
  """NumPy float64 reference of the documented rule, from independent cell centres."""
  n = mat.window_cells(geometry)
  half = n * geometry.cell / 2
  shift = 1e-3 * geometry.cell
  x0, y0, x1, y1 = geometry.bounds
  out = np.zeros(joints.shape[:-1], bool)
  for b, j in itertools.product(range(joints.shape[0]), range(joints.shape[1])):
    x, y, z = joints[b, j] - [shift, shift, 0]
    inside = (
      (centres[..., 0] >= x - half)
      & (centres[..., 0] < x + half)
      & (centres[..., 1] >= y - half)
      & (centres[..., 1] < y + half)
    )
    p = frames[b][inside].sum()
    on = x0 <= joints[b, j, 0] <= x1 and y0 <= joints[b, j, 1] <= y1
    out[b, j] = on and p >= tau1 and z <= tau2
  return out


@pytest.mark.parametrize(
  "geometry, centre_fn", [(PAPER, paper_center), (HEAD, head_center)], ids=["paper", "code_head"]
)
def test_contact_matches_reference_on_random_frames(geometry, centre_fn):
  rng = np.random.default_rng(3)
  h, w = geometry.shape
  frames = ((rng.random((6, h, w)) < 0.02) * rng.integers(1, 256, (6, h, w))).astype(np.uint8)
  # Projections kept 0.1 cell away from the window's edges (the rule is exact, float32 is not).
  frac = rng.choice([0.15, 0.3, 0.7, 0.85], size=(6, 24, 2)) + rng.uniform(-0.05, 0.05, (6, 24, 2))
  cells = rng.integers(-2, [w + 2, h + 2], size=(6, 24, 2))
  x0, y0 = geometry.origin
  xy = np.array([x0, y0]) + (cells + frac) * geometry.cell
  z = rng.uniform(0.0, 0.3, (6, 24, 1))
  joints = np.concatenate([xy, z], -1)
  r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  expected = _reference_contact(frames.astype(np.float64), joints, centre_fn(r, c), geometry)
  got = np.asarray(mat.contact_labels(frames, joints.astype(np.float32), geometry))
  assert expected.any() and not expected.all()
  np.testing.assert_array_equal(got, expected)


def test_contact_flipped_geometry_single_cell():
  f = np.zeros((110, 37), np.uint8)
  f[10, 5] = 9
  x, y = head_center(10, 5)
  joints = np.array([[x + 0.002, y - 0.003, 0.1], [x + 0.05, y, 0.1], [x, y + 0.05, 0.1]])
  labels, sums = _labels_and_sums(HEAD, f, joints)
  np.testing.assert_array_equal(labels, [True, False, False])
  np.testing.assert_array_equal(sums, [9, 0, 0])


def test_contact_leading_dims_jit_and_vmap():
  rng = np.random.default_rng(4)
  frames = ((rng.random((2, 3, 160, 120)) < 0.05) * 4).astype(np.uint8)
  joints = np.concatenate(
    [rng.uniform([-0.8, -1.05], [0.8, 1.05], (2, 3, 24, 2)), rng.uniform(0, 0.3, (2, 3, 24, 1))],
    -1,
  ).astype(np.float32)
  full = mat.contact_labels(frames, joints, PAPER)
  assert full.shape == (2, 3, 24) and full.dtype == jnp.bool_
  per = jax.vmap(jax.vmap(lambda f, j: mat.contact_labels(f, j, PAPER)))(frames, joints)
  np.testing.assert_array_equal(full, per)
  # One joint set broadcast against a batch of frames, and a name for the geometry.
  shared = mat.contact_labels(frames[0], joints[0, 0], "motionpro_paper")
  np.testing.assert_array_equal(shared[0], full[0, 0])
  with pytest.raises(ValueError, match="broadcast"):
    mat.contact_labels(frames, joints[:, :2], PAPER)
  with pytest.raises(ValueError, match="J, 3"):
    mat.contact_labels(frames, joints[..., :2], PAPER)


# --- centre of pressure, load --------------------------------------------------------------------


def test_center_of_pressure_hand_frames():
  f = np.zeros((4, 160, 120), np.uint8)
  f[0, 10, 20] = 7
  f[1, 0, 0], f[1, 159, 119] = 1, 3
  f[2, 50, 30], f[2, 50, 40], f[2, 60, 30] = 2, 2, 4
  cop, valid = mat.center_of_pressure(f, PAPER, return_valid=True)
  np.testing.assert_allclose(cop[0], paper_center(10, 20), atol=1e-6)
  np.testing.assert_allclose(
    cop[1], (paper_center(0, 0) + 3 * paper_center(159, 119)) / 4, atol=1e-6
  )
  np.testing.assert_allclose(
    cop[2],
    (2 * paper_center(50, 30) + 2 * paper_center(50, 40) + 4 * paper_center(60, 30)) / 8,
    atol=1e-6,
  )
  assert np.all(np.isnan(np.asarray(cop[3])))
  np.testing.assert_array_equal(valid, [True, True, True, False])
  # Flipped geometry: a single raw cell's CoP is that cell's centre.
  g = np.zeros((2, 3, 110, 37), np.float32)
  g[1, 2, 100, 3] = 0.5
  cop_h = mat.center_of_pressure(g, HEAD)
  assert cop_h.shape == (2, 3, 2)
  np.testing.assert_allclose(cop_h[1, 2], head_center(100, 3), atol=1e-6)


def test_center_of_pressure_random_and_gradient():
  rng = np.random.default_rng(5)
  f = rng.random((3, 110, 37)).astype(np.float32) * (rng.random((3, 110, 37)) < 0.1)
  r, c = np.meshgrid(np.arange(110), np.arange(37), indexing="ij")
  centres = head_center(r, c)
  ref = np.einsum("bhw,hwk->bk", f, centres) / f.sum((1, 2))[:, None]
  np.testing.assert_allclose(mat.center_of_pressure(f, HEAD), ref, atol=1e-5)
  # d cop_x / d p[r, c] = (x_c - cop_x) / total; the empty frame's gradient is 0, not NaN.
  frames = jnp.asarray(np.stack([f[0], np.zeros_like(f[0])]))
  grad = jax.grad(lambda p: jnp.nansum(mat.center_of_pressure(p, HEAD)[..., 0]))(frames)
  np.testing.assert_allclose(grad[0], (centres[..., 0] - ref[0, 0]) / f[0].sum(), atol=1e-5)
  np.testing.assert_array_equal(grad[1], 0.0)


def test_load():
  full = np.full((2, 160, 120), 255, np.uint8)
  full[1] = 0
  full[1, 3, 4] = 10
  np.testing.assert_allclose(mat.total_force(full, PAPER), [255 * 19200 * 0.25, 2.5])
  np.testing.assert_allclose(mat.total_force(full, PAPER, calibration=1.0), [255 * 19200, 10.0])
  with pytest.raises(ValueError, match="motionpro_code_head"):
    mat.total_force(full, HEAD)


# --- support polygon -----------------------------------------------------------------------------


def _hull_int(pts):
  """Andrew's monotone chain on integer points, CCW, no collinear vertices, starting at the
  lowest-y then lowest-x point. An independent reference: it sorts all points."""
  pts = sorted(set(map(tuple, pts)))
  if len(pts) <= 1:
    return pts

  def cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

  lower, upper = [], []
  for p in pts:
    while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
      lower.pop()
    lower.append(p)
  for p in reversed(pts):
    while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
      upper.pop()
    upper.append(p)
  hull = lower[:-1] + upper[:-1]
  start = min(range(len(hull)), key=lambda i: (hull[i][1], hull[i][0]))
  return hull[start:] + hull[:start]


def _reference_polygons(frames, geometry, threshold=1.0):
  """Per frame: the hull's vertices as world xy (float64), from `cell_centers`."""
  centres = np.asarray(mat.cell_centers(geometry), np.float64)[..., :2]
  out = []
  for f in frames.reshape(-1, *geometry.shape):
    world = centres[f >= threshold]
    ij = np.rint((world - geometry.origin) / geometry.cell - 0.5).astype(int)
    hull = np.array(_hull_int(ij), float).reshape(-1, 2)
    out.append(np.array(geometry.origin) + (hull + 0.5) * geometry.cell)
  return out


def _check_polygons(points, valid, refs):
  points, valid = np.asarray(points), np.asarray(valid)
  points, valid = points.reshape(-1, *points.shape[-2:]), valid.reshape(-1, valid.shape[-1])
  for b, ref in enumerate(refs):
    n = len(ref)
    assert valid[b].sum() == n and valid[b, :n].all(), (b, valid[b].sum(), n)
    np.testing.assert_allclose(points[b, :n], ref, atol=1e-6, err_msg=f"frame {b}")
    pad = points[b, n:]
    np.testing.assert_array_equal(pad, np.broadcast_to(points[b, :1], pad.shape))


def test_support_polygon_matches_references_on_random_frames():
  rng = np.random.default_rng(6)
  density = rng.uniform(0.0003, 0.03, (24, 1, 1))
  frames = (rng.random((24, 160, 120)) < density) * rng.integers(1, 256, (24, 160, 120))
  frames = frames.astype(np.uint8)
  # A digital disc (many hull vertices) and a blob made of two feet.
  r, c = np.meshgrid(np.arange(160), np.arange(120), indexing="ij")
  frames[0] = ((r - 80) ** 2 + (c - 60) ** 2 <= 59**2) * 9
  frames[1] = (
    ((r - 40) ** 2 / 100 + (c - 40) ** 2 / 16 <= 1)
    | ((r - 70) ** 2 / 100 + (c - 70) ** 2 / 16 <= 1)
  ) * 50
  points, valid = mat.support_polygon(frames, PAPER)
  assert points.shape == (24, mat.max_hull_vertices(160, 120), 2) == (24, 95, 2)
  refs = _reference_polygons(frames, PAPER)
  _check_polygons(points, valid, refs)
  assert max(len(p) for p in refs) >= 40  # the disc
  centres = np.asarray(mat.cell_centers(PAPER))[..., :2]
  for b in range(24):
    pts = centres[frames[b] >= 1]
    ours = np.asarray(points[b])[np.asarray(valid[b])]
    hull = ConvexHull(pts)
    # scipy keeps some collinear points as vertices; the areas agree and ours are a subset.
    x, y = ours[:, 0], ours[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert area == pytest.approx(hull.volume, rel=1e-5)  # positive: counter-clockwise
    ref_set = {tuple(v) for v in np.round(pts[hull.vertices], 6)}
    assert {tuple(v) for v in np.round(ours, 6)} <= ref_set


def test_support_polygon_degenerate_hulls_and_threshold():
  f = np.zeros((8, 110, 37), np.uint8)
  f[1, 50, 20] = 3  # one cell
  f[2, 50, 10:30] = 3  # a row segment
  f[3, 20:60, 7] = 3  # a column segment
  idx = np.arange(15)
  f[4, 10 + 2 * idx, 3 + idx] = 3  # a diagonal
  f[5, 5, 5], f[5, 6, 6] = 3, 3  # two cells
  f[6, 30:40, 10:20] = 1  # a block below the threshold of 2 ...
  f[6, 35, 15] = 2  # ... but for one cell
  f[7] = 4  # everything
  points, valid = mat.support_polygon(f, HEAD, threshold=2.0)
  np.testing.assert_array_equal(np.asarray(valid).sum(-1), [0, 1, 2, 2, 2, 2, 1, 4])
  np.testing.assert_array_equal(points[0], 0.0)
  _check_polygons(points, valid, _reference_polygons(f, HEAD, threshold=2.0))
  np.testing.assert_allclose(points[1, 0], head_center(50, 20), atol=1e-6)
  corners = [head_center(109, 36), head_center(109, 0), head_center(0, 0), head_center(0, 36)]
  np.testing.assert_allclose(points[7, :4], corners, atol=1e-6)


def test_support_polygon_exhaustive_small_grids():
  """Every subset of a 3 x 3 and a 4 x 4 grid; the vertex bound is reached and exact."""
  for n, expected_max in [(3, 6), (4, 8)]:
    g = mat.MatGeometry(f"grid{n}", n, n, 0.5, origin=(-1.0, 2.0), flip_h=n == 3)
    bits = (np.arange(2 ** (n * n))[:, None] >> np.arange(n * n)) & 1
    frames = bits.reshape(-1, n, n).astype(np.uint8)
    points, valid = mat.support_polygon(frames, g)
    assert mat.max_hull_vertices(n, n) == expected_max == points.shape[1]
    assert int(np.asarray(valid).sum(-1).max()) == expected_max
    sample = frames if n < 4 else frames[::7]
    p_s, v_s = (points, valid) if n < 4 else (points[::7], valid[::7])
    _check_polygons(p_s, v_s, _reference_polygons(sample, g))


def test_max_hull_vertices_small_cases():
  assert mat.max_hull_vertices(1, 1) == 1
  assert mat.max_hull_vertices(1, 5) == 2
  assert mat.max_hull_vertices(2, 2) == 4
  assert mat.max_hull_vertices(160, 120) == 95
  assert mat.max_hull_vertices(110, 37) <= 2 * 37


def test_support_polygon_leading_dims_vmap_and_truncation():
  rng = np.random.default_rng(7)
  frames = ((rng.random((2, 3, 16, 16)) < 0.2) * 5).astype(np.uint8)
  points, valid = mat.support_polygon(frames, EXACT)
  k = mat.max_hull_vertices(16, 16)
  assert points.shape == (2, 3, k, 2) and valid.shape == (2, 3, k)
  vp, vv = jax.vmap(lambda f: mat.support_polygon(f, EXACT))(frames)
  np.testing.assert_array_equal(vp, points)
  np.testing.assert_array_equal(vv, valid)
  _check_polygons(points, valid, _reference_polygons(frames, EXACT))
  short, short_valid = mat.support_polygon(frames, EXACT, max_vertices=3)
  assert short.shape == (2, 3, 3, 2)
  np.testing.assert_array_equal(short, points[..., :3, :])
  np.testing.assert_array_equal(short_valid, valid[..., :3])


# --- point to polygon distance -------------------------------------------------------------------


SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def test_point_polygon_distance_hand_cases():
  xy = np.array(
    [[0.5, 0.5], [1.0, 0.3], [0.0, 0.0], [2.0, 0.5], [2.0, 2.0], [-0.3, -0.4], [0.5, -0.25]]
  )
  expected = [0.0, 0.0, 0.0, 1.0, np.sqrt(2.0), 0.5, 0.25]
  valid = np.ones(4, bool)
  np.testing.assert_allclose(mat.point_polygon_distance(xy, SQUARE, valid), expected, atol=1e-6)
  # Clockwise order, and padding slots in between (any valid mask, slot order kept).
  cw = SQUARE[::-1]
  np.testing.assert_allclose(mat.point_polygon_distance(xy, cw, valid), expected, atol=1e-6)
  padded = np.array([SQUARE[0], [9.0, 9.0], SQUARE[1], SQUARE[2], [7.0, -7.0], SQUARE[3]])
  pmask = np.array([True, False, True, True, False, True])
  np.testing.assert_allclose(mat.point_polygon_distance(xy, padded, pmask), expected, atol=1e-6)


def test_point_polygon_distance_degenerate_and_empty():
  pts = np.array(
    [
      [[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]],  # one vertex
      [[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]],  # a segment
      [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
    ]
  )  # empty
  valid = np.array([[True, False, False], [True, True, False], [False, False, False]])
  xy = np.array([[[1.0, 4.0]], [[1.0, 0.0]], [[0.0, 0.0]]])
  xy = np.broadcast_to(xy, (3, 4, 2)).copy()
  xy[1] = [[1.0, 0.0], [1.0, -0.5], [3.0, 0.0], [-3.0, 4.0]]
  dist, ok = mat.point_polygon_distance(xy, pts[:, None], valid[:, None], return_valid=True)
  np.testing.assert_allclose(dist[0], 3.0, atol=1e-6)
  np.testing.assert_allclose(dist[1], [0.0, 0.5, 1.0, 5.0], atol=1e-6)
  assert np.all(np.isnan(np.asarray(dist[2])))
  np.testing.assert_array_equal(ok, [[True] * 4, [True] * 4, [False] * 4])


def test_point_polygon_distance_gradient_and_support_polygon_round_trip():
  valid = np.ones(4, bool)
  g = jax.grad(lambda p: mat.point_polygon_distance(p, SQUARE, valid))
  np.testing.assert_allclose(g(jnp.array([2.0, 0.5])), [1.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(g(jnp.array([-1.0, -1.0])), [-(0.5**0.5), -(0.5**0.5)], atol=1e-6)
  np.testing.assert_array_equal(g(jnp.array([0.5, 0.5])), 0.0)
  np.testing.assert_array_equal(g(jnp.array([1.0, 0.5])), 0.0)  # on the boundary
  empty = jax.grad(lambda p: jnp.nan_to_num(mat.point_polygon_distance(p, SQUARE, ~valid)))
  np.testing.assert_array_equal(empty(jnp.array([2.0, 0.5])), 0.0)
  # Every loaded cell centre lies in its frame's support polygon; far points match a reference.
  rng = np.random.default_rng(8)
  frames = ((rng.random((2, 3, 16, 16)) < 0.15) * 3).astype(np.uint8)  # the shape compiled above
  points, pvalid = (a.reshape(6, *a.shape[2:]) for a in mat.support_polygon(frames, EXACT))
  centres = np.asarray(mat.cell_centers(EXACT))[..., :2].reshape(1, -1, 2)
  d = np.asarray(mat.point_polygon_distance(centres, points[:, None], pvalid[:, None]))
  loaded = frames.reshape(6, -1) >= 1
  assert np.all(d[loaded] <= 1e-6) and np.all(d >= 0)
  far = rng.uniform(-1.0, 3.0, (6, 50, 2))
  got = np.asarray(mat.point_polygon_distance(far, points[:, None], pvalid[:, None]))
  for b in range(6):
    poly = np.asarray(points[b])[np.asarray(pvalid[b])]
    hull = ConvexHull(poly)
    for p, dist in zip(far[b], got[b]):
      if np.all(hull.equations[:, :2] @ p + hull.equations[:, 2] <= 1e-9):
        assert dist == 0.0
      else:
        a, bb = poly, np.roll(poly, -1, axis=0)
        t = np.clip(np.sum((p - a) * (bb - a), -1) / np.sum((bb - a) ** 2, -1), 0, 1)
        ref = np.min(np.linalg.norm(p - a - t[:, None] * (bb - a), axis=-1))
        assert dist == pytest.approx(ref, abs=1e-6)


def test_nearest_point_on_polygon():
  square = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [9.0, 9.0]])
  valid = jnp.array([True, True, True, True, False])  # the last slot is padding
  xy = jnp.array([[0.3, 0.6], [2.0, 0.5], [2.0, 2.0], [-1.0, 0.25]])
  got = mat.nearest_point_on_polygon(
    xy, jnp.broadcast_to(square, (4, 5, 2)), jnp.broadcast_to(valid, (4, 5))
  )
  np.testing.assert_allclose(
    np.asarray(got), [[0.3, 0.6], [1.0, 0.5], [1.0, 1.0], [0.0, 0.25]], atol=1e-6
  )
  # consistent with the distance
  d = mat.point_polygon_distance(xy, square, valid)
  np.testing.assert_allclose(
    np.asarray(d), np.linalg.norm(np.asarray(xy - got), axis=-1), atol=1e-6
  )
