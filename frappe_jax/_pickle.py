"""Restricted unpickling for untrusted files: only arrays, containers and inert stubs are built.

A pickle is a program: loading one calls whatever callables it names. SMPL's ``.pkl`` files and
MotionPRO's ``smpl.npy`` are downloaded from the internet, so they go through an unpickler whose
``find_class`` resolves a name only from a fixed allowlist:

- numpy arrays, dtypes and scalars (the reconstructors numpy itself pickles with);
- builtin containers and plain values (``dict``, ``list``, ``set``, ``bytes``, ...);
- ``chumpy.*`` classes, mapped to ``ChumpyStub`` (SMPL files hold chumpy objects, and chumpy no
  longer imports on current numpy and Python);
- ``scipy.sparse`` csc/csr/coo matrices and arrays, mapped to ``SparseMatrixStub``, which densifies
  with numpy alone (the old ``scipy.sparse.csc`` module names in SMPL files are gone from SciPy).

Any other name raises ``UnsafePickleError`` before anything is called. Readers of other pickled
formats extend the allowlist per call with ``extra_globals`` and resolve storages with
``persistent_load``: ``load_pth`` reads torch's zip ``.pth`` files that way, without torch, allowing
only torch's tensor-rebuild functions and storage types (mapped to NumPy stand-ins). This module
imports neither JAX nor any other frappe_jax unit.
"""

import io
import os
import pickle
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping

import numpy as np
from numpy.lib import format as npy_format

__all__ = [
  "ChumpyStub",
  "SparseMatrixStub",
  "UnsafePickleError",
  "load_pickled_npy",
  "load_pth",
  "safe_load_pickle",
]


class UnsafePickleError(ValueError):
  """A pickle names a global outside the allowlist; the refused global was never called."""


# --------------------------------------------------------------------------- stubs


class ChumpyStub:
  """Inert stand-in for a pickled ``chumpy`` object.

  chumpy pickles an object's ``__dict__`` without its caches (``_parents``, ``_cache``), so a
  plain ``chumpy.ch.Ch`` keeps its value in ``state['x']``. Derived nodes (e.g. SMPL's ``J`` as a
  ``chumpy.reordering.transpose``) store only their operands and hold no array.

  Attributes:
    state: the pickled ``__dict__``.
    chumpy_class: the pickled class as ``"module.name"`` (set on the per-class subclass).
  """

  chumpy_class = "chumpy"

  def __setstate__(self, state):
    self.state = state

  @property
  def x(self) -> np.ndarray:
    """The stored value as an array."""
    state = getattr(self, "state", None)
    if not isinstance(state, dict) or "x" not in state:
      raise ValueError(f"a {self.chumpy_class} object holds no array (a derived chumpy node)")
    return np.asarray(state["x"])

  def __array__(self, dtype=None, copy=None):
    return np.array(self.x, dtype=dtype, copy=copy)

  def __repr__(self):
    return f"<{self.chumpy_class} stub>"


class SparseMatrixStub:
  """Inert stand-in for a pickled ``scipy.sparse`` csc, csr or coo matrix (or array).

  SciPy pickles a sparse matrix's ``__dict__``: ``data``, ``_shape`` (``shape`` in old SciPy) and
  ``indices``/``indptr`` (csc: row ids, pointers per column; csr: column ids, pointers per row) or
  ``row``/``col`` (``coords`` since SciPy 1.13) for coo. Duplicate entries sum, as in SciPy.

  Attributes:
    state: the pickled ``__dict__``.
    format: ``"csc"``, ``"csr"`` or ``"coo"`` (class attribute of the per-format subclass).
  """

  format = ""

  def __setstate__(self, state):
    self.state = state

  def _field(self, *keys):
    state = getattr(self, "state", None)
    if not isinstance(state, dict):
      raise ValueError(f"a pickled {self.format} matrix has no state dict")
    for key in keys:
      if key in state:
        return state[key]
    raise ValueError(f"a pickled {self.format} matrix lacks {' or '.join(map(repr, keys))}")

  @property
  def shape(self) -> tuple[int, int]:
    shape = self._field("_shape", "shape")
    try:
      rows, cols = (int(n) for n in shape)
    except (TypeError, ValueError):
      msg = f"a pickled {self.format} matrix has shape {shape!r}, expected 2 ints"
      raise ValueError(msg) from None
    if rows < 0 or cols < 0:
      raise ValueError(f"a pickled {self.format} matrix has negative shape {(rows, cols)}")
    return rows, cols

  def toarray(self) -> np.ndarray:
    """The dense ``(rows, cols)`` matrix, in the dtype of ``data``."""
    rows, cols = self.shape
    data = _index_or_data(self.format, "data", self._field("data"), numeric=True)
    if self.format == "coo":
      if "coords" in self.state:  # self.shape has checked that the state is a dict
        coords = self.state["coords"]
      else:
        coords = (self._field("row"), self._field("col"))
      if not (isinstance(coords, (tuple, list)) and len(coords) == 2):
        raise ValueError("a pickled coo matrix has coords that are not a (row, col) pair")
      row, col = (_index_or_data(self.format, k, c) for k, c in zip(("row", "col"), coords))
    else:
      indptr = _index_or_data(self.format, "indptr", self._field("indptr"))
      indices = _index_or_data(self.format, "indices", self._field("indices"))
      major = cols if self.format == "csc" else rows
      if (
        indptr.shape != (major + 1,)
        or indptr[0] != 0
        or np.any(np.diff(indptr) < 0)
        or indptr[-1] > min(indices.size, data.size)
      ):
        raise ValueError(f"a pickled {self.format} matrix has inconsistent indptr")
      nnz = int(indptr[-1])  # scipy may keep spare capacity beyond nnz
      outer = np.repeat(np.arange(major), np.diff(indptr))
      data, inner = data[:nnz], indices[:nnz]
      row, col = (inner, outer) if self.format == "csc" else (outer, inner)
    if not row.shape == col.shape == data.shape:
      raise ValueError(f"a pickled {self.format} matrix has index and data arrays of unequal size")
    if row.size and (row.min() < 0 or row.max() >= rows or col.min() < 0 or col.max() >= cols):
      raise ValueError(f"a pickled {self.format} matrix indexes outside its shape {(rows, cols)}")
    dense = np.zeros((rows, cols), dtype=data.dtype)
    np.add.at(dense, (row, col), data)
    return dense

  def __array__(self, dtype=None, copy=None):
    return self.toarray() if dtype is None else self.toarray().astype(dtype)

  def __repr__(self):
    return f"<{self.format} sparse matrix stub>"


def _index_or_data(fmt, key, value, numeric=False):
  a = np.asarray(value).reshape(-1)
  ok = np.issubdtype(a.dtype, np.number) if numeric else np.issubdtype(a.dtype, np.integer)
  if not ok:
    want = "numeric" if numeric else "integer"
    raise ValueError(f"a pickled {fmt} matrix has {key} of dtype {a.dtype}, expected {want}")
  return a


_SPARSE_STUBS = {
  fmt: type(f"{fmt.capitalize()}MatrixStub", (SparseMatrixStub,), {"format": fmt})
  for fmt in ("csc", "csr", "coo")
}
_CHUMPY_STUBS: dict[str, type] = {}
_STUB_BASES = (ChumpyStub, SparseMatrixStub)


def _stub_class(module: str, name: str) -> type | None:
  """The stub class for a chumpy or scipy.sparse global, or None when it is neither."""
  if module == "chumpy" or module.startswith("chumpy."):
    full = f"{module}.{name}"
    if full not in _CHUMPY_STUBS:
      _CHUMPY_STUBS[full] = type(f"ChumpyStub[{full}]", (ChumpyStub,), {"chumpy_class": full})
    return _CHUMPY_STUBS[full]
  fmt, _, kind = name.partition("_")
  if fmt in _SPARSE_STUBS and kind in ("matrix", "array"):
    # SciPy renamed scipy.sparse.csc to scipy.sparse._csc (1.8) and drops the old names in 2.0.
    if module in ("scipy.sparse", f"scipy.sparse.{fmt}", f"scipy.sparse._{fmt}"):
      return _SPARSE_STUBS[fmt]
  return None


# --------------------------------------------------------------------------- allowlist


def _numpy_globals() -> dict[tuple[str, str], object]:
  # Take numpy's reconstructors from its own reduce output: no private module import, and the
  # same functions under numpy 1 (numpy.core) and numpy 2 (numpy._core) names.
  reconstruct = np.empty(0).__reduce__()[0]
  scalar = np.float64(0).__reduce__()[0]
  frombuffer = np.empty(1).__reduce_ex__(5)[0]  # protocol >= 5 pickles arrays through it
  out = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
  for core in ("numpy.core", "numpy._core"):
    out[(f"{core}.multiarray", "_reconstruct")] = reconstruct
    out[(f"{core}.multiarray", "scalar")] = scalar
    out[(f"{core}.numeric", "_frombuffer")] = frombuffer
  return out


_BUILTINS = (
  bool,
  bytearray,
  bytes,
  complex,
  dict,
  float,
  frozenset,
  int,
  list,
  object,
  set,
  str,
  tuple,
)
_ALLOWED: dict[tuple[str, str], object] = {
  **_numpy_globals(),
  **{("builtins", t.__name__): t for t in _BUILTINS},
  ("collections", "OrderedDict"): OrderedDict,
}
# Python 2 names: pickle's own find_class renames these, but an override sees them verbatim.
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}
_PY2_NAMES = {
  ("__builtin__", "unicode"): ("builtins", "str"),
  ("__builtin__", "long"): ("builtins", "int"),
}
_TEXT_CODECS = ("latin1", "latin-1", "iso-8859-1", "iso8859-1", "utf8", "utf-8", "ascii")


class _RestrictedUnpickler(pickle.Unpickler):
  """``pickle.Unpickler`` whose globals come only from the allowlist (plus ``extra_globals``)."""

  def __init__(self, file, *, source, encoding, extra_globals, persistent_load):
    super().__init__(file, encoding=encoding)
    self._source = source
    self._extra = dict(extra_globals or {})
    if persistent_load is not None:
      self.persistent_load = persistent_load

  def _refuse(self, what: str):
    raise UnsafePickleError(
      f"{self._source}: refusing to unpickle {what}: only numpy arrays, builtin containers, chumpy "
      "objects, scipy.sparse matrices (and tensors, in a .pth) are allowed, so the file is corrupt "
      "or malicious (nothing it names was called)"
    )

  def find_class(self, module, name):
    key = _PY2_NAMES.get((module, name), (_PY2_MODULES.get(module, module), name))
    if key in self._extra:
      return self._extra[key]
    if key == ("copyreg", "_reconstructor"):
      return self._reconstructor
    if key == ("_codecs", "encode"):
      return self._encode
    found = _ALLOWED.get(key) or _stub_class(*key)
    if found is None:
      self._refuse(f"global '{module}.{name}'")
    return found

  def _reconstructor(self, cls, base, state):
    # Protocols 0 and 1 create plain-class instances as copyreg._reconstructor(cls, object, None);
    # only the stubs may be made this way (copyreg's own version calls base.__init__).
    if not (isinstance(cls, type) and issubclass(cls, _STUB_BASES) and base is object):
      self._refuse(f"copyreg._reconstructor({cls!r}, {base!r})")
    return object.__new__(cls)

  def _encode(self, text, encoding="utf-8"):
    # Python 3 pickles bytes at protocols < 3 as _codecs.encode(latin-1 text, 'latin1'); other
    # codecs (zlib, base64, ...) are never needed.
    if not isinstance(text, str) or str(encoding).lower() not in _TEXT_CODECS:
      self._refuse(f"_codecs.encode(..., {encoding!r})")
    return text.encode(encoding)


# --------------------------------------------------------------------------- public API


def safe_load_pickle(
  data,
  *,
  source: str,
  encoding: str = "latin1",
  extra_globals: Mapping[tuple[str, str], object] | None = None,
  persistent_load: Callable[[object], object] | None = None,
) -> object:
  """Unpickle untrusted data, building only allowlisted objects.

  Args:
    data: the pickle as bytes-like, or a binary file object positioned at its start (reading stops
      at the pickle's STOP opcode, so trailing bytes are left unread).
    source: the file name used in error messages.
    encoding: how Python-2 ``str`` objects decode; ``"latin1"`` keeps numpy's byte buffers intact.
    extra_globals: additional allowed ``(module, name) -> object`` for other pickled formats
      (e.g. torch's tensor rebuild functions for ``.pth``).
    persistent_load: resolves persistent ids (e.g. torch storages); without it a pickle that uses
      them is an error.

  Returns:
    The unpickled object; chumpy and scipy.sparse objects come back as ``ChumpyStub`` and
    ``SparseMatrixStub`` instances (both convert with ``np.asarray``).

  Raises:
    UnsafePickleError: the pickle names a global outside the allowlist.
    ValueError: ``data`` is not a readable pickle (truncated, corrupt, not a pickle at all).
    TypeError: ``data`` is neither bytes-like nor a binary file object.
  """
  if isinstance(data, (bytes, bytearray, memoryview)):
    file = io.BytesIO(data)
  elif hasattr(data, "read") and hasattr(data, "readline"):
    file = data
  else:
    raise TypeError(f"{source}: expected bytes or a binary file object, got {type(data).__name__}")
  unpickler = _RestrictedUnpickler(
    file,
    source=source,
    encoding=encoding,
    extra_globals=extra_globals,
    persistent_load=persistent_load,
  )
  try:
    return unpickler.load()
  except UnsafePickleError:
    raise
  except Exception as e:  # a malformed pickle can fail with almost any exception type
    raise ValueError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from e


_NPY_HEADER_READERS = {
  (1, 0): npy_format.read_array_header_1_0,
  (2, 0): npy_format.read_array_header_2_0,
}


def load_pickled_npy(path) -> object:
  """Read a ``.npy`` file without ``np.load(allow_pickle=True)``.

  Numeric arrays are read directly; an object array (e.g. ``np.save(path, some_dict)``, as
  MotionPRO's ``smpl.npy``) has its pickle payload run through ``safe_load_pickle``.

  Args:
    path: the ``.npy`` file.

  Returns:
    The array; a 0-d object array is unwrapped to the object it holds (the dict, for
    ``smpl.npy``).

  Raises:
    UnsafePickleError: the payload names a global outside the allowlist.
    ValueError: naming the file, when it is not a readable ``.npy`` file.
  """
  source = os.fspath(path)
  with open(path, "rb") as f:
    try:
      read_header = _NPY_HEADER_READERS.get(npy_format.read_magic(f))
      if read_header is not None:
        shape, _, dtype = read_header(f)
      # Header version 3.0 exists only for structured dtypes with non-latin-1 field names;
      # read_array reads those itself (and refuses any with object fields).
      if read_header is None or not dtype.hasobject:
        f.seek(0)
        return npy_format.read_array(f, allow_pickle=False)
    except (ValueError, EOFError) as e:
      raise ValueError(f"{source}: not a readable .npy file ({e})") from e
    obj = safe_load_pickle(f, source=source)
  if not isinstance(obj, np.ndarray) or obj.shape != tuple(shape):
    got = obj.shape if isinstance(obj, np.ndarray) else type(obj).__name__
    raise ValueError(f"{source}: the pickled payload ({got}) does not match the header's {shape}")
  return obj[()] if obj.ndim == 0 else obj


# --------------------------------------------------------------------------- torch .pth


class _TorchStorageType:
  """Stand-in for a torch storage class (``torch.FloatStorage``, ...): names its NumPy dtype."""

  def __init__(self, name: str, dtype: str):
    self.name = name
    self.dtype = np.dtype(dtype)

  def __repr__(self):
    return f"<torch.{self.name} stand-in>"


_TORCH_STORAGES = {
  name: _TorchStorageType(name, dtype)
  for name, dtype in (
    ("DoubleStorage", "<f8"),
    ("FloatStorage", "<f4"),
    ("HalfStorage", "<f2"),
    ("LongStorage", "<i8"),
    ("IntStorage", "<i4"),
    ("ShortStorage", "<i2"),
    ("CharStorage", "i1"),
    ("ByteStorage", "u1"),
    ("BoolStorage", "?"),
  )
}


def _int_tuple(source: str, what: str, value) -> tuple[int, ...]:
  if not isinstance(value, (tuple, list)) or not all(
    isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value
  ):
    raise ValueError(f"{source}: a tensor's {what} is {value!r}, expected non-negative ints")
  return tuple(value)


def _tensor_rebuilder(source: str):
  """torch's ``_rebuild_tensor_v2(storage, offset, size, stride, ...)`` as a NumPy array copy."""

  def rebuild(storage, storage_offset, size, stride, *_ignored):
    # requires_grad, backward hooks and metadata (the trailing arguments) mean nothing to NumPy.
    if not (isinstance(storage, np.ndarray) and storage.ndim == 1):
      got = type(storage).__name__
      raise ValueError(f"{source}: a tensor is rebuilt from a {got}, not a storage")
    (offset,) = _int_tuple(source, "storage offset", (storage_offset,))
    size = _int_tuple(source, "size", size)
    stride = _int_tuple(source, "stride", stride)
    if len(size) != len(stride):
      raise ValueError(f"{source}: a tensor has size {size} but stride {stride}")
    if 0 in size:
      return np.zeros(size, dtype=storage.dtype)
    # The last element a view touches must lie inside the storage, or as_strided would read
    # memory beyond the buffer.
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
      raise ValueError(
        f"{source}: a tensor of size {size}, stride {stride} at offset {offset} reaches element "
        f"{last} of a storage holding {storage.size}"
      )
    view = np.lib.stride_tricks.as_strided(
      storage[offset:],
      shape=size,
      strides=tuple(s * storage.itemsize for s in stride),
      writeable=False,
    )
    return np.array(view, order="C")

  return rebuild


def load_pth(path) -> object:
  """Read a torch ``.pth`` file (``torch.save``'s zip format, torch >= 1.6) without torch.

  The archive holds ``<name>/data.pkl``, a pickle whose tensors are
  ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`` with each storage a
  persistent id ``('storage', torch.<Type>Storage, key, location, numel)``, and the storages'
  raw bytes in ``<name>/data/<key>`` (byte order in ``<name>/byteorder``, little when absent).
  The pickle goes through ``safe_load_pickle`` with only those rebuild functions and the numeric
  storage types added to the allowlist; sizes, strides and offsets are checked against the
  storage before any view is taken.

  Args:
    path: the ``.pth`` file.

  Returns:
    The saved object with every tensor as a NumPy array (a copy, C-contiguous) of the storage's
    dtype: an array for ``torch.save(tensor)``, dicts/lists of arrays for containers.

  Raises:
    UnsafePickleError: the pickle names anything else (nothing it names was called).
    ValueError: naming the file, when it is not a zip ``.pth`` (legacy pre-1.6 files included),
      lacks a storage, or holds inconsistent tensor metadata.
  """
  source = os.fspath(path)
  try:
    archive = zipfile.ZipFile(source)
  except (zipfile.BadZipFile, EOFError, OSError) as e:
    if isinstance(e, FileNotFoundError):
      raise
    raise ValueError(
      f"{source}: not a torch zip .pth file ({type(e).__name__}: {e}); legacy (torch < 1.6) files "
      "must be re-saved with a current torch"
    ) from e
  with archive:
    pickles = [n for n in archive.namelist() if n.count("/") == 1 and n.endswith("/data.pkl")]
    if len(pickles) != 1:
      raise ValueError(
        f"{source}: not a torch .pth archive: expected one '<name>/data.pkl', found {len(pickles)}"
      )
    prefix = pickles[0][: -len("data.pkl")]

    def read(name: str) -> bytes:
      try:
        return archive.read(name)
      except KeyError:
        raise ValueError(f"{source}: the archive lacks {name!r}") from None
      except Exception as e:  # zlib.error, BadZipFile (CRC), EOFError on a truncated archive
        raise ValueError(f"{source}: cannot read {name!r} ({type(e).__name__}: {e})") from e

    order = "little"
    if f"{prefix}byteorder" in archive.namelist():
      order = read(f"{prefix}byteorder").decode("ascii", "replace").strip()
      if order not in ("little", "big"):
        raise ValueError(f"{source}: byteorder is {order!r}, expected 'little' or 'big'")
    storages: dict[str, np.ndarray] = {}

    def persistent_load(pid):
      if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
        raise ValueError(f"{source}: unexpected persistent id {pid!r} (expected a torch storage)")
      _, kind, key, _location, numel = pid
      if not isinstance(kind, _TorchStorageType):
        raise ValueError(f"{source}: storage {key!r} has type {kind!r}, not a torch storage type")
      if not isinstance(key, str) or "/" in key or not isinstance(numel, int) or numel < 0:
        raise ValueError(f"{source}: malformed storage id {pid!r}")
      if key not in storages:
        raw = read(f"{prefix}data/{key}")
        if len(raw) != numel * kind.dtype.itemsize:
          raise ValueError(
            f"{source}: storage {key!r} holds {len(raw)} bytes, expected {numel} x "
            f"{kind.dtype.itemsize} ({kind.name})"
          )
        dtype = kind.dtype.newbyteorder("<" if order == "little" else ">")
        storages[key] = np.frombuffer(raw, dtype=dtype).astype(kind.dtype.newbyteorder("="))
      return storages[key]

    rebuild = _tensor_rebuilder(source)
    extra = {
      ("torch._utils", "_rebuild_tensor_v2"): rebuild,
      ("torch._utils", "_rebuild_tensor"): rebuild,
      **{("torch", name): kind for name, kind in _TORCH_STORAGES.items()},
    }
    data = read(pickles[0])
    return safe_load_pickle(
      data, source=source, encoding="utf-8", extra_globals=extra, persistent_load=persistent_load
    )
