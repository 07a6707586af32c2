"""Argument checks shared by the public functions (a private helper every layer may import).

Each returns the value as a plain Python number or raises a ``ValueError`` that names the
argument (``name`` may carry its source, e.g. ``"camera.json: field 'width'"``). A bool is never
taken for a number: ``True`` as a frame count or a rate is a caller's mistake.
"""

import math
import numbers


def integer(value, name: str, *, minimum: int = 1) -> int:
  """``value`` as an int ``>= minimum``."""
  if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
    what = "a positive int" if minimum == 1 else f"an int >= {minimum}"
    raise ValueError(f"{name} must be {what}, got {value!r}")
  return int(value)


def positive(value, name: str, *, what: str = "number") -> float:
  """``value`` as a finite float ``> 0`` (``what`` it is, for the error: ``"size in metres"``)."""
  ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
  if not (ok and math.isfinite(value) and value > 0):
    raise ValueError(f"{name} must be a positive finite {what}, got {value!r}")
  return float(value)


def first_few(items, limit: int = 5) -> str:
  """The first ``limit`` of ``items`` joined by commas, and how many more there are: what an
  error shows of a long list (``"a, b, c and 4 more"``)."""
  items = [str(x) for x in items]
  shown = ", ".join(items[:limit])
  return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")
