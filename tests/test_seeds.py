"""Seeds trained together (issue 27): one process, one compiled program, each seed's run what it
would be alone.

The ``smoke`` config on the session's tiny dataset, K = 2.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import cli, train
from frappe_jax._log import read_log
from frappe_jax.train import checkpoints
from frappe_jax.train.step import stack_seeds, unstack_seeds

# One step of a seed in the seed-axis program against the same step alone, from the same state:
# float32 rounding (the vmapped convolutions and products sum in another order), a few ulp.
STEP_RTOL, STEP_ATOL = 1e-6, 1e-7
# Whole runs: the training dynamics amplify those ulp (about 3-5x a step at the smoke sizes; at
# the smoke config's 1e-3 to a 1 % loss difference by step 6), so whole runs are compared at a
# learning rate of 1e-5, where 6 steps keep the losses within RUN_RTOL. Adam's first updates
# are about lr * sign(gradient), so a parameter whose gradient is rounding noise may move either
# way: final parameters agree within PARAM_ATOL, the 6 steps' reach (another seed's parameters
# lie ~1e3 times farther).
RUN_LR, RUN_RTOL, RUN_ATOL, PARAM_ATOL = 1e-5, 2e-4, 1e-6, 1e-4


def _seed(seed, **train_fields):
  config = train.load_config("smoke")
  config.train.update(seed=seed, **train_fields)
  config.data.seed = seed
  return config


def _close(got, want, rtol, atol):
  jax.tree.map(lambda g, w: np.testing.assert_allclose(g, w, rtol=rtol, atol=atol), got, want)


def test_the_seed_axis_step_is_each_seeds_own_step(tiny_dataset, tmp_path):
  """K = 2 seeds (their own initialisation, batches and dropout keys), three steps, each taken
  from the one-seed trajectory: every metric and every leaf of the state agree."""
  runs = [train.build_run(_seed(s), tmp_path / str(s), data=tiny_dataset.path) for s in (0, 1)]
  run = runs[0]
  together = train.make_train_step(
    run.model, run.optimizer, run.config.loss.to_dict(), run.mesh, seeds=True
  )
  states = [r.fresh_state() for r in runs]
  iterators = [r.iterator() for r in runs]
  keys = [jax.random.fold_in(jax.random.key(s), 1) for s in (0, 1)]
  for _ in range(3):
    batches = [next(it) for it in iterators]
    names = [k for k in run.batch_keys if k in batches[0]]
    stacked = {k: np.stack([b[k] for b in batches]) for k in names}
    new, metrics = together(
      stack_seeds(states),
      train.shard_batch(stacked, run.mesh, names, seeds=True),
      jnp.stack(keys),
      run.body_model,
    )
    new, metrics = unstack_seeds(new, 2), jax.device_get(metrics)
    alone = []
    for k in range(2):
      state, want = run.train_step(
        states[k], train.shard_batch(batches[k], run.mesh, run.batch_keys), keys[k], run.body_model
      )
      got = jax.tree.map(lambda x, k=k: x[k], metrics)
      assert got.keys() == want.keys()
      _close(got, jax.device_get(want), STEP_RTOL, STEP_ATOL)
      _close(jax.device_get(new[k]), jax.device_get(state), STEP_RTOL, STEP_ATOL)
      alone.append(state)
    states = alone
  # The seeds really differ: their own initialisation, batches and dropout masks.
  assert metrics["loss"][0] != metrics["loss"][1]


def _state(workdir):
  run = train.build_run(train.stored_config(workdir), workdir)
  with checkpoints.open_checkpoints(run) as c:
    state, _ = c.restore(c.latest_step(), checkpoints.abstract_state(run))
  return jax.device_get(state)


def _losses(workdir, kind="train"):
  return [
    {k: v for k, v in r.items() if k.startswith(("loss", "val/")) and v is not None}
    for r in read_log(workdir / "log.jsonl")
    if r["kind"] == kind
  ]


def alone_best(root, seed):
  with train.Checkpoints(root / f"s{seed}", "val/loss") as c:
    return c.best_step()


@pytest.fixture(scope="module")
def alone(tiny_dataset, tmp_path_factory):
  """Seeds 0 and 1 of ``smoke``, each trained alone."""
  root = tmp_path_factory.mktemp("alone")
  for seed in (0, 1):
    config = _seed(seed)
    config.optim.learning_rate = RUN_LR
    train.train(config, root / f"s{seed}", data=tiny_dataset.path, progress=False)
  return root


def test_seeds_trained_together_equal_each_seed_trained_alone(alone, tiny_dataset, tmp_path):
  configs = [_seed(0), _seed(1)]
  for config in configs:
    config.optim.learning_rate = RUN_LR
  compiled = []

  def record(event, seconds, fun_name="", **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
      compiled.append(fun_name)

  jax.monitoring.register_event_duration_secs_listener(record)
  try:
    results = train.train_seeds(
      configs, [tmp_path / "s0", tmp_path / "s1"], data=tiny_dataset.path, progress=False
    )
  finally:
    jax.monitoring.unregister_event_duration_listener(record)
  assert [r.steps for r in results] == [6, 6]
  assert [r.best_step for r in results] == [alone_best(alone, s) for s in (0, 1)]
  # One program for both seeds, compiled once at most (the first test may have compiled it), and
  # the one-seed programs the alone runs compiled serve both seeds' initialisation.
  assert compiled.count("jit(train_step)") <= 1, compiled
  assert "jit(init)" not in compiled and "jit(build)" not in compiled, compiled
  for seed in (0, 1):
    ours, theirs = tmp_path / f"s{seed}", alone / f"s{seed}"
    a, b = _losses(ours), _losses(theirs)
    assert len(a) == len(b) == 6 and a[0].keys() == b[0].keys()
    # The first step: the seed's own initialisation, batch and dropout, to the one step's rounding.
    np.testing.assert_allclose(
      [a[0][k] for k in a[0]], [b[0][k] for k in a[0]], rtol=STEP_RTOL, atol=STEP_ATOL
    )
    for x, y in [*zip(a, b), *zip(_losses(ours, "eval"), _losses(theirs, "eval"))]:
      np.testing.assert_allclose([x[k] for k in x], [y[k] for k in x], rtol=RUN_RTOL, atol=RUN_ATOL)
    got, want = _state(ours), _state(theirs)
    assert int(got.step) == int(want.step) == 6
    _close(got.params, want.params, 0, PARAM_ATOL)
    # Each folder's checkpoint is its own seed's state: it evaluates to the logged value.
    run = train.build_run(train.stored_config(ours), ours)
    logged = _losses(ours, "eval")[-1]["val/loss"]
    assert run.predict(train.variables_of(got)).loss == pytest.approx(logged, rel=1e-6)


def test_each_seed_of_a_group_resumes_alone_and_groups_resume_together(tiny_dataset, tmp_path):
  configs = [_seed(0), _seed(1)]
  dirs = [tmp_path / "s0", tmp_path / "s1"]
  train.train_seeds(configs, dirs, data=tiny_dataset.path, progress=False, stop_after=3)
  # One seed alone, on from step 3: a group's folders are ordinary runs.
  alone = train.train(configs[0], dirs[0], data=tiny_dataset.path, progress=False, resume=True)
  assert alone.steps == 6
  with pytest.raises(ValueError, match=r"same step: .*s0 at step 6, .*s1 at step 3"):
    train.train_seeds(configs, dirs, data=tiny_dataset.path, progress=False, resume=True)
  more = [train.apply_overrides(c, ["train.num_steps=9"]) for c in configs]
  train.train(more[1], dirs[1], data=tiny_dataset.path, progress=False, resume=True, stop_after=6)
  results = train.train_seeds(more, dirs, data=tiny_dataset.path, progress=False, resume=True)
  assert [r.steps for r in results] == [9, 9]
  for d in dirs:
    assert [r["step"] for r in read_log(d / "log.jsonl") if r["kind"] == "train"] == list(
      range(1, 10)
    )


def test_configs_that_differ_beyond_their_seeds_are_refused(tiny_dataset, tmp_path):
  other = _seed(1)
  other.optim.learning_rate = 5e-3
  with pytest.raises(ValueError, match=r"config 1 also differs from config 0 in optim\.learning"):
    train.train_seeds([_seed(0), other], [tmp_path / "a", tmp_path / "b"], data=tiny_dataset.path)
  with pytest.raises(ValueError, match="one work directory per config"):
    train.train_seeds([_seed(0)], [tmp_path / "a", tmp_path / "b"], data=tiny_dataset.path)
  assert not (tmp_path / "a").exists()


def test_train_seeds_on_the_command_line(tiny_dataset, tmp_path, capsys):
  def frappe_jax(*args):
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err

  work = tmp_path / "w"
  steps = ["--set", "train.num_steps=2", "--set", "train.eval_every=2"]
  args = ["train", "--workdir", work, "--data", tiny_dataset.path, "--seeds", "2"]
  code, out, err = frappe_jax(*args, "--config", "smoke", "--set", "train.seed=4", *steps)
  assert code == 0, err
  assert sorted(p.name for p in work.iterdir() if p.name.startswith("s")) == ["s4", "s5"]
  assert "trained 2 steps in" in out and f"-> {work / 's4'}" in out and f"-> {work / 's5'}" in out
  for seed in (4, 5):
    stored = train.stored_config(work / f"s{seed}")
    assert stored.train.seed == seed and stored.data.seed == seed - 4
  # Resumed together from the stored configs (no --config), or each alone.
  code, out, err = frappe_jax(*args, "--resume", "--set", "train.num_steps=3")
  assert code == 0 and "resumed" in out and out.count("trained 3 steps") == 2, err
  code, out, err = frappe_jax(
    "train", "--workdir", work / "s5", "--resume", "--set", "train.num_steps=4"
  )
  assert code == 0 and "trained 4 steps" in out and "s4" not in out, err
  code, _, err = frappe_jax(*args[:-1], "3", "--resume")
  assert code == 2 and "holds 2 seed runs (s<seed>/config.json), not --seeds 3: s4, s5" in err
  code, _, err = frappe_jax(*args[:-1], "0", "--config", "smoke")
  assert code == 2 and "--seeds must be >= 1, got 0" in err
