"""Fuzzing every reader of untrusted files (issue 28).

Hypothesis writes pickle programs (random opcode sequences over an alphabet of plain values,
containers, memo operations, GLOBAL / STACK_GLOBAL / INST of allowed and refused names, REDUCE,
BUILD, NEWOBJ, sized opcodes with lying lengths, and fragments of numpy's, SciPy's and chumpy's own
pickles) and mutates valid files (byte flips, truncations, insertions, deletions, length fields,
nesting, and edits of header fields and JSON values), for:

- the restricted unpickler (``safe_load_pickle``), then ``plain_array`` of what it returned, as the
  consumers convert it;
- ``.npy`` files (``load_pickled_npy``, ``load_npy``), ``.npz`` archives (``NpzArchive``), torch
  ``.pth`` zips (``load_pth``, then ``state_dict_of``), SMPL ``.pkl`` and ``.npz`` body models
  (``load_body_model``);
- the JSON files a dataset or a run holds: ``frappe_synthetic.json`` (``prepare``'s reader and
  checks, the generator's listing), ``index.json`` (``PreparedDataset``), ``run.json``
  (``load_run_info``, ``edited_fields``), ``config.json`` (``stored_config``), ``subject.json``
  and ``camera.json`` (``read_recording``'s readers).

The property, for every example: the call returns, or raises the project's own error -- a
``ValueError`` (``BadFileError`` and its subclasses included) whose message names the file, and
where the reader documents it, ``camera_from_json``'s ``TypeError`` for JSON that is not an object
and a prepared dataset's ``FileNotFoundError`` for an array its index implies -- within
``SECONDS`` and ``TRACED`` bytes (tracemalloc's peak, numpy's buffers included); never another
exception (``KeyError``, ``IndexError``, ``struct.error``, ``RecursionError``, ``MemoryError``, a
``UnicodeDecodeError`` that does not name the file). Unedited files must load. ``KNOWN_LEAKS``
lists what a reader being fixed may still let escape (counted, reported as xfail): none now.

Cost: ``FRAPPE_FUZZ_EXAMPLES`` examples per reader, 25 by default, with hypothesis's seed fixed
(``derandomize``) so that CI reruns the same examples: about a minute for the file on 2 cores.
A long run draws fresh examples:

  FRAPPE_FUZZ_EXAMPLES=5000 python -m pytest tests/test_fuzz.py -n 0 -q

Nothing here compiles a JAX program.
"""

import collections
import contextlib
import copy
import functools
import io
import json
import os
import pathlib
import pickle
import pickletools
import re
import struct
import sys
import tempfile
import time
import traceback
import tracemalloc
import types
import zipfile
from collections import OrderedDict

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from frappe_jax import mat
from frappe_jax._pickle import (
  ChumpyStub,
  NpzArchive,
  SparseMatrixStub,
  load_npy,
  load_pickled_npy,
  load_pth,
  plain_array,
  safe_load_pickle,
)
from frappe_jax._torch import state_dict_of
from frappe_jax.body.io import load_body_model, save_body_model
from frappe_jax.body.model import SMPL_PARENTS, make_body_model

EXAMPLES = int(os.environ.get("FRAPPE_FUZZ_EXAMPLES", "25"))
SECONDS = 2.0  # of the thread's CPU time: a busy CI machine does not fail an example
HUNG = 30.0  # of wall time: a read that blocks
TRACED = 200 << 20
# Exceptions of readers in other units tolerated (reported as xfail) while they are being fixed:
# none now (every JSON reader goes through _pickle.read_json, which names the file).
KNOWN_LEAKS = ()
FUZZ = settings(
  max_examples=EXAMPLES,
  deadline=None,
  database=None,
  derandomize="FRAPPE_FUZZ_EXAMPLES" not in os.environ,
  report_multiple_bugs=False,
  suppress_health_check=[
    HealthCheck.too_slow,
    HealthCheck.data_too_large,
    HealthCheck.filter_too_much,
    HealthCheck.large_base_example,
    HealthCheck.function_scoped_fixture,
  ],
)


@pytest.fixture(scope="module", autouse=True)
def _traced():
  """tracemalloc on for the module: each example's peak is read from it. Hypothesis first builds
  its tables of the characters text may hold (a loop over all of Unicode, once per machine): a
  minute, traced."""
  for strategy in (st.text(), _VALUES, _NPY_CASES, _JSON_VALUES):
    strategy.validate()
  started = not tracemalloc.is_tracing()
  if started:
    tracemalloc.start()
  yield
  if started:
    tracemalloc.stop()


def _where(error: BaseException) -> str:
  """``module.py:line`` of the frappe_jax frame deepest in ``error``'s traceback."""
  frames = [f for f in traceback.extract_tb(error.__traceback__) if "frappe_jax" in f.filename]
  return f"{frames[-1].filename.split('frappe_jax')[-1][1:]}:{frames[-1].lineno}" if frames else "?"


def _within_limits(call, names, allowed=(ValueError,), must_load=False, leaks=None, known=()):
  """Run ``call()``: it returns, or raises one of ``allowed`` whose message holds one of ``names``
  (any message, when ``names`` is None), within ``SECONDS`` of CPU and ``TRACED`` bytes.

  An error is re-raised when ``must_load`` (an unedited file). With ``leaks`` (a Counter), the
  ``KNOWN_LEAKS`` of readers in other units, and the ``known`` ``(exception type, module path)``
  pairs, are counted there by where they come from, not raised: the test reports them
  (``_report``) once its examples are done.
  """
  tracemalloc.reset_peak()
  base = tracemalloc.get_traced_memory()[0]
  start, cpu = time.perf_counter(), time.thread_time()
  try:
    call()
  except Exception as e:
    named = names is None or any(n in str(e) for n in names)
    site = _where(e)
    leak = isinstance(e, KNOWN_LEAKS) or any(
      isinstance(e, t) and site.startswith(m) for t, m in known
    )
    if leaks is not None and leak and not named:
      leaks[f"{type(e).__name__} from {site}"] += 1
    elif must_load or not isinstance(e, allowed):
      raise
    else:
      assert named, f"{type(e).__name__} from {site} does not name the file: {str(e)[:300]}"
  cpu, seconds = time.thread_time() - cpu, time.perf_counter() - start
  peak = tracemalloc.get_traced_memory()[1] - base
  assert cpu < SECONDS, f"took {cpu:.2f} s of CPU"
  assert seconds < HUNG, f"took {seconds:.2f} s"
  assert peak < TRACED, f"allocated {peak:,} bytes"


def _report(leaks):
  """xfail naming the known leaks seen, so that the test passes once their readers are fixed."""
  if leaks:
    found = "; ".join(f"{what} ({n} examples)" for what, n in sorted(leaks.items()))
    pytest.xfail(f"readers outside this task leak exceptions (issue 28): {found}")


# --------------------------------------------------------------------------- mutations

_LENGTHS = [0, 1, 7, 255, 1 << 16, (1 << 31) - 1, 1 << 31, (1 << 32) - 1, 1 << 40, (1 << 63) - 1]


@st.composite
def _mutated(draw, data: bytes, hot=()):
  """``(data after 0 to 4 edits, whether it was edited)``. Half the edits fall on ``hot``
  offsets (opcodes, headers, length fields), where a change alters the structure, not a value."""
  out = bytearray(data)
  edits = draw(st.integers(0, 4))
  for _ in range(edits):
    if hot and draw(st.booleans()):
      pos = draw(st.sampled_from(hot))
    else:
      pos = draw(st.integers(0, max(len(out) - 1, 0)))
    pos = min(pos, len(out))
    kind = draw(st.sampled_from(["flip", "byte", "cut", "insert", "delete", "length", "nest"]))
    if kind == "flip" and pos < len(out):
      out[pos] ^= 1 << draw(st.integers(0, 7))
    elif kind == "byte" and pos < len(out):
      out[pos] = draw(st.integers(0, 255))
    elif kind == "cut":
      del out[pos:]
    elif kind == "insert":
      out[pos:pos] = draw(st.binary(min_size=1, max_size=12))
    elif kind == "delete":
      del out[pos : pos + draw(st.integers(1, 12))]
    elif kind == "length":  # a 4- or 8-byte length field, little-endian
      value = draw(st.sampled_from(_LENGTHS))
      width = draw(st.sampled_from([4, 8]))
      out[pos : pos + width] = (value % (1 << (8 * width))).to_bytes(width, "little")
    elif kind == "nest":  # brackets nested deep: recursive parsers (json, literal_eval) meet them
      depth = draw(st.sampled_from([100, 5_000, 100_000]))
      out[pos:pos] = b"[" * depth + b"]" * draw(st.sampled_from([0, depth]))
  return bytes(out), edits > 0


def _opcode_offsets(data: bytes) -> list[int]:
  try:
    return [pos for _, _, pos in pickletools.genops(data)]
  except Exception:  # a pickle that pickletools cannot walk (Python 2 text): no hot offsets
    return []


def _zip_offsets(data: bytes) -> list[int]:
  """Offsets of the fields of a zip's headers and of the ``.npy`` headers its members hold."""
  starts = [m.start() for m in re.finditer(rb"PK\x03\x04|PK\x01\x02|PK\x05\x06|\x93NUMPY", data)]
  return [s + k for s in starts for k in range(0, 48, 2)]


# --------------------------------------------------------------------------- pickle programs

_ALLOWED = [
  ("builtins", "str"),
  ("builtins", "list"),
  ("builtins", "tuple"),
  ("builtins", "set"),
  ("builtins", "frozenset"),
  ("builtins", "dict"),
  ("builtins", "bytes"),
  ("builtins", "bytearray"),
  ("builtins", "int"),
  ("builtins", "float"),
  ("builtins", "complex"),
  ("builtins", "object"),
  ("__builtin__", "unicode"),
  ("copy_reg", "_reconstructor"),
  ("_codecs", "encode"),
  ("collections", "OrderedDict"),
  ("numpy", "dtype"),
  ("numpy", "ndarray"),
  ("numpy.core.multiarray", "_reconstruct"),
  ("numpy._core.multiarray", "scalar"),
  ("numpy._core.numeric", "_frombuffer"),
  ("chumpy.ch", "Ch"),
  ("scipy.sparse.csc", "csc_matrix"),
  ("scipy.sparse._coo", "coo_matrix"),
]
_REFUSED = [
  ("os", "system"),
  ("posix", "system"),
  ("builtins", "eval"),
  ("builtins", "getattr"),
  ("builtins", "__import__"),
  ("builtins", "repr"),
  ("builtins", "format"),
  ("subprocess", "Popen"),
  ("numpy", "load"),
  ("functools", "partial"),
  ("copyreg", "__newobj__"),
  ("pickle", "loads"),
]
_GLOBALS = _ALLOWED + _REFUSED
_TEXTS = [
  "",
  "b",
  "f8",
  "O8",
  "U3",
  "S0",
  "V0",
  "x",
  "latin1",
  "zlib_codec",
  "storage",
  "_metadata",
]


def _unicode(text: str) -> bytes:
  raw = text.encode()
  return b"\x8c" + bytes([len(raw)]) + raw  # SHORT_BINUNICODE


def _long1(value: int) -> bytes:
  raw = value.to_bytes((value.bit_length() + 8) // 8, "little", signed=True)
  return b"\x8a" + bytes([len(raw)]) + raw


class _Ch:
  """Pickles as ``chumpy.ch.Ch``: its ``__dict__`` holds ``x``."""

  def __init__(self, x):
    self.x = x


class FloatStorage:
  """Pickles as ``torch.FloatStorage``."""


class LongStorage:
  """Pickles as ``torch.LongStorage``."""


def _rebuild_tensor_v2(*args):
  raise AssertionError("never called: it names torch's function in a pickle")


_Ch.__module__, _Ch.__qualname__, _Ch.__name__ = "chumpy.ch", "Ch", "Ch"
FloatStorage.__module__ = LongStorage.__module__ = "torch"
_rebuild_tensor_v2.__module__ = "torch._utils"
_rebuild_tensor_v2.__qualname__ = _rebuild_tensor_v2.__name__ = "_rebuild_tensor_v2"
_STAND_INS = (_Ch, FloatStorage, LongStorage, _rebuild_tensor_v2)


@contextlib.contextmanager
def _stand_ins():
  """The stand-ins importable under the names they pickle as (chumpy, torch), for a dump only."""
  with pytest.MonkeyPatch.context() as mp:
    for obj in _STAND_INS:
      parts = obj.__module__.split(".")
      for i in range(1, len(parts) + 1):
        name = ".".join(parts[:i])
        if not isinstance(sys.modules.get(name), types.ModuleType) or i == len(parts):
          mp.setitem(sys.modules, name, sys.modules.get(name) or types.ModuleType(name))
      mp.setattr(sys.modules[obj.__module__], obj.__name__, obj, raising=False)
    yield


def _fragment(obj) -> bytes:
  """The body of a protocol-2 pickle of ``obj``: its opcodes without PROTO and STOP."""
  with _stand_ins():
    return pickle.dumps(obj, protocol=2)[2:-1]


_FRAGMENTS = [
  _fragment(obj)
  for obj in (
    np.arange(3.0),
    np.array([None, 1], dtype=object),
    np.dtype("<U2"),
    np.float32(1.5),
    np.str_("ab"),
    OrderedDict(a=1),
    {1, 2},
    bytearray(b"ab"),
    b"xy",
    complex(1, 2),
    sp.csr_matrix(np.eye(2)),
    sp.coo_matrix((3, 3)),
    _Ch(np.ones(2)),
    _Ch([1.0, 2.0]),
  )
]


def _global(name) -> bytes:
  return b"c%s\n%s\n" % (name[0].encode(), name[1].encode())


# Opcodes that push one value.
_PUSHES = st.one_of(
  st.sampled_from([b"N", b"\x88", b"\x89", b"]", b"}", b")", b"\x8f", b"I12\n", b"F1.5\n"]),
  st.sampled_from([b"S'abc'\n", b"Vabc\n", b"L5L\n", b"g3\n"]),
  st.integers(0, 255).map(lambda i: b"K" + bytes([i])),
  st.integers(-(2**31), 2**31 - 1).map(lambda i: b"J" + struct.pack("<i", i)),
  st.floats().map(lambda f: b"G" + struct.pack(">d", f)),
  st.integers(-(2**80), 2**80).map(_long1),
  st.sampled_from(_TEXTS).map(_unicode),
  st.binary(max_size=16).map(lambda b: b"C" + bytes([len(b)]) + b),  # SHORT_BINBYTES
  st.binary(max_size=16).map(lambda b: b"U" + bytes([len(b)]) + b),  # SHORT_BINSTRING
  st.integers(0, 7).map(lambda i: b"h" + bytes([i])),  # BINGET
  st.sampled_from(_GLOBALS).map(_global),
  st.sampled_from(_GLOBALS).map(lambda g: _unicode(g[0]) + _unicode(g[1]) + b"\x93"),
  st.sampled_from(_FRAGMENTS),
)
_ARGUMENTS = st.lists(_PUSHES, max_size=4).map(b"".join)
_OPCODES = st.one_of(
  _PUSHES,
  st.sampled_from(
    [b"(", b"t", b"l", b"d", b"a", b"e", b"s", b"u", b"\x90", b"\x91", b"\x85", b"\x86"]
    + [b"\x87", b"\x94", b"2", b"0", b"1", b"R", b"b", b"\x81", b"\x92", b"o", b"Q", b"\x97"]
    + [b"\x98", b"\x82\x01", b"P0\n", b"p3\n", b"p99999999999\n"]
  ),
  st.integers(0, 7).map(lambda i: b"q" + bytes([i])),  # BINPUT
  st.sampled_from(_GLOBALS).map(lambda g: b"(i%s\n%s\n" % (g[0].encode(), g[1].encode())),
  st.sampled_from(_LENGTHS).map(lambda n: b"\x96" + struct.pack("<Q", n)),  # BYTEARRAY8
  st.sampled_from(_LENGTHS).map(lambda n: b"\x95" + struct.pack("<Q", n)),  # FRAME
  st.sampled_from(_LENGTHS).map(lambda n: b"B" + struct.pack("<I", n % (1 << 32))),  # BINBYTES
  st.sampled_from(_LENGTHS).map(lambda n: b"X" + struct.pack("<I", n % (1 << 32))),  # BINUNICODE
  # A call, a NEWOBJ, a BUILD, a filled list or dict: whole statements, so that programs get
  # past the stack's first underflow.
  st.tuples(st.sampled_from(_GLOBALS), _ARGUMENTS).map(
    lambda t: _global(t[0]) + b"(" + t[1] + b"tR"
  ),
  st.sampled_from(_GLOBALS).map(lambda g: _global(g) + b")\x81"),
  _ARGUMENTS.map(lambda a: b"(" + a + b"tb"),
  _ARGUMENTS.map(lambda a: b"](" + a + b"e"),
  _ARGUMENTS.map(lambda a: b"}(" + a + b"u"),
)


@st.composite
def _programs(draw):
  proto = draw(st.sampled_from([b"", b"\x80\x02", b"\x80\x04", b"\x80\x05"]))
  return proto + b"".join(draw(st.lists(_OPCODES, max_size=30))) + b"."


def _convert_leaves(obj, source):
  """``plain_array`` of every array and stub in ``obj`` (a bounded walk), as consumers convert."""
  seen, todo = set(), [obj]
  while todo and len(seen) < 1000:
    node = todo.pop()
    if id(node) in seen:
      continue
    seen.add(id(node))
    if isinstance(node, (ChumpyStub, SparseMatrixStub, np.ndarray)):
      _within_limits(lambda node=node: plain_array(node, f"{source}: value"), None)
    elif isinstance(node, dict):
      todo += node.values()
    elif isinstance(node, (list, tuple)):
      todo += node


@FUZZ
@given(_programs())
def test_pickle_programs(data):
  out = []
  _within_limits(lambda: out.append(safe_load_pickle(data, source="fuzz.pkl")), ["fuzz.pkl"])
  if out:
    _convert_leaves(out[0], "fuzz.pkl")


# --------------------------------------------------------------------------- pickled values

_DTYPES = ["<f8", ">f4", "<f2", "|i1", ">i2", "<i8", "|u1", "<u4", "|b1", "<c16", "<U3", "|S2"]
_DTYPES += ["<M8[s]", "<m8[ms]"]
_ARRAYS = hnp.arrays(
  dtype=st.sampled_from(_DTYPES).map(np.dtype),
  shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4),
)
# What the unpickler rebuilds: dict keys and set items are strings, bytes and numbers.
_KEYS = st.one_of(
  st.text(max_size=6),
  st.binary(max_size=4),
  st.integers(-(2**63), 2**63),
  st.floats(),
  st.booleans(),
  st.none(),
)
_ATOMS = st.one_of(
  _KEYS,
  st.complex_numbers(),
  _ARRAYS,
  _ARRAYS.filter(lambda a: a.size).map(lambda a: a.reshape(-1)[0]),  # numpy scalars
  st.binary(max_size=8).map(bytearray),
)


def _object_array(items):
  out = np.empty(len(items), dtype=object)
  for i, item in enumerate(items):
    out[i] = item
  return out


_VALUES = st.recursive(
  _ATOMS,
  lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.tuples(inner, inner),
    st.dictionaries(_KEYS, inner, max_size=4),
    st.dictionaries(st.text(max_size=4), inner, max_size=3).map(OrderedDict),
    st.sets(_KEYS, max_size=3),
    st.frozensets(_KEYS, max_size=3),
    st.lists(inner, max_size=3).map(_object_array),
  ),
  max_leaves=10,
)


@st.composite
def _pickled_values(draw):
  protocol = draw(st.integers(0, 5))
  data = pickle.dumps(draw(_VALUES), protocol=protocol)
  return draw(_mutated(data, _opcode_offsets(data)))


@FUZZ
@given(_pickled_values())
def test_mutated_pickles_of_values(case):
  data, edited = case
  out = []
  load = lambda: out.append(safe_load_pickle(data, source="fuzz.pkl"))  # noqa: E731
  _within_limits(load, ["fuzz.pkl"], must_load=not edited)
  if out:
    _convert_leaves(out[0], "fuzz.pkl")


# --------------------------------------------------------------------------- .npy

_DESCRS = ["'<f8'", "'>f4'", "'|u1'", "'|b1'", "'<c16'", "'<U3'", "'|S2'", "'|S0'", "'|V0'"]
_DESCRS += ["'<U0'", "'|O'", "'|V4'", "'<M8[s]'", "'x'", "'<f8,<i4'", "'(3,)<f8'", "3", "None"]
_DESCRS += [
  "[('a', '<f8'), ('b', '<i2')]",
  "[('a', '|O')]",
  "[('a', '|S0')]",
  "[('a', '<f8', (2,))]",
]
_DIMS = st.sampled_from([-1, 0, 1, 2, 3, 7, 10**6, 10**12, 2**63])


@st.composite
def _npy_headers(draw):
  """A ``.npy`` written field by field: magic, version, header length, the header's dict (any
  descr, shape, fortran_order, keys missing or extra), then data or a pickle."""
  fields = {
    "descr": draw(st.sampled_from(_DESCRS)),
    "fortran_order": draw(st.sampled_from(["False", "True", "0", "'x'"])),
    "shape": repr(tuple(draw(st.lists(_DIMS, max_size=3)))),
  }
  for key in draw(st.sets(st.sampled_from(list(fields)), max_size=1)):
    del fields[key]
  if draw(st.booleans()):
    fields[draw(st.sampled_from(["extra", "shape "]))] = "1"
  text = "{" + ", ".join(f"'{k}': {v}" for k, v in fields.items()) + "}"
  version = draw(st.sampled_from([1, 2, 3, 0xFF]))
  raw = text.encode("latin-1")
  length = struct.pack("<H" if version == 1 else "<I", len(raw) + 1)
  if draw(st.booleans()):
    payload = pickle.dumps({"betas": np.zeros(10)}, protocol=draw(st.integers(0, 5)))
  else:
    payload = draw(st.binary(max_size=96))
  return b"\x93NUMPY" + bytes([version, 0]) + length + raw + b"\n" + payload


@st.composite
def _saved_npys(draw):
  """What ``np.save`` writes (an array; a dict pickled, as MotionPRO's ``smpl.npy``), edited."""
  if draw(st.booleans()):
    value = draw(_ARRAYS)
    if draw(st.booleans()):
      value = np.asfortranarray(value)
  else:
    value = {"betas": draw(_ARRAYS), "transl": draw(_ARRAYS)}
  buf = io.BytesIO()
  np.save(buf, value, allow_pickle=True)
  data = buf.getvalue()
  header = data.index(b"\n") + 1
  return draw(
    _mutated(data, list(range(header)) + [p + header for p in _opcode_offsets(data[header:])])
  )


_NPY_CASES = st.one_of(_npy_headers().map(lambda d: (d, True)), _saved_npys())


# numpy parses a header with ast.literal_eval, which warns of a backslash in its text.
@pytest.mark.filterwarnings("ignore:invalid escape sequence:DeprecationWarning")
@FUZZ
@given(_NPY_CASES)
def test_npy_files(tmp_path, case):
  data, edited = case
  path = tmp_path / "smpl.npy"
  path.write_bytes(data)
  _within_limits(lambda: load_pickled_npy(path), [str(path)], must_load=not edited)
  _within_limits(lambda: load_npy(path, field="keypoints"), [str(path)])


# --------------------------------------------------------------------------- .npz


@st.composite
def _npz_files(draw):
  arrays = draw(st.dictionaries(st.sampled_from(["pressure", "a", "b"]), _ARRAYS, max_size=3))
  buf = io.BytesIO()
  (np.savez_compressed if draw(st.booleans()) else np.savez)(buf, **arrays)
  data = buf.getvalue()
  return draw(_mutated(data, _zip_offsets(data)))


@FUZZ
@given(_npz_files())
def test_npz_archives(tmp_path, case):
  data, edited = case
  path = tmp_path / "pressure.npz"
  path.write_bytes(data)

  def read():
    with NpzArchive(path) as archive:
      for key in archive.files:
        archive[key]

  _within_limits(read, [str(path)], must_load=not edited)


# --------------------------------------------------------------------------- .pth


class _Tensor:
  """Pickles as torch pickles a tensor: ``_rebuild_tensor_v2(storage, offset, size, stride,
  requires_grad, hooks)``, its storage a persistent id."""

  def __init__(self, storage, offset, size, stride):
    self.args = (storage, offset, size, stride, False, OrderedDict())

  def __reduce__(self):
    return (_rebuild_tensor_v2, self.args)


class _StorageRef:
  def __init__(self, key, numel, kind):
    self.key, self.numel, self.kind = key, numel, kind


class _TorchPickler(pickle.Pickler):
  def persistent_id(self, obj):
    if isinstance(obj, _StorageRef):
      return ("storage", obj.kind, obj.key, "cpu", obj.numel)
    return None


def _torch_pickle(state) -> bytes:
  buf = io.BytesIO()
  with _stand_ins():
    _TorchPickler(buf, protocol=2).dump(state)
  return buf.getvalue()


@st.composite
def _pth_files(draw):
  """A ``torch.save`` zip of a state dict: 1 to 3 tensors viewing 1 or 2 storages, edited in its
  pickle or in the zip."""
  numels = draw(st.lists(st.integers(1, 12), min_size=1, max_size=2))
  kinds = [draw(st.sampled_from([FloatStorage, LongStorage])) for _ in numels]
  state = OrderedDict()
  for i in range(draw(st.integers(1, 3))):
    k = draw(st.integers(0, len(numels) - 1))
    n = draw(st.integers(0, numels[k]))
    ref = _StorageRef(str(k), numels[k], kinds[k])
    state[f"layer{i}.weight"] = _Tensor(ref, draw(st.integers(0, numels[k] - n)), (n,), (1,))
  pkl = _torch_pickle(state)
  pkl, pkl_edited = draw(_mutated(pkl, _opcode_offsets(pkl)))
  buf = io.BytesIO()
  with zipfile.ZipFile(buf, "w") as z:
    z.writestr("archive/data.pkl", pkl)
    z.writestr("archive/byteorder", "little")
    for k, (n, kind) in enumerate(zip(numels, kinds)):
      z.writestr(f"archive/data/{k}", bytes(n * (4 if kind is FloatStorage else 8)))
  data, zip_edited = draw(_mutated(buf.getvalue(), _zip_offsets(buf.getvalue())))
  return data, pkl_edited or zip_edited


@FUZZ
@given(_pth_files())
def test_pth_zips(tmp_path, case):
  data, edited = case
  path = tmp_path / "feature_hrnet.pth"
  path.write_bytes(data)

  def read():
    state_dict_of(load_pth(path), str(path), wrappers=("state_dict",), wrapped="a wrapped one")

  _within_limits(read, [str(path)], must_load=not edited)


# --------------------------------------------------------------------------- SMPL files

V = 8  # vertices of the tiny SMPL-layout model


def _tiny_smpl() -> dict:
  rng = np.random.default_rng(0)
  jreg = np.zeros((24, V))
  jreg[np.arange(24), np.arange(24) % V] = 1.0
  return {
    "v_template": rng.normal(size=(V, 3)),
    "shapedirs": rng.normal(size=(V, 3, 10)).astype(np.float32),
    "posedirs": rng.normal(size=(V, 3, 207)).astype(np.float32),
    "J_regressor": jreg,
    "weights": rng.dirichlet(np.ones(24), size=V),
    "kintree_table": np.array([(2**32 - 1,) + SMPL_PARENTS[1:], range(24)], dtype=np.int64),
    "f": rng.integers(0, V, size=(4, 3)).astype(np.uint32),
  }


@st.composite
def _smpl_pkls(draw):
  """An SMPL ``.pkl`` as released (chumpy values, a sparse regressor, extras), edited."""
  a = _tiny_smpl()
  obj = {
    **a,
    "v_template": _Ch(a["v_template"]),
    "weights": _Ch(a["weights"]),
    "J_regressor": sp.csc_matrix(a["J_regressor"]),
    "bs_style": "lbs",
    "J": _Ch(np.zeros((24, 3))),
  }
  with _stand_ins():
    data = pickle.dumps(obj, protocol=draw(st.integers(0, 5)))
  return draw(_mutated(data, _opcode_offsets(data)))


@functools.cache
def _saved_model() -> bytes:
  """What ``save_body_model`` writes for the tiny model."""
  a = _tiny_smpl()
  model = make_body_model(
    *(a[k] for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "f")),
    parents=a["kintree_table"][0],
    name="tiny",
  )
  with tempfile.TemporaryDirectory() as folder:
    path = pathlib.Path(folder) / "tiny.npz"
    save_body_model(model, path)
    return path.read_bytes()


@st.composite
def _smpl_npzs(draw):
  """An smplx-style ``.npz``, or the one ``save_body_model`` writes, edited."""
  if draw(st.booleans()):
    data = _saved_model()
  else:
    buf = io.BytesIO()
    np.savez(buf, **_tiny_smpl())
    data = buf.getvalue()
  return draw(_mutated(data, _zip_offsets(data)))


@pytest.fixture(scope="module")
def warm_body_model(tmp_path_factory):
  """One load first: the first puts JAX's CPU backend up, which is no reader's cost."""
  path = tmp_path_factory.mktemp("warm") / "tiny.npz"
  path.write_bytes(_saved_model())
  load_body_model(path)


@FUZZ
@given(st.one_of(_smpl_pkls(), _smpl_npzs()))
def test_smpl_body_model_files(tmp_path, warm_body_model, case):
  data, edited = case
  path = tmp_path / "SMPL_NEUTRAL.pkl"
  path.write_bytes(data)
  _within_limits(lambda: load_body_model(path), [str(path)], must_load=not edited)


# --------------------------------------------------------------------------- JSON files

_JSON_VALUES = st.recursive(
  st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8)),
  lambda inner: (
    st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
  ),
  max_leaves=6,
)


def _slots(node, out):
  """Every (container, key) of a JSON tree."""
  items = node.items() if isinstance(node, dict) else enumerate(node)
  for key, value in items:
    out.append((node, key))
    if isinstance(value, (dict, list)):
      _slots(value, out)
  return out


@st.composite
def _edited_json(draw, doc):
  """``(bytes, edited)``: ``doc`` with 0 to 3 of its values replaced, dropped or added, then
  0 to 4 byte edits of its text."""
  doc = copy.deepcopy(doc)
  edits = draw(st.integers(0, 3))
  for _ in range(edits):
    slots = _slots(doc, [])
    if not slots:
      break
    node, key = draw(st.sampled_from(slots))
    kind = draw(st.sampled_from(["replace", "drop", "add"]))
    if kind == "replace":
      node[key] = draw(_JSON_VALUES)
    elif kind == "drop":
      del node[key]
    elif isinstance(node, dict):
      node[draw(st.text(max_size=6))] = draw(_JSON_VALUES)
    else:
      node.append(draw(_JSON_VALUES))
  text = json.dumps(doc).encode()
  values = [m.end() for m in re.finditer(rb"[:\[,] ?", text)]  # where a value starts
  data, byte_edited = draw(_mutated(text, values))
  return data, edits > 0 or byte_edited


_GEOMETRY = mat.centered_geometry(4, 3, 0.1, name="fuzz_4x3").to_dict()
_BODY = {"name": "builtin", "sha256": "0" * 64}


def _synthetic_json():
  from frappe_jax.data.synthetic.generate import GENERATOR_VERSION

  return {
    "format": "frappe_synthetic",
    "generator_version": GENERATOR_VERSION,
    "seed": 0,
    "body_model": dict(_BODY),
    "geometry": copy.deepcopy(_GEOMETRY),
    "written": {"folders": ["s0", "s0/d"], "files": ["s0/d/m/pressure.npz"]},
  }


def _fuzz_json(doc, write, read, names, allowed=(ValueError,), known=()):
  """Fuzz ``read()`` of what ``write(bytes)`` wrote: ``doc`` edited, each example within limits;
  then the known leaks of readers in other units seen, if any, are reported (xfail)."""
  leaks = collections.Counter()

  @FUZZ
  @given(_edited_json(doc))
  def run(case):
    data, edited = case
    write(data)
    _within_limits(read, names, allowed, must_load=not edited, leaks=leaks, known=known)

  run()
  _report(leaks)


def test_frappe_synthetic_json(tmp_path):
  from frappe_jax.data import convert
  from frappe_jax.data.synthetic import generate

  path = tmp_path / "frappe_synthetic.json"

  def read():
    meta = convert._read_meta(tmp_path)  # what prepare reads, then checks
    convert._resolve_geometry(tmp_path, meta, None)
    convert._check_model(tmp_path, meta, _BODY, True)
    generate._listing(tmp_path)  # what a rerun of the generator reads

  _fuzz_json(_synthetic_json(), path.write_bytes, read, [str(path)])


def _write_prepared(root: pathlib.Path, frames=5) -> dict:
  """The smallest prepared dataset (docs/data.md#the-prepared-form): 2 sequences, zero arrays;
  returns its index."""
  from frappe_jax.data import pipeline

  geometry = mat.get_geometry(_GEOMETRY)
  specs = {"pressure": (np.uint8, geometry.shape), "image_features": (np.float32, (2,))}
  for name, (dtype, tail) in {**specs, **pipeline._FRAME_ARRAYS}.items():
    np.save(root / f"{name}.npy", np.zeros((frames, *tail), dtype))
  for name, (dtype, tail) in pipeline._SEQUENCE_ARRAYS.items():
    np.save(root / f"{name}.npy", np.zeros((2, *tail), dtype))
  zeros = np.zeros((24, 6), np.float32), np.zeros(3, np.float32)
  np.savez(root / "mean_pose.npz", pose6d=zeros[0], transl=zeros[1])
  sequences = [("train", 0, 3), ("val", 3, 2)]
  return {
    "format": pipeline.FORMAT,
    "version": pipeline.VERSION,
    "num_frames": frames,
    "sequences": [
      {"name": f"s/d/m{i}", "subject": "s", "motion": f"m{i}", "split": split}
      | {"offset": offset, "length": length}
      for i, (split, offset, length) in enumerate(sequences)
    ],
    "geometry": copy.deepcopy(_GEOMETRY),
    "body_model": dict(_BODY),
    "synthetic": True,
    "model_mismatch": False,
    "feature_dim": 2,
    "frame_shape": None,
  }


def test_index_json(tmp_path):
  from frappe_jax.data.pipeline import PreparedDataset

  index = _write_prepared(tmp_path)
  write = (tmp_path / "index.json").write_bytes
  # An index may imply an array the dataset lacks: FileNotFoundError, as documented.
  allowed = (ValueError, FileNotFoundError)
  _fuzz_json(index, write, lambda: PreparedDataset(tmp_path), [str(tmp_path)], allowed)


def _run_json():
  from frappe_jax.train import runinfo

  return {
    "format": runinfo.FORMAT,
    "version": runinfo.VERSION,
    "geometry": copy.deepcopy(_GEOMETRY),
    "body_model": dict(_BODY),
    "image": {"input": "image_features", "feature_dim": 2},
    "config": {"model": {"kind": "frappe"}, "seed": 0},
  }


def test_run_json(tmp_path):
  from frappe_jax.train import runinfo

  info = _run_json()
  (tmp_path / "config.json").write_text(json.dumps(info["config"]))

  def read():
    found = runinfo.load_run_info(tmp_path)
    runinfo.edited_fields(found, tmp_path)  # train --resume: against config.json

  _fuzz_json(info, (tmp_path / "run.json").write_bytes, read, [str(tmp_path)])


def test_config_json(tmp_path):
  from frappe_jax.configs._base import base_config  # what stored_config merges into

  from frappe_jax.train.config import stored_config

  doc = json.loads(base_config("frappe", "published").to_json())
  write = (tmp_path / "config.json").write_bytes
  # A "model.size" that is not a string, or an unknown key with a dot (which ml_collections
  # refuses in words of its own), are refused naming the file like every other edit.
  read = lambda: stored_config(tmp_path)  # noqa: E731
  _fuzz_json(doc, write, read, [str(tmp_path)])


@pytest.mark.filterwarnings("ignore:.*shape coefficients; keeping the first:UserWarning")
def test_subject_json(tmp_path):
  from frappe_jax.data import motionpro

  path = tmp_path / "subject.json"

  def read():
    info = motionpro._read_subject(path)  # as read_recording reads it
    if "betas" in info:
      motionpro._betas(str(path), info["betas"])

  doc = {"stature": 1.7, "mass": 70.0, "bmi": 24.2, "betas": [0.1] * 10, "sex": None}
  _fuzz_json(doc, path.write_bytes, read, [str(path)])


def test_camera_json(tmp_path):
  from frappe_jax.render.camera import camera_from_json, camera_to_json, default_camera

  path = tmp_path / "camera.json"
  # camera_from_json documents a TypeError for JSON that is not an object.
  allowed = (ValueError, TypeError)
  doc = camera_to_json(default_camera())
  _fuzz_json(doc, path.write_bytes, lambda: camera_from_json(str(path)), [str(path)], allowed)
