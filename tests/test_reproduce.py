"""``reproduce``: the pressure table end to end at smoke size (one row x 3 seeds of 4 steps, in a
spawned process: the two fresh seeds trained together, the interrupted one resumed), finished
runs reused, the claim rule on hand numbers, bad arguments refused."""

import json
import math
import os

import numpy as np
import pytest
from frappe_jax.configs import reproduce as experiment

from frappe_jax import cli, train
from frappe_jax.apps import reproduce

VERDICTS = {"holds", "does not hold", "within noise"}


def _quiet(*_):
  pass


def test_reproduce_resumes_an_interrupted_run_and_reuses_finished_ones(tiny_dataset, tmp_path):
  raw, workdir = os.path.join(os.path.dirname(tiny_dataset.path), "raw"), tmp_path / "w"
  runs = workdir / "runs"
  # An interrupted run: 2 of its 4 steps done, checkpointed, no result.
  prepared = train.prepare_if_raw(raw, workdir, body_model=train.load_body("builtin"), out=_quiet)
  config = experiment.row_config("pressure_only", "smoke", 0)
  train.train(config, runs / "pressure_only-s0", data=prepared, progress=False, stop_after=2)

  lines = []
  result = reproduce.reproduce("pressure", raw, workdir, size="smoke", seeds=3, out=lines.append)
  assert result["trained"] == [f"pressure_only-s{s}" for s in (0, 1, 2)]
  assert result["prepared"] == prepared and result["synthetic"] is True
  stored = [
    json.loads((runs / f"pressure_only-s{s}" / "result.json").read_text()) for s in range(3)
  ]
  assert [r["resumed_from"] for r in stored] == [2, None, None]
  assert [r["train"]["steps"] for r in stored] == [4, 4, 4]
  # Seeds 1 and 2 trained together: one group, so the same wall time; seed 0 apart, before.
  seconds = [r["train"]["seconds"] for r in stored]
  assert seconds[1] == seconds[2] != seconds[0]

  rows = result["rows"]
  assert list(rows) == ["pressure-only", *(train.BASELINE_LABELS[b] for b in ("B1", "B2", "B3"))]
  for column in ("MPJPE", "LMPJPE", "PMPJPE", "LPMPJPE", "GTraj", "GMPJPE"):
    values = [r["model"]["tables"]["pressure_only"][column]["value"] for r in stored]
    stats = rows["pressure-only"]["columns"][column]
    assert stats["values"] == values
    assert math.isclose(stats["mean"], np.mean(values)) and math.isclose(
      stats["std"], np.std(values, ddof=1)
    )
    assert rows["B1 mean pose"]["columns"][column]["std"] == 0.0
  assert rows["pressure-only"]["published"]["values"]["MPJPE"] == 90.6
  assert len(result["claims"]) == len(reproduce.TABLES["pressure"].claims)
  assert {c["verdict"] for c in result["claims"]} <= VERDICTS

  markdown = (workdir / "pressure.md").read_text()
  assert markdown == result["markdown"] and json.loads((workdir / "pressure.json").read_text())
  assert "SYNTHETIC" in markdown and "published (MotionPRO)" in markdown
  assert result["curves"] == str(workdir / "pressure_curves.png") and os.path.isfile(
    result["curves"]
  )
  for label in rows:
    assert f"| {label} |" in markdown
  for claim in result["claims"]:
    assert f"- {claim['claim']}: **{claim['verdict']}**" in markdown

  # A second call trains nothing: every result file stays as it was.
  results = sorted(runs.glob("*/result.json"))
  mtimes = [p.stat().st_mtime_ns for p in results]
  again = reproduce.reproduce("pressure", raw, workdir, size="smoke", seeds=3, out=lines.append)
  assert again["trained"] == [] and again["rows"] == rows
  assert [p.stat().st_mtime_ns for p in results] == mtimes
  # Other settings in the same workdir would mix runs of two budgets.
  with pytest.raises(ValueError, match="trained with"):
    reproduce.reproduce("pressure", raw, workdir, size="smoke", steps=5, seeds=3, out=_quiet)


def _rows(a, sa, b, sb):
  return {
    label: {"columns": {"MPJPE": {"mean": m, "std": s}}}
    for label, m, s in (("FRAPPE", a, sa), ("pressure-only", b, sb))
  }


@pytest.mark.parametrize(
  "a, sa, b, sb, verdict",
  [
    (10.0, 1.0, 13.0, 1.0, "holds"),  # 3 mm lower, pooled std 1
    (10.0, 1.0, 10.5, 1.0, "within noise"),
    (10.0, 3.0, 14.0, 5.0, "within noise"),  # pooled sqrt(17) = 4.12 > 4
    (12.0, 0.5, 10.0, 0.5, "does not hold"),
    (12.0, 0.0, 11.9, 0.0, "does not hold"),  # one seed each: the sign decides
  ],
)
def test_claim_rule_is_the_difference_of_means_against_the_pooled_std(a, sa, b, sb, verdict):
  spec = reproduce.TABLES["fusion"]
  claim = reproduce._claim(spec, _rows(a, sa, b, sb), "frappe", "pressure_only", "MPJPE")
  assert claim["verdict"] == verdict
  assert math.isclose(claim["difference"], b - a)
  assert math.isclose(claim["pooled_std"], math.sqrt((sa**2 + sb**2) / 2))
  same = reproduce._claim(spec, _rows(a, sa, b, sb), "frappe", "pressure_only", "MPJPE", "same")
  assert same["verdict"] == ("holds" if verdict == "within noise" else "does not hold")


def test_bad_table_seeds_and_size_are_refused(tmp_path, capsys):
  data, workdir = tmp_path / "data", tmp_path / "w"
  with pytest.raises(ValueError, match="TABLE must be one of pressure, fusion, ablation"):
    reproduce.reproduce("tables", data, workdir)
  with pytest.raises(ValueError, match="--seeds must be >= 1, got 0"):
    reproduce.reproduce("fusion", data, workdir, seeds=0)
  with pytest.raises(ValueError, match="size must be one of smoke, small, published"):
    reproduce.reproduce("fusion", data, workdir, size="huge")
  assert not workdir.exists()  # refused before anything is written
  argv = ["reproduce", "ablation", "--data", str(data), "--workdir", str(workdir)]
  assert cli.main([*argv, "--seeds", "0"]) == 2
  assert "--seeds must be >= 1" in capsys.readouterr().err
  assert cli.main(["reproduce", "tables", *argv[2:]]) == 2
  assert "TABLE must be one of" in capsys.readouterr().err


def test_rows_share_data_budget_and_seed_and_differ_by_their_change_only(config_diff):
  full = experiment.row_config("frappe", "small", 1).to_dict()
  assert full["train"]["num_steps"] == 400 and full["train"]["eval_every"] == 50
  assert full["train"]["seed"] == full["data"]["seed"] == 1
  assert full["optim"]["learning_rate"] == 1e-3 and full["model"]["size"] == "small"
  expected = {
    "frappe_no_lsam": ["model.use_lsam"],
    "frappe_no_fcam": ["model.fusion"],
    "frappe_no_contact": ["loss.weights.contact"],
    "frappe_no_2d": ["loss.weights.proj2d"],
  }
  for row, fields in expected.items():
    assert config_diff(experiment.row_config(row, "small", 1).to_dict(), full) == fields, row
  image = experiment.row_config("image_only", "small", 1).to_dict()
  assert config_diff(image, full) == ["model.kind"]  # FRAPPE's losses, 2D and contact included
  pressure = experiment.row_config("pressure_only", "small", 1).to_dict()
  assert sorted(config_diff(pressure, full)) == ["loss.weights.proj2d", "model.kind"]
  other_seed = experiment.row_config("frappe", "small", 2).to_dict()
  assert sorted(config_diff(other_seed, full)) == ["data.seed", "train.seed"]
  assert (
    train.load_config("reproduce:frappe_no_2d,small,1").to_dict()
    == experiment.row_config("frappe_no_2d", "small", 1).to_dict()
  )
  assert train.load_config("image_only").model.kind == "image"
  smoke = experiment.row_config("frappe", "smoke", 0, steps=6)
  assert smoke.train.num_steps == smoke.train.eval_every == 6 and smoke.model.feature_dim == 16
  with pytest.raises(ValueError, match="row must be one of"):
    experiment.row_config("vibe")
