"""The training log (JSON Lines) read back and validated (a private utility, no JAX).

The writer is ``frappe_jax.train.RunLog``, whose docstring (and the README) states the schema;
``frappe_jax.viz`` plots it. Both layers read it through here.
"""

import json
import os
import pathlib
import warnings
from collections.abc import Iterable, Mapping

KINDS = ("train", "eval")
# Keys outside ``loss/...`` and ``val/...`` whose values must be numbers (or null).
NUMERIC_KEYS = ("time", "loss", "lr", "grad_norm", "nonfinite", "steps_per_s", "lr_scale")


def check_record(rec, where):
  if not isinstance(rec, Mapping):
    raise ValueError(f"{where}: a log record must be a JSON object, got {type(rec).__name__}")
  if rec.get("kind") not in KINDS:
    raise ValueError(f"{where}: 'kind' must be one of {KINDS}, got {rec.get('kind')!r}")
  step = rec.get("step")
  if isinstance(step, bool) or not isinstance(step, int):
    raise ValueError(f"{where}: 'step' must be an int, got {step!r}")
  for key, value in rec.items():
    numeric = key in NUMERIC_KEYS or key.startswith(("loss/", "val/"))
    if (
      numeric
      and value is not None
      and (isinstance(value, bool) or not isinstance(value, (int, float)))
    ):
      raise ValueError(f"{where}: {key!r} must be a number or null, got {value!r}")
  return dict(rec)


def read_log(log, *, allow_empty: bool = False) -> list[dict]:
  """The records of a training log (JSON Lines of ``frappe_jax.train``), validated.

  A last line that is not valid JSON and lacks its newline is a write cut short (the process was
  killed mid-line): it is dropped with a warning. Any other bad line is an error.

  Args:
    log: a path to the ``.jsonl`` file, or a list of records (dicts).
    allow_empty: return ``[]`` for a log without records instead of raising.

  Returns:
    The records in order. Each has ``kind`` (``"train"`` or ``"eval"``) and an int ``step``;
    losses, ``lr``, ``time`` and ``val/...`` values are numbers or None.

  Raises:
    ValueError: naming the file and line (or list index): no record at all (unless
      ``allow_empty``), a line that is not a JSON object, a missing or bad ``kind`` / ``step``, a
      non-numeric value of a known key.
  """
  records = []
  if isinstance(log, (str, os.PathLike)):
    source = pathlib.Path(log)
    try:
      text = source.read_text(encoding="utf-8")
    except OSError as e:
      raise ValueError(f"{source}: cannot read the training log ({e.strerror})") from None
    except UnicodeDecodeError as e:
      raise ValueError(f"{source}: not a training log (not UTF-8 text: {e.reason})") from None
    lines = text.split("\n")  # the writer ends every record with "\n"; the last item is the rest
    for lineno, line in enumerate(lines, 1):
      if not line.strip():
        continue
      where = f"{source}:{lineno}"
      try:
        rec = json.loads(line)
      except json.JSONDecodeError as e:
        if lineno == len(lines):
          warnings.warn(
            f"{where}: dropping a torn last line (a write cut short, e.g. by a kill; {e.msg})",
            stacklevel=2,
          )
          continue
        raise ValueError(f"{where}: not valid JSON ({e.msg})") from None
      except RecursionError:  # the decoder recurses once per nesting level
        raise ValueError(f"{where}: JSON nested too deeply to be read") from None
      records.append(check_record(rec, where))
  elif isinstance(log, Iterable) and not isinstance(log, (bytes, Mapping)):
    source = "log"
    records = [check_record(rec, f"log[{i}]") for i, rec in enumerate(log)]
  else:
    raise TypeError(f"log must be a path or a list of records, got {type(log).__name__}")
  if not records and not allow_empty:
    raise ValueError(f"{source}: the training log holds no record")
  return records
