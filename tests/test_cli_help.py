"""What the command line tells a user: defaults in --help, --version, config-name suggestions,
the out-of-memory line, half-written datasets, the synth progress bar (in process, no training)."""

import argparse
import importlib.metadata
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import cli, data, train
from frappe_jax.data import synthetic
from frappe_jax.data.motionpro import SYNTHETIC_INCOMPLETE
from frappe_jax.train.logs import Progress


def _subcommands(parser):
  (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
  return action.choices


def test_every_option_of_every_subcommand_states_its_default():
  parser = cli.build_parser()
  missing = []
  for name, sub in _subcommands(parser).items():
    formatter = sub._get_formatter()
    for action in sub._actions:
      if not action.option_strings or isinstance(action, argparse._HelpAction):
        continue
      if action.required or action.nargs == 0:  # a required option or a flag: no default to say
        continue
      text = formatter._expand_help(action) if action.help else ""
      if "(default" not in text:
        missing.append(f"{name} {action.option_strings[0]}: {text!r}")
  assert not missing, "options whose help states no default:\n" + "\n".join(missing)


def test_help_shows_defaults_and_units():
  subs = _subcommands(cli.build_parser())
  synth = " ".join(subs["synth"].format_help().split())  # unwrapped
  for text in ("(default: 6)", "seconds", "(default: 60.0)", "(default: 0)", "40x30@0.05"):
    assert text in synth
  assert "motionpro_paper (160x120@0.0125)" in synth  # the presets with their size and cell
  assert "(default: best)" in " ".join(subs["eval"].format_help().split())


def test_version_comes_from_the_package_metadata(capsys):
  with pytest.raises(SystemExit) as exit_info:
    cli.build_parser().parse_args(["--version"])
  assert exit_info.value.code == 0
  assert capsys.readouterr().out.strip() == f"frappe-jax {importlib.metadata.version('frappe_jax')}"


@pytest.mark.parametrize(
  "typo, closest",
  [("pressure-only", "pressure_only"), ("presure_only", "pressure_only"), ("frape", "frappe")],
)
def test_config_typo_suggests_the_closest_names(typo, closest):
  with pytest.raises(ValueError, match=f"did you mean '{closest}'") as e:
    train.load_config(typo)
  assert "known: frappe," in str(e.value)


def test_config_size_argument():
  assert train.load_config("pressure_only:small").model.size == "small"
  assert train.load_config("frappe").model.size == "published"


def _xla_out_of_memory(*args, **kwargs):
  # A genuine XLA error: 4 TB asked of the CPU allocator, refused at once (nothing is allocated).
  jax.jit(lambda a: jnp.broadcast_to(a, (10**6, 10**6)) * 2)(jnp.ones(10**6)).block_until_ready()


def test_out_of_memory_is_one_line_with_the_size_and_the_knobs(tmp_path, monkeypatch, capsys):
  monkeypatch.setattr(cli, "_prepared", lambda path, workdir, config: str(tmp_path))
  monkeypatch.setattr(cli.train, "train", _xla_out_of_memory)
  code = cli.main(["train", "--config", "pressure_only", "--workdir", str(tmp_path / "run")])
  err = capsys.readouterr().err
  assert code == 2
  assert err.count("\n") == 1 and "Traceback" not in err
  assert "out of memory on cpu" in err and "XLA asked for 4000.0 GB" in err
  assert "--set data.batch_size=N (now 64" in err and "pressure_only:small" in err
  assert "40x30@0.05" in err


def test_other_runtime_errors_are_not_mistaken_for_out_of_memory():
  assert cli.out_of_memory_message(RuntimeError("INVALID_ARGUMENT: shapes differ")) is None
  text = cli.out_of_memory_message(
    RuntimeError("RESOURCE_EXHAUSTED: Failed to allocate request for 38.40GiB (41231686042B)")
  )
  assert "XLA asked for 41.2 GB" in text


def test_prepare_on_an_interrupted_prepare_says_incomplete(tmp_path, builtin_model):
  half = tmp_path / "prepared"
  (half / ".prepare-abc123").mkdir(parents=True)
  np.save(half / "pressure.npy", np.zeros((2, 40, 30), np.uint8))
  with pytest.raises(ValueError, match="incomplete prepared dataset") as e:
    data.prepare(half, tmp_path / "out", body_model=builtin_model)
  assert "mismatch" not in str(e.value) and ".prepare-abc123" in str(e.value)
  with pytest.raises(ValueError, match="incomplete prepared dataset"):  # train --data HALF
    train.prepare_if_raw(str(half), str(tmp_path / "run"), body_model=builtin_model)


def test_interrupted_synth_leaves_nothing_and_a_killed_one_says_incomplete(tmp_path, builtin_model):
  raw = tmp_path / "raw"
  calls = []

  def interrupt(done):
    calls.append(done)
    raise KeyboardInterrupt  # Ctrl-C after the first sequence

  with pytest.raises(KeyboardInterrupt):
    synthetic.generate_dataset(
      raw,
      num_subjects=1,
      seconds=0.2,
      motions=["stand", "walk"],
      geometry=cli.parse_geometry("40x30@0.05"),
      frames=False,
      features=False,
      progress=interrupt,
    )
  # The dataset is staged beside the target and renamed at the end: Ctrl-C leaves no trace.
  assert calls == [1] and sorted(p.name for p in tmp_path.iterdir()) == []
  with pytest.raises(ValueError, match="dataset root is not a directory"):
    data.prepare(raw, tmp_path / "out", body_model=builtin_model)
  # kill -9 skips the clean-up: its staging folder still holds the marker, and prepare says so.
  killed = tmp_path / ".raw.new-123-abcd"
  (killed / "S01").mkdir(parents=True)
  (killed / SYNTHETIC_INCOMPLETE).write_text("writing\n")
  with pytest.raises(ValueError, match="incomplete synthetic dataset") as e:
    data.prepare(killed, tmp_path / "out", body_model=builtin_model)
  assert "mismatch" not in str(e.value)


def test_progress_states_its_unit():
  stream = io.StringIO()
  bar = Progress(4, label="synth", unit="sequences", stream=stream, every_s=0.0)
  for done in range(5):
    bar.update(done)
  bar.close()
  lines = stream.getvalue().splitlines()
  assert len(lines) == 5 and lines[-1].startswith("synth [########################] 4/4")
  assert all("sequences/s" in line and "steps/s" not in line for line in lines)
