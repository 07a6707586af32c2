"""Reading untrusted files: restricted unpickling; ``.npy``, ``.npz``, ``.pth`` within size limits.

A pickle is a program: loading one calls whatever callables it names. SMPL's ``.pkl`` files and
MotionPRO's ``smpl.npy`` are downloaded from the internet, so they go through an unpickler that
rebuilds data and nothing else. Its ``find_class`` resolves a name only from a fixed allowlist,
and every allowed name is a reconstructor of data, written here, that checks its arguments:

- numpy arrays, dtypes and scalars (numpy's own reconstructors, given only the states numpy
  writes);
- builtin containers and plain values (``dict``, ``list``, ``set``, ``bytes``, ...), rebuilt from
  plain values only: nothing that formats or iterates its argument (``str`` of a list, ``list`` of
  an array), since nested lists sharing references make a 300-byte pickle whose text or items
  run into gigabytes;
- ``chumpy.*`` classes, mapped to ``ChumpyStub`` (SMPL files hold chumpy objects, and chumpy no
  longer imports on current numpy and Python);
- ``scipy.sparse`` csc/csr/coo matrices and arrays, mapped to ``SparseMatrixStub``, which densifies
  with numpy alone (the old ``scipy.sparse.csc`` module names in SMPL files are gone from SciPy).

Any other name raises ``UnsafePickleError`` before anything is called, and so does a call of
anything but those reconstructors. Readers of other pickled formats extend the allowlist per call
with ``extra_globals`` and resolve storages with ``persistent_load``: ``load_pth`` reads torch's zip
``.pth`` files that way, without torch, allowing only torch's tensor-rebuild functions and storage
types (mapped to NumPy stand-ins).

Allowed names are not enough: numpy trusts the states it is handed (an object array whose list is
shorter than its shape, or a dtype state with forged flags, make it read memory it does not own),
and sizes in a file can ask for any amount of memory. So the readers also check, before anything is
allocated, and refuse with a ``BadFileError`` naming the file (``OversizeError`` for sizes,
``UnsafePickleError`` for names and forged states; all are ``ValueError``):

- a pickle's arrays are numpy's own states (consistent data length, plain dtypes of a non-zero
  item size only);
- one budget per file, ``pickle_limit`` of its size, pays for everything the unpickler builds:
  each opcode is charged what its objects cost CPython (a list, a memo entry, a slot in a
  container) before it runs, each read what it copies out of the file, each reconstructor and
  BUILD its output (arrays, scalars, ``bytearray(n)``, sets) before allocating it, and a sparse
  matrix its dense array when it is densified. What a pickle can make is a bounded multiple of
  its size, whatever it does;
- work is bounded too: dict keys and set items are strings, bytes and numbers (hashing nested
  tuples takes time exponential in their depth, and numbers whose hashes collide are bounded in
  number), memo indices are 32-bit, and an object array may hold object arrays only
  ``MAX_OBJECT_NESTING`` deep (freeing a deeper chain overflows the C stack);
- ``.npy`` data must lie in the file after its header, with a dtype of a non-zero item size;
  ``.npz`` and ``.pth`` members must be stored or deflated, lie within the archive, stay under
  deflate's maximum ratio, and in total under ``zip_limit`` of the archive's size; an array's
  header must fit its member's declared size; a torch storage must have its declared size, and a
  tensor view may not repeat its storage's elements (a stride 0 on a huge size) nor exceed it;
- only regular files are opened (reading a FIFO would wait forever).

What a pickle returns is data: error messages describe its values by type and size, never by
``repr`` (whose text is what the attack above grows), and ``plain_array`` is how consumers turn a
pickled value into an array (``np.asarray`` of nested lists would expand them).

The unpickler is CPython's pure-Python one: its memo is a dict, where the C unpickler's memo is an
array that a 12-byte pickle resizes to gigabytes, and its opcodes can be overridden. This module
imports neither JAX nor any other frappe_jax unit.
"""

import io
import json
import math
import os
import pickle
import pickletools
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
  "MAX_OBJECT_NESTING",
  "NpzArchive",
  "OversizeError",
  "SparseMatrixStub",
  "UnsafePickleError",
  "load_npy",
  "load_pickled_npy",
  "load_pth",
  "open_regular",
  "parse_json",
  "pickle_limit",
  "read_json",
  "read_json_object",
  "plain_array",
  "safe_load_pickle",
  "zip_limit",
]


class BadFileError(ValueError):
  """An untrusted file was refused (malformed, unsafe or oversized); the message names the file."""


class UnsafePickleError(BadFileError):
  """A pickle names a global outside the allowlist, or asks an allowed one for something it does
  not rebuild; the refused global was never called."""


class OversizeError(BadFileError):
  """A file asks for more memory than its size accounts for; nothing that large was allocated."""


# --------------------------------------------------------------------------- limits

# A pickle's arrays cost what their data does, a few times over (a Python 2 string is read,
# decoded, then encoded back), but its Python objects cost far more than their opcodes: a 3-byte
# EMPTY_LIST and BINPUT make a 56-byte list and a memo entry, and plain containers of numbers and
# strings are charged 15 to 30 times their pickle's size. The floor leaves small files room for
# a dense sparse matrix (SMPL's J_regressor, 24 x 6890 float64, is 1.3 MB).
PICKLE_FLOOR = 8 << 20
PICKLE_EXPANSION = 32
# Deflate-compressed members (np.savez_compressed) of mostly-zero pressure frames legitimately
# expand hundreds of times, so an archive's budget is generous; deflate itself cannot exceed 1032:1.
ZIP_FLOOR = 64 << 20
ZIP_EXPANSION = 64
DEFLATE_MAX_RATIO = 1032
MAX_OBJECT_NESTING = 64  # object arrays directly inside object arrays, levels
_CHUNK = 1 << 24  # bytes read at a time into a preallocated array


def pickle_limit(size: int) -> int:
  """Bytes that unpickling a pickle of ``size`` bytes may build, all of it counted."""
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


def _describe(value) -> str:
  """What untrusted ``value`` is, in a few words, in time and memory bounded by its size.

  Never its ``repr``: the text of nested lists sharing references is exponentially longer than the
  pickle that built them, and ``repr`` of an int of more than 4,300 digits raises.
  """
  if value is None or type(value) in (bool, float, complex):
    return repr(value)
  if type(value) is int:
    return repr(value) if value.bit_length() <= 64 else f"an int of {value.bit_length()} bits"
  if type(value) in (str, bytes, bytearray):
    head = repr(value[:80])
    return head if len(value) <= 80 else f"{head}... ({len(value):,} long)"
  if isinstance(value, np.dtype):
    return f"dtype {value.str!r}"
  if isinstance(value, np.ndarray):
    return f"a {value.dtype.str} array of shape {value.shape}"
  if isinstance(value, (_ArrayClass, _ChumpyClass, _TorchStorageType)):
    return repr(value)
  if isinstance(value, type):
    return f"class {value.__qualname__[:80]}"
  name = type(value).__name__[:80]
  if type(value) in (tuple, list) and len(value) <= 8 and all(map(_is_small_number, value)):
    return repr(value)  # a shape, a stride: short whatever they hold
  if isinstance(value, (tuple, list, dict, set, frozenset)):
    return f"a {name} of {len(value):,} items"
  return f"a {name}"


def _arguments(args: tuple) -> str:
  """What a refused call was given, by type alone (never the values: see ``_describe``)."""
  return f"a {type(args[0]).__name__}" if len(args) == 1 else f"{len(args)} arguments"


def _is_small_number(value) -> bool:
  return type(value) in (bool, float) or (type(value) is int and value.bit_length() <= 64)


def plain_array(value, where: str) -> np.ndarray:
  """``value``, read from a pickle, as an array when it holds one already.

  Arrays, numpy scalars and Python numbers convert; so do the stubs (``ChumpyStub`` to its ``x``,
  ``SparseMatrixStub`` densified within its file's budget).

  Raises:
    ValueError: starting with ``where``, for anything else, and for arrays of Python objects.
      Lists and tuples are refused, not converted: ``np.asarray`` expands nested lists that share
      references into their full tree (2**30 elements from 30 levels of ``[x, x]``), and object
      arrays would convert element by element whatever their elements hold.
  """
  if isinstance(value, (ChumpyStub, SparseMatrixStub)):
    value = value.toarray() if isinstance(value, SparseMatrixStub) else value.x
  elif isinstance(value, np.generic) or type(value) in (bool, int, float, complex):
    value = np.asarray(value)
  if not isinstance(value, np.ndarray):
    raise ValueError(f"{where}: holds {_describe(value)}, expected an array")
  if value.dtype.hasobject:
    raise ValueError(f"{where}: holds an array of Python objects, expected numbers")
  return value


class ChumpyStub:
  """Inert stand-in for a pickled ``chumpy`` object.

  chumpy pickles an object's ``__dict__`` without its caches (``_parents``, ``_cache``), so a
  plain ``chumpy.ch.Ch`` keeps its value in ``state['x']``. Derived nodes (e.g. SMPL's ``J`` as a
  ``chumpy.reordering.transpose``) store only their operands and hold no array.

  Attributes:
    state: the pickled ``__dict__``.
    chumpy_class: the pickled class as ``"module.name"``.
  """

  chumpy_class = "chumpy"

  def __setstate__(self, state):
    self.state = state

  @property
  def x(self) -> np.ndarray:
    """The stored value as an array.

    Raises:
      ValueError: the object holds no ``x`` (a derived chumpy node), or an ``x`` that is not an
        array of numbers (``plain_array``).
    """
    state = getattr(self, "state", None)
    if not isinstance(state, dict) or "x" not in state:
      raise ValueError(f"a {self.chumpy_class} object holds no array (a derived chumpy node)")
    return plain_array(state["x"], f"a {self.chumpy_class} object")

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
  # The budget of the pickle it came from, set by the unpickler: the dense matrix is charged to it.
  _budget = None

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
    ok = isinstance(shape, (tuple, list)) and len(shape) == 2
    ok = ok and all(type(n) is int or isinstance(n, np.integer) for n in shape)
    if not ok:
      raise ValueError(
        f"a pickled {self.format} matrix has shape {_describe(shape)}, expected 2 ints"
      )
    rows, cols = (int(n) for n in shape)
    if rows < 0 or cols < 0:
      raise ValueError(f"a pickled {self.format} matrix has negative shape {(rows, cols)}")
    return rows, cols

  def toarray(self) -> np.ndarray:
    """The dense ``(rows, cols)`` matrix, in the dtype of ``data`` (a new one at every call).

    Raises:
      OversizeError: the dense matrix would take more than what is left of the budget of the
        file the matrix was unpickled from (``pickle_limit`` of its size; checked before anything
        is allocated).
      ValueError: inconsistent or out-of-range indices, or a malformed state.
    """
    rows, cols = self.shape
    data = _index_or_data(self.format, "data", self._field("data"), numeric=True)
    budget = self._budget
    if budget is None:  # made outside the unpickler: the budget of an empty pickle
      budget = _Budget("a pickled sparse matrix", PICKLE_FLOOR, "an empty pickle")
    nbytes = rows * cols * data.dtype.itemsize
    if nbytes > budget.left:
      raise OversizeError(
        f"{budget.source}: a pickled {self.format} matrix of shape {(rows, cols)} needs "
        f"{nbytes:,} bytes dense, more than its file accounts for ({budget.left:,} of "
        f"{budget.limit:,} bytes left): corrupt or malicious"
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
    budget.charge(nbytes, f"a pickled {self.format} matrix of shape {(rows, cols)}, dense")
    dense = np.zeros((rows, cols), dtype=data.dtype)
    np.add.at(dense, (row, col), data)
    return dense

  def __array__(self, dtype=None, copy=None):
    return self.toarray() if dtype is None else self.toarray().astype(dtype)

  def __repr__(self):
    return f"<{self.format} sparse matrix stub>"


def _index_or_data(fmt, key, value, numeric=False):
  a = plain_array(value, f"a pickled {fmt} matrix's {key}").reshape(-1)
  ok = np.issubdtype(a.dtype, np.number) if numeric else np.issubdtype(a.dtype, np.integer)
  if not ok:
    want = "numeric" if numeric else "integer"
    raise ValueError(f"a pickled {fmt} matrix has {key} of dtype {a.dtype}, expected {want}")
  return a


class _ChumpyClass:
  """What a ``chumpy.*`` global unpickles to: makes ``ChumpyStub`` instances naming the class
  (one stub class for every name, so that a pickle naming many classes makes no new types)."""

  def __init__(self, name: str):
    self.name = name

  def make(self) -> ChumpyStub:
    stub = ChumpyStub.__new__(ChumpyStub)
    stub.chumpy_class = self.name
    return stub

  def __repr__(self):
    return f"<chumpy class {self.name[:80]!r} stand-in>"


_SPARSE_STUBS = {
  fmt: type(f"{fmt.capitalize()}MatrixStub", (SparseMatrixStub,), {"format": fmt})
  for fmt in ("csc", "csr", "coo")
}


def _stub_class(module: str, name: str):
  """The stand-in for a chumpy or scipy.sparse global, or None when it is neither."""
  if module == "chumpy" or module.startswith("chumpy."):
    return _ChumpyClass(f"{module}.{name}")
  fmt, _, kind = name.partition("_")
  if fmt in _SPARSE_STUBS and kind in ("matrix", "array"):
    # SciPy renamed scipy.sparse.csc to scipy.sparse._csc (1.8) and drops the old names in 2.0.
    if module in ("scipy.sparse", f"scipy.sparse.{fmt}", f"scipy.sparse._{fmt}"):
      return _SPARSE_STUBS[fmt]
  return None


def _make_stub(cls):
  """A new stub instance for what ``_stub_class`` returned, or None when ``cls`` is not one."""
  if isinstance(cls, _ChumpyClass):
    return cls.make()
  if isinstance(cls, type) and issubclass(cls, SparseMatrixStub) and cls.format:
    return cls.__new__(cls)
  return None


# --------------------------------------------------------------------------- the unpickler

# numpy's reconstructors, taken from its own reduce output: no private module import, and the same
# functions under numpy 1 (numpy.core) and numpy 2 (numpy._core) names.
_RECONSTRUCT = np.empty(0).__reduce__()[0]
_SCALAR = np.float64(0).__reduce__()[0]
_NUMPY_CORES = ("numpy.core", "numpy._core")
_DTYPE_CODE = re.compile(r"[A-Za-z][0-9]*")  # what numpy's dtype.__reduce__ writes: 'f8', 'U5', ...
# Python 2 names: pickle's own find_class renames these, but an override sees them verbatim.
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}
_PY2_NAMES = {
  ("__builtin__", "unicode"): ("builtins", "str"),
  ("__builtin__", "long"): ("builtins", "int"),
}
_LATIN_CODECS = ("latin1", "latin-1", "iso-8859-1", "iso8859-1", "ascii")
_TEXT_CODECS = (*_LATIN_CODECS, "utf8", "utf-8")
_NUMBERS = (bool, int, float)
_SEQUENCES = (list, tuple, set, frozenset)
# Dict keys and set items: hashing them takes time bounded by their size, and few can be made to
# collide (strings and bytes hash with a per-process random key; ints below 2**64 share a hash
# with at most 16 others, floats with at most a few thousand). A tuple's hash recurses without
# a limit (a deep one overflows the C stack) and visits a shared element once per reference.
_KEY_TYPES = (str, bytes, bool, float, type(None))
_KEY_INT = 1 << 64
_MEMO_INDEX = 1 << 32  # LONG_BINPUT's range: larger text indices could be made to collide

# What the objects an opcode makes cost CPython (64-bit), in bytes; charged before it runs.
_SLOT = 8  # a reference on the stack, in a list or in a tuple
_OBJECT = 64  # a small object: an int, a float, an empty list or dict, a short tuple
_ENTRY = 112  # a dict, set or memo entry (hash, key, value), with its table's spare room
_ARRAY = 128  # an ndarray or dtype object, without its data


def _opcode_costs() -> list:
  """Per opcode byte: ``(bytes, bytes per stack item since the MARK, charge per byte read)``;
  None for an opcode that is not read."""
  costs = {}
  for names, cost in (
    ("STOP POP POP_MARK PROTO BUILD FRAME EXT1 EXT2 EXT4", (0, 0, 1)),
    ("DUP NONE NEWTRUE NEWFALSE BININT1 EMPTY_TUPLE GET BINGET LONG_BINGET", (_SLOT, 0, 1)),
    ("APPEND GLOBAL STACK_GLOBAL REDUCE", (_SLOT, 0, 1)),
    ("INT BININT BININT2 FLOAT BINFLOAT EMPTY_LIST EMPTY_DICT MARK", (_OBJECT, 0, 1)),
    ("TUPLE1 TUPLE2 TUPLE3 PERSID BINPERSID NEXT_BUFFER READONLY_BUFFER", (_OBJECT, 0, 1)),
    ("BINBYTES SHORT_BINBYTES BINBYTES8 BYTEARRAY8", (_OBJECT, 0, 1)),
    # the bytes read, then the int or str made of them
    ("LONG LONG1 LONG4 STRING BINSTRING SHORT_BINSTRING", (_OBJECT, 0, 2)),
    # a str that holds one 4-byte character takes 4 bytes for every character
    ("UNICODE BINUNICODE SHORT_BINUNICODE BINUNICODE8", (_OBJECT, 0, 4)),
    ("PUT BINPUT LONG_BINPUT MEMOIZE SETITEM", (_ENTRY, 0, 1)),
    ("NEWOBJ NEWOBJ_EX", (2 * _OBJECT, 0, 1)),
    ("EMPTY_SET", (4 * _OBJECT, 0, 1)),
    ("TUPLE LIST", (_OBJECT, _SLOT, 1)),
    ("APPENDS OBJ INST", (0, _SLOT, 1)),
    ("DICT", (_OBJECT, _ENTRY // 2, 1)),  # keys and values alternate on the stack
    ("SETITEMS", (0, _ENTRY // 2, 1)),
    ("ADDITEMS", (0, _ENTRY, 1)),
    ("FROZENSET", (4 * _OBJECT, _ENTRY, 1)),
  ):
    costs.update(dict.fromkeys(names.split(), cost))
  table = [None] * 256
  for op in pickletools.opcodes:
    table[op.code.encode("latin-1")[0]] = costs.get(op.name)
  return table


_COSTS = _opcode_costs()


def _int_tuple(source: str, what: str, value) -> tuple[int, ...]:
  if type(value) not in (tuple, list) or not all(type(v) is int and v >= 0 for v in value):
    raise BadFileError(f"{source}: {what} is {_describe(value)}, expected non-negative ints")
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
  """The pure-Python unpickler rebuilding data only: globals from the allowlist (plus
  ``extra_globals``), calls of those reconstructors only, containers filled with plain keys,
  BUILD only for the stubs, numpy arrays and dtypes (and the ignored ``_metadata`` of a torch state
  dict), and everything it makes charged to one budget before it is made."""

  dispatch = dict(pickle._Unpickler.dispatch)

  def __init__(self, file, size, *, source, encoding, extra_globals, persistent_load, budget):
    super().__init__(file, encoding=encoding)
    self._source = source
    self._size = size
    self._budget = budget
    self._factor = 1  # charge per byte read, set per opcode
    self._pending = {}  # id -> array or dtype made by a reconstructor, waiting for its BUILD
    self._nesting = {}  # id -> (object array, how deep object arrays nest in it)
    self._globals = {
      ("numpy", "ndarray"): _ArrayClass(self._refuse),
      ("numpy", "dtype"): self._dtype,
      ("builtins", "object"): object,  # copyreg._reconstructor's base only: never called
      ("copyreg", "_reconstructor"): self._reconstructor,
      ("_codecs", "encode"): self._encode,
      ("collections", "OrderedDict"): self._empty(OrderedDict),
      ("builtins", "dict"): self._empty(dict),
      ("builtins", "list"): self._sequence(list),
      ("builtins", "tuple"): self._sequence(tuple),
      ("builtins", "set"): self._set(set),
      ("builtins", "frozenset"): self._set(frozenset),
      ("builtins", "str"): self._str,
      ("builtins", "bytes"): self._bytes(bytes),
      ("builtins", "bytearray"): self._bytes(bytearray),
    }
    for t in (bool, int, float, complex):
      self._globals[("builtins", t.__name__)] = self._number(t)
    for core in _NUMPY_CORES:
      self._globals[(f"{core}.multiarray", "_reconstruct")] = self._reconstruct_array
      self._globals[(f"{core}.multiarray", "scalar")] = self._scalar
      self._globals[(f"{core}.numeric", "_frombuffer")] = self._frombuffer
    self._globals.update(extra_globals or {})
    # What REDUCE, INST and OBJ may call (the dict keeps them alive, so their ids stay theirs).
    self._callables = {id(v) for v in self._globals.values() if callable(v) and v is not object}
    if persistent_load is not None:
      self.persistent_load = persistent_load

  def _refuse(self, what: str):
    raise UnsafePickleError(
      f"{self._source}: refusing to unpickle {what}: only numpy arrays, builtin containers, chumpy "
      "objects, scipy.sparse matrices (and tensors, in a .pth) are allowed, so the file is corrupt "
      "or malicious (nothing it names outside those was called)"
    )

  def _invalid(self, what: str):
    raise BadFileError(f"{self._source}: not a readable pickle: {what}")

  def find_class(self, module, name):
    key = _PY2_NAMES.get((module, name), (_PY2_MODULES.get(module, module), name))
    if key in self._globals:
      return self._globals[key]
    found = _stub_class(*key)
    if found is None:
      self._refuse(f"global {_describe(f'{module}.{name}')}")
    return found

  # ----------------------------------------------------------------- the budget

  def load(self):
    # pickle._Unpickler.load, with every opcode charged before it runs and every read as it is
    # made (self.read and self.readline are what the opcodes read their arguments with).
    self._unframer = pickle._Unframer(self._file_read, self._file_readline)
    self.read, self.readline = self._read, self._readline
    self.readinto = self._unframer.readinto  # BYTEARRAY8 only, which charges its size first
    self.metastack, self.stack = [], []
    self.append = self.stack.append
    self.proto = 0
    read, dispatch, budget = self._unframer.read, self.dispatch, self._budget
    try:
      while True:
        key = read(1)
        if not key:
          raise EOFError
        cost = _COSTS[key[0]]
        if cost is None:
          raise pickle.UnpicklingError(f"invalid load key, {key!r}")
        fixed, per_item, self._factor = cost
        nbytes = fixed + per_item * len(self.stack)
        if nbytes > budget.left:
          budget.charge(budget.limit - budget.left + nbytes, "what it builds")
        budget.left -= nbytes
        dispatch[key[0]](self)
    except pickle._Stop as stop:
      return stop.value

  def _read(self, n):
    # A read returns at most the pickle's size, whatever length field asked for it.
    self._budget.charge(min(n, self._size) * self._factor, "the data it holds")
    return self._unframer.read(n)

  def _readline(self):
    line = self._unframer.readline()
    self._budget.charge(len(line) * self._factor, "the data it holds")
    return line

  def _load_frame(self):
    (size,) = struct.unpack("<Q", self.read(8))
    self._budget.charge(min(size, self._size), "a frame")
    self._unframer.load_frame(size)

  dispatch[pickle.FRAME[0]] = _load_frame

  def _load_bytearray8(self):
    (size,) = struct.unpack("<Q", self.read(8))
    # The buffer, and the bytes read into it: the pure-Python unframer reads a copy first.
    self._budget.charge(2 * size, f"a bytearray of {size:,} bytes")
    buf = bytearray(size)
    self.readinto(buf)
    self.append(buf)

  dispatch[pickle.BYTEARRAY8[0]] = _load_bytearray8

  def _memo_index(self) -> int:
    line = self.readline()
    if not re.fullmatch(rb"[0-9]{1,10}\r?\n", line) or int(line) >= _MEMO_INDEX:
      self._invalid(f"memo index {_describe(line)} (0 to 2**32 - 1)")
    return int(line)

  def _load_get(self):
    i = self._memo_index()
    if i not in self.memo:
      self._invalid(f"memo index {i} read before it was stored")
    self.append(self.memo[i])

  def _load_put(self):
    self.memo[self._memo_index()] = self.stack[-1]

  dispatch[pickle.GET[0]] = _load_get
  dispatch[pickle.PUT[0]] = _load_put

  def _load_ext(self):
    # copyreg's extension registry is process-wide, and its cache hands out objects that were
    # loaded without this unpickler's checks.
    self._refuse("an extension code (EXT1, EXT2, EXT4: copyreg's registry)")

  dispatch.update(dict.fromkeys((pickle.EXT1[0], pickle.EXT2[0], pickle.EXT4[0]), _load_ext))

  # ----------------------------------------------------------------- calls

  def _call(self, func, args):
    """``func(*args)`` for an allowed reconstructor; a stub made for a stub class without
    arguments; anything else refused."""
    if type(args) is not tuple:
      self._invalid(f"a call with arguments that are {_describe(args)}, not a tuple")
    if id(func) in self._callables:
      return func(*args)
    stub = _make_stub(func)
    if stub is None:
      self._refuse(f"a call of {_describe(func)}")
    if args:
      self._invalid(f"{len(args)} arguments for {_describe(func)}, which takes none")
    return stub

  def _new(self, cls, args, kwargs):
    stub = _make_stub(cls)
    if stub is None:
      self._refuse(f"a new instance of {_describe(cls)} (NEWOBJ makes stubs only)")
    if type(args) is not tuple or args or type(kwargs) is not dict or kwargs:
      self._invalid(f"arguments for a new {_describe(cls)}, which takes none")
    return stub

  def _load_reduce(self):
    args = self.stack.pop()
    self.stack[-1] = self._call(self.stack[-1], args)

  def _load_newobj(self):
    args = self.stack.pop()
    cls = self.stack.pop()
    self.append(self._new(cls, args, {}))

  def _load_newobj_ex(self):
    kwargs = self.stack.pop()
    args = self.stack.pop()
    cls = self.stack.pop()
    self.append(self._new(cls, args, kwargs))

  def _instantiate(self, klass, args):  # INST and OBJ
    self.append(self._call(klass, tuple(args)))

  dispatch[pickle.REDUCE[0]] = _load_reduce
  dispatch[pickle.NEWOBJ[0]] = _load_newobj
  dispatch[pickle.NEWOBJ_EX[0]] = _load_newobj_ex

  # ----------------------------------------------------------------- containers

  def _key(self, key):
    if type(key) in _KEY_TYPES or (type(key) is int and -_KEY_INT < key < _KEY_INT):
      return key
    self._refuse(f"{_describe(key)} as a dict key or set item (only strings, bytes and numbers)")

  def _keys(self, items):
    for item in items:
      self._key(item)
    return items

  def _pairs_into(self, target, items):
    if len(items) % 2:
      self._invalid(f"{len(items):,} items for a dict, which takes keys and values in pairs")
    for i in range(0, len(items), 2):
      target[self._key(items[i])] = items[i + 1]

  def _target(self, kinds, opcode):
    target = self.stack[-1]
    if type(target) not in kinds:
      names = " or ".join(k.__name__ for k in kinds)
      self._invalid(f"{opcode} into {_describe(target)}, not a {names}")
    return target

  def _load_dict(self):
    items = self.pop_mark()
    d = {}
    self._pairs_into(d, items)
    self.append(d)

  def _load_setitem(self):
    value = self.stack.pop()
    key = self.stack.pop()
    self._target((dict, OrderedDict), "SETITEM")[self._key(key)] = value

  def _load_setitems(self):
    items = self.pop_mark()
    self._pairs_into(self._target((dict, OrderedDict), "SETITEMS"), items)

  def _load_append(self):
    value = self.stack.pop()
    self._target((list,), "APPEND").append(value)

  def _load_appends(self):
    items = self.pop_mark()
    self._target((list,), "APPENDS").extend(items)

  def _load_additems(self):
    items = self.pop_mark()
    self._target((set,), "ADDITEMS").update(self._keys(items))

  def _load_frozenset(self):
    items = self.pop_mark()  # before self.append, which pop_mark rebinds
    self.append(frozenset(self._keys(items)))

  dispatch[pickle.DICT[0]] = _load_dict
  dispatch[pickle.SETITEM[0]] = _load_setitem
  dispatch[pickle.SETITEMS[0]] = _load_setitems
  dispatch[pickle.APPEND[0]] = _load_append
  dispatch[pickle.APPENDS[0]] = _load_appends
  dispatch[pickle.ADDITEMS[0]] = _load_additems
  dispatch[pickle.FROZENSET[0]] = _load_frozenset

  # ----------------------------------------------------------------- reconstructors

  def _plain_items(self, kind, args):
    if not args:
      return ()
    if len(args) == 1 and type(args[0]) in _SEQUENCES:
      return args[0]
    self._refuse(f"{kind.__name__}() of {_arguments(args)} (builtins get plain values)")

  def _sequence(self, kind):
    def make(*args):
      items = self._plain_items(kind, args)
      self._budget.charge(_OBJECT + _SLOT * len(items), f"a {kind.__name__} of {len(items):,}")
      return kind(items)

    return make

  def _set(self, kind):
    def make(*args):
      items = self._plain_items(kind, args)
      self._budget.charge(4 * _OBJECT + _ENTRY * len(items), f"a {kind.__name__} of {len(items):,}")
      return kind(self._keys(items))

    return make

  def _empty(self, kind):
    # dict(pairs) unpacks every pair, from an array of 10**9 empty rows too; pickles fill dicts
    # with opcodes and call OrderedDict() without arguments.
    def make(*args):
      if args:
        self._refuse(f"{kind.__name__}() with arguments (pickles fill dicts with opcodes)")
      self._budget.charge(2 * _OBJECT, f"a {kind.__name__}")
      return kind()

    return make

  def _str(self, *args):
    # str of anything but a str formats it: nested lists sharing references print as text
    # exponentially longer than the pickle.
    if not args:
      return ""
    if len(args) == 1 and type(args[0]) is str:
      return args[0]
    self._refuse(f"str() of {_arguments(args)} (only a str is rebuilt as a str)")

  def _bytes(self, kind):
    def make(*args):
      if not args:
        return kind()
      arg = args[0]
      if len(args) == 1 and type(arg) in (bytes, bytearray):
        self._budget.charge(_OBJECT + len(arg), f"{kind.__name__} of {len(arg):,} bytes")
        return kind(arg)
      if len(args) == 1 and type(arg) is int:  # zeros: sized before they are made
        self._budget.charge(arg, f"{kind.__name__}({_describe(arg)})")
        return kind(arg)
      # bytearray at protocols < 3: its bytes as latin-1 text
      codec = args[1] if len(args) == 2 else None
      if kind is bytearray and type(arg) is str and type(codec) is str:
        if codec.lower() in _LATIN_CODECS:
          self._budget.charge(_OBJECT + len(arg), f"a bytearray of {len(arg):,} bytes")
          return kind(arg, codec)
      described = ", ".join(_describe(a) for a in args[:2])
      self._refuse(f"{kind.__name__}({described}{', ...' if len(args) > 2 else ''})")

    return make

  def _number(self, kind):
    most = 2 if kind is complex else 1

    def make(*args):
      if len(args) > most or not all(type(a) in _NUMBERS for a in args):
        described = ", ".join(_describe(a) for a in args[:2])
        self._refuse(f"{kind.__name__}({described}) (numbers are rebuilt from numbers)")
      self._budget.charge(_OBJECT, f"a {kind.__name__}")
      return kind(*args)

    return make

  def _reconstructor(self, cls, base, state):
    # Protocols 0 and 1 create plain-class instances as copyreg._reconstructor(cls, object, None);
    # only the stubs may be made this way (copyreg's own version calls base.__init__).
    stub = _make_stub(cls) if base is object else None
    if stub is None:
      self._refuse(f"copyreg._reconstructor({_describe(cls)}, {_describe(base)})")
    self._budget.charge(2 * _OBJECT, "an object")
    return stub

  def _encode(self, text, encoding="utf-8"):
    # Python 3 pickles bytes at protocols < 3 as _codecs.encode(latin-1 text, 'latin1'); other
    # codecs (zlib, base64, ...) are never needed.
    if not (type(text) is str and type(encoding) is str and encoding.lower() in _TEXT_CODECS):
      self._refuse(f"_codecs.encode({_describe(text)}, {_describe(encoding)})")
    per_char = 1 if encoding.lower() in _LATIN_CODECS else 4
    self._budget.charge(_OBJECT + per_char * len(text), f"{len(text):,} characters encoded")
    return text.encode(encoding)

  def _dtype(self, code, align=False, copy=False):
    # Always a copy: the BUILD that follows sets its state, which must not touch numpy's own.
    if not (type(code) is str and _DTYPE_CODE.fullmatch(code)):
      self._refuse(f"numpy.dtype({_describe(code)}) (numpy pickles a dtype as a type code: 'f8')")
    if type(align) not in (bool, int) or type(copy) not in (bool, int):
      self._invalid(f"numpy.dtype({_describe(code)}, {_describe(align)}, {_describe(copy)})")
    self._budget.charge(_ARRAY, "a numpy dtype")
    dtype = np.dtype(code, bool(align), True)
    self._pending[id(dtype)] = dtype
    return dtype

  def _scalar(self, dtype, *value):
    if not isinstance(dtype, np.dtype) or len(value) != 1:
      self._invalid(f"a numpy scalar of {_describe(dtype)} and {len(value)} values")
    (data,) = value
    if dtype.hasobject:  # what numpy's scalar() returns for an object dtype
      return data
    if type(data) not in (bytes, str) or len(data) != dtype.itemsize:
      self._invalid(f"a numpy {dtype} scalar of {_describe(data)}, not its {dtype.itemsize} bytes")
    self._budget.charge(_OBJECT + dtype.itemsize, f"a numpy {dtype} scalar")
    return _SCALAR(dtype, data)

  def _reconstruct_array(self, cls, shape, typecode):
    # numpy pickles every array as _reconstruct(ndarray, (0,), b'b') plus a BUILD state holding
    # the shape and the data, which _check_array_state checks; another shape would be allocated
    # here, another type code parsed.
    plain = (
      isinstance(cls, _ArrayClass)
      and type(shape) in (tuple, list)
      and len(shape) == 1
      and type(shape[0]) is int
      and shape[0] == 0
      and type(typecode) in (bytes, str)
      and typecode in (b"b", "b")
    )
    if not plain:
      self._refuse(
        f"numpy's _reconstruct({_describe(cls)}, {_describe(shape)}, {_describe(typecode)}) "
        "(numpy writes (ndarray, (0,), b'b'))"
      )
    self._budget.charge(_ARRAY, "an array")
    array = _RECONSTRUCT(np.ndarray, (0,), b"b")
    self._pending[id(array)] = array
    return array

  def _frombuffer(self, buf, dtype, shape, order, axis_order=None):
    # numpy's _frombuffer (protocol 5): a view of the buffer the pickle holds, so nothing is copied.
    if type(buf) not in (bytes, bytearray):
      self._invalid(f"an array made from {_describe(buf)}, not from bytes")
    self._check_dtype(dtype)
    shape = _int_tuple(self._source, "a pickled array's shape", shape)
    if not (type(order) is str and order in ("C", "F", "K")):
      self._invalid(f"an array of order {_describe(order)}")
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes != len(buf):
      self._invalid(f"a {dtype} array of shape {shape} holds {len(buf):,} of its {nbytes:,} bytes")
    self._budget.charge(_ARRAY, "an array")
    array = np.frombuffer(buf, dtype=dtype)
    if axis_order is None:
      return array.reshape(shape, order=order)
    axes = _int_tuple(self._source, "a pickled array's axis order", axis_order)
    if order != "K" or sorted(axes) != list(range(len(shape))):
      self._invalid(f"an array of order {order!r} with axis order {axes}")
    return array.reshape(shape, order="C").transpose(axes)

  # ----------------------------------------------------------------- BUILD

  def _load_build(self):
    state = self.stack.pop()
    inst = self.stack[-1]
    if isinstance(inst, (ChumpyStub, SparseMatrixStub)):
      inst.__setstate__(state)
      if isinstance(inst, SparseMatrixStub):
        inst._budget = self._budget  # its dense array is charged when it is made
    elif isinstance(inst, np.ndarray) and self._pending.get(id(inst)) is inst:
      depth = self._check_array_state(state)
      del self._pending[id(inst)]
      inst.__setstate__(state)
      if depth:
        self._nesting[id(inst)] = (inst, depth)
    elif isinstance(inst, np.dtype) and self._pending.get(id(inst)) is inst:
      self._check_dtype_state(inst, state)
      del self._pending[id(inst)]
      inst.__setstate__(state)
    elif type(inst) is OrderedDict and type(state) is dict and set(state) == {"_metadata"}:
      # torch's state_dict() is an OrderedDict carrying a _metadata attribute (module versions),
      # pickled as the instance's state: every saved state dict has it. It is dropped unread.
      pass
    else:
      self._refuse(f"a state for a {type(inst).__name__[:80]} object (BUILD)")

  dispatch[pickle.BUILD[0]] = _load_build

  def _check_dtype(self, dtype):
    if not isinstance(dtype, np.dtype) or dtype.subdtype is not None or dtype.names is not None:
      self._invalid(f"an array of {_describe(dtype)}")
    if dtype.hasobject or dtype.itemsize == 0:
      self._invalid(f"an array of dtype {dtype} made from bytes (objects or zero-size items)")

  def _check_array_state(self, state) -> int:
    """Checks numpy's ``(version, shape, dtype, fortran, data)`` and charges the array; returns
    how deep object arrays nest in it (0 when it holds no objects)."""
    # ndarray.__setstate__ reads past an object array's list when it is shorter than the shape.
    if not (type(state) is tuple and len(state) in (4, 5)):
      self._invalid("an array state that is not numpy's (version, shape, dtype, order, data)")
    shape, dtype, _, data = state[-4:]
    shape = _int_tuple(self._source, "a pickled array's shape", shape)
    if not isinstance(dtype, np.dtype) or dtype.subdtype is not None or dtype.names is not None:
      self._invalid(f"an array state with {_describe(dtype)}")
    count = math.prod(shape)
    if dtype.itemsize == 0 and count:
      self._invalid(f"{count:,} items of the zero-size dtype {dtype} (they hold nothing)")
    if dtype.hasobject:
      ok, nbytes = type(data) is list and len(data) == count, count * _SLOT
    else:
      nbytes = count * dtype.itemsize
      ok = type(data) in (bytes, bytearray, str) and len(data) == nbytes
    if not ok:
      got = f"{len(data):,}" if type(data) in (bytes, bytearray, str, list) else "no"
      want = f"{count:,} items" if dtype.hasobject else f"{nbytes:,} bytes"
      self._invalid(f"a {dtype} array of shape {shape} holds {got} of its {want}")
    self._budget.charge(nbytes, f"a {dtype} array of shape {shape}")
    if not dtype.hasobject:
      return 0
    # Freeing an object array frees the object arrays it holds from inside numpy's deallocator,
    # with no limit on how deep: a chain 100,000 deep overflows the C stack. Lists between them
    # reset the depth (CPython frees deep lists iteratively). Every array inside was built
    # before this one, so its depth is final.
    depth = 1
    for item in data:
      if isinstance(item, np.ndarray):
        if id(item) in self._pending:
          self._invalid("an object array that holds an array not yet built")
        depth = max(depth, 1 + self._nesting.get(id(item), (None, 0))[1])
    if depth > MAX_OBJECT_NESTING:
      self._refuse(f"object arrays nested {depth} deep (at most {MAX_OBJECT_NESTING})")
    return depth

  def _check_dtype_state(self, dtype, state):
    # dtype.__setstate__ takes flags, fields, subarrays and sizes on trust: forged states get numpy
    # to read object pointers from raw bytes, or 4-byte characters from 3-byte items. Only numpy's
    # own states of plain dtypes pass: no subarray, names or fields, and the item size, alignment
    # and flags that the type code already gave (-1: keep).
    plain = (
      type(state) is tuple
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
    file if type(file) is io.BytesIO else _Capped(file, size),  # a BytesIO holds the pickle only
    size,
    source=source,
    encoding=encoding,
    extra_globals=extra_globals,
    persistent_load=persistent_load,
    budget=budget,
  )
  try:
    return unpickler.load()
  except (BadFileError, MemoryError):  # a MemoryError is the machine's, not the file's
    raise
  except Exception as e:  # a malformed pickle can fail with almost any exception type
    raise ValueError(f"{source}: not a readable pickle ({type(e).__name__}: {str(e)[:300]})") from e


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
    UnsafePickleError: the pickle names a global outside the allowlist, calls anything but the
      allowlist's reconstructors or hands them what they do not rebuild (``str`` of a list, a
      tuple as a dict key), or hands numpy a state it would not write itself.
    OversizeError: what the pickle builds would exceed ``pickle_limit`` of its size (every
      object and byte is charged before it is made).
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
  except MemoryError:
    raise
  except Exception as e:  # also what ast.literal_eval raises on a header nested too deep
    raise BadFileError(f"{where}: not a readable .npy file ({str(e)[:300]})") from e


def _read_array(f, where: str, header, available: int) -> np.ndarray:
  """The array of a ``.npy`` stream after its header, once its ``available`` bytes are known to
  hold it (with the dtype's real item size: a zero-size dtype is refused, whatever its shape)."""
  shape, fortran, dtype = header
  if any(n < 0 for n in shape):
    raise BadFileError(f"{where}: not a readable .npy file: its header declares shape {shape}")
  if dtype.itemsize == 0:
    raise BadFileError(
      f"{where}: not a readable .npy file: its header declares dtype {dtype.str!r}, whose items "
      "have no size (an array of them claims any shape from no data)"
    )
  count = math.prod(shape)
  nbytes = count * dtype.itemsize
  if nbytes > available:
    raise BadFileError(
      f"{where}: not a readable .npy file: its header declares a {dtype} array of shape {shape} "
      f"({nbytes:,} bytes) but only {available:,} bytes follow it"
    )
  out = np.empty(count, dtype)
  _fill(f, out, where)
  try:
    return out.reshape(shape[::-1]).transpose() if fortran else out.reshape(shape)
  except ValueError as e:  # more than 64 dimensions, a subarray dtype's extra axes
    raise BadFileError(f"{where}: not a readable .npy file: shape {shape} ({e})") from e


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


def _load_npy(path, field, objects: bool) -> object:
  source = os.fspath(path)
  where = source if field is None else f"{source}: field {field!r}"
  with open_regular(source) as f:
    size = _file_size(f)
    header = _npy_header(f, where)
    shape, _, dtype = header
    if not dtype.hasobject:
      return _read_array(f, where, header, size - f.tell())
    if not objects:
      raise BadFileError(f"{where}: it holds Python objects ({dtype}), which are never unpickled")
    obj = _unpickle(f, size - f.tell(), source=source, encoding="latin1")
  if not isinstance(obj, np.ndarray) or obj.shape != tuple(shape):
    got = obj.shape if isinstance(obj, np.ndarray) else type(obj).__name__
    raise BadFileError(f"{where}: the pickled payload ({got}) does not match the header's {shape}")
  return obj[()] if obj.ndim == 0 else obj


def load_pickled_npy(path, *, field: str | None = None) -> object:
  """Read a ``.npy`` file without ``np.load(allow_pickle=True)``, within size limits.

  Numeric arrays are read directly, once the header's shape is known to fit the bytes after it;
  an object array (e.g. ``np.save(path, some_dict)``, as MotionPRO's ``smpl.npy``) has its pickle
  payload run through the restricted unpickler, within ``pickle_limit`` of its size.

  Args:
    path: the ``.npy`` file (a regular file).
    field: names the array in error messages (``"<path>: field '<field>': ..."``).

  Returns:
    The array; a 0-d object array is unwrapped to the object it holds (the dict, for
    ``smpl.npy``).

  Raises:
    UnsafePickleError: the payload names a global outside the allowlist.
    OversizeError: the payload would build more than ``pickle_limit`` of its size.
    ValueError: naming the file, when it is not a readable ``.npy`` file (a header whose shape
      the file cannot hold, or whose dtype has items of size zero, included) or not a regular file.
  """
  return _load_npy(path, field, objects=True)


def parse_json(text, where: str):
  """``text`` (bytes as UTF-8, or str) parsed as JSON; errors name ``where``.

  Raises:
    BadFileError: not UTF-8, not JSON, or nested too deeply for the decoder (it recurses once
      per level; Python's ``RecursionError`` would otherwise escape).
  """
  try:
    return json.loads(text.decode("utf-8") if isinstance(text, bytes) else text)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise BadFileError(f"{where}: not valid JSON ({e})") from None
  except RecursionError:
    raise BadFileError(f"{where}: JSON nested too deeply to be read") from None


def read_json(path):
  """A JSON file (a regular file, UTF-8) parsed (``parse_json``); errors name the file.

  Raises:
    FileNotFoundError: ``path`` does not exist.
    BadFileError: not a regular file, or what ``parse_json`` refuses.
  """
  with open_regular(path) as f:
    return parse_json(f.read(), os.fspath(path))


def read_json_object(path) -> dict:
  """``read_json`` of a file that must hold an object.

  Raises:
    BadFileError: what ``read_json`` refuses, or another JSON value than an object.
  """
  info = read_json(path)
  if not isinstance(info, dict):
    raise BadFileError(f"{os.fspath(path)}: expected a JSON object, got {type(info).__name__}")
  return info


def load_npy(path, *, field: str | None = None) -> np.ndarray:
  """Read a ``.npy`` file of plain values (``np.load(allow_pickle=False)``) within size limits.

  ``np.load`` allocates whatever the header declares before it reads a byte (7 TiB for a float64
  ``(10**6, 10**6)`` header in a 128-byte file); here the header's shape and item size must fit
  the bytes that follow it first.

  Raises:
    ValueError: naming the file (and ``field``): not a readable ``.npy`` file, a header the file
      cannot hold, a zero-size dtype, an object array (never unpickled), not a regular file.
  """
  return _load_npy(path, field, objects=False)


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
    if id(storage) not in storages:
      raise BadFileError(f"{source}: a tensor is rebuilt from {_describe(storage)}, not a storage")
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
  by_id: dict[int, np.ndarray] = {}  # the same arrays, for the rebuild to know them

  def persistent_load(pid):
    if not (type(pid) is tuple and len(pid) == 5 and type(pid[0]) is str and pid[0] == "storage"):
      raise BadFileError(
        f"{source}: unexpected persistent id {_describe(pid)} (expected a torch storage)"
      )
    _, kind, key, _location, numel = pid
    if not isinstance(kind, _TorchStorageType):
      raise BadFileError(
        f"{source}: storage {_describe(key)} has type {_describe(kind)}, not a torch storage type"
      )
    if not isinstance(key, str) or "/" in key or not isinstance(numel, int) or numel < 0:
      raise BadFileError(
        f"{source}: malformed storage id ({_describe(key)}, {_describe(numel)}): expected a name "
        "and an element count"
      )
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
      storages[key] = by_id[id(array)] = array
    return storages[key]

  rebuild = _tensor_rebuilder(source, by_id, budget)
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
