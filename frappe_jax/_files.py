"""Atomic file writes (nothing half-written is ever visible under a final name) and the one-writer
lock of a directory (a private utility).

A file is written to a temporary name in the same folder, flushed to disk, renamed over the target
(``os.replace`` is atomic on POSIX and Windows), and on POSIX the folder is synced so the rename
itself survives a crash. Must not import JAX or any other frappe_jax unit.
"""

import contextlib
import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import BinaryIO

try:
  import fcntl
except ImportError:  # Windows: no advisory locks here
  fcntl = None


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


class DirectoryBusy(OSError):
  """Another process holds the directory's lock (the message names its pid)."""


_held: dict[
  str, object
] = {}  # real path of a lock file -> its open file, while this process holds it


@contextlib.contextmanager
def exclusive(directory, *, what="directory", hint=""):
  """Hold ``<directory>/.lock`` exclusively (``fcntl.flock``) while the block runs.

  The operating system releases the lock when the process ends, however it ends, so a killed
  run never blocks the next one. Nested use in the process that holds it is a no-op. The holder
  writes its pid into the file, which a refusal names. A no-op where ``fcntl`` does not exist
  (Windows).

  Raises:
    DirectoryBusy: another process holds it; the message names ``what``, the directory, the
      holder's pid and ``hint`` (what to do instead).
  """
  os.makedirs(directory, exist_ok=True)
  path = os.path.realpath(os.path.join(directory, ".lock"))
  if fcntl is None or path in _held:
    yield
    return
  f = open(path, "a+")
  try:
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    f.seek(0)
    holder = f.read().strip() or "unknown"
    f.close()
    raise DirectoryBusy(
      f"{what} {os.path.dirname(path)} is in use by another process (pid {holder})"
      + (f"; {hint}" if hint else "")
    ) from None
  f.truncate(0)
  f.write(f"{os.getpid()}\n")
  f.flush()
  _held[path] = f
  try:
    yield
  finally:
    del _held[path]
    f.close()  # the last descriptor closed releases the flock
