"""Figures: pressure heatmaps, skeletons, root height, trajectories, training curves (matplotlib).

A middle unit (docs/design.md#layers): it imports the leaves ``body`` and ``mat`` only (and the
private ``_files`` and ``_log``). Figures are built with matplotlib's object API
(``matplotlib.figure.Figure`` on an Agg canvas), never pyplot's global state, so they work headless
and from threads. Every plotting function returns its ``Figure`` (the one holding ``ax`` when an
axes is given) and, given ``path``, also writes it as a PNG atomically (``frappe_jax._files``: a
reader never sees half a file).

Conventions (docs/conventions.md, docs/data.md#the-mat): world frame z-up, floor at z = 0, metres,
30 fps; pressure frames are raw ``(H, W)`` readings as stored in ``pressure.npz`` (``H`` = the
geometry's rows), drawn where their cells physically lie (the geometry's origin, cell size and
flips). Inputs are NumPy or JAX arrays. The drawing colours are module constants (``PRED_COLOR``,
``COP_COLOR``, ...), so tests and callers can find what was drawn.
"""

import io
import pathlib
import re

import matplotlib as mpl
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from frappe_jax import _checks, body, mat
from frappe_jax._files import atomic_write_bytes, makedirs
from frappe_jax._log import read_log

PRESSURE_CMAP = "inferno"  # perceptually uniform, dark at low load and light at full load
ZERO_COLOR = "#000000"  # cells reading exactly 0; the colour map starts above it
PRED_COLOR = "#d62728"
GT_COLOR = "#1f77b4"
# None of these occurs in PRESSURE_CMAP, so markers stay visible on any reading.
COP_COLOR = "#00ffff"
CONTACT_COLOR = "#00ff00"
NO_CONTACT_COLOR = "#ffffff"
_MESH_COLOR = "#9a9a9a"
_FLOOR_COLOR = "#d9d9d9"
DPI = 100
MIN_SPAN_M = 0.2  # the least span of a root-height or trajectory axis (metres)

# Training-log keys by panel (the JSONL contract of frappe_jax.train).
_TRAIN_LOSS, _VAL_LOSS, _LR = "loss", "val/loss", "lr"
_LOSS_TERMS = ("pose", "joints3d", "proj2d", "trans", "contact")  # loss/<term>, val/<term>
_TERM_NAMES = {
  "pose": "pose",
  "joints3d": "3D joints",
  "proj2d": "2D projection",
  "trans": "translation",
  "contact": "contact joints",
}


# --------------------------------------------------------------------------- helpers


def _figure(ax, figsize, projection=None):
  """``(fig, ax)``: ``ax``'s own figure, or a new Agg-backed figure with one axes."""
  if ax is not None:
    if projection == "3d" and not isinstance(ax, Axes3D):
      raise TypeError("ax must be a 3D axes (add_subplot(projection='3d'))")
    return ax.figure, ax
  fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
  FigureCanvasAgg(fig)
  return fig, fig.add_subplot(projection=projection)


def save_png(fig, path, *, inside=None) -> str:
  """Write ``fig`` (its root figure, for a subfigure) to ``path`` as a PNG, atomically.

  ``inside``: the output folder the file must stay inside (``_files.check_inside``: a symlink
  under it that leads out is refused with ``OutsideFolderError``, a ``ValueError``); None: no
  check.

  Returns:
    ``path`` as a string.
  """
  buf = io.BytesIO()
  fig.figure.savefig(buf, format="png")
  atomic_write_bytes(path, buf.getvalue(), inside=inside)
  return str(path)


def _finish(fig, path):
  if path is not None:
    save_png(fig, path)
  return fig


def _array(name, x, shapes):
  """``x`` as float64 with one of ``shapes`` (tuples; None matches any size)."""
  a = np.asarray(x)
  if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
    raise TypeError(f"{name} must be a numeric array, got dtype {a.dtype}")
  for shape in shapes:
    if a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape)):
      return a.astype(np.float64)
  want = " or ".join(
    "(" + ", ".join("*" if s is None else str(s) for s in sh) + ")" for sh in shapes
  )
  raise ValueError(f"{name} must have shape {want}, got {a.shape}")


def _frame_mask(mask, t, name="mask"):
  """``(T,)`` bool mask (all True when None)."""
  if mask is None:
    return np.ones(t, bool)
  m = np.asarray(mask)
  if m.shape != (t,):
    raise ValueError(f"{name} must have shape ({t},) (one entry per frame), got {m.shape}")
  return m.astype(bool)


def _root_positions(name, x):
  """``(T, J, 3)`` joints or ``(T, 2 or 3)`` pelvis positions -> ``(T, 2 or 3)``, metres."""
  a = _array(name, x, [(None, None, 3), (None, 3), (None, 2)])
  return a[:, 0] if a.ndim == 3 else a


def _plain_ticks(ax, axis="both"):
  """Tick labels as plain numbers: no ``1e-8 + 9.389902e-1`` offset over float noise."""
  ax.ticklabel_format(axis=axis, style="plain", useOffset=False)


def _span_at_least(values, span):
  """``(lo, hi)`` around the finite ``values`` (5 % margins), at least ``span`` wide, so a steady
  signal reads as steady rather than as magnified float noise; None when nothing is finite."""
  values = np.asarray(values, np.float64)
  values = values[np.isfinite(values)]
  if not values.size:
    return None
  lo, hi = values.min(), values.max()
  pad = max(span - (hi - lo), 0.0) / 2 + 0.05 * (hi - lo)
  return lo - pad, hi + pad


def _outside_legend(ax):
  """The legend to the right of the axes, where it covers no data."""
  ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize="small")


def _masked(values, mask):
  """``values (T, ...)`` with masked frames NaN (matplotlib breaks lines there)."""
  out = np.array(values, np.float64)
  out[~mask] = np.nan
  return out


# --------------------------------------------------------------------------- pressure


def plot_pressure(
  frame,
  geometry,
  *,
  cop=None,
  contact_points=None,
  contact=None,
  ax=None,
  path=None,
  title=None,
  vmax=None,
) -> Figure:
  """A raw pressure frame as a heatmap on the mat's world extent, with CoP and contact joints.

  Each cell's colour covers the cell's world rectangle (``mat.cell_centers``, so the geometry's
  origin and flips hold); x and y are world metres, equal aspect, the colour bar in raw units.
  Cells reading exactly 0 are ``ZERO_COLOR``; positive readings run through ``PRESSURE_CMAP``
  from a visible purple, so the lightest contact stands out from the unloaded mat.

  Args:
    frame: ``(H, W)`` raw readings (any real dtype), ``(H, W)`` = the geometry's ``(rows, cols)``.
    geometry: ``mat.MatGeometry``, preset name or mapping.
    cop: world ``(2,)`` centre of pressure in metres; default ``mat.center_of_pressure(frame)``.
      No marker for an empty frame (NaN).
    contact_points: optional ``(10, 3)`` or ``(10, 2)`` world positions (metres) of the contact
      joints ``body.CONTACT_JOINTS``; only x and y are drawn.
    contact: optional ``(10,)`` 0/1 labels for ``contact_points``: in-contact joints are filled
      ``CONTACT_COLOR`` discs, the others ``NO_CONTACT_COLOR`` rings (all rings when None).
    ax: axes to draw into (default: a new figure).
    path: also save the figure here as a PNG.
    title: axes title (default ``"pressure (raw units)"``).
    vmax: the reading at the top of the colour map (default: the frame's maximum, at least 1).

  Returns:
    The figure; the heatmap is ``ax.images[0]`` (its ``cmap`` and ``norm`` map readings to colours).
  """
  geometry = mat.get_geometry(geometry)
  mat.validate_frames(geometry, np.shape(frame), source="frame")
  frame = _array("frame", frame, [geometry.shape])  # one frame, not a sequence
  centers = np.asarray(mat.cell_centers(geometry), np.float64)
  half = geometry.cell / 2
  # imshow puts raw row 0 / column 0 at the first extent value, so an extent running from the
  # first to the last cell's outer edge (decreasing along a flipped axis) draws each cell in place.
  x_first, x_last = centers[0, 0, 0], centers[0, -1, 0]
  y_first, y_last = centers[0, 0, 1], centers[-1, 0, 1]
  sx = 1.0 if x_last >= x_first else -1.0
  sy = 1.0 if y_last >= y_first else -1.0
  extent = (x_first - sx * half, x_last + sx * half, y_first - sy * half, y_last + sy * half)
  top = max(float(np.max(frame)), 1.0) if vmax is None else float(vmax)
  # Light contacts read a few units: starting the map at a visible purple and drawing exact zeros
  # black (as masked cells) keeps them apart from the unloaded mat.
  base = mpl.colormaps[PRESSURE_CMAP]
  cmap = ListedColormap(base(np.linspace(0.2, 1.0, 256)), name=f"{PRESSURE_CMAP}_above_zero")
  cmap = cmap.with_extremes(bad=ZERO_COLOR)

  fig, ax = _figure(ax, (5.0, 5.6))
  image = ax.imshow(
    np.ma.masked_equal(frame, 0.0),
    cmap=cmap,
    vmin=0.0,
    vmax=top,
    origin="lower",
    extent=extent,
    interpolation="nearest",
  )
  x0, y0, x1, y1 = geometry.bounds
  ax.set_xlim(x0, x1)
  ax.set_ylim(y0, y1)
  ax.set_aspect("equal")
  fig.colorbar(image, ax=ax, label="reading (raw units; black: 0)", shrink=0.85)

  if contact_points is not None:
    pts = _array(
      "contact_points",
      contact_points,
      [(len(body.CONTACT_JOINTS), 3), (len(body.CONTACT_JOINTS), 2)],
    )
    if contact is None:
      on = np.zeros(len(pts), bool)
      off_label = "contact joints"
    else:
      labels = _array("contact", contact, [(len(pts),)])
      if not np.all((labels == 0) | (labels == 1)):
        raise ValueError(f"contact must hold 0/1 labels, got {np.unique(labels)}")
      on = labels == 1
      off_label = "no contact"
    if np.any(on):
      ax.plot(
        pts[on, 0],
        pts[on, 1],
        linestyle="none",
        marker="o",
        markersize=7,
        color=CONTACT_COLOR,
        markeredgecolor="black",
        label="in contact",
      )
    if np.any(~on):
      ax.plot(
        pts[~on, 0],
        pts[~on, 1],
        linestyle="none",
        marker="o",
        markersize=7,
        markerfacecolor="none",
        markeredgecolor=NO_CONTACT_COLOR,
        markeredgewidth=1.5,
        label=off_label,
      )
  if cop is None:
    cop = mat.center_of_pressure(frame, geometry)
  cop = _array("cop", cop, [(2,)])
  if np.all(np.isfinite(cop)):
    ax.plot(
      [cop[0]],
      [cop[1]],
      linestyle="none",
      marker="o",
      markersize=9,
      color=COP_COLOR,
      markeredgecolor="black",
      label="centre of pressure",
    )
  ax.set_xlabel("world x (m)")
  ax.set_ylabel("world y (m)")
  ax.set_title("pressure (raw units)" if title is None else title)
  if ax.get_legend_handles_labels()[0]:
    # Below the axes, so no legend swatch covers the mat; dark, like the unloaded mat, so the
    # white rings show.
    # The pad (in font sizes) clears the tick labels and the x label at any axes size.
    ax.legend(
      loc="upper center",
      bbox_to_anchor=(0.5, 0.0),
      borderaxespad=4.0,
      ncol=3,
      fontsize="small",
      facecolor="0.2",
      labelcolor="white",
      framealpha=1.0,
    )
  return _finish(fig, path)


# --------------------------------------------------------------------------- skeleton


def plot_skeleton(
  pred_joints,
  gt_joints=None,
  *,
  parents=body.SMPL_PARENTS,
  vertices=None,
  faces=None,
  ax=None,
  path=None,
  elev=12.0,
  azim=-70.0,
  title=None,
  labels=("prediction", "ground truth"),
) -> Figure:
  """A 3D snapshot of one frame: predicted (``PRED_COLOR``) against ground-truth (``GT_COLOR``)
  joints and bones, an optional mesh drawn lightly, the floor z = 0; equal aspect.

  Args:
    pred_joints: ``(J, 3)`` world joints in metres (z-up), e.g. SMPL's 24; None draws
      ``gt_joints`` alone.
    gt_joints: optional ``(J, 3)`` ground-truth joints.
    parents: parent index per joint (root -1) for the bones, ``J`` entries; None draws no bones.
    vertices: optional ``(V, 3)`` world mesh vertices (metres), drawn with ``faces``.
    faces: ``(F, 3)`` vertex indices of ``vertices``' triangles.
    ax: a 3D axes to draw into (default: a new figure).
    path: also save the figure here as a PNG.
    elev, azim: the view (degrees; azim -90 looks along +y, like the default frontal camera).
    title: axes title.
    labels: legend entries of ``pred_joints`` and ``gt_joints``.

  Returns:
    The figure. Artists are stacked in a fixed order (floor, mesh, bones, joints), not by depth,
    so joints are never hidden behind the mesh.
  """
  if pred_joints is None and gt_joints is None:
    raise ValueError("pred_joints and gt_joints are both None; give at least one")
  pred = None if pred_joints is None else _array("pred_joints", pred_joints, [(None, 3)])
  n = (pred if pred is not None else np.asarray(gt_joints)).shape[0]
  gt = None if gt_joints is None else _array("gt_joints", gt_joints, [(n, 3)])
  if parents is not None:
    parents = tuple(int(p) for p in parents)
    if len(parents) != n or any(not -1 <= p < n for p in parents):
      raise ValueError(f"parents must hold {n} indices in [-1, {n}), got {parents}")
  if (vertices is None) != (faces is None):
    raise ValueError("vertices and faces must be given together")
  if vertices is not None:
    verts = _array("vertices", vertices, [(None, 3)])
    tris = np.asarray(faces)
    if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
      raise ValueError(f"faces must be an (F, 3) integer array, got {tris.dtype} {tris.shape}")
    if tris.size and (tris.min() < 0 or tris.max() >= len(verts)):
      raise ValueError(f"faces index vertices outside [0, {len(verts)})")

  fig, ax = _figure(ax, (5.0, 5.0), projection="3d")
  ax.computed_zorder = False
  clouds = [c for c in (pred, gt, None if vertices is None else verts) if c is not None]
  pts = np.concatenate([c[np.all(np.isfinite(c), axis=1)] for c in clouds])
  if len(pts) == 0:
    raise ValueError("the joints have no finite entry")
  lo, hi = pts.min(0), pts.max(0)
  z_lo = min(0.0, lo[2])
  side = 1.1 * max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - z_lo, 0.1)
  cx, cy = (lo[:2] + hi[:2]) / 2
  xl, yl = (cx - side / 2, cx + side / 2), (cy - side / 2, cy + side / 2)
  floor = [[(xl[0], yl[0], 0.0), (xl[1], yl[0], 0.0), (xl[1], yl[1], 0.0), (xl[0], yl[1], 0.0)]]
  ax.add_collection3d(Poly3DCollection(floor, facecolor=_FLOOR_COLOR, alpha=0.5, zorder=0))
  if vertices is not None:
    ax.add_collection3d(
      Poly3DCollection(verts[tris], facecolor=_MESH_COLOR, edgecolor="none", alpha=0.12, zorder=1)
    )
  labels = _labels(labels)
  for joints, color, label in ((gt, GT_COLOR, labels[1]), (pred, PRED_COLOR, labels[0])):
    if joints is None:
      continue
    if parents is not None:
      for j, p in enumerate(parents):
        if p >= 0:
          seg = joints[[p, j]]
          ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=color, linewidth=1.5, zorder=2)
    ax.plot(
      joints[:, 0],
      joints[:, 1],
      joints[:, 2],
      linestyle="none",
      marker="o",
      markersize=4,
      color=color,
      label=label,
      zorder=3,
    )
  ax.set_xlim(*xl)
  ax.set_ylim(*yl)
  ax.set_zlim(z_lo, z_lo + side)
  ax.set_box_aspect((1.0, 1.0, 1.0))
  ax.view_init(elev=elev, azim=azim)
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_zlabel("z (m)")
  if title is not None:
    ax.set_title(title)
  ax.legend(loc="upper left", fontsize="small")
  return _finish(fig, path)


# --------------------------------------------------------------------------- time series


def _pair(pred, gt, convert):
  """``[(index, series)]`` of the given ones of ``pred`` and ``gt``, same frame count."""
  if pred is None and gt is None:
    raise ValueError("pred and gt are both None; give at least one")
  series = [
    (i, convert(name, x))
    for i, (name, x) in enumerate((("pred", pred), ("gt", gt)))
    if x is not None
  ]
  if len({len(x) for _, x in series}) > 1:
    raise ValueError(f"pred has {len(series[0][1])} frames, gt {len(series[1][1])}")
  return series


def _labels(labels):
  labels = tuple(labels)
  if len(labels) != 2 or not all(isinstance(x, str) for x in labels):
    raise ValueError(f"labels must be two strings (pred, gt), got {labels!r}")
  return labels


def plot_root_height(
  pred,
  gt,
  *,
  fps=30,
  mask=None,
  ax=None,
  path=None,
  title=None,
  labels=("prediction", "ground truth"),
) -> Figure:
  """Root (pelvis) height over time, prediction against ground truth (paper Fig. 9).

  Args:
    pred: ``(T,)`` pelvis heights (world z, metres) or ``(T, J, 3)`` world joints (joint 0's z);
      None draws the ground truth alone.
    gt: the ground truth, the same layout and ``T``; None draws the prediction alone.
    fps: frames per second of the time axis.
    mask: optional ``(T,)`` frame mask; frames with 0 (padding) are left out of the lines.
    ax: axes to draw into (default: a new figure).
    path: also save the figure here as a PNG.
    title: axes title.
    labels: legend entries of ``pred`` and ``gt``.

  Returns:
    The figure; ``ax.lines`` holds the prediction (``PRED_COLOR``) then the ground truth
    (``GT_COLOR``, dashed), those given, as (time in seconds, height in metres). The height axis
    spans at least ``MIN_SPAN_M`` and its tick labels carry no offset.
  """

  def heights(name, x):
    a = _array(name, x, [(None,), (None, None, 3)])
    return a[:, 0, 2] if a.ndim == 3 else a

  series = _pair(pred, gt, heights)
  labels = _labels(labels)
  if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
    raise ValueError(f"fps must be a positive number, got {fps!r}")
  m = _frame_mask(mask, len(series[0][1]))
  t = np.arange(len(m)) / fps
  fig, ax = _figure(ax, (6.0, 3.2))
  for i, h in series:
    ax.plot(
      t, _masked(h, m), color=(PRED_COLOR, GT_COLOR)[i], linestyle=("-", "--")[i], label=labels[i]
    )
  limits = _span_at_least(np.concatenate([h[m] for _, h in series]), MIN_SPAN_M)
  if limits is not None:
    ax.set_ylim(*limits)
  _plain_ticks(ax, "y")
  ax.set_xlabel("time (s)")
  ax.set_ylabel("pelvis height (m)")
  ax.set_title("root height" if title is None else title)
  ax.legend(fontsize="small")
  ax.grid(alpha=0.3)
  return _finish(fig, path)


def plot_trajectory(
  pred,
  gt,
  *,
  geometry=None,
  mask=None,
  ax=None,
  path=None,
  title=None,
  labels=("prediction", "ground truth"),
) -> Figure:
  """Top view of the root (pelvis) xy trajectory, prediction against ground truth; equal aspect.

  Args:
    pred: ``(T, J, 3)`` world joints (joint 0 is the pelvis) or ``(T, 3)`` / ``(T, 2)`` world
      pelvis positions, metres (the pelvis, not SMPL's ``transl``); None draws ``gt`` alone.
    gt: the ground truth, the same layout and ``T``; None draws ``pred`` alone.
    geometry: optional mat geometry; its outline is drawn.
    mask: optional ``(T,)`` frame mask; frames with 0 (padding, or NaN points such as the CoP of
      an empty frame) are left out.
    ax: axes to draw into (default: a new figure).
    path: also save the figure here as a PNG.
    title: axes title.
    labels: legend entries of ``pred`` and ``gt``.

  Returns:
    The figure; ``ax.lines`` holds the prediction (``PRED_COLOR``) then the ground truth
    (``GT_COLOR``, dashed), those given, as (world x, world y); start (circle) and end (square)
    markers are scatter collections in the same order.
  """
  series = _pair(pred, gt, lambda name, x: _root_positions(name, x)[:, :2])
  labels = _labels(labels)
  m = _frame_mask(mask, len(series[0][1]))
  if not np.any(m):
    raise ValueError("mask leaves no frame to draw")
  first, last = np.flatnonzero(m)[[0, -1]]
  fig, ax = _figure(ax, (5.0, 5.0))
  if geometry is not None:
    x0, y0, x1, y1 = mat.get_geometry(geometry).bounds
    ax.add_patch(
      Rectangle(
        (x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="0.4", linestyle="--", label="mat"
      )
    )
  for i, xy in series:
    b = _masked(xy, m)
    ax.plot(
      b[:, 0], b[:, 1], color=(PRED_COLOR, GT_COLOR)[i], linestyle=("-", "--")[i], label=labels[i]
    )
  for i, xy in series:
    ax.scatter(*xy[first], marker="o", color=(PRED_COLOR, GT_COLOR)[i], zorder=3)
    ax.scatter(*xy[last], marker="s", color=(PRED_COLOR, GT_COLOR)[i], zorder=3)
  drawn = np.concatenate([_masked(xy, m) for _, xy in series])
  spans = [_span_at_least(drawn[:, i], MIN_SPAN_M) for i in range(2)]
  if None not in spans:
    ax.update_datalim(np.array(spans).T)  # the corners of the least extent, drawn nowhere
  ax.set_aspect("equal", adjustable="datalim")
  ax.autoscale_view()
  _plain_ticks(ax)
  ax.set_xlabel("world x (m)")
  ax.set_ylabel("world y (m)")
  ax.set_title("root trajectory (o start, □ end)" if title is None else title)
  ax.legend(fontsize="small")
  ax.grid(alpha=0.3)
  return _finish(fig, path)


# --------------------------------------------------------------------------- training curves


def _series(records, kind, key):
  """``(steps, values)`` of ``key`` over the records of ``kind`` where it is not null."""
  pts = [
    (r["step"], float(r[key])) for r in records if r["kind"] == kind and r.get(key) is not None
  ]
  if not pts:
    return None
  steps, values = zip(*pts)
  return np.asarray(steps), np.asarray(values)


def _metric_label(key, names, units, panel_unit):
  """``"val/lower_pa_mpjpe"`` -> ``"lower-body PA-MPJPE"`` (its unit appended when it is not the
  panel's)."""
  metric = key[len("val/") :]
  label = (names or {}).get(metric, metric.replace("_", " "))
  unit = (units or {}).get(metric)
  return label if unit is None or unit == panel_unit else f"{label} ({unit})"


def plot_training_curves(
  log, *, keys=None, names=None, units=None, path=None, title=None
) -> Figure:
  """Training curves from a training log: losses, loss terms, validation metrics, learning rate.

  Four panels against the step: the training and validation loss (log y); the loss terms,
  ``loss/<term>`` (train) and ``val/<term>`` (validation, dashed in the same colour) (log y;
  squared errors in m², the pose term unitless); every other ``val/...`` value (the metrics, in
  ``units``); ``lr`` (log y). Lines are named as a person says them (``names``), legends sit
  beside the panels, off the data. Other keys are ignored; null values are skipped; a panel
  without data says so.

  Args:
    log: the JSONL path or a list of records (``read_log``).
    keys: optional keys to plot (e.g. ``["loss", "val/mpjpe"]``); default: every known key present.
    names: ``{metric: display name}`` for the metric keys without ``val/`` (e.g.
      ``frappe_jax.metrics.NAMES``); default: the key with spaces.
    units: ``{metric: unit}`` (e.g. ``frappe_jax.metrics.UNITS``); the metrics panel's y label is
      the unit most of them share, and any other unit goes into its line's name.
    path: also save the figure here as a PNG.
    title: figure title (e.g. the run's label).

  Returns:
    The figure; panel ``fig.axes[i]`` has one line per key, labelled with its display name, the
    key in ``line.get_gid()``.

  Raises:
    ValueError: a bad log (``read_log``), or ``keys`` of which none is in the log.
  """
  records = read_log(log)
  present = sorted({k for r in records for k, v in r.items() if v is not None})
  wanted = set(present) if keys is None else set(keys)
  terms = sorted(set(_LOSS_TERMS) | {k[len("loss/") :] for k in present if k.startswith("loss/")})
  val_terms = {f"val/{t}" for t in terms} | {_VAL_LOSS}
  metric_keys = [k for k in present if k.startswith("val/") and k not in val_terms]
  shown = [k[len("val/") :] for k in metric_keys if k in wanted]
  metric_units = [u for u in ((units or {}).get(m) for m in shown) if u is not None]
  panel_unit = max(set(metric_units), key=metric_units.count) if metric_units else None

  def term(t):
    return _TERM_NAMES.get(t, t.replace("_", " "))

  panels = [
    (
      "loss",
      "weighted sum of the terms",
      [("train", _TRAIN_LOSS, "training"), ("eval", _VAL_LOSS, "validation")],
      True,
    ),
    (
      "loss terms (dashed: validation)",
      "m² (pose: unitless)",
      [("train", f"loss/{t}", term(t)) for t in terms]
      + [("eval", f"val/{t}", f"{term(t)} (validation)") for t in terms],
      True,
    ),
    (
      "validation metrics",
      panel_unit or "value",
      [("eval", k, _metric_label(k, names, units, panel_unit)) for k in metric_keys],
      False,
    ),
    ("learning rate", "learning rate", [("train", _LR, "learning rate")], True),
  ]
  fig = Figure(figsize=(12.0, 7.0), dpi=DPI, layout="constrained")
  FigureCanvasAgg(fig)
  drawn = 0
  for i, (name, ylabel, series, log_y) in enumerate(panels):
    ax = fig.add_subplot(2, 2, i + 1)
    for kind, key, label in series:
      data = None if key not in wanted else _series(records, kind, key)
      if data is None:
        continue
      # Evaluations are sparse: markers; a val loss term shares its train term's colour, dashed.
      style = {"marker": "o", "markersize": 3} if kind == "eval" else {}
      if kind == "eval" and name.startswith("loss terms"):
        partner = [ln for ln in ax.lines if ln.get_gid() == "loss/" + key[len("val/") :]]
        if partner:
          style.update(color=partner[0].get_color(), linestyle="--")
      ax.plot(*data, label=label, gid=key, **style)
      drawn += 1
    if ax.lines:
      if log_y:
        ax.set_yscale("log", nonpositive="mask")
      if name != "learning rate":
        _outside_legend(ax)
    else:
      ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
    ax.set_title(name)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
  if title is not None:
    fig.suptitle(title)
  if drawn == 0:
    raise ValueError(f"none of keys {sorted(wanted)} has a value in the log; present: {present}")
  return _finish(fig, path)


# --------------------------------------------------------------------------- evaluation


def save_eval_figures(
  out_dir,
  *,
  pressure,
  geometry,
  pred_joints,
  gt_joints,
  contact,
  parents=body.SMPL_PARENTS,
  vertices=None,
  faces=None,
  fps=30,
  log=None,
  name="sequence",
  label="prediction",
  inside=None,
) -> list[str]:
  """The standard figures of one evaluated sequence, as PNGs in ``out_dir``.

  ``<name>_pressure.png`` (the frame with the most load, with its CoP and the ground-truth
  contact joints and labels), ``<name>_skeleton.png`` (that frame, prediction against ground
  truth), ``<name>_root_height.png``, ``<name>_trajectory.png``, and ``<name>_training.png`` when
  ``log`` is given. ``name`` may be a sequence name such as ``"S06/synth/walk"`` (in the file
  names, characters other than letters, digits, ``-``, ``_`` and ``.`` become ``_``); every
  title names the sequence, the model (``label``) and, for a snapshot, the frame.

  Args:
    out_dir: folder for the figures (created).
    pressure: ``(T, H, W)`` raw readings.
    geometry: the mat geometry.
    pred_joints: ``(T, J, 3)`` predicted world joints, metres.
    gt_joints: ``(T, J, 3)`` ground-truth world joints, metres.
    contact: ``(T, 10)`` ground-truth contact labels (``body.CONTACT_JOINTS`` order).
    parents: the skeleton's parents (``plot_skeleton``).
    vertices: optional ``(T, V, 3)`` world mesh vertices (with ``faces``) for the skeleton figure.
    faces: ``(F, 3)`` triangles of ``vertices``.
    fps: frames per second.
    log: optional training log (path or records) for the training curves.
    name: the sequence's name: the titles' and (sanitised) the file names' prefix.
    label: the model's name in the titles and legends, e.g. ``"FRAPPE (small, step 400)"``.
    inside: the output folder ``out_dir`` and the figures must stay inside (``save_png``), e.g.
      the run's folder for ``<run>/eval``; None: no check.

  Returns:
    The paths written, in the order above.

  Raises:
    OutsideFolderError: (a ``ValueError``) ``out_dir`` or a figure leads out of ``inside``
      through a symlink.
  """
  geometry = mat.get_geometry(geometry)
  press = np.asarray(pressure)
  mat.validate_frames(geometry, press.shape, source="pressure")
  if press.ndim != 3 or press.shape[0] == 0:
    raise ValueError(f"pressure must have shape (T, H, W) with T >= 1, got {press.shape}")
  t = press.shape[0]
  pred = _array("pred_joints", pred_joints, [(t, None, 3)])
  gt = _array("gt_joints", gt_joints, [(t, pred.shape[1], 3)])
  labels = _array("contact", contact, [(t, len(body.CONTACT_JOINTS))])
  if pred.shape[1] <= max(body.CONTACT_JOINTS):
    raise ValueError(
      f"joints must include the contact joints {body.CONTACT_JOINTS}, got {pred.shape[1]} joints"
    )
  verts = None if vertices is None else _array("vertices", vertices, [(t, None, 3)])
  out = pathlib.Path(out_dir)
  makedirs(out, inside=inside)
  stem = re.sub(r"[^A-Za-z0-9._-]", "_", str(name)) or "sequence"
  k = int(np.argmax(np.asarray(mat.total_force(press, geometry))))
  when = f"{name}, frame {k} ({k / fps:.2f} s)"
  versus = f"{label} vs ground truth"
  pair = (label, "ground truth")
  paths = [
    save_png(
      plot_pressure(
        press[k],
        geometry,
        contact_points=gt[k, list(body.CONTACT_JOINTS)],
        contact=labels[k],
        title=f"{when}\n{label}\npressure, ground-truth contacts",
      ),
      out / f"{stem}_pressure.png",
      inside=inside,
    ),
    save_png(
      plot_skeleton(
        pred[k],
        gt[k],
        parents=parents,
        vertices=None if verts is None else verts[k],
        faces=faces,
        title=f"{when}\n{versus}",
        labels=pair,
      ),
      out / f"{stem}_skeleton.png",
      inside=inside,
    ),
    save_png(
      plot_root_height(pred, gt, fps=fps, title=f"{name}: root height\n{versus}", labels=pair),
      out / f"{stem}_root_height.png",
      inside=inside,
    ),
    save_png(
      plot_trajectory(
        pred,
        gt,
        geometry=geometry,
        title=f"{name}: root trajectory (o start, □ end)\n{versus}",
        labels=pair,
      ),
      out / f"{stem}_trajectory.png",
      inside=inside,
    ),
  ]
  if log is not None:
    paths.append(
      save_png(plot_training_curves(log, title=label), out / f"{stem}_training.png", inside=inside)
    )
  return paths


# --------------------------------------------------------------------------- animation


def animate_prediction(
  path,
  pressure,
  joints,
  *,
  geometry,
  parents=body.SMPL_PARENTS,
  fps=30.0,
  stride=1,
  title=None,
  inside=None,
) -> str:
  """An animation of a predicted sequence: each pressure frame with its centre of pressure
  (``COP_COLOR``) beside the predicted skeleton (``PRED_COLOR``) over the floor, and a frame
  counter; written atomically as a GIF (Pillow) or an MP4 (H.264 through PyAV, the ``video``
  extra; no system ffmpeg), by the suffix of ``path``.

  Args:
    path: ``*.gif`` or ``*.mp4``.
    pressure: ``(T, H, W)`` raw readings on ``geometry`` (colour scale fixed over the sequence).
    joints: ``(T, J, 3)`` world joints in metres (z-up), e.g. the predicted SMPL joints.
    geometry: the mat geometry (preset name, ``MatGeometry`` or mapping).
    parents: parent index per joint (root -1) for the bones.
    fps: frames per second of the recording (30 for MotionPRO).
    stride: draw every ``stride``-th frame (the animation keeps real time).
    title: a label above the counter (e.g. the sequence name).
    inside: the output folder the file must stay inside (``save_png``); None: no check.

  Returns:
    ``path`` as a string.
  """
  path = pathlib.Path(path)
  kind = path.suffix.lower()
  if kind not in (".gif", ".mp4"):
    raise ValueError(f"{path}: the animation must be a .gif or an .mp4")
  geometry = mat.get_geometry(geometry)
  mat.validate_frames(geometry, np.shape(pressure), source="pressure")
  frames = _array("pressure", pressure, [(None, *geometry.shape)])
  t = frames.shape[0]
  pts = _array("joints", joints, [(t, None, 3)])
  parents = tuple(int(p) for p in parents)
  if len(parents) != pts.shape[1] or any(not -1 <= p < pts.shape[1] for p in parents):
    raise ValueError(
      f"parents must hold {pts.shape[1]} indices in [-1, {pts.shape[1]}), got {parents}"
    )
  stride = _checks.integer(stride, "stride")
  if isinstance(fps, bool) or not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
    raise ValueError(f"fps must be a positive number, got {fps!r}")
  if t == 0 or not np.all(np.isfinite(pts)):
    raise ValueError("joints must hold at least one frame of finite positions")
  cop = np.asarray(mat.center_of_pressure(frames, geometry), np.float64)

  fig = Figure(figsize=(8.0, 4.2), dpi=DPI)  # 800 x 420 pixels: even sides for H.264
  canvas = FigureCanvasAgg(fig)
  left = fig.add_subplot(1, 2, 1)
  plot_pressure(
    frames[0],
    geometry,
    cop=(np.nan, np.nan),
    ax=left,
    vmax=max(frames.max(), 1.0),
    title="pressure and centre of pressure",
  )
  heat = left.images[0]
  (cop_marker,) = left.plot(
    [], [], linestyle="none", marker="o", markersize=9, color=COP_COLOR, markeredgecolor="black"
  )
  ax = fig.add_subplot(1, 2, 2, projection="3d")
  ax.computed_zorder = False
  lo, hi = pts.reshape(-1, 3).min(0), pts.reshape(-1, 3).max(0)
  side = 1.1 * max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - min(0.0, lo[2]), 0.5)
  cx, cy = (lo[:2] + hi[:2]) / 2
  xl, yl = (cx - side / 2, cx + side / 2), (cy - side / 2, cy + side / 2)
  floor = [[(xl[0], yl[0], 0.0), (xl[1], yl[0], 0.0), (xl[1], yl[1], 0.0), (xl[0], yl[1], 0.0)]]
  ax.add_collection3d(Poly3DCollection(floor, facecolor=_FLOOR_COLOR, alpha=0.5, zorder=0))
  bones = [(j, p) for j, p in enumerate(parents) if p >= 0]
  bone_lines = [ax.plot([], [], [], color=PRED_COLOR, linewidth=1.5, zorder=2)[0] for _ in bones]
  (joint_marks,) = ax.plot(
    [], [], [], linestyle="none", marker="o", markersize=3, color=PRED_COLOR, zorder=3
  )
  ax.set_xlim(*xl)
  ax.set_ylim(*yl)
  ax.set_zlim(min(0.0, lo[2]), min(0.0, lo[2]) + side)
  ax.set_box_aspect((1.0, 1.0, 1.0))
  ax.view_init(elev=12.0, azim=-70.0)
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_zlabel("z (m)")
  ax.set_title("predicted skeleton")
  counter = fig.suptitle("")
  fig.subplots_adjust(left=0.06, right=0.98, bottom=0.12, top=0.86, wspace=0.25)

  images = []
  for i in range(0, t, stride):
    heat.set_data(np.ma.masked_equal(frames[i], 0.0))
    cop_marker.set_data(cop[i, :1], cop[i, 1:])  # empty frames: NaN, nothing drawn
    for line, (j, p) in zip(bone_lines, bones):
      seg = pts[i, [p, j]]
      line.set_data_3d(seg[:, 0], seg[:, 1], seg[:, 2])
    joint_marks.set_data_3d(pts[i, :, 0], pts[i, :, 1], pts[i, :, 2])
    label = f"frame {i + 1} / {t}   {i / fps:.2f} s"
    counter.set_text(label if title is None else f"{title}   {label}")
    canvas.draw()
    images.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
  buf = io.BytesIO()
  if kind == ".gif":
    from PIL import Image

    gif = [Image.fromarray(a).quantize(colors=255) for a in images]
    # GIF delays are whole centiseconds: frames of 30 and 40 ms that add up to real time.
    ends = np.round(np.arange(len(gif) + 1) * (100.0 * stride / fps)) * 10
    durations = [int(d) for d in np.diff(ends)]
    gif[0].save(buf, format="GIF", save_all=True, append_images=gif[1:], duration=durations, loop=0)
  else:
    try:
      import av
    except ImportError:
      raise ImportError(
        "MP4 animations need PyAV: pip install av (the 'video' extra); or write a .gif"
      ) from None
    from fractions import Fraction

    with av.open(buf, mode="w", format="mp4") as container:
      stream = container.add_stream("libx264", rate=Fraction(fps / stride).limit_denominator(1000))
      stream.height, stream.width = images[0].shape[:2]
      stream.pix_fmt = "yuv420p"
      for a in images:
        container.mux(stream.encode(av.VideoFrame.from_ndarray(a, format="rgb24")))
      container.mux(stream.encode())
  atomic_write_bytes(path, buf.getvalue(), inside=inside)
  return str(path)
