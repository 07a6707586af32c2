"""frappe_jax.viz: what each figure draws, checked on the rendered pixels and the artists' data."""

import json

import matplotlib
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import proj3d

from frappe_jax import body, mat, viz

DPI = 80
PLAIN = mat.MatGeometry("plain", 20, 15, 0.05, origin=(-0.375, -0.5))
# Both flips and an off-centre origin: raw cell (r, c) lies at oriented (19 - r, 14 - c).
FLIPPED = mat.MatGeometry("flipped", 20, 15, 0.05, origin=(0.3, -0.2), flip_h=True, flip_v=True)
HOT = (2, 3)  # the most loaded raw cell


def oriented_center(geometry, r, c):
  """World xy of raw cell (r, c), from the stated convention of frappe_jax.mat.geometry (not from its code)."""
  i = geometry.rows - 1 - r if geometry.flip_v else r
  k = geometry.cols - 1 - c if geometry.flip_h else c
  return np.array(
    [geometry.origin[0] + (k + 0.5) * geometry.cell, geometry.origin[1] + (i + 0.5) * geometry.cell]
  )


def ramp_frame(geometry):
  """One clear maximum at HOT and a 7 x 5 ramp of 35 distinct readings elsewhere."""
  f = np.zeros(geometry.shape, np.uint8)
  f[10:15, 5:12] = 5 + 5 * np.arange(35).reshape(5, 7)
  f[HOT] = 255
  return f


def axes(projection=None):
  fig = Figure(figsize=(4.0, 4.0), dpi=DPI)
  FigureCanvasAgg(fig)
  return fig.add_subplot(projection=projection)


def render(fig):
  """RGB pixels (row 0 at the top) and a function from display coords to (row, col)."""
  fig.canvas.draw()
  rgba = np.asarray(fig.canvas.buffer_rgba())
  height = rgba.shape[0]
  return rgba[..., :3].astype(int), lambda xy: (
    height - np.asarray(xy)[..., 1],
    np.asarray(xy)[..., 0],
  )


def pixels_of(rgb, color, region=None, tol=3):
  """(rows, cols) of the pixels of ``color`` (a matplotlib colour), optionally in a bbox."""
  want = np.round(np.asarray(to_rgb(color)) * 255).astype(int)
  hit = np.all(np.abs(rgb - want) <= tol, axis=-1)
  if region is not None:
    # Strictly inside the bbox: its border pixels hold the axes frame.
    h = rgb.shape[0]
    keep = np.zeros_like(hit)
    keep[
      int(h - region.y1) + 1 : int(h - region.y0) - 1, int(region.x0) + 1 : int(region.x1) - 1
    ] = True
    hit &= keep
  return np.nonzero(hit)


@pytest.mark.parametrize("geometry", [PLAIN, FLIPPED], ids=lambda g: g.name)
def test_heatmap_cells_and_cop_are_where_they_lie_in_the_world(geometry):
  frame = ramp_frame(geometry)
  ax = axes()
  fig = viz.plot_pressure(frame, geometry, ax=ax)
  assert fig is ax.figure
  rgb, to_pixel = render(fig)

  # The hottest colour appears only inside the most loaded cell's world rectangle, and fills it.
  centre = oriented_center(geometry, *HOT)
  half = geometry.cell / 2
  corners = ax.transData.transform([centre - half, centre + half])
  rows, cols = to_pixel(corners)
  r_lo, r_hi, c_lo, c_hi = rows.min(), rows.max(), cols.min(), cols.max()
  image = ax.images[0]
  assert image.cmap(1.0) == matplotlib.colormaps[viz.PRESSURE_CMAP](1.0)
  hr, hc = pixels_of(rgb, image.cmap(1.0), ax.bbox, tol=2)
  assert hr.size >= 0.8 * (r_hi - r_lo) * (c_hi - c_lo)
  assert np.all((hr >= r_lo - 1) & (hr <= r_hi + 1) & (hc >= c_lo - 1) & (hc <= c_hi + 1))

  # The ramp's lowest and highest cells lie in their world rectangles too; an unloaded cell is
  # ZERO_COLOR, apart from the lightest reading's colour.
  for r, c in ((10, 5), (14, 11), (0, 0)):
    level = image.cmap(image.norm(frame[r, c])) if frame[r, c] else to_rgb(viz.ZERO_COLOR)
    pr, pc = to_pixel(ax.transData.transform(oriented_center(geometry, r, c)))
    assert np.all(np.abs(rgb[int(pr), int(pc)] - np.round(np.asarray(level[:3]) * 255)) <= 2)
  assert sum(image.cmap(image.norm(1.0))[:3]) > 0.2  # a reading of 1 is visibly not black

  # At least 20 distinct colours on the mat.
  inside = rgb[
    int(fig.bbox.height - ax.bbox.y1) + 2 : int(fig.bbox.height - ax.bbox.y0) - 2,
    int(ax.bbox.x0) + 2 : int(ax.bbox.x1) - 2,
  ]
  assert len(np.unique(inside.reshape(-1, 3), axis=0)) >= 20

  # The default CoP marker sits at the reading-weighted mean of the cell centres (NumPy here).
  r_idx, c_idx = np.meshgrid(np.arange(geometry.rows), np.arange(geometry.cols), indexing="ij")
  centres = np.stack(
    [oriented_center(geometry, a, b) for a, b in zip(r_idx.ravel(), c_idx.ravel())]
  )
  w = frame.ravel().astype(float)
  cop = (centres * w[:, None]).sum(0) / w.sum()
  want_r, want_c = to_pixel(ax.transData.transform(cop))
  cr, cc = pixels_of(rgb, viz.COP_COLOR, ax.bbox)
  assert cr.size > 10
  assert abs(cr.mean() - want_r) <= 2 and abs(cc.mean() - want_c) <= 2


def test_contact_joints_drawn_by_label():
  frame = ramp_frame(PLAIN)
  points = np.zeros((10, 3))
  points[:, 0] = np.linspace(-0.3, 0.3, 10)
  points[:, 1] = 0.35
  points[:, 2] = 0.05
  labels = np.zeros(10)
  labels[[2, 7]] = 1
  ax = axes()
  fig = viz.plot_pressure(
    frame, PLAIN, ax=ax, cop=np.array([0.0, -0.4]), contact_points=points, contact=labels
  )
  rgb, to_pixel = render(fig)
  want_r, want_c = to_pixel(ax.transData.transform(points[:, :2]))
  gr, gc = pixels_of(rgb, viz.CONTACT_COLOR, ax.bbox)
  # Filled discs at exactly the in-contact joints.
  near = np.hypot(gr[:, None] - want_r, gc[:, None] - want_c) <= 5
  assert np.all(near.any(1))
  assert set(np.nonzero(near.any(0))[0]) == {2, 7}
  # Rings around the others: white pixels near each, none at the ring's centre.
  wr, wc = pixels_of(rgb, viz.NO_CONTACT_COLOR, ax.bbox, tol=30)
  for j in set(range(10)) - {2, 7}:
    d = np.hypot(wr - want_r[j], wc - want_c[j])
    assert np.any((d >= 2) & (d <= 6)) and not np.any(d < 1.5)
  # The explicit CoP is drawn where it was given.
  cr, cc = pixels_of(rgb, viz.COP_COLOR, ax.bbox)
  pr, pc = to_pixel(ax.transData.transform([0.0, -0.4]))
  assert abs(cr.mean() - pr) <= 2 and abs(cc.mean() - pc) <= 2


def test_empty_frame_has_no_cop_marker():
  ax = axes()
  viz.plot_pressure(np.zeros(PLAIN.shape), PLAIN, ax=ax)
  assert not ax.lines  # NaN CoP: nothing drawn


def test_skeleton_joints_project_to_their_pixels():
  rng = np.random.default_rng(0)
  pred = rng.uniform([-0.4, -0.3, 0.05], [0.4, 0.3, 1.7], size=(24, 3))
  gt = pred + np.array([0.05, 0.02, -0.03])
  ax = axes("3d")
  fig = viz.plot_skeleton(pred, gt, parents=None, ax=ax, elev=20.0, azim=-60.0)
  rgb, to_pixel = render(fig)
  legend = ax.get_legend().get_window_extent()

  def expected(joints):
    xs, ys, _ = proj3d.proj_transform(*joints.T, ax.get_proj())
    return to_pixel(ax.transData.transform(np.column_stack([xs, ys])))

  pr_want, pc_want = expected(pred)
  for joints, color, occluders in ((pred, viz.PRED_COLOR, None), (gt, viz.GT_COLOR, pred)):
    want_r, want_c = expected(joints)
    r, c = pixels_of(rgb, color, ax.bbox, tol=8)
    in_legend = (
      (c >= legend.x0 - 2)
      & (c <= legend.x1 + 2)
      & (r >= fig.bbox.height - legend.y1 - 2)
      & (r <= fig.bbox.height - legend.y0 + 2)
    )
    r, c = r[~in_legend], c[~in_legend]
    d = np.hypot(r[:, None] - want_r, c[:, None] - want_c)
    # Every marker pixel belongs to a joint, and every visible joint has its marker.
    assert np.all(d.min(1) <= 4.0)
    hidden = np.zeros(len(joints), bool)
    if occluders is not None:  # predicted markers are drawn over ground-truth ones
      hidden = np.hypot(want_r[:, None] - pr_want, want_c[:, None] - pc_want).min(1) <= 5
    assert np.all(d.min(0)[~hidden] <= 1.5)
  # Equal aspect: the three axis ranges are equal, the floor at z = 0 is in view.
  spans = [np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())]
  np.testing.assert_allclose(spans, spans[0])
  assert ax.get_zlim()[0] <= 0.0


def test_skeleton_bones_and_mesh():
  joints = np.zeros((24, 3))
  joints[:, 2] = np.linspace(0.1, 1.6, 24)
  verts = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.2, 0.5]])
  ax = axes("3d")
  viz.plot_skeleton(joints, vertices=verts, faces=np.array([[0, 1, 2]]), ax=ax)
  bones = [line for line in ax.lines if line.get_linestyle() != "None"]
  assert len(bones) == 23  # one per non-root joint of SMPL's tree
  z = bones[0].get_data_3d()[2]
  np.testing.assert_allclose(z, joints[[body.SMPL_PARENTS[1], 1], 2])
  assert len(ax.collections) == 2  # floor and mesh
  ax = axes("3d")
  viz.plot_skeleton(None, joints, parents=None, ax=ax, labels=("unused", "rest"))
  (dots,) = ax.lines
  assert dots.get_label() == "rest" and dots.get_color() == viz.GT_COLOR


def test_root_height_lines_hold_the_inputs():
  t = 40
  rng = np.random.default_rng(1)
  pred = rng.normal(size=(t, 24, 3))
  gt = rng.normal(size=t)
  mask = np.ones(t, bool)
  mask[35:] = False
  ax = axes()
  viz.plot_root_height(pred, gt, fps=20, mask=mask, ax=ax)
  x0, y0 = ax.lines[0].get_data()
  x1, y1 = ax.lines[1].get_data()
  np.testing.assert_allclose(x0, np.arange(t) / 20)
  np.testing.assert_allclose(x1, x0)
  np.testing.assert_allclose(y0[:35], pred[:35, 0, 2])
  np.testing.assert_allclose(y1[:35], gt[:35])
  assert np.all(np.isnan(y0[35:])) and np.all(np.isnan(y1[35:]))
  # One series alone, with its own legend entry and colour.
  ax = axes()
  viz.plot_root_height(None, gt, ax=ax, labels=("unused", "pelvis"))
  (line,) = ax.lines
  np.testing.assert_allclose(line.get_data()[1], gt)
  assert line.get_label() == "pelvis" and line.get_color() == viz.GT_COLOR


def test_trajectory_lines_markers_and_mat_outline():
  t = 30
  ang = np.linspace(0, np.pi, t)
  gt = np.stack([0.5 * np.cos(ang), 0.5 * np.sin(ang), np.full(t, 0.9)], -1)
  pred = np.repeat(gt[:, None], 24, axis=1) + 0.01
  ax = axes()
  viz.plot_trajectory(pred, gt, geometry=PLAIN, ax=ax)
  np.testing.assert_allclose(np.column_stack(ax.lines[0].get_data()), pred[:, 0, :2])
  np.testing.assert_allclose(np.column_stack(ax.lines[1].get_data()), gt[:, :2])
  starts_ends = np.concatenate([c.get_offsets() for c in ax.collections])
  np.testing.assert_allclose(starts_ends, [pred[0, 0, :2], pred[-1, 0, :2], gt[0, :2], gt[-1, :2]])
  (outline,) = ax.patches
  np.testing.assert_allclose(outline.get_bbox().bounds, (-0.375, -0.5, 0.75, 1.0))
  assert ax.get_aspect() == 1.0
  ax = axes()
  viz.plot_trajectory(gt[:, :2], None, ax=ax, mask=np.arange(t) >= 5, labels=("CoP", "unused"))
  (line,) = ax.lines
  assert line.get_label() == "CoP" and line.get_color() == viz.PRED_COLOR
  assert np.all(np.isnan(line.get_data()[0][:5]))
  np.testing.assert_allclose(ax.collections[0].get_offsets(), [gt[5, :2]])  # first valid frame


def test_steady_root_height_and_trajectory_show_no_float_noise():
  # A standing pelvis: 0.9389902 m with 1e-8 m of float noise. Matplotlib's default axis would
  # zoom into the noise and label it "1e-8 + 9.389902e-1".
  t = 60
  noise = 1e-8 * np.random.default_rng(3).standard_normal(t)
  height = 0.9389902 + noise
  ax = axes()
  viz.plot_root_height(None, height, ax=ax)
  ax.figure.canvas.draw()
  assert ax.yaxis.get_offset_text().get_text() == ""
  lo, hi = ax.get_ylim()
  assert hi - lo >= viz.MIN_SPAN_M and lo < 0.9389902 < hi
  ticks = [float(tick.get_text().replace("\u2212", "-")) for tick in ax.get_yticklabels()]
  assert all(abs(v - 0.94) < 0.2 for v in ticks)  # plain heights in metres
  xy = np.stack([1.2345678 + noise, -0.4321 + noise], -1)
  ax = axes()
  viz.plot_trajectory(xy, None, ax=ax)
  ax.figure.canvas.draw()
  assert ax.xaxis.get_offset_text().get_text() == ax.yaxis.get_offset_text().get_text() == ""
  assert min(np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim())) >= viz.MIN_SPAN_M


LOG = [
  {
    "kind": "train",
    "step": 0,
    "time": 0.1,
    "loss": 4.0,
    "loss/pose": 1.0,
    "loss/joints3d": 2.0,
    "loss/proj2d": 0.5,
    "loss/trans": 0.3,
    "loss/contact": 0.2,
    "grad_norm": 3.0,
    "lr": 5e-5,
    "nonfinite": 0,
    "steps_per_s": 2.0,
  },
  {
    "kind": "train",
    "step": 10,
    "time": 1.1,
    "loss": 2.0,
    "loss/pose": 0.5,
    "loss/joints3d": 1.0,
    "loss/proj2d": 0.25,
    "loss/trans": 0.1,
    "loss/contact": None,
    "grad_norm": 2.0,
    "lr": 5e-5,
    "nonfinite": 1,
    "steps_per_s": 2.1,
    "future_key": "ignored",
  },
  {
    "kind": "eval",
    "step": 10,
    "time": 1.5,
    "val/loss": 2.5,
    "val/pose": 0.6,
    "val/mpjpe": 120.0,
    "val/gtraj": None,
    "val/pa_mpjpe": 80.0,
    "lr_scale": 1.0,
  },
  {
    "kind": "train",
    "step": 20,
    "time": 2.1,
    "loss": 1.0,
    "loss/pose": 0.25,
    "loss/joints3d": 0.5,
    "loss/proj2d": 0.1,
    "loss/trans": 0.05,
    "loss/contact": 0.1,
    "grad_norm": 1.0,
    "lr": 2.5e-5,
    "nonfinite": 1,
    "steps_per_s": 2.2,
  },
  {
    "kind": "eval",
    "step": 20,
    "time": 2.5,
    "val/loss": 1.5,
    "val/pose": 0.4,
    "val/mpjpe": 100.0,
    "val/gtraj": None,
    "val/pa_mpjpe": 70.0,
    "lr_scale": 0.5,
  },
]


def lines_by_key(ax):
  """``{log key: (N, 2) data}`` of the lines of a training-curves panel (the key is the gid)."""
  return {line.get_gid(): np.column_stack(line.get_data()) for line in ax.lines}


def labels_by_key(ax):
  return {line.get_gid(): line.get_label() for line in ax.lines}


def test_training_curves_from_jsonl(tmp_path):
  path = tmp_path / "train.jsonl"
  path.write_text("\n".join(json.dumps(r) for r in LOG) + "\n\n")
  fig = viz.plot_training_curves(path, path=tmp_path / "curves.png", title="run")
  assert fig.get_suptitle() == "run"
  assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  loss, terms, metrics, lr = fig.axes
  got = lines_by_key(loss)
  np.testing.assert_allclose(got["loss"], [[0, 4.0], [10, 2.0], [20, 1.0]])
  np.testing.assert_allclose(got["val/loss"], [[10, 2.5], [20, 1.5]])
  assert loss.get_yscale() == "log"
  got = lines_by_key(terms)
  assert set(got) == {
    "loss/pose",
    "loss/joints3d",
    "loss/proj2d",
    "loss/trans",
    "loss/contact",
    "val/pose",
  }
  np.testing.assert_allclose(got["loss/contact"], [[0, 0.2], [20, 0.1]])  # the null is skipped
  np.testing.assert_allclose(got["val/pose"], [[10, 0.6], [20, 0.4]])
  pose = {ln.get_gid(): ln for ln in terms.lines}
  assert pose["val/pose"].get_color() == pose["loss/pose"].get_color()
  got = lines_by_key(metrics)
  assert set(got) == {"val/mpjpe", "val/pa_mpjpe"}  # val/gtraj is null throughout; no loss term
  np.testing.assert_allclose(got["val/mpjpe"], [[10, 120.0], [20, 100.0]])
  np.testing.assert_allclose(lines_by_key(lr)["lr"], [[0, 5e-5], [10, 5e-5], [20, 2.5e-5]])


def test_training_curves_speak_plainly_and_keep_legends_off_the_data():
  from frappe_jax import metrics

  log = LOG + [{"kind": "eval", "step": 30, "val/lower_pa_mpjpe": 50.0, "val/accel": 9.0}]
  fig = viz.plot_training_curves(log, names=metrics.NAMES, units=metrics.UNITS)
  loss, terms, panel, lr = fig.axes
  assert labels_by_key(loss) == {"loss": "training", "val/loss": "validation"}
  assert labels_by_key(terms)["loss/joints3d"] == "3D joints"
  assert labels_by_key(terms)["val/pose"] == "pose (validation)"
  assert labels_by_key(panel) == {
    "val/mpjpe": "MPJPE",
    "val/pa_mpjpe": "PA-MPJPE",
    "val/lower_pa_mpjpe": "lower-body PA-MPJPE",
    "val/accel": "acceleration error (m/s²)",  # not the panel's unit: said in its name
  }
  assert panel.get_ylabel() == "mm"
  assert terms.get_ylabel() == "m² (pose: unitless)" and lr.get_ylabel() == "learning rate"
  assert all(ax.get_ylabel() for ax in fig.axes)
  fig.canvas.draw()
  for ax in (loss, terms, panel):
    legend, box = ax.get_legend().get_window_extent(), ax.get_window_extent()
    assert legend.x0 >= box.x1, "the legend overlaps the axes"
    assert fig.bbox.x1 >= legend.x1  # and stays on the figure
  # Without names the key is still readable.
  fig = viz.plot_training_curves(LOG)
  assert labels_by_key(fig.axes[2])["val/pa_mpjpe"] == "pa mpjpe"


def test_training_curves_key_selection():
  fig = viz.plot_training_curves(LOG, keys=["loss", "val/mpjpe"])
  assert [sorted(lines_by_key(ax)) for ax in fig.axes] == [["loss"], [], ["val/mpjpe"], []]
  with pytest.raises(ValueError, match="none of keys"):
    viz.plot_training_curves(LOG, keys=["val/nothing"])


@pytest.mark.parametrize(
  "text, match",
  [
    ("", r"train.jsonl: the training log holds no record"),
    ("\n  \n", r"holds no record"),
    (json.dumps(LOG[0]) + "\n{not json\n", r"train.jsonl:2: not valid JSON"),
    ("[1, 2]\n", r"train.jsonl:1: a log record must be a JSON object"),
    ('{"step": 1, "loss": 1.0}\n', r"train.jsonl:1: 'kind' must be one of"),
    ('{"kind": "train", "step": 1.5}\n', r"train.jsonl:1: 'step' must be an int"),
    ('{"kind": "train", "step": 1, "loss": "high"}\n', r"train.jsonl:1: 'loss' must be a number"),
  ],
)
def test_bad_training_logs_name_file_and_line(tmp_path, text, match):
  path = tmp_path / "train.jsonl"
  path.write_text(text)
  with pytest.raises(ValueError, match=match):
    viz.plot_training_curves(path)


def test_bad_training_log_sources(tmp_path):
  with pytest.raises(ValueError, match="cannot read"):
    viz.read_log(tmp_path / "missing.jsonl")
  with pytest.raises(ValueError, match=r"log\[1\]: 'val/mpjpe' must be a number"):
    viz.read_log([LOG[0], {"kind": "eval", "step": 3, "val/mpjpe": [1]}])
  with pytest.raises(ValueError, match="log: the training log holds no record"):
    viz.read_log([])
  with pytest.raises(TypeError, match="log must be a path"):
    viz.read_log(3)


def test_save_eval_figures_picks_the_most_loaded_frame(tmp_path, monkeypatch):
  t = 6
  pressure = np.zeros((t,) + PLAIN.shape, np.uint8)
  pressure[:, 5, 5] = 10
  pressure[4, 6:9, 6:9] = 200  # frame 4 carries the most load
  rng = np.random.default_rng(2)
  gt = rng.uniform(0.0, 0.4, size=(t, 24, 3))
  pred = gt + 0.02
  contact = np.zeros((t, 10))
  contact[4, :4] = 1
  seen = {}
  original = viz.plot_pressure

  def spy(frame, geometry, **kw):
    seen.update(frame=np.asarray(frame), **kw)
    titles_seen.append(kw["title"])
    return original(frame, geometry, **kw)

  monkeypatch.setattr(viz, "plot_pressure", spy)
  titles_seen = []

  def recording(fn):
    def titled(*args, **kw):
      titles_seen.append(kw["title"])
      return fn(*args, **kw)

    return titled

  for name in ("plot_skeleton", "plot_root_height", "plot_trajectory"):
    monkeypatch.setattr(viz, name, recording(getattr(viz, name)))
  paths = viz.save_eval_figures(
    tmp_path / "figs",
    pressure=pressure,
    geometry=PLAIN,
    pred_joints=pred,
    gt_joints=gt,
    contact=contact,
    log=LOG,
    name="S06/synth/walk",
    label="FRAPPE (small, step 9)",
  )
  names = ["pressure", "skeleton", "root_height", "trajectory", "training"]
  assert paths == [str(tmp_path / "figs" / f"S06_synth_walk_{n}.png") for n in names]
  assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == sorted(
    f"S06_synth_walk_{n}.png" for n in names
  )  # no temporary file left behind
  for p in paths:
    with open(p, "rb") as f:
      assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  assert len(titles_seen) == 4  # pressure, skeleton, root height, trajectory
  for title in titles_seen:  # each names the sequence and the model
    assert "S06/synth/walk" in title and "FRAPPE (small, step 9)" in title
  assert "frame 4 (0.13 s)" in titles_seen[0] and "frame 4 (0.13 s)" in titles_seen[1]
  np.testing.assert_array_equal(seen["frame"], pressure[4])
  np.testing.assert_allclose(seen["contact_points"], gt[4, list(body.CONTACT_JOINTS)])
  np.testing.assert_array_equal(seen["contact"], contact[4])
  assert (
    len(
      viz.save_eval_figures(
        tmp_path / "no_log",
        pressure=pressure,
        geometry=PLAIN,
        pred_joints=pred,
        gt_joints=gt,
        contact=contact,
      )
    )
    == 4
  )


def test_bad_inputs_raise():
  frame = np.zeros(PLAIN.shape)
  with pytest.raises(ValueError, match="transposed"):
    viz.plot_pressure(frame.T, PLAIN)
  with pytest.raises(ValueError, match=r"contact_points must have shape \(10, 3\) or \(10, 2\)"):
    viz.plot_pressure(frame, PLAIN, contact_points=np.zeros((24, 3)))
  with pytest.raises(ValueError, match="0/1 labels"):
    viz.plot_pressure(frame, PLAIN, contact_points=np.zeros((10, 2)), contact=np.full(10, 0.5))
  with pytest.raises(ValueError, match="parents must hold 24"):
    viz.plot_skeleton(np.zeros((24, 3)), parents=(-1, 0))
  with pytest.raises(ValueError, match=r"gt_joints must have shape \(24, 3\)"):
    viz.plot_skeleton(np.zeros((24, 3)), np.zeros((22, 3)))
  with pytest.raises(ValueError, match="together"):
    viz.plot_skeleton(np.zeros((24, 3)), vertices=np.zeros((3, 3)))
  with pytest.raises(ValueError, match="faces index vertices"):
    viz.plot_skeleton(np.zeros((24, 3)), vertices=np.zeros((3, 3)), faces=np.array([[0, 1, 3]]))
  with pytest.raises(TypeError, match="3D axes"):
    viz.plot_skeleton(np.zeros((24, 3)), ax=axes())
  with pytest.raises(ValueError, match="pred has 5 frames, gt 6"):
    viz.plot_root_height(np.zeros(5), np.zeros(6))
  with pytest.raises(ValueError, match=r"mask must have shape \(5,\)"):
    viz.plot_root_height(np.zeros(5), np.zeros(5), mask=np.ones(4))
  with pytest.raises(ValueError, match="fps"):
    viz.plot_root_height(np.zeros(5), np.zeros(5), fps=0)
  with pytest.raises(ValueError, match="both None"):
    viz.plot_root_height(None, None)
  with pytest.raises(ValueError, match="both None"):
    viz.plot_skeleton(None)
  with pytest.raises(ValueError, match="labels must be two strings"):
    viz.plot_trajectory(np.zeros((5, 3)), None, labels=("one",))
  with pytest.raises(ValueError, match="no frame"):
    viz.plot_trajectory(np.zeros((5, 3)), np.zeros((5, 3)), mask=np.zeros(5))
  with pytest.raises(TypeError, match="numeric"):
    viz.plot_trajectory(np.array([["a", "b"]]), np.zeros((1, 2)))
  with pytest.raises(ValueError, match=r"gt_joints must have shape \(3, 24, 3\)"):
    viz.save_eval_figures(
      "unused",
      pressure=np.zeros((3,) + PLAIN.shape),
      geometry=PLAIN,
      pred_joints=np.zeros((3, 24, 3)),
      gt_joints=np.zeros((4, 24, 3)),
      contact=np.zeros((3, 10)),
    )
