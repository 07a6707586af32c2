"""Atomic file writes (nothing half-written is ever visible under a final name), writes kept
inside their output folder, and the one-writer lock of a directory (a private utility).

A file is written to a temporary name in the same folder, flushed to disk, renamed over the target
(``os.replace`` is atomic on POSIX and Windows), and on POSIX the folder is synced so the rename
itself survives a crash. Must not import JAX or any other frappe_jax unit.

Writes under an output folder (``predict --out`` and the like) pass ``inside=<that folder>``: a
symlink met on the way from the folder down to the file that leads out of it is refused
(``OutsideFolderError``), so a stray or planted link never makes a run overwrite a file elsewhere.
The folder itself may be a symlink (the user chose it); only what lies under it is checked. The
check runs right before the write; it guards against links already there, not against another
process swapping a folder for a link in the instant between the check and the write.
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


class OutsideFolderError(ValueError):
  """A path to write under an output folder leads out of it (through a symlink, or ``..``)."""


def _within(path: str, folder: str) -> bool:
  try:
    return os.path.commonpath([path, folder]) == folder
  except ValueError:  # another drive (Windows)
    return False


def check_inside(path, inside) -> None:
  """Refuse ``path`` unless writing it stays inside the folder ``inside``.

  ``path`` must lie under ``inside`` (after ``..`` are resolved), and every component of it that
  exists below ``inside`` (the folders on the way and the final name) must be a real folder or
  file or a symlink whose real path stays inside ``realpath(inside)``. Components that do not
  exist yet are fine: what ``makedirs`` and the writers here create there are real folders.
  Last, ``realpath(path)`` itself must stay inside: the operating system applies a ``..`` after
  a link to where the link leads, which the component walk (on the path with ``..`` removed
  as text) cannot see.

  Raises:
    OutsideFolderError: naming ``path``, the offending component, where it leads and the folder.
  """
  folder, target = os.path.abspath(inside), os.path.abspath(path)
  if target == folder or not _within(target, folder):
    raise OutsideFolderError(
      f"{path}: refusing to write there: it is not inside the output folder {inside}"
    )
  real = os.path.realpath(inside)  # as the system resolves it, ``..`` after a link included
  current = folder
  for part in os.path.relpath(target, folder).split(os.sep):
    current = os.path.join(current, part)
    if not os.path.islink(current):
      if not os.path.lexists(current):
        break  # nothing deeper can exist
      continue
    leads = os.path.realpath(current)
    if not _within(leads, real):
      raise OutsideFolderError(
        f"{path}: refusing to write there: {current} is a symlink to {leads}, which leads out "
        f"of the output folder {inside}; remove the link or choose another output folder"
      )
  leads = os.path.realpath(path)
  if not _within(leads, real):
    raise OutsideFolderError(
      f"{path}: refusing to write there: it leads to {leads}, outside the output folder {inside}"
    )


def makedirs(path, *, inside=None) -> None:
  """``os.makedirs(path, exist_ok=True)``, checked by ``check_inside`` first when ``inside`` is
  given (the folders created are then real folders inside it).

  Raises:
    OutsideFolderError: see ``check_inside``.
  """
  if inside is not None and os.path.abspath(path) != os.path.abspath(inside):
    check_inside(path, inside)
  os.makedirs(path, exist_ok=True)


def atomic_write(path, write: Callable[[BinaryIO], None], *, inside=None) -> None:
  """Create or replace ``path`` with what ``write(f)`` writes to a binary file object.

  Args:
    path: the file.
    write: fills the temporary file.
    inside: the output folder the file must stay inside (``check_inside``, checked before the
      temporary file is made and again before it is renamed into place); None: no check.

  Raises:
    OutsideFolderError: ``path`` leads out of ``inside``; nothing is written then.
  """
  path = pathlib.Path(path)
  if inside is not None:
    check_inside(path, inside)  # first, so that a refusal names the file
  makedirs(path.parent, inside=inside)
  # The writer's pid in the name tells a killed run's leftover from a live writer's file.
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      write(f)
      f.flush()
      os.fsync(f.fileno())
    if inside is not None:  # ``write`` may have taken long: look again before the rename
      check_inside(path, inside)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  fsync_dir(path.parent)


def process_alive(pid: int) -> bool:
  """Whether a process ``pid`` exists (someone else's counts)."""
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


def remove_stale_temporaries(path) -> list[str]:
  """Delete what ``atomic_write(path, ...)`` calls of processes that no longer exist left beside
  ``path`` (killed mid-write); a live writer's temporary, and anything else, is kept.

  Returns:
    The names removed.
  """
  path = pathlib.Path(path)
  prefix = f".{path.name}."
  removed = []
  try:
    names = os.listdir(path.parent)
  except FileNotFoundError:
    return removed
  for name in names:
    pid = name[len(prefix) :].split("-")[0]
    if not (name.startswith(prefix) and name.endswith(".tmp") and pid.isdigit()):
      continue
    stale = path.parent / name
    if stale.is_file() and not stale.is_symlink() and not process_alive(int(pid)):
      stale.unlink()
      removed.append(name)
  return removed


def atomic_write_bytes(path, data: bytes, *, inside=None) -> None:
  """Create or replace ``path`` with ``data`` (``inside``: as ``atomic_write``)."""
  atomic_write(path, lambda f: f.write(data), inside=inside)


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
    OutsideFolderError: ``<directory>/.lock`` is a symlink leading out of ``directory``.
  """
  os.makedirs(directory, exist_ok=True)
  # Opening truncates and writes the file: a planted ``.lock`` link must not reach a user's file.
  check_inside(os.path.join(directory, ".lock"), directory)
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
