"""Training: the step (loss goes down, determinism, the non-finite guard, freezing, schedules),
stitched evaluation, baselines, checkpoints with exact resume, logs, configs.

Everything runs on one tiny synthetic dataset (6 subjects, 16 x 12 mat) and the ``smoke`` config's
tiny FRAPPE; the compiled step is shared through module fixtures.
"""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from frappe_jax import body, mat, models, train
from frappe_jax._log import read_log
from frappe_jax.data import pipeline
from frappe_jax.train import checkpoints


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
  return tiny_dataset


def _config(**train_fields):
  config = train.load_config("smoke")
  config.train.update(train_fields)
  return config


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
  return train.build_run(_config(), tmp_path_factory.mktemp("run"), data=dataset.path)


def _batch(run, index=0):
  it = pipeline.make_train_iterator(run.dataset, batch_size=4, window=8, stride=8, seed=index)
  return train.shard_batch(next(it), run.mesh, run.batch_keys)


def _leaves_equal(a, b):
  return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_owner_starts_matches_brute_force():
  rng = np.random.default_rng(0)
  for window, stride in ((20, 10), (20, 20), (20, 7), (8, 3), (5, 1)):
    for length in [1, window - 1, window, window + 1] + list(rng.integers(1, 90, 6)):
      starts = pipeline.window_starts(int(length), window, stride)
      frames = np.arange(length)
      got = train.owner_starts(frames, length, window, stride)
      c = (window - 1) / 2
      for f in frames:
        holding = [s for s in starts if s <= f < s + window]
        dist = [abs(f - s - c) for s in holding]
        want = holding[int(np.argmin(dist))]  # argmin takes the first: the earlier window
        assert got[f] == want, (window, stride, length, f)
  # Window 20, stride 10, 45 frames: windows start at 0, 10, 20, 30 (the last runs past the end);
  # window 0 owns frames 0..14, window 10 owns 15..24, window 20 owns 25..34, window 30 the rest.
  frames = np.array([0, 14, 15, 24, 25, 34, 35, 44])
  np.testing.assert_array_equal(
    train.owner_starts(frames, 45, 20, 10), [0, 0, 10, 10, 20, 20, 30, 30]
  )


def test_steps_on_a_fixed_batch_lower_the_loss(run):
  batch = _batch(run)
  state = run.fresh_state()
  key = jax.random.key(0)
  losses = []
  for _ in range(8):
    state, m = run.train_step(state, batch, key, run.body_model)
    losses.append(float(m["loss"]))
  assert losses[-1] < 0.7 * losses[0], losses
  assert int(state.step) == 8 and int(state.nonfinite) == 0
  assert set(m) >= {
    "loss",
    "loss/pose",
    "loss/joints3d",
    "loss/proj2d",
    "loss/trans",
    "loss/contact",
    "grad_norm",
    "lr",
    "finite",
  }
  # The reported total is the weighted sum of the terms (smoke: the FRAPPE weights).
  weights = run.config.loss.weights
  total = sum(weights[t] * float(m[f"loss/{t}"]) for t in weights)
  assert float(m["loss"]) == pytest.approx(total, rel=1e-5)
  assert float(m["lr"]) == pytest.approx(run.config.optim.learning_rate)


def test_the_initial_pose_is_an_input_of_the_step(run):
  """Another dataset's mean pose makes the same program (one compile serves both); the step reads
  the pose from the state and never changes it."""
  batch, key = _batch(run), jax.random.key(0)
  other = run.config.model.copy_and_resolve_references()
  moved = np.asarray(other.init_transl, np.float32) + np.float32([0.5, 0.0, 0.0])
  other.init_transl = tuple(float(x) for x in moved)
  step = train.make_train_step(models.build_model(other), run.optimizer, run.config.loss, run.mesh)
  assert step is run.train_step  # the starting point is not part of the step's structure
  state = run.fresh_state()
  lowered = step.lower(state, batch, key, run.body_model).as_text()
  assert lowered == run.train_step.lower(state, batch, key, run.body_model).as_text()

  start = state.constants["regressor"]
  np.testing.assert_allclose(start["init_transl"], run.config.model.init_transl, rtol=1e-6)
  np.testing.assert_allclose(start["init_pose6d"], run.config.model.init_pose6d, rtol=1e-6)
  _, m = step(run.fresh_state(), batch, key, run.body_model)
  shifted = {**state.constants, "regressor": {**start, "init_transl": jnp.asarray(moved)}}
  after, m_shifted = step(state.replace(constants=shifted), batch, key, run.body_model)
  # 0.5 m along x over the 3 translation values: about 0.5**2 / 3 more squared error.
  assert float(m_shifted["loss/trans"]) > float(m["loss/trans"]) + 0.06
  np.testing.assert_array_equal(after.constants["regressor"]["init_transl"], moved)


def test_same_seed_same_run_other_seed_other_run(run, dataset, tmp_path):
  batch = _batch(run)

  def two_steps(r):
    state = r.fresh_state()
    for _ in range(2):
      state, _ = r.train_step(state, batch, jax.random.key(3), r.body_model)
    return state.params

  a, b = two_steps(run), two_steps(run)
  assert _leaves_equal(a, b)
  other = train.build_run(_config(seed=1), tmp_path, data=dataset.path)
  assert not _leaves_equal(a, two_steps(other))


def test_non_finite_loss_leaves_the_state_unchanged(run):
  batch = dict(_batch(run))
  state = run.fresh_state()
  state, _ = run.train_step(state, batch, jax.random.key(0), run.body_model)  # a real opt state
  before = jax.device_get(state)
  bad = dict(batch, transl=batch["transl"].at[0, 0, 0].set(jnp.nan))
  state, m = run.train_step(state, bad, jax.random.key(0), run.body_model)
  assert not bool(m["finite"]) and not math.isfinite(float(m["loss"]))
  assert int(state.nonfinite) == 1 and int(state.step) == 2
  for field in ("params", "opt_state", "batch_stats"):
    assert _leaves_equal(getattr(before, field), getattr(state, field)), field
  state, m = run.train_step(state, batch, jax.random.key(0), run.body_model)
  assert bool(m["finite"]) and int(state.nonfinite) == 1
  assert not _leaves_equal(before.params, state.params)


def test_frozen_blocks_get_no_update(run):
  config = _config()
  config.optim.freeze = ("pressure_encoder",)
  opt = train.make_optimizer(config.optim, 10, run.untrained["params"])
  step = train.make_train_step(run.model, opt, config.loss.to_dict(), run.mesh)
  state = train.create_state(
    jax.tree.map(jnp.copy, run.untrained), opt, run.mesh, config.loss.weights
  )
  before = jax.device_get(state)
  state, m = step(state, _batch(run), jax.random.key(0), run.body_model)
  after = jax.device_get(state)
  assert _leaves_equal(before.params["pressure_encoder"], after.params["pressure_encoder"])
  assert not _leaves_equal(before.params["regressor"], after.params["regressor"])
  # No running statistics either: the frozen encoder's eval output must not drift.
  enc = "pressure_encoder"
  assert _leaves_equal(before.batch_stats[enc], after.batch_stats[enc])
  # The gradient norm is the trained blocks' only: below the same step's norm unfrozen.
  _, full = run.train_step(run.fresh_state(), _batch(run), jax.random.key(0), run.body_model)
  assert 0 < float(m["grad_norm"]) < float(full["grad_norm"])
  np.testing.assert_allclose(float(m["loss"]), float(full["loss"]), rtol=1e-6)
  config.optim.freeze = ("no_such_block",)
  with pytest.raises(ValueError, match="no_such_block"):
    train.make_optimizer(config.optim, 10, run.untrained["params"])


def test_schedules_and_plateau(run):
  config = _config()
  config.optim.update(
    schedule="warmup_cosine",
    warmup_steps=4,
    learning_rate=1e-2,
    final_lr_factor=0.1,
    plateau_patience=2,
    plateau_factor=0.5,
  )
  opt = train.make_optimizer(config.optim, 20, run.untrained["params"])
  sched = train.step.learning_rate(opt.hyper, jnp.array([0, 2, 4, 20]))
  np.testing.assert_allclose(sched, [0.0, 5e-3, 1e-2, 1e-3], rtol=1e-6, atol=1e-9)
  config.optim.schedule = "triangle"
  with pytest.raises(ValueError, match="optim.schedule"):
    train.make_optimizer(config.optim, 20, run.untrained["params"])
  # Patience 2 counts evaluations, as torch's ReduceLROnPlateau: a flat validation loss (the first
  # call sets the best value) is tolerated twice and halves the scale at the third; an
  # improvement resets the count.
  # The logged learning rate is the one the update used: a skipped step does not advance the
  # schedule (it counts the updates applied: the steps less the skipped ones).
  step = train.make_train_step(run.model, opt, config.loss.to_dict(), run.mesh)
  state = train.create_state(
    jax.tree.map(jnp.copy, run.untrained), opt, run.mesh, config.loss.weights
  )
  batch = dict(_batch(run))
  bad = dict(batch, transl=batch["transl"].at[0, 0, 0].set(jnp.nan))
  lrs = []
  for b in (bad, batch, batch):
    state, m = step(state, b, jax.random.key(0), run.body_model)
    lrs.append(float(m["lr"]))
  np.testing.assert_allclose(lrs, [0.0, 0.0, 2.5e-3], atol=1e-9)
  state = train.create_state(jax.tree.map(jnp.copy, run.untrained), opt)
  scales = []
  for value in (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5):
    state = train.plateau_update(state, opt, value)
    scales.append(float(state.plateau.scale))
  assert scales == [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.25]


def _other_numbers():
  """The smoke config with other values of every number that is an input of the steps: the
  schedule's (kind, rate, warmup, final factor, length), weight decay, clipping (from none to a
  norm) and every loss weight (one of them 0)."""
  config = _config(num_steps=9)
  config.optim.update(
    schedule="warmup_cosine",
    learning_rate=3e-3,
    warmup_steps=2,
    final_lr_factor=0.2,
    weight_decay=0.5,
    clip_norm=0.25,
  )
  config.loss.weights = {"pose": 2.0, "joints3d": 3.0, "proj2d": 0.0, "trans": 0.5, "contact": 1.5}
  return config


def test_the_numbers_are_inputs_of_the_compiled_steps(run, dataset, tmp_path):
  """A config that differs in numbers only gets the same jitted train and eval steps, lowering to
  the same programs (what the persistent cache keys on in another process), and running them
  traces and compiles nothing; the steps read the numbers from the state."""
  batch, key = _batch(run), jax.random.key(0)
  state = run.fresh_state()
  weights = state.hyper["loss_weights"]
  args = (batch, key, run.body_model)
  # Compiled before counting, at the shapes used below (evaluation's windows are others).
  run.train_step(run.fresh_state(), *args)
  run.eval_step(train.variables_of(state), batch, run.body_model, weights)
  run.predict(train.variables_of(state))
  assert run.config.optim.clip_norm is None and run.config.optim.schedule == "constant"
  compiles = []

  def record(event, seconds, fun_name="", **kwargs):
    if event.startswith("/jax/core/compile/") and "_step" in fun_name:
      compiles.append((event, fun_name))

  jax.monitoring.register_event_duration_secs_listener(record)
  try:
    other = train.build_run(_other_numbers(), tmp_path, data=dataset.path)
    assert other.train_step is run.train_step and other.eval_step is run.eval_step
    state_b = other.fresh_state()
    for k, v in jax.device_get(state_b.hyper["loss_weights"]).items():
      assert v == other.config.loss.weights[k], k
    new, m = other.train_step(other.fresh_state(), *args)
    total, terms = other.eval_step(
      train.variables_of(new), batch, other.body_model, state_b.hyper["loss_weights"]
    )[2:4]
    preds = other.predict(train.variables_of(new))
  finally:
    jax.monitoring.unregister_event_duration_listener(record)
  assert compiles == []  # neither traced, lowered nor compiled again
  train_text = run.train_step.lower(state, *args).as_text()
  assert other.train_step.lower(state_b, *args).as_text() == train_text
  variables = train.variables_of(state)
  lowered = [
    r.eval_step.lower(variables, batch, r.body_model, s.hyper["loss_weights"]).as_text()
    for r, s in ((run, state), (other, state_b))
  ]
  assert lowered[0] == lowered[1]
  # The numbers took effect: the warmup's first rate is 0, the losses are the new weighted sums.
  w = other.config.loss.weights
  assert float(m["lr"]) == 0.0
  assert float(m["loss"]) == pytest.approx(sum(w[t] * float(m[f"loss/{t}"]) for t in w), rel=1e-5)
  assert float(total) == pytest.approx(sum(w[t] * float(terms[t]) for t in w), rel=1e-5)
  assert preds.loss == pytest.approx(sum(w[t] * preds.terms[t] for t in w), rel=1e-5)


def test_the_learning_rate_is_optax_schedule_and_the_state_sets_it(run):
  """``step.learning_rate`` gives optax's schedules at every step (to float32 rounding), whatever
  the numbers; a state with ten times the rate moves the parameters ten times as far."""
  counts = jnp.arange(30, dtype=jnp.int32)
  cases = [
    ("constant", 0, 0.0, optax.constant_schedule(2e-3)),
    ("constant", 5, 0.0, optax.linear_schedule(0.0, 2e-3, 5)),
    ("cosine", 0, 0.1, optax.warmup_cosine_decay_schedule(2e-3, 2e-3, 0, 20, 2e-4)),
    ("warmup_cosine", 4, 0.0, optax.warmup_cosine_decay_schedule(0.0, 2e-3, 4, 20, 0.0)),
    ("warmup_cosine", 25, 0.5, optax.warmup_cosine_decay_schedule(0.0, 2e-3, 25, 26, 1e-3)),
  ]
  for schedule, warmup, final, reference in cases:
    config = _config()
    config.optim.update(
      schedule=schedule, warmup_steps=warmup, final_lr_factor=final, learning_rate=2e-3
    )
    opt = train.make_optimizer(config.optim, 20, run.untrained["params"])
    np.testing.assert_allclose(
      train.step.learning_rate(opt.hyper, counts), reference(counts), rtol=2e-7, atol=0
    )

  batch, key = _batch(run), jax.random.key(0)
  start = jax.device_get(run.fresh_state().params)
  moved = {}
  for factor in (1, 10):
    state = run.fresh_state()
    rate = state.hyper["learning_rate"] * factor
    expected = float(rate)  # before the step: it donates the state, ``rate`` with it
    state, m = run.train_step(
      state.replace(hyper={**state.hyper, "learning_rate": rate}), batch, key, run.body_model
    )
    assert float(m["lr"]) == pytest.approx(expected)
    moved[factor] = jax.tree.map(lambda a, b: np.float64(a) - b, state.params, start)
  for p, small, large in zip(*(jax.tree.leaves(t) for t in (start, moved[1], moved[10]))):
    # Each move is the float32 sum p + update minus p, rounded to half a unit in the last place
    # of the sum (at most two of p's units): ten small moves may miss the large one by 11.
    assert np.all(np.abs(large - 10 * small) <= 11 * np.spacing(np.abs(p)) + 1e-5 * np.abs(large))
  assert any(np.any(x != 0) for x in jax.tree.leaves(moved[1]))


def test_stitching_gives_each_frame_its_most_central_window(run, dataset):
  """A stand-in eval step that writes each window's (sequence, start, position) as the
  translation: the stitched result must name the owner window of every frame."""

  def fake_step(variables, batch, body_model):
    b, t = batch["mask"].shape
    pos = jnp.broadcast_to(jnp.arange(t, dtype=jnp.float32), (b, t))
    start = jnp.broadcast_to(batch["start"][:, None].astype(jnp.float32), (b, t))
    seq = jnp.broadcast_to(batch["seq_id"][:, None].astype(jnp.float32), (b, t))
    transl = jnp.stack([seq, start, pos], -1)
    rot = jnp.broadcast_to(jnp.eye(3), (b, t, 24, 3, 3))
    return rot, transl, jnp.float32(2.0), {"pose": jnp.float32(1.0)}, jnp.sum(batch["mask"])

  preds = train.predict_split(
    fake_step,
    None,
    dataset,
    None,
    window=8,
    stride=3,
    batch_size=5,
    mesh=run.mesh,
    keys=("mask", "start", "seq_id"),
  )
  assert preds.seq_ids == dataset.split("val") and preds.loss == pytest.approx(2.0)
  assert preds.terms == {"pose": pytest.approx(1.0)}
  for sid, tr in zip(preds.seq_ids, preds.transl):
    n = dataset.sequences[sid].length
    owner = train.owner_starts(np.arange(n), n, 8, 3)
    np.testing.assert_array_equal(tr[:, 0], sid)
    np.testing.assert_array_equal(tr[:, 1], owner)
    np.testing.assert_array_equal(tr[:, 1] + tr[:, 2], np.arange(n))  # start + position = frame


def test_baselines_put_the_pelvis_where_the_design_says(run, dataset, builtin_model):
  seq_ids = dataset.split("val")
  joints = dataset.array("joints")
  train_rows = np.concatenate(
    [
      np.arange(
        dataset.sequences[i].offset, dataset.sequences[i].offset + dataset.sequences[i].length
      )
      for i in dataset.split("train")
    ]
  )
  height = joints[train_rows, 0, 2].mean()
  b1 = train.baseline_predictions(dataset, builtin_model, seq_ids, "B1")
  b3 = train.baseline_predictions(dataset, builtin_model, seq_ids, "B3")
  mean_rot = np.asarray(body.rot6d_to_matrix(jnp.asarray(dataset.mean_pose()["pose6d"])))
  for k, sid in enumerate(seq_ids):
    info = dataset.sequences[sid]
    betas = jnp.asarray(dataset.array("betas")[sid])
    for preds, name in ((b1, "B1"), (b3, "B3")):
      np.testing.assert_allclose(
        preds.rotmat[k], np.broadcast_to(mean_rot, preds.rotmat[k].shape), atol=1e-6
      )
      pelvis = np.asarray(
        body.joints_only(
          builtin_model, betas, jnp.asarray(preds.rotmat[k]), jnp.asarray(preds.transl[k])
        )
      )[:, 0]
      np.testing.assert_allclose(pelvis[:, 2], height, atol=1e-5, err_msg=name)
    p1 = np.asarray(
      body.joints_only(builtin_model, betas, jnp.asarray(b1.rotmat[k]), jnp.asarray(b1.transl[k]))
    )[:, 0]
    centre = np.broadcast_to(np.array(dataset.geometry.center), (info.length, 2))
    np.testing.assert_allclose(p1[:, :2], centre, atol=1e-5)
    press = dataset.array("pressure")[info.offset : info.offset + info.length].astype(np.float64)
    centres = np.asarray(mat.cell_centers(dataset.geometry))[
      ..., :2
    ]  # (H, W, 2) world xy of each cell
    total = press.sum((1, 2))
    cop = np.einsum("thw,hwc->tc", press, centres) / np.maximum(total, 1e-12)[:, None]
    cop = np.where(total[:, None] > 0, cop, np.array(dataset.geometry.center))
    p3 = np.asarray(
      body.joints_only(builtin_model, betas, jnp.asarray(b3.rotmat[k]), jnp.asarray(b3.transl[k]))
    )[:, 0]
    np.testing.assert_allclose(p3[:, :2], cop, atol=1e-4)
  with pytest.raises(ValueError, match="B2"):
    train.baseline_predictions(dataset, builtin_model, seq_ids, "B2")
  reports, preds = train.compare(run, {}, baselines=("B1",))
  assert list(reports) == list(preds) == ["B1 mean pose"]
  np.testing.assert_array_equal(preds["B1 mean pose"].transl[0], b1.transl[0])
  with pytest.raises(ValueError, match="B4"):
    train.compare(run, {}, baselines=("B4",))


def _final_state(workdir):
  """The full TrainState of a work directory's latest checkpoint."""
  run = train.build_run(train.stored_config(workdir), workdir)
  with checkpoints.open_checkpoints(run) as c:
    state, _ = c.restore(c.latest_step(), checkpoints.abstract_state(run))
    return jax.device_get(state)


def test_resume_continues_exactly_and_survives_a_half_written_checkpoint(dataset, tmp_path):
  config = _config(num_steps=6, eval_every=2, log_every=1)
  straight = train.train(config, tmp_path / "straight", data=dataset.path, progress=False)
  parted = tmp_path / "parted"
  # Stopped between two evaluations (step 3 of eval_every 2), as an interruption would be.
  first = train.train(config, parted, data=dataset.path, progress=False, stop_after=3)
  assert first.steps == 3
  stored = (parted / "config.json").read_text()
  with pytest.raises(ValueError, match="--resume"):
    train.train(config, parted, data=dataset.path, progress=False)
  other = _config(num_steps=6, eval_every=2, log_every=1)
  other.data.batch_size = 2  # another batch order: the saved iterator position means nothing
  with pytest.raises(ValueError, match="data.batch_size"):
    train.train(other, parted, data=dataset.path, progress=False, resume=True)
  assert (parted / "config.json").read_text() == stored  # refused runs leave it alone
  # A save killed half-way leaves an orbax temporary directory: it must be ignored and cleaned.
  junk = parted / "checkpoints" / "4.orbax-checkpoint-tmp"
  junk.mkdir()
  (junk / "_CHECKPOINT_METADATA").write_text("{")
  second = train.train(config, parted, data=dataset.path, progress=False, resume=True)
  assert second.steps == 6 and straight.steps == 6 and not junk.exists()  # ignored, then removed
  a, b = _final_state(tmp_path / "straight"), _final_state(parted)
  for field in ("params", "batch_stats", "opt_state", "plateau", "step", "nonfinite", "hyper"):
    assert _leaves_equal(getattr(a, field), getattr(b, field)), field
  # Logs: the resumed run's records continue the first one's, nothing doubled.
  steps = [(r["kind"], r["step"]) for r in read_log(parted / "log.jsonl")]
  straight_log = read_log(tmp_path / "straight" / "log.jsonl")
  assert steps == [(r["kind"], r["step"]) for r in straight_log]
  assert [s for k, s in steps if k == "train"] == [1, 2, 3, 4, 5, 6]
  assert [s for k, s in steps if k == "eval"] == [2, 4, 6]
  assert os.listdir(parted / "tensorboard")


def test_a_resume_takes_the_numbers_of_its_config(dataset, tmp_path):
  """The checkpoint holds the numbers a step was taken with; a resume takes the config's (here
  ``--set optim.learning_rate=...``), as a fresh start does."""
  config = _config(num_steps=2, eval_every=2, log_every=1)
  train.train(config, tmp_path, data=dataset.path, progress=False, stop_after=1)
  lr = float(jax.device_get(_final_state(tmp_path).hyper["learning_rate"]))
  assert lr == pytest.approx(config.optim.learning_rate)
  faster = train.apply_overrides(config, ["optim.learning_rate=4e-3"])
  train.train(faster, tmp_path, data=dataset.path, progress=False, resume=True)
  assert float(jax.device_get(_final_state(tmp_path).hyper["learning_rate"])) == np.float32(4e-3)
  rates = [r["lr"] for r in read_log(tmp_path / "log.jsonl") if r["kind"] == "train"]
  assert rates == pytest.approx([config.optim.learning_rate, 4e-3])


def test_a_run_of_the_previous_version_is_refused_with_the_reason(run, tmp_path):
  """A version-2 run's checkpoints hold no ``hyper``: its ``run.json`` is refused, saying so,
  before anything is restored."""
  info = train.runinfo.run_info(run.config, run.dataset, run.body_model)
  (tmp_path / "run.json").write_text(json.dumps(info | {"version": 2}))
  with pytest.raises(ValueError, match=r"'version' must be 3, got 2: .*lack the config's numbers"):
    train.runinfo.load_run_info(tmp_path)
  with pytest.raises(ValueError, match=r"retrain it.*TrainState\.hyper"):
    train.build_run(run.config, tmp_path)


def test_log_schema(dataset, tmp_path):
  summary = train.train(
    _config(num_steps=2, eval_every=2), tmp_path, data=dataset.path, progress=False
  )
  records = read_log(tmp_path / "log.jsonl")
  kinds = [r["kind"] for r in records]
  assert kinds == ["train", "train", "eval"]
  tr, ev = records[1], records[2]
  for key in (
    "step",
    "time",
    "loss",
    "loss/pose",
    "loss/joints3d",
    "loss/proj2d",
    "loss/trans",
    "loss/contact",
    "grad_norm",
    "lr",
    "nonfinite",
    "steps_per_s",
  ):
    assert key in tr, key
  for key in ("val/loss", "val/mpjpe", "val/gtraj", "val/pa_mpjpe", "lr_scale"):
    assert key in ev, key
  assert ev == summary.final
  assert json.loads((tmp_path / "config.json").read_text())["train"]["num_steps"] == 2
  (tmp_path / "bad.jsonl").write_text('{"kind": "train", "step": 1}\nnot json\n')
  with pytest.raises(ValueError, match="bad.jsonl:2"):
    read_log(tmp_path / "bad.jsonl")


def test_torn_last_log_line_is_dropped_on_resume(tmp_path):
  records = [{"kind": "train", "step": s, "loss": 1.0 / s} for s in (1, 2, 3)]
  lines = "".join(json.dumps(r) + "\n" for r in records)
  path = tmp_path / "log.jsonl"
  path.write_text(lines + '{"kind": "train", "step": 4, "lo')  # killed mid-write
  with pytest.warns(UserWarning, match=r"log\.jsonl:4: dropping a torn last line"):
    assert read_log(path) == records
  with pytest.warns(UserWarning, match="torn last line"):
    train.RunLog(tmp_path, start_step=2, tensorboard=False).close()
  assert path.read_text() == lines[: lines.index('{"kind": "train", "step": 3')]
  path.write_text('{"kind": "tr')  # killed during the first write
  with pytest.warns(UserWarning, match=r"log\.jsonl:1: dropping a torn last line"):
    train.RunLog(tmp_path, start_step=0, tensorboard=False).close()
  assert path.read_text() == ""
  # A bad line before the last, or a complete (newline-terminated) bad last line, is not a torn
  # write: still an error.
  for text, line in ((lines[:30] + "\n" + lines, 1), (lines + "{not json\n", 4)):
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"log\.jsonl:{line}: not valid JSON"):
      train.RunLog(tmp_path, start_step=3, tensorboard=False)


def test_evaluation_settings_are_checked_before_training(dataset, tmp_path):
  with pytest.raises(ValueError, match="best_metric 'val/pve'"):
    train.build_run(_config(best_metric="val/pve"), tmp_path, data=dataset.path)  # fusion table
  assert train.build_run(_config(best_metric="val/mpjpe"), tmp_path, data=dataset.path)
  with pytest.raises(ValueError, match="eval_tables"):
    train.build_run(_config(eval_tables=("humanoid",)), tmp_path, data=dataset.path)


def test_configs_load_and_ablations_change_one_thing(config_diff):
  names = train.config_names()
  assert {
    "frappe",
    "pressure_only",
    "smoke",
    "quickstart",
    "frappe_no_lsam",
    "frappe_no_fcam",
    "frappe_no_contact",
    "frappe_no_2d",
  } <= set(names)
  full = train.load_config("frappe").to_dict()
  assert full["optim"]["learning_rate"] == 5e-5 and full["optim"]["weight_decay"] == 1e-3
  assert full["data"]["batch_size"] == 64 and full["data"]["window"] == 20
  assert full["loss"]["weights"] == {
    "pose": 1.0,
    "joints3d": 10.0,
    "proj2d": 5.0,
    "trans": 1.0,
    "contact": 5.0,
  }
  assert full["model"]["size"] == "published" and full["optim"]["plateau_patience"] == 5
  pressure = train.load_config("pressure_only").to_dict()
  assert pressure["loss"]["weights"]["proj2d"] == 0.0 and pressure["model"]["kind"] == "pressure"

  expected = {
    "frappe_no_lsam": ["model.use_lsam"],
    "frappe_no_fcam": ["model.fusion"],
    "frappe_no_contact": ["loss.weights.contact"],
    "frappe_no_2d": ["loss.weights.proj2d"],
  }
  for name, fields in expected.items():
    assert config_diff(full, train.load_config(name).to_dict()) == fields, name
  assert train.load_config("quickstart:frappe,notebook").model.kind == "frappe"
  with pytest.raises(ValueError, match="unknown config"):
    train.load_config("nope")
  with pytest.raises(ValueError, match="KIND,SIZE"):
    train.load_config("quickstart:frappe,huge")


def test_config_files_and_overrides(tmp_path):
  path = tmp_path / "mine.py"
  path.write_text(
    "from frappe_jax.configs import smoke\n\ndef get_config():\n"
    "  c = smoke.get_config()\n  c.train.num_steps = 3\n  return c\n"
  )
  config = train.load_config(str(path))
  assert config.train.num_steps == 3
  config = train.apply_overrides(
    config,
    [
      "train.num_steps=7",
      "optim.learning_rate=2e-3",
      "model.fusion=concat",
      "optim.freeze=('regressor',)",
    ],
  )
  assert config.train.num_steps == 7 and config.optim.learning_rate == 2e-3
  assert config.model.fusion == "concat" and tuple(config.optim.freeze) == ("regressor",)
  with pytest.raises(ValueError, match="train.nope"):
    train.apply_overrides(config, ["train.nope=1"])
  with pytest.raises(ValueError, match="KEY=VALUE"):
    train.apply_overrides(config, ["train.num_steps"])
  with pytest.raises(FileNotFoundError, match="missing.py"):
    train.load_config(str(tmp_path / "missing.py"))


def test_bfloat16_compute_tracks_float32(run):
  """``train.precision="bfloat16"``: the layers compute in bfloat16, parameters, optimizer state
  and loss stay float32. On the same batches the first loss (the same parameters) is within 1 %
  of float32's, the next three within 10 % (Adam divides each coordinate by its own gradient
  scale, so bfloat16's rounding of a small gradient can move a parameter by the learning rate)."""
  loss_config = run.config.loss.to_dict()
  low = train.make_train_step(run.model, run.optimizer, loss_config, run.mesh, "bfloat16")
  out = {}
  for name, step in (("float32", run.train_step), ("bfloat16", low)):
    state, losses = run.fresh_state(), []
    for i in range(4):
      state, m = step(state, _batch(run, i), jax.random.key(0), run.body_model)
      losses.append(float(m["loss"]))
    out[name] = losses, state
  (f32, _), (bf16, state) = out["float32"], out["bfloat16"]
  assert np.all(np.isfinite(bf16)) and int(state.nonfinite) == 0
  np.testing.assert_allclose(bf16[0], f32[0], rtol=0.01)
  np.testing.assert_allclose(bf16[1:], f32[1:], rtol=0.1)
  assert bf16 != f32  # the bfloat16 path really computes differently
  floats = jax.tree.leaves((state.params, state.opt_state, state.batch_stats))
  assert {str(x.dtype) for x in floats if jnp.issubdtype(x.dtype, jnp.floating)} == {"float32"}
  with pytest.raises(ValueError, match="train.precision must be one of .*'float16'"):
    train.make_train_step(run.model, run.optimizer, loss_config, run.mesh, "float16")
  config = _config(precision="half")
  with pytest.raises(ValueError, match="train.precision"):
    train.validate_config(config)


def test_compiles_counts_programs_and_says_what_the_cache_did(monkeypatch):
  from frappe_jax.train import compiles

  x = jnp.ones(7, jnp.float32).block_until_ready()
  before = compiles.counts()
  f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.5)  # a program nothing else compiles
  f(x).block_until_ready()
  f(x).block_until_ready()  # the same program again: no new compile
  done = compiles.counts() - before
  assert done.programs == 1 and done.seconds > 0 and done.tracing > 0
  line = compiles.summary(done, 2.0)
  assert line.startswith(f"compiled 1 programs in {done.seconds:.1f} s of 2.0 s (+")
  monkeypatch.setattr(compiles, "_cache_dir", lambda: None)
  assert compiles.summary(done).endswith("the persistent compilation cache is off")
  lines = []
  with pytest.raises(RuntimeError), compiles.reported(lines.append, "run"):
    jax.jit(lambda x: x - 1.25)(x).block_until_ready()
    raise RuntimeError("stopped")
  assert len(lines) == 1 and lines[0].startswith("[run: compiled 1 programs in ")
