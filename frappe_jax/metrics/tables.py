"""The paper's tables: their columns and units, the evaluated report, Markdown rendering.

``TABLES`` names each table's columns and the metric key behind each; ``EvalReport`` holds pooled
results per table and column; ``report_from`` builds one from a ``MetricAccumulator``;
``markdown_tables`` prints several reports as one table per paper table, a row per report.
"""

import dataclasses
import math
from collections.abc import Sequence

from .accumulate import MetricAccumulator

TABLES = {
  "pressure_only": (
    "Pressure only (paper Table 2)",
    (
      ("MPJPE", "mpjpe"),
      ("LMPJPE", "lower_mpjpe"),
      ("PMPJPE", "pa_mpjpe"),
      ("LPMPJPE", "lower_pa_mpjpe"),
      ("GTraj", "gtraj"),
      ("GMPJPE", "gmpjpe"),
    ),
  ),
  # The -FF columns: each sequence's heading aligned with the ground truth's at its first frame,
  # the paper's protocol for this table (joints.heading_alignment); the plain columns stay as
  # they are. PA-MPJPE fits its own rotation per frame and needs no -FF column.
  "fusion": (
    "Fusion: pose (paper Table 3; -FF: heading aligned at the first frame)",
    (
      ("MPJPE", "mpjpe"),
      ("PMPJPE", "pa_mpjpe"),
      ("PVE", "pve"),
      ("Accel", "accel"),
      ("MPJPE-FF", "mpjpe_ff"),
      ("PVE-FF", "pve_ff"),
      ("Accel-FF", "accel_ff"),
    ),
  ),
  "trajectory": (
    "Fusion: global trajectory (paper Table 4)",
    (
      ("WMPJPE", "wmpjpe"),
      ("WAMPJPE", "wampjpe"),
      ("RTE", "rte"),
      ("Jitter", "jitter"),
      ("WBCE", "wbce"),
    ),
  ),
  "ablation": (
    "Ablation (paper Table 5)",
    (
      ("GTraj", "gtraj"),
      ("GMPJPE", "gmpjpe"),
      ("Jitter", "jitter"),
      ("MPJPE", "mpjpe"),
      ("FS", "fs"),
    ),
  ),
  "humanoid": (
    "Humanoid (paper Table 6)",
    (
      ("MPJPE-H", "mpjpe"),
      ("MPJPE-R", "mpjpe_r"),
      ("Fréchet", "frechet"),
      ("Complete", "completeness"),
      ("E_com", "e_com"),
      ("E_cop", "e_cop"),
    ),
  ),
}
# The metrics as a person names them (figures, logs read by people); the tables keep the paper's
# column names.
NAMES = {
  "mpjpe": "MPJPE",
  "lower_mpjpe": "lower-body MPJPE",
  "pa_mpjpe": "PA-MPJPE",
  "lower_pa_mpjpe": "lower-body PA-MPJPE",
  "gtraj": "global trajectory error",
  "gmpjpe": "global MPJPE",
  "pve": "vertex error (PVE)",
  "accel": "acceleration error",
  "wmpjpe": "W-MPJPE (100 frames)",
  "wampjpe": "WA-MPJPE (100 frames)",
  "rte": "root translation error",
  "jitter": "jitter",
  "wbce": "contact-joint height (WBCE)",
  "fs": "foot sliding",
  "mpjpe_r": "humanoid tracking MPJPE",
  "frechet": "Fréchet distance of the paths",
  "completeness": "completed frames",
  "e_com": "centre-of-mass support error",
  "e_cop": "centre-of-pressure support error",
}
UNITS = {
  "mpjpe": "mm",
  "lower_mpjpe": "mm",
  "pa_mpjpe": "mm",
  "lower_pa_mpjpe": "mm",
  "gtraj": "mm",
  "gmpjpe": "mm",
  "pve": "mm",
  "accel": "m/s²",
  "mpjpe_ff": "mm",
  "pve_ff": "mm",
  "accel_ff": "m/s²",
  "wmpjpe": "mm",
  "wampjpe": "mm",
  "rte": "mm",
  "jitter": "10 m/s³",
  "wbce": "mm",
  "fs": "mm",
  "mpjpe_r": "mm",
  "frechet": "mm",
  "completeness": "%",
  "e_com": "mm",
  "e_cop": "mm",
}


@dataclasses.dataclass(frozen=True)
class EvalReport:
  """The evaluated tables.

  Attributes:
    tables: ``{table: {column: MetricResult or None}}`` (None: n/a, the inputs were not given).
    units: ``{metric key: unit}``; ``columns`` maps ``(table, column)`` to the metric key.
    columns: ``{table: ((column, metric key), ...)}``.
    synthetic: the data are synthetic (every table is labelled SYNTHETIC).
    label: the method's row label.
    notes: remarks printed under the tables (e.g. the body-model mismatch).
  """

  tables: dict
  units: dict
  columns: dict
  synthetic: bool = False
  label: str = "ours"
  notes: tuple = ()

  def as_dict(self) -> dict:
    """Plain JSON-ready dict: per table and column ``value`` (None for n/a), unit, counts."""
    out = {}
    for name, cols in self.tables.items():
      row = {}
      for col, key in self.columns[name]:
        res = cols[col]
        row[col] = {
          "value": None if res is None or math.isnan(res.mean) else res.mean,
          "unit": self.units[key],
          "count": 0 if res is None else res.count,
          "invalid": 0 if res is None else res.invalid,
        }
      out[name] = row
    return {
      "synthetic": self.synthetic,
      "label": self.label,
      "tables": out,
      "notes": list(self.notes),
    }

  def markdown(self, digits: int = 1) -> str:
    """The tables as Markdown (``markdown_tables([self], digits)``)."""
    return markdown_tables([self], digits)


def _cell(res, digits) -> str:
  if res is None:  # the inputs it needs were not given
    return "n/a"
  # NaN (0 entries): computed, but no entry is defined (e.g. no contact at all).
  text = "NaN (0 entries)" if res.count == 0 else f"{res.mean:.{digits}f}"
  return text + (f" ({res.invalid} invalid)" if res.invalid else "")


def markdown_tables(reports: Sequence[EvalReport], digits: int = 1) -> str:
  """Markdown tables with one row per report (a method or a baseline), units in the headers.

  The tables and columns are the first report's; a report that lacks a table shows ``n/a``.
  ``n/a``: the inputs the column needs were not given; ``NaN (0 entries)``: computed but empty;
  invalid-entry counts follow the numbers. Humanoid numbers get one more digit, as in the paper.
  Titles and rows say SYNTHETIC when any report is synthetic.
  """
  reports = list(reports)
  if not reports:
    raise ValueError("markdown_tables needs at least one report")
  first, synthetic = reports[0], any(r.synthetic for r in reports)
  lines = []
  for name in first.tables:
    title = TABLES[name][0] if name in TABLES else name
    lines += [f"### {'SYNTHETIC — ' if synthetic else ''}{title}", ""]
    header = ["method"] + [f"{col} ({first.units[key]})" for col, key in first.columns[name]]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for rep in reports:
      cols = rep.tables.get(name, {})
      cells = [rep.label + (" (SYNTHETIC)" if rep.synthetic else "")]
      places = digits + (name == "humanoid")
      cells += [_cell(cols.get(col), places) for col, _ in first.columns[name]]
      lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
  notes = dict.fromkeys(n for rep in reports for n in rep.notes)  # unique, in order
  lines += [f"Note: {n}" for n in notes]
  return "\n".join(lines).rstrip() + "\n"


def report_from(
  acc: MetricAccumulator,
  tables: Sequence[str],
  *,
  units=None,
  synthetic: bool = False,
  label: str = "ours",
  notes: Sequence[str] = (),
) -> EvalReport:
  """``tables`` filled from ``acc`` (a column whose metric was never added is None: n/a)."""
  units = dict(UNITS if units is None else units)
  built = {
    name: {col: (acc.result(key) if key in acc else None) for col, key in TABLES[name][1]}
    for name in tables
  }
  return EvalReport(
    tables=built,
    units=units,
    columns={name: TABLES[name][1] for name in tables},
    synthetic=synthetic,
    label=label,
    notes=tuple(notes),
  )
