"""``frappe-jax reproduce TABLE``: the paper's tables with seeds, beside the published numbers.

Every row of ``TABLES[table]`` is trained once per seed on the same data with the same budget
(``configs/reproduce.py``), in ``<workdir>/runs/<row>-s<seed>``; a row's seeds are trained
together, in one process by one compiled program (``train.train_seeds``). A row's run is the same in every
table (the ablation's full model is the fusion table's FRAPPE), so a second table reuses it. A
run is finished once its ``result.json`` (the final model's report and its untrained twin's, B2,
on the validation participants) is written, atomically, at its end: finished runs are skipped,
an interrupted one resumes from its latest checkpoint (``train(resume=True)``). A raw data root
is prepared once into ``<workdir>/prepared`` and shared by every row.

The table (``<workdir>/<table>.md`` / ``.json``, its learning curves ``<table>_curves.png``) gives each metric as mean ± standard deviation
over the seeds, the published row beside it (on MotionPRO; ours on the data given, SYNTHETIC
when it is), B1 (and for ``pressure`` B2, B3) for reference, and one line per claim of the
paper, decided by ``RULE``.
"""

import dataclasses
import json
import math
import os

import numpy as np

from frappe_jax import _files, metrics, train
from frappe_jax._pickle import read_json_object
from frappe_jax.configs import reproduce as experiment
from frappe_jax.data.pipeline import PreparedDataset

from .quickstart import in_processes

RESULT = "result.json"
RULE = (
  "difference of the seed means against the pooled standard deviation sqrt((s_a^2 + s_b^2) / 2): "
  "|difference| <= pooled -> within noise; otherwise holds or does not hold by its sign "
  "(one seed: no noise estimate, the sign decides)"
)
SAME_RULE = (
  "the two rows agree when |difference of means| <= pooled standard deviation (holds), "
  "else does not hold"
)
LABELS = {
  "pressure_only": "pressure-only",
  "image_only": "image-only",
  "frappe": "FRAPPE",
  "frappe_no_lsam": "w/o LSAM",
  "frappe_no_fcam": "w/o FCAM",
  "frappe_no_contact": "w/o contact",
  "frappe_no_2d": "w/o 2D",
  "frappe_release": "FRAPPE (release)",
}
B1, B2, B3 = (train.BASELINE_LABELS[b] for b in ("B1", "B2", "B3"))
POSE = ("MPJPE", "LMPJPE", "PMPJPE", "LPMPJPE")  # the pressure table's pose columns


def _cols(table, *names):
  return tuple((table, name) for name in names)


FUSION_COLUMNS = (
  _cols("fusion", "MPJPE", "PMPJPE", "PVE", "Accel")
  + _cols("trajectory", "WMPJPE", "WAMPJPE", "RTE", "Jitter", "WBCE")
  + _cols("pressure_only", "GTraj")
)
PUBLISHED_FRAPPE = {
  "MPJPE": 41.8,
  "PMPJPE": 30.2,
  "PVE": 58.6,
  "Accel": 3.0,
  "WMPJPE": 60.8,
  "WAMPJPE": 44.6,
  "RTE": 41.6,
  "Jitter": 6.0,
  "WBCE": 110.2,
  "GTraj": 62.2,  # Table 5's full model
}

# Table 2's pressure-only row (the fusion table quotes three of its columns).
PUBLISHED_PRESSURE = dict(zip((*POSE, "GTraj", "GMPJPE"), (90.6, 58.5, 70.2, 32.4, 85.9, 127.6)))


@dataclasses.dataclass(frozen=True)
class Table:
  """A paper table: its rows, columns ``(metrics table, column)``, the published row beside each
  of ours (``{row: (published name, {column: value})}``), and its claims: ``(better, worse,
  column)`` (better's mean is lower) or ``(a, b, column, "same")``."""

  title: str
  rows: tuple
  columns: tuple
  published: dict
  claims: tuple
  baselines: tuple = (B1,)


TABLES = {
  "pressure": Table(
    "Pressure only (paper Table 2) against the baselines B1-B3",
    ("pressure_only",),
    _cols("pressure_only", *POSE, "GTraj", "GMPJPE"),
    {
      "pressure_only": ("ours (paper)", PUBLISHED_PRESSURE),
    },
    tuple(("pressure_only", B1, c) for c in (*POSE, "GTraj", "GMPJPE"))
    + tuple(("pressure_only", b, c) for b in (B2, B3) for c in ("MPJPE", "GTraj")),
    (B1, B2, B3),
  ),
  "fusion": Table(
    "Fusion (paper Tables 3-4): image-only, pressure-only and FRAPPE",
    ("image_only", "pressure_only", "frappe"),
    FUSION_COLUMNS,
    {
      "image_only": ("VIBE", {"MPJPE": 59.7, "PMPJPE": 40.9, "PVE": 82.9, "Accel": 19.6}),
      "pressure_only": (
        "pressure-only (Table 2)",
        {c: PUBLISHED_PRESSURE[c] for c in ("MPJPE", "PMPJPE", "GTraj")},
      ),
      "frappe": ("FRAPPE", PUBLISHED_FRAPPE),
    },
    (
      ("frappe", "pressure_only", "MPJPE"),
      ("frappe", "pressure_only", "PMPJPE"),
      ("frappe", "image_only", "MPJPE"),
      ("frappe", "image_only", "PMPJPE"),
      ("frappe", "image_only", "WMPJPE"),
      ("pressure_only", "image_only", "GTraj"),
    ),
  ),
  "ablation": Table(
    "Ablation (paper Table 5)",
    ("frappe", "frappe_no_lsam", "frappe_no_fcam", "frappe_no_contact", "frappe_no_2d"),
    _cols("ablation", "GTraj", "GMPJPE", "Jitter", "MPJPE", "FS"),
    {
      row: (LABELS[row], dict(zip(("GTraj", "GMPJPE", "Jitter", "MPJPE", "FS"), values)))
      for row, values in (
        ("frappe", (62.2, 68.6, 6.0, 40.5, 3.6)),
        ("frappe_no_lsam", (93.1, 92.9, 6.3, 44.4, 3.6)),
        ("frappe_no_fcam", (66.0, 70.7, 6.6, 39.5, 3.9)),
        ("frappe_no_contact", (68.7, 75.9, 8.5, 42.6, 5.7)),
        ("frappe_no_2d", (82.1, 95.5, 5.5, 52.2, 3.3)),
      )
    },
    # What the paper says each removal hurts most (its Table 5's largest changes).
    (
      ("frappe", "frappe_no_lsam", "GTraj"),
      ("frappe", "frappe_no_lsam", "MPJPE"),
      ("frappe", "frappe_no_fcam", "GTraj"),
      ("frappe", "frappe_no_fcam", "Jitter"),
      ("frappe", "frappe_no_contact", "FS"),
      ("frappe", "frappe_no_contact", "Jitter"),
      ("frappe", "frappe_no_2d", "MPJPE"),
      ("frappe", "frappe_no_2d", "GMPJPE"),
    ),
  ),
  "release": Table(
    "FRAPPE (paper text) against the release-faithful variant (the published numbers' code)",
    ("frappe", "frappe_release"),
    FUSION_COLUMNS,
    {"frappe_release": ("FRAPPE (published)", PUBLISHED_FRAPPE)},
    tuple(("frappe", "frappe_release", c, "same") for c in ("MPJPE", "PMPJPE", "WMPJPE")),
  ),
}


def run_name(row: str, seed: int) -> str:
  return f"{row}-s{seed}"


def reproduce(
  table: str,
  data,
  workdir,
  *,
  size: str = "small",
  steps: int | None = None,
  seeds: int = 3,
  jobs: int = 2,
  out=print,
) -> dict:
  """Train (or reuse) every row x seed of ``table``, evaluate, write ``<table>.md`` / ``.json``.

  Args:
    table: a key of ``TABLES`` (``pressure``, ``fusion``, ``ablation``, ``release``).
    data: a prepared dataset or a raw MotionPRO-layout root (prepared into ``workdir/prepared``).
    workdir: runs, the prepared data and the tables go here.
    size: ``configs/reproduce.SIZES`` (``smoke``, ``small``, ``published``).
    steps: training steps per run (None: the size's).
    seeds: seeds 0 .. seeds - 1 per row.
    jobs: rows trained at once, each in its own process (its seeds together).

  Returns:
    the ``<table>.json`` content plus ``"markdown"`` and ``"trained"`` (the runs this call
    trained or resumed).
  """
  if table not in TABLES:
    raise ValueError(f"TABLE must be one of {', '.join(TABLES)}, got {table!r}")
  if seeds < 1:
    raise ValueError(f"--seeds must be >= 1, got {seeds}")
  if jobs < 1:
    raise ValueError(f"--jobs must be >= 1, got {jobs}")
  spec = TABLES[table]
  # Every row's config is built (and so checked) before anything trains.
  configs = {
    run_name(row, seed): (row, seed, experiment.row_config(row, size, seed, steps))
    for row in spec.rows
    for seed in range(seeds)
  }
  workdir = os.path.abspath(workdir)
  os.makedirs(os.path.join(workdir, "runs"), exist_ok=True)
  body_model = train.load_body("builtin")
  prepared = train.prepare_if_raw(data, workdir, body_model=body_model, out=out)
  request = {"size": size, "steps": next(iter(configs.values()))[2].train.num_steps}
  todo, rows = [], {}
  for name, (row, seed, config) in configs.items():
    run_dir = os.path.join(workdir, "runs", name)
    if _finished(run_dir, _run_request(size, config, row, seed)):
      out(f"{name}: finished earlier, reused")
    else:
      todo.append(name)
      rows.setdefault(row, (row, size, [], steps, workdir, prepared))[2].append(seed)
  if todo:
    out(
      f"training {len(todo)} run(s), the seeds of a row together, {jobs} row(s) at a time: "
      f"{', '.join(todo)}"
    )
    in_processes(rows, _train_row, parallel=jobs)
  dataset = PreparedDataset(prepared)
  fixed, _ = train.baseline_reports(dataset, body_model, ("B1", "B3"))
  results = {name: _load(os.path.join(workdir, "runs", name, RESULT)) for name in configs}
  result = _table(table, spec, results, fixed, dataset.synthetic, seeds, request)
  result.update(data=os.path.abspath(data), prepared=prepared, workdir=workdir)
  result["curves"] = learning_curves(
    result, fixed[B1].as_dict(), os.path.join(workdir, f"{table}_curves.png")
  )
  markdown = _markdown(result, spec)
  _files.atomic_write_bytes(
    os.path.join(workdir, f"{table}.json"), json.dumps(result, indent=2).encode()
  )
  _files.atomic_write_bytes(os.path.join(workdir, f"{table}.md"), markdown.encode())
  out(markdown)
  return {**result, "markdown": markdown, "trained": sorted(todo)}


def _run_request(size, config, row, seed) -> dict:
  """What a run's ``result.json`` says it was trained for; a later call reuses it only if equal."""
  return {"size": size, "steps": config.train.num_steps, "row": row, "seed": seed}


def _finished(run_dir, request) -> bool:
  """Whether ``run_dir`` holds the result of ``request``; a result of another request is an error
  (its runs would not be this table's)."""
  path = os.path.join(run_dir, RESULT)
  if not os.path.isfile(path):
    return False
  stored = _load(path)["request"]
  if stored != request:
    raise ValueError(
      f"{run_dir} was trained with {stored}, not {request}: use another --workdir (or the "
      f"same --size / --steps)"
    )
  return True


def _load(path) -> dict:
  return read_json_object(path)


def _train_row(row, size, seeds, steps, workdir, data):
  """The unfinished seeds of one row (in its own process): trained or resumed together
  (``train.train_seeds``: one compiled program; seeds resumed from different steps in one group
  per step), then each final state and its untrained twin (B2) evaluated, ``result.json``
  written last in each run's folder."""
  configs = {seed: experiment.row_config(row, size, seed, steps) for seed in seeds}
  dirs = {seed: os.path.join(workdir, "runs", run_name(row, seed)) for seed in seeds}
  resumed_from = {}
  for seed in seeds:
    os.makedirs(dirs[seed], exist_ok=True)
    with train.Checkpoints(dirs[seed], configs[seed].train.best_metric) as checkpoints:
      resumed_from[seed] = checkpoints.latest_step()
  groups = {}
  for seed in seeds:
    groups.setdefault(resumed_from[seed], []).append(seed)
  summaries = {}
  for group in groups.values():
    results = train.train_seeds(
      [configs[s] for s in group],
      [dirs[s] for s in group],
      data=data,
      resume=True,
      progress="lines",
    )
    summaries.update(zip(group, results))
  for seed in seeds:
    run = train.build_run(train.stored_config(dirs[seed]), dirs[seed])
    variables, _ = train.restore_variables(run, "latest")
    reports, _ = train.compare(run, {LABELS[row]: variables}, baselines=("B2",))
    result = {
      "request": _run_request(size, configs[seed], row, seed),
      "resumed_from": resumed_from[seed],
      "train": dataclasses.asdict(summaries[seed]),
      "model": reports[LABELS[row]].as_dict(),
      "B2": reports[B2].as_dict(),
    }
    _files.atomic_write_bytes(
      os.path.join(dirs[seed], RESULT), json.dumps(result, indent=2).encode()
    )
  return sorted(summaries)


def _value(report: dict, table: str, column: str) -> float:
  value = report["tables"][table][column]["value"]
  return math.nan if value is None else float(value)


def _stats(values) -> dict:
  a = np.asarray(values, np.float64)
  finite = a[np.isfinite(a)]
  mean = float(finite.mean()) if finite.size else None
  std = float(finite.std(ddof=1)) if finite.size > 1 else 0.0 if finite.size else None
  return {"mean": mean, "std": std, "values": [None if math.isnan(v) else v for v in a.tolist()]}


def _table(table, spec: Table, results, fixed, synthetic, seeds, request) -> dict:
  """The rows (ours and the baselines: per column mean, std, per-seed values) and the claims."""
  rows = {}
  for row in spec.rows:
    reports = [results[run_name(row, s)]["model"] for s in range(seeds)]
    rows[LABELS[row]] = _row(spec, reports, seeds, row)
  for label in spec.baselines:
    if label == B2:  # the untrained pressure-only model of each seed
      reports = [results[run_name(spec.rows[0], s)]["B2"] for s in range(seeds)]
    else:
      reports = [fixed[label].as_dict()]
    rows[label] = _row(spec, reports, len(reports), None)
  claims = [_claim(spec, rows, *c) for c in spec.claims]
  units = {col: metrics.UNITS[_key(t, col)] for t, col in spec.columns}
  return {
    "table": table,
    "title": spec.title,
    "synthetic": bool(synthetic),
    "seeds": seeds,
    **request,
    "units": units,
    "rows": rows,
    "claims": claims,
    "rule": RULE,
    "same_rule": SAME_RULE,
  }


def _key(table, column) -> str:
  return dict(metrics.TABLES[table][1])[column]


def _row(spec: Table, reports, seeds, row) -> dict:
  name, published = spec.published.get(row, (None, {}))
  return {
    "row": row,
    "seeds": seeds,
    "columns": {col: _stats([_value(r, t, col) for r in reports]) for t, col in spec.columns},
    "published": {"name": name, "values": published} if name else None,
  }


def _claim(spec: Table, rows, a, b, column, kind="less") -> dict:
  la, lb = (LABELS.get(x, x) for x in (a, b))
  sa, sb = rows[la]["columns"][column], rows[lb]["columns"][column]
  text = f"{la} and {lb} agree on {column}" if kind == "same" else f"{la} below {lb} on {column}"
  if sa["mean"] is None or sb["mean"] is None:
    return {"claim": text, "verdict": "undefined (no value)", "column": column}
  diff = sb["mean"] - sa["mean"]  # > 0: a is lower (better)
  pooled = math.sqrt((sa["std"] ** 2 + sb["std"] ** 2) / 2)
  noise = abs(diff) <= pooled
  if kind == "same":
    verdict = "holds" if noise else "does not hold"
  else:
    verdict = "within noise" if noise else "holds" if diff > 0 else "does not hold"
  return {
    "claim": text,
    "verdict": verdict,
    "column": column,
    "a": sa["mean"],
    "b": sb["mean"],
    "difference": diff,
    "pooled_std": pooled,
  }


def _fmt(stats) -> str:
  if stats["mean"] is None:
    return "n/a"
  if sum(v is not None for v in stats["values"]) < 2:  # one seed, or a baseline: no spread
    return f"{stats['mean']:.1f}"
  return f"{stats['mean']:.1f} ± {stats['std']:.1f}"


def _markdown(result, spec: Table) -> str:
  cols = [col for _, col in spec.columns]
  data = "SYNTHETIC data" if result["synthetic"] else "the data given"
  lines = [
    f"## {result['title']}",
    "",
    f"Ours: {data} ({result['data']}), size {result['size']}, {result['steps']} steps, "
    + (
      f"mean ± std over {result['seeds']} seeds" if result["seeds"] > 1 else "one seed (no spread)"
    )
    + " (B1, B3: no seed). Published: on MotionPRO "
    f"(paper), for orientation only{' -- not comparable to SYNTHETIC numbers' if result['synthetic'] else ''}.",
    "",
    "| row | numbers | " + " | ".join(f"{c} ({result['units'][c]})" for c in cols) + " |",
    "|---|---|" + "---|" * len(cols),
  ]
  source = "SYNTHETIC" if result["synthetic"] else "ours"
  for label, row in result["rows"].items():
    lines.append(
      f"| {label} | {source} | " + " | ".join(_fmt(row["columns"][c]) for c in cols) + " |"
    )
    if row["published"]:
      pub = row["published"]
      lines.append(
        f"| {pub['name']} | published (MotionPRO) | "
        + " | ".join(f"{pub['values'][c]:g}" if c in pub["values"] else "—" for c in cols)
        + " |"
      )
  lines += ["", f"Claims ({source}; rule: {result['rule']}; 'agree': {result['same_rule']}):", ""]
  for c in result["claims"]:
    detail = (
      f": {c['a']:.1f} vs {c['b']:.1f} (difference {c['difference']:+.1f}, pooled std "
      f"{c['pooled_std']:.1f})"
      if "difference" in c
      else ""
    )
    lines.append(f"- {c['claim']}: **{c['verdict']}**{detail}")
  lines += ["", f"Learning curves: {os.path.basename(result['curves'])}"]
  return "\n".join(lines) + "\n"


CURVES = _cols("pressure_only", "MPJPE", "PMPJPE", "LPMPJPE", "GTraj")


def learning_curves(result: dict, b1: dict, path) -> str:
  """``path`` (a PNG): validation MPJPE, PMPJPE, LPMPJPE and GTraj against the step for every
  row of a ``reproduce`` result (mean over its seeds, the band from the lowest to the highest
  seed), from the runs' ``log.jsonl``; B1 (its report, ``EvalReport.as_dict``) dashed."""
  from matplotlib.figure import Figure

  from frappe_jax import viz

  fig = Figure(figsize=(13, 3.4), dpi=72, layout="constrained")
  axes = fig.subplots(1, len(CURVES))
  for row in (r["row"] for r in result["rows"].values() if r["row"] is not None):
    curves = {}
    for seed in range(result["seeds"]):
      log = os.path.join(result["workdir"], "runs", run_name(row, seed), "log.jsonl")
      for rec in viz.read_log(log):
        if rec["kind"] == "eval":
          curves.setdefault(rec["step"], []).append(rec)
    steps = sorted(curves)
    for ax, (table, column) in zip(axes, CURVES):
      key = "val/" + _key(table, column)
      v = np.array([[np.nan if r.get(key) is None else r[key] for r in curves[s]] for s in steps])
      (line,) = ax.plot(steps, np.nanmean(v, axis=1), label=LABELS[row])
      ax.fill_between(
        steps, np.nanmin(v, axis=1), np.nanmax(v, axis=1), alpha=0.2, lw=0, color=line.get_color()
      )
  for ax, (table, column) in zip(axes, CURVES):
    level = _value(b1, table, column)
    ax.axhline(level, color="k", ls="--", lw=1, label=B1)
    lo, hi = ax.get_ylim()  # axhline leaves the limits alone: B1 may lie outside the curves'
    ax.set_ylim(min(lo, 0.95 * level), max(hi, 1.05 * level))
    ax.set(title=f"val {column}", xlabel="step", ylabel=metrics.UNITS[_key(table, column)])
  axes[-1].legend(loc="upper right", fontsize=8)
  data = "SYNTHETIC" if result["synthetic"] else "ours"
  fig.suptitle(
    f"{result['title']}: learning curves ({data}, size {result['size']}, "
    + ("1 seed)" if result["seeds"] == 1 else f"{result['seeds']} seeds: mean, band min-max)"),
    fontsize=10,
  )
  return viz.save_png(fig, path)
