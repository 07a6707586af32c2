"""The run's logs: JSONL + TensorBoard scalars (``RunLog``) and the progress bar."""

import json
import math
import os
import sys
import time
from collections.abc import Mapping

import jax
import numpy as np

from frappe_jax import _files
from frappe_jax._log import read_log

# The fields every log record carries; the rest are its measured values.
RECORD_KEYS = ("kind", "step", "time")


class RunLog:
  """The run's JSONL log and TensorBoard scalars (README "Logs").

  Every line of ``log.jsonl`` is one JSON object with ``kind`` (``"train"`` or ``"eval"``),
  ``step`` (int) and ``time`` (seconds since this process started the run). Train lines add
  ``loss``, ``loss/<term>`` (``pose``, ``joints3d``, ``proj2d``, ``trans``, ``contact``),
  ``grad_norm``, ``lr``, ``nonfinite`` (skipped steps so far) and ``steps_per_s``; eval lines add
  ``val/loss``, ``val/<term>``, ``val/<metric>`` in the units of ``metrics.UNITS`` (null when
  undefined) and ``lr_scale``. Resuming from step ``s`` first drops lines after ``s`` (they
  belong to the interrupted tail that is about to be redone), atomically, and a torn last line
  left by a kill mid-write (with a warning).
  """

  def __init__(self, workdir, start_step: int = 0, *, tensorboard: bool = True):
    self.path = os.path.join(workdir, "log.jsonl")
    self._start = time.perf_counter()
    self._lead = jax.process_index() == 0
    self._tb = None
    if not self._lead:
      return
    if os.path.exists(self.path) and os.path.getsize(self.path):
      kept = [r for r in read_log(self.path, allow_empty=True) if r["step"] <= start_step]
      text = "".join(json.dumps(r) + "\n" for r in kept)
      _files.atomic_write_bytes(self.path, text.encode())
    if tensorboard:
      from tensorboardX import SummaryWriter

      self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"), purge_step=start_step + 1)

  def write(self, kind: str, step: int, values: Mapping) -> dict:
    record = {"kind": kind, "step": int(step), "time": round(time.perf_counter() - self._start, 3)}
    record.update({k: _plain(v) for k, v in values.items()})
    if self._lead:
      with open(self.path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
      if self._tb is not None:
        for k, v in record.items():
          if k not in RECORD_KEYS and isinstance(v, (int, float)) and v is not None:
            self._tb.add_scalar(k if "/" in k else f"{kind}/{k}", v, step)
    return record

  def close(self):
    if self._tb is not None:
      self._tb.close()


def _plain(v):
  v = np.asarray(v).item() if hasattr(v, "shape") or isinstance(v, np.generic) else v
  if isinstance(v, float) and not math.isfinite(v):
    return None
  return v


class Progress:
  """A progress bar with a rate in ``unit``/s (``"steps"``, ``"frames"``, ``"sequences"``) and an
  ETA: redrawn in place on a terminal, a line every ``every_s`` seconds otherwise (logs,
  notebooks). The rate is measured from the first update, so compilation before it does not
  count; ``update`` takes the count done so far."""

  def __init__(
    self, total: int, *, label="train", unit="steps", stream=None, every_s=15.0, lines=False
  ):
    self.total, self.label, self.unit = total, label, unit
    self.stream = sys.stderr if stream is None else stream
    self.tty = not lines and getattr(self.stream, "isatty", lambda: False)()
    self.every_s, self._last = every_s, -math.inf
    self._first = None  # (time, step) of the first update

  def update(self, step: int, info: str = "") -> None:
    now = time.perf_counter()
    if self._first is None:
      self._first = (now, step)
    if not self.tty and now - self._last < self.every_s and step < self.total:
      return
    self._last = now
    t0, s0 = self._first
    rate = (step - s0) / (now - t0) if now > t0 and step > s0 else math.nan
    eta = (self.total - step) / rate if rate > 0 else math.nan
    filled = int(24 * step / max(self.total, 1))
    eta_text = "?" if math.isnan(eta) else f"{int(eta // 60)}:{int(eta % 60):02d}"
    rate_text = "?" if math.isnan(rate) else f"{rate:.2f}"
    text = (
      f"{self.label} [{'#' * filled}{'-' * (24 - filled)}] {step}/{self.total} "
      f"{rate_text} {self.unit}/s ETA {eta_text}" + (f"  {info}" if info else "")
    )
    self.stream.write(("\r" + text + "\x1b[K") if self.tty else text + "\n")
    self.stream.flush()

  def close(self) -> None:
    if self.tty:
      self.stream.write("\n")
      self.stream.flush()
