"""Pooling of metric entries across sequences, as the reference evaluators do.

WHAM, GVHMR and TRAM concatenate the per-frame arrays of all sequences and take one mean, so a
dataset number is weighted by frame count (docs/metrics.md#pooling). ``MetricAccumulator`` keeps
running float64 sums on the host, which gives the same number without holding the arrays.
"""

from typing import NamedTuple

import numpy as np


class MetricResult(NamedTuple):
  """A pooled metric: ``mean`` over the valid entries (NaN if none), their ``count``, and the
  number of ``invalid`` (undefined, NaN) entries that were excluded."""

  mean: float
  count: int
  invalid: int


class MetricAccumulator:
  """Pools metric entries (and contact counts) over sequences.

  ``add(name, values, valid)`` takes the arrays a metric returns with ``return_valid=True``:
  entries where ``valid`` is True enter the mean; NaN entries (undefined: a degenerate fit, a
  static ground truth for RTE %, an empty support region) are excluded and counted as invalid;
  other entries with ``valid`` False (padding, frames outside the metric's support) are ignored.
  Without ``valid`` every non-NaN entry counts.
  """

  def __init__(self):
    self._sums: dict[str, list] = {}
    self._prf: dict[str, np.ndarray] = {}

  def add(self, name: str, values, valid=None) -> None:
    """Add the entries ``values`` (any shape) with an optional boolean ``valid`` of that shape."""
    v = np.asarray(values, dtype=np.float64)
    if valid is None:
      ok = np.ones(v.shape, bool)
    else:
      ok = np.asarray(valid, bool)
      if ok.shape != v.shape:
        raise ValueError(f"{name}: valid has shape {ok.shape}, values {v.shape}")
    nan = np.isnan(v)
    ok = ok & ~nan
    acc = self._sums.setdefault(name, [0.0, 0, 0])
    acc[0] += float(np.sum(v, where=ok))
    acc[1] += int(np.count_nonzero(ok))
    acc[2] += int(np.count_nonzero(nan))

  def add_prf(self, name: str, prf) -> None:
    """Add the true/false-positive and false-negative counts of a ``ContactPRF``."""
    counts = np.array([np.sum(np.asarray(x, np.float64)) for x in (prf.tp, prf.fp, prf.fn)])
    self._prf[name] = self._prf.get(name, np.zeros(3)) + counts

  def __contains__(self, name: str) -> bool:
    return name in self._sums or name in self._prf

  def names(self) -> list[str]:
    return list(self._sums) + [n for n in self._prf if n not in self._sums]

  def result(self, name: str) -> MetricResult:
    """The pooled ``MetricResult`` of ``name`` (a mean metric).

    Raises:
      KeyError: if nothing was added under ``name``.
    """
    if name not in self._sums:
      raise KeyError(f"no entries were added for metric {name!r}")
    total, count, invalid = self._sums[name]
    return MetricResult(total / count if count else float("nan"), count, invalid)

  def prf(self, name: str) -> dict[str, float]:
    """Pooled precision, recall and F1 (NaN where the denominator is 0) and the counts."""
    tp, fp, fn = self._prf[name]

    def ratio(a, b):
      return float(a / b) if b > 0 else float("nan")

    return {
      "precision": ratio(tp, tp + fp),
      "recall": ratio(tp, tp + fn),
      "f1": ratio(2 * tp, 2 * tp + fp + fn),
      "tp": int(tp),
      "fp": int(fp),
      "fn": int(fn),
    }

  def summary(self) -> dict[str, MetricResult]:
    """Every mean metric's ``MetricResult``, by name."""
    return {name: self.result(name) for name in self._sums}
