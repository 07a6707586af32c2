"""``frappe-jax eval``'s figures: every validation sequence (or the chosen ones), named in the
titles and files, from the run's predictions (an untrained tiny FRAPPE on SYNTHETIC data)."""

import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body, train
from frappe_jax.train import report


@pytest.fixture(scope="module")
def predicted(tmp_path_factory, tiny_dataset):
  root = tmp_path_factory.mktemp("eval_figures")
  run = train.build_run(train.load_config("smoke"), root / "run", data=tiny_dataset.path)
  return run, run.predict(run.untrained)


def test_sequence_arrays_are_the_predicted_and_true_joints(predicted, builtin_model):
  run, preds = predicted
  arrays = train.sequence_arrays(run, preds, 1)
  seq = preds.seq_ids[1]
  assert arrays["name"] == run.dataset.sequences[seq].name
  betas = jnp.asarray(run.dataset.array("betas")[seq])
  expected = body.joints_only(builtin_model, betas, preds.rotmat[1], preds.transl[1])
  np.testing.assert_allclose(arrays["pred_joints"], expected, atol=1e-5)
  n, start = len(arrays["pred_joints"]), run.dataset.sequences[seq].offset
  assert n == run.dataset.sequences[seq].length
  np.testing.assert_array_equal(arrays["gt_joints"], run.dataset.array("joints")[start : start + n])
  assert arrays["pressure"].shape == (n, 16, 12) and arrays["contact"].shape == (n, 10)


def test_figures_cover_every_validation_sequence_or_the_chosen_one(predicted, tmp_path):
  run, preds = predicted
  names = [run.dataset.sequences[s].name for s in preds.seq_ids]
  assert len(names) == 2  # the validation subject's stand and walk
  paths = report._figures(run, preds, tmp_path / "all", tmp_path / "no_log.jsonl", "tiny", None)
  kinds = ("pressure", "skeleton", "root_height", "trajectory")
  expected = [f"{n.replace('/', '_')}_{k}.png" for n in names for k in kinds]
  assert sorted(p.split("/")[-1] for p in paths) == sorted(expected)
  (walk,) = [n for n in names if n.endswith("walk")]
  paths = report._figures(run, preds, tmp_path / "one", tmp_path / "no_log.jsonl", "tiny", [walk])
  assert sorted(p.split("/")[-1] for p in paths) == sorted(
    f"{walk.replace('/', '_')}_{k}.png" for k in kinds
  )
  with pytest.raises(ValueError, match="no validation sequence.*they are"):
    report._figures(run, preds, tmp_path / "x", tmp_path / "no_log.jsonl", "tiny", ["S01/nope"])
