"""Reading untrusted files: restricted unpickling; ``.npy``, ``.npz``, ``.pth`` within size limits.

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
only torch's tensor-rebuild functions and storage types (mapped to NumPy stand-ins).

Allowed names are not enough: numpy trusts the states it is handed (an object array whose list is
shorter than its shape, or a dtype state with forged flags, make it read memory it does not own),
and sizes in a file can ask for any amount of memory. So the readers also check, before anything is
allocated, and refuse with a ``BadFileError`` naming the file (``OversizeError`` for sizes,
``UnsafePickleError`` for names and forged states; all are ``ValueError``):

- a pickle's arrays are numpy's own states (consistent data length, plain dtypes only); builtins
  are called with plain values only (never an array, whose iteration could build a huge list);
- what a pickle's calls and sized opcodes may allocate (``bytearray(n)``, arrays, numpy scalars,
  dense sparse matrices) is at most ``pickle_limit`` of its size: the bytes it holds, a few times
  over (its Python objects cost a bounded multiple of their opcodes);
- ``.npy`` data must lie in the file after its header; ``.npz`` and ``.pth`` members must be stored
  or deflated, lie within the archive, stay under deflate's maximum ratio, and in total under
  ``zip_limit`` of the archive's size; an array's header must fit its member's declared size; a
  torch storage must have its declared size, and a tensor view may not repeat its storage's
  elements (a stride 0 on a huge size) nor exceed it;
- only regular files are opened (reading a FIFO would wait forever).

The unpickler is CPython's pure-Python one: its memo is a dict, where the C unpickler's memo is an
array that a 12-byte pickle resizes to gigabytes, and its opcodes can be overridden. This module
imports neither JAX nor any other frappe_jax unit.
"""

import io
import math
import os
import pickle
import re
import stat
import struct
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping

import numpy as np
from numpy.lib import format as npy_format

__all__ = [
  "BadFileError",
  "ChumpyStub",
  "NpzArchive",
  "OversizeError",
  "SparseMatrixStub",
  "UnsafePickleError",
  "load_pickled_npy",
  "load_pth",
  "open_regular",
  "pickle_limit",
  "safe_load_pickle",
  "zip_limit",
]


class BadFileError(ValueError):
  """An untrusted file was refused (malformed, unsafe or oversized); the message names the file."""


class UnsafePickleError(BadFileError):
  """A pickle names a global outside the allowlist; the refused global was never called."""


class OversizeError(BadFileError):
  """A file asks for more memory than its size accounts for; nothing that large was allocated."""


# --------------------------------------------------------------------------- limits

# A pickle's arrays are copies of bytes it holds; the floor leaves small files room for numpy's
# scalars and a dense sparse matrix (SMPL's J_regressor, 24 x 6890 float64, comes from a 40 MB file).
PICKLE_FLOOR = 1 << 20
PICKLE_EXPANSION = 4
# Deflate-compressed members (np.savez_compressed) of mostly-zero pressure frames legitimately
# expand hundreds of times, so an archive's budget is generous; deflate itself cannot exceed 1032:1.
ZIP_FLOOR = 64 << 20
ZIP_EXPANSION = 64
DEFLATE_MAX_RATIO = 1032
_CHUNK = 1 << 24  # bytes read at a time into a preallocated array


def pickle_limit(size: int) -> int:
  """Bytes that a pickle of ``size`` bytes may allocate through calls and sized opcodes."""
  return PICKLE_FLOOR + PICKLE_EXPANSION * int(size)


def zip_limit(size: int) -> int:
  """Bytes that the members read from a zip archive of ``size`` bytes may declare in total."""
  return ZIP_FLOOR + ZIP_EXPANSION * int(size)


class _Budget:
  """What a reader may still allocate for one file; ``charge`` comes before the allocation."""

  def __init__(self, source: str, limit: int, basis: str):
    self.source, self.limit, self.left, self.basis = source, limit, limit, basis

  def charge(self, nbytes: int, what: str) -> None:
    if nbytes > self.left:
      raise OversizeError(
        f"{self.source}: {what} needs {nbytes:,} bytes, more than {self.basis} can account for "
        f"({self.limit:,} bytes in all, {self.left:,} left): the file is corrupt or malicious "
        "(nothing that large was allocated)"
      )
    self.left -= max(nbytes, 0)

  def grant(self, nbytes: int) -> None:
    self.limit += nbytes
    self.left += nbytes


_FILE_KINDS = (
  (stat.S_ISDIR, "a directory"),
  (stat.S_ISFIFO, "a FIFO"),
  (stat.S_ISSOCK, "a socket"),
  (stat.S_ISCHR, "a character device"),
  (stat.S_ISBLK, "a block device"),
)


def open_regular(path):
  """``path`` opened for binary reading; anything but a regular file (symlinks followed) is refused.

  The descriptor is opened non-blocking (opening a FIFO for reading would otherwise wait for a
  writer forever; on a regular file the flag has no effect) and checked after opening, so a rename
  in between cannot slip another kind of file in.

  Raises:
    FileNotFoundError: ``path`` does not exist.
    ValueError: naming ``path``, when it is a directory, FIFO, socket or device.
  """
  source = os.fspath(path)
  fd = os.open(source, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
  try:
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
      kind = next((name for test, name in _FILE_KINDS if test(mode)), "a special file")
      raise BadFileError(f"{source}: is {kind}, not a regular file (only regular files are read)")
  except BaseException:
    os.close(fd)
    raise
  return os.fdopen(fd, "rb")


def _file_size(f) -> int:
  return os.fstat(f.fileno()).st_size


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
  # (file, byte limit) of the pickle it came from, set by the unpickler; the class default is the
  # limit of an empty pickle.
  _origin = ("a pickled sparse matrix", PICKLE_FLOOR)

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
    """The dense ``(rows, cols)`` matrix, in the dtype of ``data``.

    Raises:
      OversizeError: the dense matrix would take more than ``pickle_limit`` of the size of the
        file the matrix was unpickled from (checked before anything is allocated).
      ValueError: inconsistent or out-of-range indices, or a malformed state.
    """
    rows, cols = self.shape
    data = _index_or_data(self.format, "data", self._field("data"), numeric=True)
    source, limit = self._origin
    nbytes = rows * cols * data.dtype.itemsize
    if nbytes > limit:
      raise OversizeError(
        f"{source}: a pickled {self.format} matrix of shape {(rows, cols)} needs {nbytes:,} bytes "
        f"dense, more than its file accounts for ({limit:,}): corrupt or malicious"
      )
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


# --------------------------------------------------------------------------- the unpickler

# numpy's reconstructors, taken from its own reduce output: no private module import, and the same
# functions under numpy 1 (numpy.core) and numpy 2 (numpy._core) names.
_RECONSTRUCT = np.empty(0).__reduce__()[0]
_SCALAR = np.float64(0).__reduce__()[0]
_FROMBUFFER = np.empty(1).__reduce_ex__(5)[0]  # protocol >= 5 pickles arrays through it
_NUMPY_CORES = ("numpy.core", "numpy._core")
_DTYPE_CODE = re.compile(r"[A-Za-z][0-9]*")  # what numpy's dtype.__reduce__ writes: 'f8', 'U5', ...
# Builtins a pickle may call, and the only argument types they get (an array argument would be
# iterated: a zero-byte array of shape (10**9, 0) makes a list of 10**9 views).
_BUILTINS = (bool, bytearray, bytes, complex, dict, float, frozenset, int, list, set, str, tuple)
_PLAIN_TYPES = frozenset(_BUILTINS) | {OrderedDict, type(None)}
# Python 2 names: pickle's own find_class renames these, but an override sees them verbatim.
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}
_PY2_NAMES = {
  ("__builtin__", "unicode"): ("builtins", "str"),
  ("__builtin__", "long"): ("builtins", "int"),
}
_TEXT_CODECS = ("latin1", "latin-1", "iso-8859-1", "iso8859-1", "utf8", "utf-8", "ascii")


def _int_tuple(source: str, what: str, value) -> tuple[int, ...]:
  if not isinstance(value, (tuple, list)) or not all(
    isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value
  ):
    raise BadFileError(f"{source}: {what} is {value!r}, expected non-negative ints")
  return tuple(value)


class _ArrayClass:
  """What ``numpy.ndarray`` unpickles to: an argument of numpy's ``_reconstruct`` only.

  Calling the class itself (REDUCE, NEWOBJ) would allocate a shape taken from the file.
  """

  def __init__(self, refuse):
    self._refuse = refuse

  def __call__(self, *args):
    self._refuse("a call of numpy.ndarray (numpy pickles arrays through _reconstruct)")

  def __repr__(self):
    return "<numpy.ndarray stand-in>"


class _Capped:
  """A binary reader that never asks ``file`` for more than ``size`` bytes in all (the unpickler
  sizes its reads from length fields in the file)."""

  def __init__(self, file, size: int):
    self._file, self._left = file, size

  def read(self, n=-1):
    data = self._file.read(self._left if n is None or n < 0 else min(n, self._left))
    self._left -= len(data)
    return data

  def readline(self):
    line = self._file.readline(self._left)
    self._left -= len(line)
    return line


class _RestrictedUnpickler(pickle._Unpickler):
  """The pure-Python unpickler with globals from the allowlist (plus ``extra_globals``) only,
  sized allocations charged to a budget, and BUILD only for the stubs, numpy arrays and dtypes
  (and the ignored ``_metadata`` of a torch state dict)."""

  dispatch = dict(pickle._Unpickler.dispatch)

  def __init__(self, file, *, source, encoding, extra_globals, persistent_load, budget):
    super().__init__(file, encoding=encoding)
    self._source = source
    self._budget = budget
    self._pending = {}  # id -> array made by _reconstruct, waiting for its BUILD state
    self._globals = {
      ("numpy", "ndarray"): _ArrayClass(self._refuse),
      ("numpy", "dtype"): self._dtype,
      ("builtins", "object"): object,
      ("copyreg", "_reconstructor"): self._reconstructor,
      ("_codecs", "encode"): self._encode,
      ("collections", "OrderedDict"): self._plain_call(OrderedDict),
    }
    for t in _BUILTINS:
      self._globals[("builtins", t.__name__)] = self._plain_call(t)
    for core in _NUMPY_CORES:
      self._globals[(f"{core}.multiarray", "_reconstruct")] = self._reconstruct_array
      self._globals[(f"{core}.multiarray", "scalar")] = self._scalar
      self._globals[(f"{core}.numeric", "_frombuffer")] = _FROMBUFFER
    self._globals.update(extra_globals or {})
    if persistent_load is not None:
      self.persistent_load = persistent_load

  def _refuse(self, what: str):
    raise UnsafePickleError(
      f"{self._source}: refusing to unpickle {what}: only numpy arrays, builtin containers, chumpy "
      "objects, scipy.sparse matrices (and tensors, in a .pth) are allowed, so the file is corrupt "
      "or malicious (nothing it names was called)"
    )

  def _invalid(self, what: str):
    raise BadFileError(f"{self._source}: not a readable pickle: {what}")

  def find_class(self, module, name):
    key = _PY2_NAMES.get((module, name), (_PY2_MODULES.get(module, module), name))
    if key in self._globals:
      return self._globals[key]
    found = _stub_class(*key)
    if found is None:
      self._refuse(f"global '{module}.{name}'")
    return found

  # ----------------------------------------------------------------- callables

  def _plain_call(self, cls):
    def call(*args):
      for arg in args:
        if type(arg) not in _PLAIN_TYPES:
          self._refuse(f"{cls.__name__}() of a {type(arg).__name__} (builtins get plain values)")
      # dict(pairs) turns every pair into a list, an array of 10**9 empty rows too; pickles fill
      # dicts with opcodes and call OrderedDict() without arguments.
      if cls in (dict, OrderedDict) and args:
        self._refuse(f"{cls.__name__}() with arguments")
      if cls in (bytes, bytearray) and args and type(args[0]) is int:
        self._budget.charge(args[0], f"{cls.__name__}({args[0]})")
      return cls(*args)

    return call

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

  def _dtype(self, code, align=False, copy=False):
    if not (isinstance(code, str) and _DTYPE_CODE.fullmatch(code)):
      self._refuse(f"numpy.dtype({code!r}) (numpy pickles a dtype as a type code such as 'f8')")
    return np.dtype(code, bool(align), bool(copy))

  def _scalar(self, dtype, *value):
    if not isinstance(dtype, np.dtype):
      self._invalid(f"a numpy scalar of dtype {type(dtype).__name__}")
    self._budget.charge(dtype.itemsize, f"a numpy {dtype} scalar")
    return _SCALAR(dtype, *value)

  def _reconstruct_array(self, cls, shape, dtype):
    # numpy pickles every array as _reconstruct(ndarray, (0,), 'b') plus a BUILD state holding
    # the shape and the data, which _load_build checks; any other shape would be allocated here.
    if (
      not isinstance(cls, _ArrayClass)
      or not isinstance(shape, (tuple, list))
      or tuple(shape) != (0,)
    ):
      self._refuse(f"numpy's _reconstruct({cls!r}, {shape!r}) (numpy writes (ndarray, (0,)))")
    array = _RECONSTRUCT(np.ndarray, (0,), dtype)
    self._pending[id(array)] = array
    return array

  # ----------------------------------------------------------------- opcodes

  def _load_build(self):
    state = self.stack.pop()
    inst = self.stack[-1]
    if isinstance(inst, _STUB_BASES):
      inst.__setstate__(state)
      if isinstance(inst, SparseMatrixStub):
        inst._origin = (self._source, self._budget.limit)
    elif isinstance(inst, np.ndarray) and self._pending.pop(id(inst), None) is inst:
      self._check_array_state(state)
      inst.__setstate__(state)
    elif isinstance(inst, np.dtype):
      self._check_dtype_state(inst, state)
      inst.__setstate__(state)
    elif type(inst) is OrderedDict and isinstance(state, dict) and set(state) == {"_metadata"}:
      # torch's state_dict() is an OrderedDict carrying a _metadata attribute (module versions),
      # pickled as the instance's state: every saved state dict has it. It is dropped unread.
      pass
    else:
      self._refuse(f"a state for a {type(inst).__name__} object (BUILD)")

  dispatch[pickle.BUILD[0]] = _load_build

  def _load_bytearray8(self):
    (size,) = struct.unpack("<Q", self.read(8))
    self._budget.charge(size, f"a bytearray of {size:,} bytes")
    buf = bytearray(size)
    self.readinto(buf)
    self.append(buf)

  dispatch[pickle.BYTEARRAY8[0]] = _load_bytearray8

  def _check_array_state(self, state):
    # ndarray.__setstate__ reads past an object array's list when it is shorter than the shape.
    if not (isinstance(state, tuple) and len(state) in (4, 5)):
      self._invalid("an array state that is not numpy's (version, shape, dtype, order, data)")
    shape, dtype, _, data = state[-4:]
    shape = _int_tuple(self._source, "a pickled array's shape", shape)
    if not isinstance(dtype, np.dtype) or dtype.subdtype is not None:
      self._invalid(f"an array state with dtype {dtype!r}")
    count = math.prod(shape)
    if dtype.hasobject:
      ok, nbytes = isinstance(data, list) and len(data) == count, count * np.dtype(object).itemsize
    else:
      nbytes = count * dtype.itemsize
      ok = isinstance(data, (bytes, bytearray, str)) and len(data) == nbytes
    if not ok:
      got = f"{len(data):,}" if isinstance(data, (bytes, bytearray, str, list)) else "no"
      want = f"{count:,} items" if dtype.hasobject else f"{nbytes:,} bytes"
      self._invalid(f"a {dtype} array of shape {shape} holds {got} of its {want}")
    self._budget.charge(nbytes, f"a {dtype} array of shape {shape}")

  def _check_dtype_state(self, dtype, state):
    # dtype.__setstate__ takes flags, fields, subarrays and sizes on trust: forged states get numpy
    # to read object pointers from raw bytes, or 4-byte characters from 3-byte items. Only numpy's
    # own states of plain dtypes pass: no subarray, names or fields, and the item size, alignment
    # and flags that the type code already gave (-1: keep).
    plain = (
      isinstance(state, tuple)
      and len(state) in (8, 9)
      and all(part is None for part in state[2:5])
      and all(type(part) is int for part in state[5:8])
      and state[5] in (-1, dtype.itemsize)
      and state[6] in (-1, dtype.alignment)
      and state[7] == dtype.flags
    )
    if not plain:
      self._refuse("a numpy dtype state with fields, a subarray, or another size or flags")


def _unpickle(
  file, size, *, source, encoding, extra_globals=None, persistent_load=None, budget=None
):
  if budget is None:
    budget = _Budget(source, pickle_limit(size), f"a pickle of {size:,} bytes")
  unpickler = _RestrictedUnpickler(
    _Capped(file, size),
    source=source,
    encoding=encoding,
    extra_globals=extra_globals,
    persistent_load=persistent_load,
    budget=budget,
  )
  try:
    return unpickler.load()
  except BadFileError:
    raise
  except Exception as e:  # a malformed pickle can fail with almost any exception type
    raise ValueError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from e


# --------------------------------------------------------------------------- public API


def safe_load_pickle(
  data,
  *,
  source: str,
  encoding: str = "latin1",
  extra_globals: Mapping[tuple[str, str], object] | None = None,
  persistent_load: Callable[[object], object] | None = None,
) -> object:
  """Unpickle untrusted data, building only allowlisted objects, within ``pickle_limit`` bytes.

  Args:
    data: the pickle as bytes-like, or a binary file object positioned at its start (reading stops
      at the pickle's STOP opcode, so trailing bytes are left unread; the bytes up to the end of a
      seekable file count as the pickle's size).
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
    UnsafePickleError: the pickle names a global outside the allowlist, or hands numpy a state
      it would not write itself.
    OversizeError: the pickle would allocate more than ``pickle_limit`` of its size.
    ValueError: ``data`` is not a readable pickle (truncated, corrupt, not a pickle at all).
    TypeError: ``data`` is neither bytes-like nor a binary file object.
  """
  if isinstance(data, (bytes, bytearray, memoryview)):
    file, size = io.BytesIO(data), memoryview(data).nbytes
  elif hasattr(data, "read") and hasattr(data, "readline"):
    file = data
    try:
      start = file.tell()
      size = file.seek(0, os.SEEK_END) - start
      file.seek(start)
    except (AttributeError, OSError, ValueError):  # not seekable: its size is what it holds
      blob = file.read()
      file, size = io.BytesIO(blob), len(blob)
  else:
    raise TypeError(f"{source}: expected bytes or a binary file object, got {type(data).__name__}")
  return _unpickle(
    file,
    size,
    source=source,
    encoding=encoding,
    extra_globals=extra_globals,
    persistent_load=persistent_load,
  )


# --------------------------------------------------------------------------- .npy / .npz

_NPY_HEADER_READERS = {
  (1, 0): npy_format.read_array_header_1_0,
  (2, 0): npy_format.read_array_header_2_0,
}


def _npy_header(f, where: str):
  """``(shape, fortran_order, dtype)`` of the ``.npy`` stream ``f`` (versions 1 and 2)."""
  try:
    version = npy_format.read_magic(f)
    read_header = _NPY_HEADER_READERS.get(version)
    if read_header is None:  # 3.0: structured dtypes with non-latin-1 field names only
      raise ValueError(f"unsupported format version {version[0]}.{version[1]}")
    return read_header(f)
  except (ValueError, EOFError) as e:
    raise BadFileError(f"{where}: not a readable .npy file ({e})") from e


def _read_array(f, where: str, header, available: int) -> np.ndarray:
  """The array of a ``.npy`` stream after its header, if its ``available`` bytes hold it."""
  shape, fortran, dtype = header
  count = math.prod(shape)
  nbytes = count * dtype.itemsize
  if nbytes > available:
    raise BadFileError(
      f"{where}: not a readable .npy file: its header declares a {dtype} array of shape {shape} "
      f"({nbytes:,} bytes) but only {available:,} bytes follow it"
    )
  out = np.empty(count, dtype)
  _fill(f, out, where)
  return out.reshape(shape[::-1]).transpose() if fortran else out.reshape(shape)


def _fill(f, out: np.ndarray, where: str) -> None:
  """Read ``out.nbytes`` bytes from ``f`` straight into the contiguous array ``out``."""
  if out.nbytes == 0:
    return
  view = memoryview(out.reshape(-1).view(np.uint8))
  pos = 0
  while pos < len(view):
    n = f.readinto(view[pos : pos + _CHUNK])
    if not n:
      raise BadFileError(f"{where}: truncated after {pos:,} of {len(view):,} bytes of data")
    pos += n


def load_pickled_npy(path, *, field: str | None = None) -> object:
  """Read a ``.npy`` file without ``np.load(allow_pickle=True)``, within size limits.

  Numeric arrays are read directly, once the header's shape is known to fit the bytes after it;
  an object array (e.g. ``np.save(path, some_dict)``, as MotionPRO's ``smpl.npy``) has its pickle
  payload run through the restricted unpickler.

  Args:
    path: the ``.npy`` file (a regular file).
    field: names the array in error messages (``"<path>: field '<field>': ..."``).

  Returns:
    The array; a 0-d object array is unwrapped to the object it holds (the dict, for
    ``smpl.npy``).

  Raises:
    UnsafePickleError: the payload names a global outside the allowlist.
    OversizeError: the payload would allocate more than ``pickle_limit`` of its size.
    ValueError: naming the file, when it is not a readable ``.npy`` file (a header whose shape
      the file cannot hold included) or not a regular file.
  """
  source = os.fspath(path)
  where = source if field is None else f"{source}: field {field!r}"
  with open_regular(source) as f:
    size = _file_size(f)
    header = _npy_header(f, where)
    shape, _, dtype = header
    if not dtype.hasobject:
      return _read_array(f, where, header, size - f.tell())
    obj = _unpickle(f, size - f.tell(), source=source, encoding="latin1")
  if not isinstance(obj, np.ndarray) or obj.shape != tuple(shape):
    got = obj.shape if isinstance(obj, np.ndarray) else type(obj).__name__
    raise BadFileError(f"{where}: the pickled payload ({got}) does not match the header's {shape}")
  return obj[()] if obj.ndim == 0 else obj


def _open_member(archive, info, where: str, archive_size: int, budget: _Budget):
  """Open the zip member ``info`` once its declared sizes are plausible and within ``budget``.

  zipfile never returns more than a member's declared size, so the declaration bounds the memory.
  """
  method, size, packed = info.compress_type, info.file_size, info.compress_size
  if method not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
    raise BadFileError(f"{where}: compression method {method} (only stored and deflated are read)")
  if packed > archive_size or (method == zipfile.ZIP_STORED and size != packed):
    raise BadFileError(
      f"{where}: the member declares {size:,} bytes in {packed:,} (of an archive of "
      f"{archive_size:,}): corrupt"
    )
  if size > DEFLATE_MAX_RATIO * max(packed, 1):
    raise OversizeError(
      f"{where}: the member declares {size:,} bytes from {packed:,} compressed, beyond deflate's "
      f"{DEFLATE_MAX_RATIO}:1: corrupt or a zip bomb (nothing was decompressed)"
    )
  budget.charge(size, f"member {info.filename!r}")
  return archive.open(info)


class NpzArchive:
  """An ``.npz`` (``np.savez`` / ``np.savez_compressed``) read key by key without pickle, within
  size limits (``np.load`` allocates whatever a member's header declares).

  A context manager; ``archive[key]`` reads one array. Members must be stored or deflated, and
  the members read may declare ``zip_limit`` of the archive's size in total.

  Attributes:
    source: the path, as given.
    files: the keys (member names without ``.npy``), in archive order.

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError: naming the file, when it is not a regular file, is a plain ``.npy``, or is not a
      readable zip archive.
  """

  def __init__(self, path):
    self.source = os.fspath(path)
    self._file = open_regular(self.source)
    try:
      self._size = _file_size(self._file)
      if self._file.read(len(npy_format.MAGIC_PREFIX)) == npy_format.MAGIC_PREFIX:
        raise BadFileError(f"{self.source}: a plain .npy file, expected an .npz archive")
      self._file.seek(0)
      self._zip = zipfile.ZipFile(self._file)
    except BadFileError:
      self._file.close()
      raise
    except Exception as e:  # BadZipFile, EOFError, struct.error, ... of a damaged archive
      self._file.close()
      raise BadFileError(
        f"{self.source}: not a readable .npz archive ({type(e).__name__}: {e})"
      ) from e
    self._budget = _Budget(
      self.source, zip_limit(self._size), f"an archive of {self._size:,} bytes"
    )
    infos = self._zip.infolist()
    self._members = {i.filename[: -len(".npy")]: i for i in infos if i.filename.endswith(".npy")}
    self.files = list(self._members)

  def __getitem__(self, key: str) -> np.ndarray:
    """The array under ``key``.

    Raises:
      KeyError: no such key.
      OversizeError: the member would exceed the archive's limits.
      ValueError: naming the file and key: an unreadable member, an object array (never
        unpickled), or a header whose shape the member cannot hold.
    """
    info = self._members[key]
    where = f"{self.source}: cannot read key {key!r}"
    try:
      with _open_member(self._zip, info, where, self._size, self._budget) as member:
        header = _npy_header(member, where)
        if header[2].hasobject:
          raise BadFileError(f"{where}: it holds Python objects, which are never unpickled")
        return _read_array(member, where, header, info.file_size - member.tell())
    except BadFileError:
      raise
    except Exception as e:  # zlib.error, BadZipFile (CRC), EOFError of a damaged member
      raise BadFileError(f"{where} ({type(e).__name__}: {e})") from e

  def close(self) -> None:
    self._zip.close()
    self._file.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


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


def _tensor_rebuilder(source: str, storages: dict, budget: _Budget):
  """torch's ``_rebuild_tensor_v2(storage, offset, size, stride, ...)`` as a NumPy array copy."""

  def rebuild(storage, storage_offset, size, stride, *_ignored):
    # requires_grad, backward hooks and metadata (the trailing arguments) mean nothing to NumPy.
    if not any(storage is s for s in storages.values()):
      got = type(storage).__name__
      raise BadFileError(f"{source}: a tensor is rebuilt from a {got}, not a storage")
    (offset,) = _int_tuple(source, "a tensor's storage offset", (storage_offset,))
    size = _int_tuple(source, "a tensor's size", size)
    stride = _int_tuple(source, "a tensor's stride", stride)
    if len(size) != len(stride):
      raise BadFileError(f"{source}: a tensor has size {size} but stride {stride}")
    count = math.prod(size)
    if count == 0:
      return np.zeros(size, dtype=storage.dtype)
    # The last element a view touches must lie inside the storage, or as_strided would read
    # memory beyond the buffer; and a view of more elements than its storage repeats some (a
    # stride 0 over a huge size): its copy would be made of nothing the file holds.
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
      raise BadFileError(
        f"{source}: a tensor of size {size}, stride {stride} at offset {offset} reaches element "
        f"{last} of a storage holding {storage.size}"
      )
    if count > storage.size:
      raise BadFileError(
        f"{source}: a tensor of size {size}, stride {stride} has {count:,} elements, more than "
        f"its storage's {storage.size:,} (a zero or overlapping stride; re-save it after "
        "tensor.clone())"
      )
    budget.charge(count * storage.itemsize, f"a tensor of size {size}")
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
  The pickle goes through the restricted unpickler with only those rebuild functions and the
  numeric storage types added to the allowlist. A storage's member must declare exactly its
  ``numel`` elements (checked before it is read, within the archive limits of ``NpzArchive``); a
  tensor's size, stride and offset must stay inside its storage without repeating elements; the
  tensor copies may total the storages' bytes plus ``pickle_limit`` of the pickle.

  Args:
    path: the ``.pth`` file (a regular file).

  Returns:
    The saved object with every tensor as a NumPy array (a copy, C-contiguous) of the storage's
    dtype: an array for ``torch.save(tensor)``, dicts/lists of arrays for containers.

  Raises:
    UnsafePickleError: the pickle names anything else (nothing it names was called).
    OversizeError: a member or the tensors would exceed those limits.
    ValueError: naming the file, when it is not a zip ``.pth`` (legacy pre-1.6 files included),
      lacks a storage, or holds inconsistent tensor metadata.
  """
  source = os.fspath(path)
  with open_regular(source) as f:
    size = _file_size(f)
    try:
      archive = zipfile.ZipFile(f)
    except Exception as e:  # BadZipFile, EOFError, struct.error, ... of a damaged archive
      raise BadFileError(
        f"{source}: not a torch zip .pth file ({type(e).__name__}: {e}); legacy (torch < 1.6) "
        "files must be re-saved with a current torch"
      ) from e
    with archive:
      return _read_pth(archive, source, size)


def _read_pth(archive, source: str, size: int) -> object:
  members = {info.filename: info for info in archive.infolist()}
  pickles = [n for n in members if n.count("/") == 1 and n.endswith("/data.pkl")]
  if len(pickles) != 1:
    raise BadFileError(
      f"{source}: not a torch .pth archive: expected one '<name>/data.pkl', found {len(pickles)}"
    )
  prefix = pickles[0][: -len("data.pkl")]
  zip_budget = _Budget(source, zip_limit(size), f"an archive of {size:,} bytes")

  def read(name: str, dtype=None, count=None):
    """Member ``name``: bytes, or ``count`` elements of ``dtype`` read straight into an array."""
    if name not in members:
      raise BadFileError(f"{source}: the archive lacks {name!r}")
    where = f"{source}: member {name!r}"
    try:
      with _open_member(archive, members[name], where, size, zip_budget) as member:
        if dtype is None:
          return member.read()
        out = np.empty(count, dtype)
        _fill(member, out, where)
        return out
    except BadFileError:
      raise
    except Exception as e:  # zlib.error, BadZipFile (CRC), EOFError on a truncated archive
      raise BadFileError(f"{where}: cannot be read ({type(e).__name__}: {e})") from e

  order = "little"
  if f"{prefix}byteorder" in members:
    order = read(f"{prefix}byteorder").decode("ascii", "replace").strip()
    if order not in ("little", "big"):
      raise BadFileError(f"{source}: byteorder is {order!r}, expected 'little' or 'big'")
  data = read(pickles[0])
  budget = _Budget(
    source, pickle_limit(len(data)), f"a pickle of {len(data):,} bytes with its storages"
  )
  storages: dict[str, np.ndarray] = {}

  def persistent_load(pid):
    if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
      raise BadFileError(f"{source}: unexpected persistent id {pid!r} (expected a torch storage)")
    _, kind, key, _location, numel = pid
    if not isinstance(kind, _TorchStorageType):
      raise BadFileError(f"{source}: storage {key!r} has type {kind!r}, not a torch storage type")
    if not isinstance(key, str) or "/" in key or not isinstance(numel, int) or numel < 0:
      raise BadFileError(f"{source}: malformed storage id {pid!r}")
    if key not in storages:
      name = f"{prefix}data/{key}"
      declared = members[name].file_size if name in members else None
      if declared is not None and declared != numel * kind.dtype.itemsize:
        raise BadFileError(
          f"{source}: storage {key!r} holds {declared} bytes, expected {numel} x "
          f"{kind.dtype.itemsize} ({kind.name})"
        )
      stored = kind.dtype.newbyteorder("<" if order == "little" else ">")
      array = read(name, stored, numel).astype(kind.dtype.newbyteorder("="), copy=False)
      budget.grant(array.nbytes)  # the tensors viewing it may copy that much
      storages[key] = array
    return storages[key]

  rebuild = _tensor_rebuilder(source, storages, budget)
  extra = {
    ("torch._utils", "_rebuild_tensor_v2"): rebuild,
    ("torch._utils", "_rebuild_tensor"): rebuild,
    **{("torch", name): kind for name, kind in _TORCH_STORAGES.items()},
  }
  return _unpickle(
    io.BytesIO(data),
    len(data),
    source=source,
    encoding="utf-8",
    extra_globals=extra,
    persistent_load=persistent_load,
    budget=budget,
  )
