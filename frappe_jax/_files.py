"""Atomic file writes: nothing half-written is ever visible under a final name (a private utility).

A file is written to a temporary name in the same folder, flushed to disk, renamed over the target
(``os.replace`` is atomic on POSIX and Windows), and on POSIX the folder is synced so the rename
itself survives a crash. Must not import JAX or any other frappe_jax unit.
"""

import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import BinaryIO


def fsync_dir(directory) -> None:
  """Make renames inside ``directory`` durable (a no-op where folders cannot be opened)."""
  if os.name == "posix":
    fd = os.open(directory, os.O_RDONLY)
    try:
      os.fsync(fd)
    finally:
      os.close(fd)


def atomic_write(path, write: Callable[[BinaryIO], None]) -> None:
  """Create or replace ``path`` with what ``write(f)`` writes to a binary file object."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      write(f)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  fsync_dir(path.parent)


def atomic_write_bytes(path, data: bytes) -> None:
  """Create or replace ``path`` with ``data``."""
  atomic_write(path, lambda f: f.write(data))
