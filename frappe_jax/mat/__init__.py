"""The pressure mat (a leaf: it imports JAX and NumPy only).

``geometry`` (presets, ``MatGeometry``, the mat <-> world mapping), ``contact`` (the paper's
contact rule, centre of pressure, total force) and ``support`` (the support polygon of a frame and
convex point-to-polygon distances). Every name is importable from ``frappe_jax.mat``.
"""

from .contact import center_of_pressure, contact_labels, total_force, window_sum
from .geometry import (
  DEFAULT_GEOMETRY,
  PRESETS,
  MatGeometry,
  cell_centers,
  centered_geometry,
  get_geometry,
  in_mat,
  validate_frames,
  window_cells,
  world_to_cell,
)
from .support import (
  max_hull_vertices,
  nearest_point_on_polygon,
  point_polygon_distance,
  support_polygon,
)

__all__ = [
  "DEFAULT_GEOMETRY",
  "PRESETS",
  "MatGeometry",
  "cell_centers",
  "center_of_pressure",
  "centered_geometry",
  "contact_labels",
  "get_geometry",
  "in_mat",
  "max_hull_vertices",
  "nearest_point_on_polygon",
  "point_polygon_distance",
  "support_polygon",
  "total_force",
  "validate_frames",
  "window_cells",
  "window_sum",
]
