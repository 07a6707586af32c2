"""Restricted unpickling and bounded readers (frappe_jax._pickle), body-model files (body.io).

SMPL ``.pkl`` files are imitated without chumpy: stand-in classes that pickle under chumpy's names
(registered in ``sys.modules`` only while dumping), real scipy sparse matrices, and a Python-2 style
pickler that writes byte strings as Python 2 wrote ``str`` and uses Python 2's module names.
"""

import codecs
import contextlib
import io
import os
import pickle
import re
import struct
import subprocess
import sys
import time
import tracemalloc
import types
import zipfile
import zlib
from collections import OrderedDict

import numpy as np
import pytest
import scipy.sparse as sp

from frappe_jax._pickle import (
  MAX_OBJECT_NESTING,
  BadFileError,
  ChumpyStub,
  NpzArchive,
  OversizeError,
  SparseMatrixStub,
  UnsafePickleError,
  load_npy,
  load_pickled_npy,
  load_pth,
  plain_array,
  safe_load_pickle,
)
from frappe_jax._torch import state_dict_of
from frappe_jax.body.io import load_body_model, save_body_model
from frappe_jax.body.model import (
  SMPL_FOOT_IDS,
  SMPL_LANDMARK_IDS,
  SMPL_NUM_VERTICES,
  SMPL_PARENTS,
  make_body_model,
)

V = 50  # vertices of the small random SMPL-layout model
L = 16  # stored shape directions (SMPL v1.1.0 has 300)
SENTINEL = 4294967295  # the root's kintree entry in SMPL files (uint32 -1)


# --------------------------------------------------------------------------- fixtures


class _FakeCh:
  """Pickles like ``chumpy.ch.Ch``: its ``__dict__`` minus the weak-reference caches."""

  def __init__(self, x):
    self.x = x
    self._parents = {}
    self._cache = {}
    self._dirty_vars = set()
    self.label = None

  def __getstate__(self):
    return {k: v for k, v in self.__dict__.items() if k not in ("_parents", "_cache")}


class _FakeTranspose(_FakeCh):
  """A derived chumpy node (SMPL's ``J``): it stores its operand, not an array."""

  def __init__(self, a):
    self.a = a
    self._parents = {}


_FakeCh.__module__, _FakeCh.__qualname__, _FakeCh.__name__ = "chumpy.ch", "Ch", "Ch"
_FakeTranspose.__module__ = "chumpy.reordering"
_FakeTranspose.__qualname__ = _FakeTranspose.__name__ = "transpose"


@contextlib.contextmanager
def _fake_chumpy():
  """Make the stand-ins picklable under chumpy's module names, for the dump only."""
  pkg, ch, reordering = (types.ModuleType(n) for n in ("chumpy", "chumpy.ch", "chumpy.reordering"))
  ch.Ch, reordering.transpose = _FakeCh, _FakeTranspose
  with pytest.MonkeyPatch.context() as mp:
    for mod in (pkg, ch, reordering):
      mp.setitem(sys.modules, mod.__name__, mod)
    yield
  assert "chumpy" not in sys.modules


class _Py2Pickler(pickle._Pickler):
  """Writes ``bytes`` as Python 2 wrote ``str`` (STRING / SHORT_BINSTRING / BINSTRING opcodes).

  Loaded with ``encoding="latin1"`` these become Python 3 ``str``, as in real SMPL files; with
  protocol < 3 the pure-Python pickler also writes ``__builtin__`` and ``copy_reg`` names.
  """

  dispatch = dict(pickle._Pickler.dispatch)

  def _save_py2_str(self, obj):
    if self.proto == 0:
      self.write(pickle.STRING + b"'" + codecs.escape_encode(obj)[0] + b"'\n")
    elif len(obj) < 256:
      self.write(pickle.SHORT_BINSTRING + bytes([len(obj)]) + obj)
    else:
      self.write(pickle.BINSTRING + struct.pack("<i", len(obj)) + obj)
    self.memoize(obj)

  dispatch[bytes] = _save_py2_str


# Python 2 era module names of numpy's reconstructors and SciPy's csc class.
_PY2_RENAMES = (
  (b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n"),
  (b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n"),
)


def _dump_py2(obj, protocol):
  buf = io.BytesIO()
  _Py2Pickler(buf, protocol).dump(obj)
  data = buf.getvalue()
  for old, new in _PY2_RENAMES:
    data = data.replace(old, new)
  return data


def _smpl_arrays(seed=0):
  """The seven consumed SMPL keys, random, in SMPL's file dtypes (f64, int64 kintree, uint32 f)."""
  rng = np.random.default_rng(seed)
  jreg = rng.random((24, V)) * (rng.random((24, V)) < 0.2)
  jreg[np.arange(24), np.arange(24)] += 1.0
  return {
    "v_template": rng.normal(size=(V, 3)),
    "shapedirs": rng.normal(size=(V, 3, L)) * 0.01,
    "posedirs": rng.normal(size=(V, 3, 207)) * 1e-3,
    "J_regressor": jreg / jreg.sum(1, keepdims=True),
    "weights": rng.dirichlet(np.ones(24), size=V),
    "kintree_table": np.array([(SENTINEL,) + SMPL_PARENTS[1:], range(24)], dtype=np.int64),
    "f": rng.integers(0, V, size=(96, 3)).astype(np.uint32),
  }


def _smpl_pkl_dict(arrays):
  """A dict laid out like SMPL_NEUTRAL.pkl: chumpy values, sparse regressors, unused extras."""
  shapedirs = _FakeCh(arrays["shapedirs"])
  return {
    "v_template": _FakeCh(arrays["v_template"]),
    "shapedirs": shapedirs,
    "posedirs": arrays["posedirs"],
    "J_regressor": sp.csc_matrix(arrays["J_regressor"]),
    "J_regressor_prior": sp.csc_matrix(arrays["J_regressor"][:, ::-1]),
    "weights": _FakeCh(arrays["weights"]),
    "weights_prior": arrays["weights"],
    "kintree_table": arrays["kintree_table"],
    "f": arrays["f"],
    "J": _FakeTranspose(shapedirs),
    "bs_style": "lbs",
    "bs_type": "lrotmin",
    "vert_sym_idxs": np.arange(V)[::-1].copy(),
    "pose_training_info": {"nSubjects": 3, "nPoses": np.int64(1786)},
  }


def _write(path, data):
  path.write_bytes(data)
  return path


def _assert_matches(model, arrays, num_betas=10):
  f32 = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
  np.testing.assert_array_equal(model.v_template, f32["v_template"])
  np.testing.assert_array_equal(model.shapedirs, f32["shapedirs"][:, :, :num_betas])
  np.testing.assert_array_equal(model.posedirs, f32["posedirs"])
  np.testing.assert_array_equal(model.J_regressor, f32["J_regressor"])
  np.testing.assert_array_equal(model.weights, f32["weights"])
  assert model.faces.dtype == np.int32
  np.testing.assert_array_equal(model.faces, arrays["f"].astype(np.int64))
  assert model.parents == SMPL_PARENTS


@contextlib.contextmanager
def _no_chumpy_no_scipy_formats():
  """Importing chumpy or scipy.sparse's format modules fails inside (a None entry blocks import)."""
  with pytest.MonkeyPatch.context() as mp:
    for name in ("chumpy", "scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse._csr"):
      mp.setitem(sys.modules, name, None)
    yield
  assert "chumpy" not in sys.modules


# --------------------------------------------------------------------------- SMPL .pkl


@pytest.mark.parametrize(
  "variant", ["py3-protocol2", "py2-protocol0", "py2-protocol1", "py2-protocol2"]
)
def test_chumpy_pickle_loads_without_chumpy(variant, tmp_path):
  arrays = _smpl_arrays()
  style, protocol = variant.split("-protocol")
  with _fake_chumpy():
    obj = _smpl_pkl_dict(arrays)
    data = pickle.dumps(obj, protocol=2) if style == "py3" else _dump_py2(obj, int(protocol))
  assert b"chumpy.ch" in data
  if style == "py2":
    # The Python 2 names that a find_class override sees verbatim.
    assert b"c__builtin__\n" in data and b"cnumpy.core.multiarray\n_reconstruct\n" in data
    assert b"cscipy.sparse.csc\ncsc_matrix\n" in data
    assert (b"ccopy_reg\n_reconstructor\n" in data) == (protocol != "2")
  path = _write(tmp_path / "SMPL_TEST.pkl", data)
  with _no_chumpy_no_scipy_formats():
    model = load_body_model(path)
    raw = safe_load_pickle(data, source="x.pkl")
  _assert_matches(model, arrays)
  assert model.name == "SMPL_TEST.pkl"
  assert model.landmark_ids is None and model.foot_ids is None  # not a 6890-vertex mesh
  # The raw pickle: stubs expose the arrays, extras come back as plain values.
  assert isinstance(raw["shapedirs"], ChumpyStub)
  assert raw["shapedirs"].chumpy_class == "chumpy.ch.Ch"
  np.testing.assert_array_equal(raw["shapedirs"].x, arrays["shapedirs"])
  assert raw["J_regressor"].format == "csc"
  prior = np.asarray(raw["J_regressor_prior"])
  np.testing.assert_array_equal(prior, arrays["J_regressor"][:, ::-1])
  assert raw["bs_style"] == "lbs" and raw["pose_training_info"]["nPoses"] == 1786
  np.testing.assert_array_equal(raw["vert_sym_idxs"], np.arange(V)[::-1])


def test_derived_chumpy_node_has_no_array():
  with _fake_chumpy():
    data = pickle.dumps({"J": _FakeTranspose(_FakeCh(np.ones(3)))}, protocol=2)
  j = safe_load_pickle(data, source="m.pkl")["J"]
  assert j.chumpy_class == "chumpy.reordering.transpose"
  np.testing.assert_array_equal(j.state["a"].x, np.ones(3))  # the operand is still reachable
  with pytest.raises(ValueError, match="chumpy.reordering.transpose object holds no array"):
    np.asarray(j)


def test_derived_chumpy_node_under_a_consumed_key_names_file_and_key(tmp_path):
  arrays = _smpl_arrays()
  with _fake_chumpy():
    obj = _smpl_pkl_dict(arrays)
    obj["weights"] = _FakeTranspose(obj["weights"])
    path = _write(tmp_path / "SMPL_TEST.pkl", pickle.dumps(obj, protocol=2))
  with pytest.raises(ValueError, match=r"SMPL_TEST\.pkl: key 'weights' cannot be read as an array"):
    load_body_model(path)


@pytest.mark.parametrize(
  "make", [sp.csc_matrix, sp.csr_matrix, sp.coo_matrix, sp.csc_array, sp.csr_array]
)
def test_sparse_stubs_densify_like_scipy(make):
  rng = np.random.default_rng(1)
  dense = rng.normal(size=(5, 7)) * (rng.random((5, 7)) < 0.4)
  m = make(dense.astype(np.float32))
  stub = safe_load_pickle(pickle.dumps(m, protocol=2), source="m.pkl")
  assert isinstance(stub, SparseMatrixStub) and stub.shape == (5, 7)
  out = np.asarray(stub)
  assert out.dtype == np.float32
  np.testing.assert_array_equal(out, m.toarray())


def test_coo_duplicates_sum_and_bad_indices_are_errors():
  m = sp.coo_matrix(([1.0, 2.0, 4.0], ([0, 0, 2], [1, 1, 0])), shape=(3, 2))
  stub = safe_load_pickle(pickle.dumps(m), source="m.pkl")
  np.testing.assert_array_equal(stub.toarray(), [[0, 3], [0, 0], [4, 0]])
  bad = sp.csc_matrix(np.eye(3))
  bad.indices = bad.indices + 5
  stub = safe_load_pickle(pickle.dumps(bad), source="m.pkl")
  with pytest.raises(ValueError, match="indexes outside its shape"):
    np.asarray(stub)
  bad = sp.csr_matrix(np.eye(3))
  bad.indptr = bad.indptr[::-1].copy()
  stub = safe_load_pickle(pickle.dumps(bad), source="m.pkl")
  with pytest.raises(ValueError, match="csr matrix has inconsistent indptr"):
    np.asarray(stub)


# --------------------------------------------------------------------------- safe_load_pickle


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_numpy_and_builtin_values_round_trip(protocol):
  obj = {
    "f32_fortran": np.asfortranarray(np.arange(12, dtype=np.float32).reshape(3, 4)),
    "i64": np.arange(-3, 3),
    "bool": np.array([True, False]),
    "u32": np.array([SENTINEL], dtype=np.uint32),
    "zero_d": np.array(2.5),
    "object_array": np.array([{"a": 1}, None], dtype=object),
    "scalars": (np.float64(1.5), np.int32(-7), np.bool_(True)),
    "plain": [1, 2.0, "s", b"\x00\xff", None, True, complex(1, 2)],
    "sets": (set([1, 2]), frozenset(["a"])),
    "bytearray": bytearray(b"ab"),
    "ordered": OrderedDict([("k", 1)]),
  }
  out = safe_load_pickle(pickle.dumps(obj, protocol=protocol), source="v.pkl")
  for key in ("f32_fortran", "i64", "bool", "u32", "zero_d"):
    assert out[key].dtype == obj[key].dtype
    np.testing.assert_array_equal(out[key], obj[key])
  assert out["f32_fortran"].flags.f_contiguous
  assert out["object_array"].tolist() == [{"a": 1}, None]
  assert out["scalars"] == obj["scalars"]
  assert [type(s) for s in out["scalars"]] == [np.float64, np.int32, np.bool_]
  assert out["plain"] == obj["plain"] and out["sets"] == obj["sets"]
  assert out["bytearray"] == bytearray(b"ab") and out["ordered"] == OrderedDict([("k", 1)])


def test_python2_names_resolve():
  # Python 3 itself writes __builtin__ / copy_reg names at protocols < 3.
  data = pickle.dumps({1, 2}, protocol=2)
  assert b"c__builtin__\nset\n" in data
  assert safe_load_pickle(data, source="s.pkl") == {1, 2}
  py2 = b"c__builtin__\nunicode\n(S'abc'\ntR."  # unicode('abc'), protocol 0
  assert safe_load_pickle(py2, source="s.pkl") == "abc"


class _RunsCommand:
  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return (os.system, (f"touch {self.marker}",))


def test_command_pickle_is_refused_and_nothing_runs(tmp_path):
  marker = tmp_path / "xyz_marker_io"
  path = _write(tmp_path / "evil.pkl", pickle.dumps({"v_template": _RunsCommand(marker)}))
  refused = r"evil\.pkl: refusing to unpickle global '(posix|os)\.system'"
  with pytest.raises(UnsafePickleError, match=refused):
    load_body_model(path)
  with pytest.raises(UnsafePickleError, match="evil.pkl"):
    safe_load_pickle(path.read_bytes(), source=str(path))
  assert not marker.exists()


@pytest.mark.parametrize(
  "module, name",
  [
    ("builtins", "eval"),
    ("__builtin__", "eval"),
    ("builtins", "getattr"),
    ("builtins", "__import__"),
    ("subprocess", "Popen"),
    ("functools", "partial"),
    ("numpy", "load"),
    ("numpy.testing", "measure"),
    ("scipy.sparse", "lil_matrix"),
    ("copyreg", "__newobj__"),
    ("pickle", "loads"),
  ],
)
def test_unknown_globals_are_refused(module, name):
  # Protocol 0: push the global, call it with ('x',).
  data = f"c{module}\n{name}\n(S'x'\ntR.".encode()
  refused = rf"m\.pkl: refusing to unpickle global '{module}\.{name}'"
  with pytest.raises(UnsafePickleError, match=refused):
    safe_load_pickle(data, source="m.pkl")


def test_reconstructor_and_codecs_are_restricted():
  # copy_reg._reconstructor(set, object, None): an allowed class, but not a stub.
  data = b"ccopy_reg\n_reconstructor\n(c__builtin__\nset\nc__builtin__\nobject\nNtR."
  with pytest.raises(UnsafePickleError, match=r"copyreg\._reconstructor"):
    safe_load_pickle(data, source="m.pkl")
  data = b"c_codecs\nencode\n(Vx\nVzlib_codec\ntR."
  with pytest.raises(UnsafePickleError, match="zlib_codec"):
    safe_load_pickle(data, source="m.pkl")


def test_unreadable_pickles_are_value_errors(tmp_path):
  good = pickle.dumps({"a": np.arange(100)}, protocol=2)
  for bad in (good[: len(good) // 2], b"hello world\n", b""):
    with pytest.raises(ValueError, match=r"^m\.pkl: not a readable pickle") as e:
      safe_load_pickle(bad, source="m.pkl")
    assert not isinstance(e.value, UnsafePickleError)
  with pytest.raises(TypeError, match="bytes or a binary file"):
    safe_load_pickle("m.pkl", source="m.pkl")


def test_extension_points_for_other_formats():
  class Tagged:
    def __init__(self, tag):
      self.tag = tag

  class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
      return ("storage", obj.tag) if isinstance(obj, Tagged) else None

  buf = io.BytesIO()
  Pickler(buf, protocol=2).dump({"t": Tagged(7), "f": os.path.join})
  data = buf.getvalue()
  with pytest.raises(UnsafePickleError, match="join"):
    safe_load_pickle(data, source="m.pth", persistent_load=lambda pid: pid)
  join = os.path.join.__module__, os.path.join.__name__
  with pytest.raises(ValueError, match="persistent"):
    safe_load_pickle(data, source="m.pth", extra_globals={join: len})
  out = safe_load_pickle(data, source="m.pth", extra_globals={join: len}, persistent_load=list)
  assert out == {"t": ["storage", 7], "f": len}


# --------------------------------------------------------------------------- load_pickled_npy


def test_pickled_npy_dict_and_numeric_npy(tmp_path):
  rng = np.random.default_rng(2)
  smpl = {
    "betas": rng.normal(size=16).astype(np.float32),
    "body_pose": rng.normal(size=(5, 69)),
    "global_orient": rng.normal(size=(5, 3)),
    "transl": rng.normal(size=(5, 3)),
  }
  np.save(tmp_path / "smpl.npy", smpl, allow_pickle=True)
  out = load_pickled_npy(tmp_path / "smpl.npy")
  assert sorted(out) == sorted(smpl)
  for key, value in smpl.items():
    assert out[key].dtype == value.dtype
    np.testing.assert_array_equal(out[key], value)
  numeric = rng.normal(size=(4, 22, 3))
  np.save(tmp_path / "keypoints.npy", numeric)
  np.testing.assert_array_equal(load_pickled_npy(tmp_path / "keypoints.npy"), numeric)
  objects = np.array([{"a": 1}, [2]], dtype=object)
  np.save(tmp_path / "objects.npy", objects, allow_pickle=True)
  assert load_pickled_npy(tmp_path / "objects.npy").tolist() == [{"a": 1}, [2]]


def test_pickled_npy_refuses_code_and_bad_files(tmp_path):
  marker = tmp_path / "xyz_marker_npy"
  np.save(tmp_path / "evil.npy", {"transl": _RunsCommand(marker)}, allow_pickle=True)
  with pytest.raises(UnsafePickleError, match=r"evil\.npy: refusing .*system"):
    load_pickled_npy(tmp_path / "evil.npy")
  assert not marker.exists()
  np.save(tmp_path / "full.npy", {"betas": np.zeros(10)}, allow_pickle=True)
  data = (tmp_path / "full.npy").read_bytes()
  truncated = _write(tmp_path / "cut.npy", data[:-20])
  with pytest.raises(ValueError, match=r"cut\.npy: not a readable pickle"):
    load_pickled_npy(truncated)
  np.save(tmp_path / "num.npy", np.zeros(100))
  cut_numeric = _write(tmp_path / "cutnum.npy", (tmp_path / "num.npy").read_bytes()[:-8])
  with pytest.raises(ValueError, match=r"cutnum\.npy: not a readable \.npy file"):
    load_pickled_npy(cut_numeric)
  text = _write(tmp_path / "text.npy", b"just some text\n")
  with pytest.raises(ValueError, match=r"text\.npy: not a readable \.npy file"):
    load_pickled_npy(text)


# --------------------------------------------------------------------------- .npz files


def _model(arrays, **kw):
  return make_body_model(
    arrays["v_template"],
    arrays["shapedirs"],
    arrays["posedirs"],
    arrays["J_regressor"],
    arrays["weights"],
    arrays["f"],
    arrays["kintree_table"][0],
    **kw,
  )


@pytest.mark.parametrize("ids", [True, False])
def test_save_load_round_trip_is_exact(ids, tmp_path):
  arrays = _smpl_arrays()
  kw = dict(name="my-model", landmark_ids=tuple(range(21)), foot_ids=(3, 9, 27, 49)) if ids else {}
  model = _model(arrays, **kw)
  path = tmp_path / "model.npz"
  path.write_bytes(b"stale")  # overwritten atomically
  save_body_model(model, path)
  assert sorted(os.listdir(tmp_path)) == ["model.npz"]  # no temporary file left behind
  back = load_body_model(path, num_betas=None)
  for field in (
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "faces",
    "J_template",
    "J_shapedirs",
  ):
    a, b = np.asarray(getattr(model, field)), np.asarray(getattr(back, field))
    assert a.dtype == b.dtype
    np.testing.assert_array_equal(a, b, err_msg=field)
  for field in ("parents", "name", "landmark_ids", "foot_ids", "has_posedirs"):
    assert getattr(back, field) == getattr(model, field), field
  assert back.name == ("my-model" if ids else "body")
  with pytest.raises(ValueError, match=r"must end in \.npz"):
    save_body_model(model, tmp_path / "SMPL_NEUTRAL.pkl")
  with pytest.raises(TypeError, match="BodyModel"):
    save_body_model(arrays, tmp_path / "x.npz")


def test_smpl_sized_model_round_trips_with_default_landmarks(tmp_path):
  n = SMPL_NUM_VERTICES
  rng = np.random.default_rng(3)
  model = make_body_model(
    rng.normal(size=(n, 3)),
    rng.normal(size=(n, 3, 10)),
    np.zeros((n, 3, 207)),
    np.full((24, n), 1.0 / n),
    np.full((n, 24), 1.0 / 24),
    rng.integers(0, n, size=(10, 3)),
  )
  save_body_model(model, tmp_path / "smpl.npz")
  back = load_body_model(tmp_path / "smpl.npz")
  assert back.num_vertices == n and not back.has_posedirs
  assert back.landmark_ids == SMPL_LANDMARK_IDS and back.foot_ids == SMPL_FOOT_IDS
  np.testing.assert_array_equal(back.v_template, model.v_template)


def test_smplx_style_npz_and_num_betas(tmp_path):
  arrays = _smpl_arrays()
  extras = {
    "bs_style": np.array("lbs"),  # strings stored as 0-d arrays
    "J": np.zeros((24, 3)),
    "pose_training_info": np.array({"a": 1}, dtype=object),  # pickled: must never be read
  }
  path = tmp_path / "SMPL_NEUTRAL.npz"
  np.savez(path, **arrays, **extras)
  model = load_body_model(path)
  _assert_matches(model, arrays)
  assert model.name == "SMPL_NEUTRAL.npz" and model.num_betas == 10
  assert load_body_model(path, num_betas=4).num_betas == 4
  np.testing.assert_array_equal(
    load_body_model(path, num_betas=4).shapedirs, arrays["shapedirs"][:, :, :4].astype(np.float32)
  )
  assert load_body_model(path, num_betas=None).num_betas == L
  too_many = rf"SMPL_NEUTRAL\.npz: key 'shapedirs' holds {L} shape directions, .*num_betas=17"
  with pytest.raises(ValueError, match=too_many):
    load_body_model(path, num_betas=17)
  for bad in (0, 2.5, True):
    with pytest.raises(ValueError, match="num_betas"):
      load_body_model(path, num_betas=bad)
  # The root sentinel also as uint32, and faces as uint32, come out as -1 / int32.
  np.savez(path, **{**arrays, "kintree_table": arrays["kintree_table"].astype(np.uint32)})
  assert load_body_model(path).parents == SMPL_PARENTS


def _npz(tmp_path, name="m.npz", **changes):
  arrays = {**_smpl_arrays(), **changes}
  path = tmp_path / name
  np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
  return path


@pytest.mark.parametrize(
  "changes, message",
  [
    ({"weights": None}, r"m\.npz: missing key 'weights'"),
    ({"weights": None, "f": None}, r"m\.npz: missing keys 'weights', 'f'"),
    ({"weights": np.zeros((V, 23))}, r"m\.npz: key 'weights' has shape \(50, 23\), expected"),
    ({"v_template": np.zeros((V, 2))}, r"m\.npz: key 'v_template' has shape"),
    ({"shapedirs": np.zeros((V, 3))}, r"m\.npz: key 'shapedirs' has shape"),
    ({"J_regressor": np.zeros((52, V))}, r"m\.npz: key 'J_regressor' has 52 joints"),
    ({"v_template": np.full((V, 3), "a")}, r"m\.npz: key 'v_template' must be numeric"),
    ({"kintree_table": np.arange(24)}, r"m\.npz: key 'kintree_table' has shape \(24,\)"),
    ({"kintree_table": np.zeros((2, 24), "U1")}, r"m\.npz: key 'kintree_table' must be numeric"),
    ({"f": np.full((4, 3), V)}, r"m\.npz: key 'faces' indexes vertices outside"),
    ({"posedirs": np.array([{"a": 1}], dtype=object)}, r"m\.npz: cannot read key 'posedirs'"),
    ({"v_template": np.full((V, 3), np.nan)}, r"m\.npz: key 'v_template' contains NaN"),
  ],
)
def test_npz_content_errors_name_file_and_key(changes, message, tmp_path):
  with pytest.raises(ValueError, match=message):
    load_body_model(_npz(tmp_path, **changes))


def test_files_that_are_not_body_models(tmp_path):
  path = _npz(tmp_path)
  data = path.read_bytes()
  cases = {
    "cut.npz": (data[: len(data) // 2], r"cut\.npz: not a readable \.npz archive"),
    "cut_tail.npz": (data[:-30], r"cut_tail\.npz: not a readable \.npz archive"),
    "notes.txt": (b"v_template 1 2 3\nthis is text\n", r"notes\.txt: not a body model file"),
    "list.pkl": (pickle.dumps([1, 2, 3]), r"list\.pkl: expected a pickled dict .* got list"),
    "empty.pkl": (b"", r"empty\.pkl: not a body model file"),
    "other.pkl": (pickle.dumps({"pressure": 1}), r"other\.pkl: not an SMPL-layout .*pressure"),
  }
  for name, (content, message) in cases.items():
    with pytest.raises(ValueError, match=message):
      load_body_model(_write(tmp_path / name, content))
  np.savez(tmp_path / "pressure.npz", pressure=np.zeros((2, 3, 3), np.uint8))
  with pytest.raises(ValueError, match=r"pressure\.npz: not an SMPL-layout .*found pressure"):
    load_body_model(tmp_path / "pressure.npz")
  with pytest.raises(FileNotFoundError):
    load_body_model(tmp_path / "absent.pkl")


def test_newer_format_version_is_refused(tmp_path):
  path = tmp_path / "m.npz"
  save_body_model(_model(_smpl_arrays()), path)
  with np.load(path) as z:
    arrays = dict(z)
  np.savez(path, **{**arrays, "frappe_body_model_version": np.array(99)})
  with pytest.raises(ValueError, match=r"m\.npz: body-model format version 99"):
    load_body_model(path)


# --------------------------------------------------------------------------- bounded readers

BIG = 400_000_000  # bytes the files below ask for; no reader may allocate that much
SMALL = 32 << 20  # the most a reader may allocate (traced peak) while refusing them


def _traced_peak(fn):
  """``(exception, peak)``: what ``fn()`` raised (None if nothing) and the peak of the memory
  Python and numpy allocated meanwhile (tracemalloc traces both, touched or not)."""
  assert not tracemalloc.is_tracing()
  tracemalloc.start()
  try:
    fn()
  except Exception as e:  # MemoryError included: a clean error is expected instead
    error = e
  else:
    error = None
  finally:
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
  return error, peak


def _assert_refused(fn, error, match):
  e, peak = _traced_peak(fn)
  assert isinstance(e, error) and re.search(match, str(e)), repr(e)
  assert peak < SMALL, f"{peak:,} bytes allocated before {e!r}"


class _Reduce:
  """Pickles as ``fn(*args)`` (plus a BUILD of ``state``) without calling anything at dump time."""

  def __init__(self, fn, args, state=None):
    self.fn, self.args, self.state = fn, args, state

  def __reduce__(self):
    return (self.fn, self.args) if self.state is None else (self.fn, self.args, self.state)


_RECONSTRUCT = np.empty(0).__reduce__()[0]
_FROMBUFFER = np.empty(1).__reduce_ex__(5)[0]


_GREEDY_PICKLES = [
  ("bytearray", pickle.dumps(_Reduce(bytearray, (BIG,)), 2), OversizeError, r"bytearray\(400"),
  ("bytes", pickle.dumps(_Reduce(bytes, (BIG,)), 3), OversizeError, r"bytes\(400000000\)"),
  # BYTEARRAY8 with its length and no data; LONG_BINPUT to memo slot 2**25 (the C unpickler
  # grows its memo array to 2**26 pointers).
  ("bytearray8", b"\x80\x05\x96" + struct.pack("<Q", BIG) + b".", OversizeError, "bytearray"),
  ("memo", b"\x80\x02K\x01r" + struct.pack("<I", 1 << 25) + b".", None, None),
  ("ndarray", pickle.dumps(_Reduce(np.ndarray, ((BIG // 8,),)), 2), UnsafePickleError, "call"),
  (
    "reconstruct",
    pickle.dumps(_Reduce(_RECONSTRUCT, (np.ndarray, (BIG,), b"b")), 2),
    UnsafePickleError,
    r"_reconstruct\(",
  ),
  (
    "list of a zero-byte array",  # 0 bytes of data, 4e6 rows: list() makes 4e6 views (480 MB)
    pickle.dumps(
      _Reduce(list, (_Reduce(_FROMBUFFER, (b"", np.dtype("f8"), (4 * 10**6, 0), "C")),)), 2
    ),
    UnsafePickleError,
    r"list\(\) of a ndarray",
  ),
  (
    "dict of a zero-byte array",  # dict() makes a list of each item to unpack it
    pickle.dumps(
      _Reduce(dict, ([_Reduce(_FROMBUFFER, (b"", np.dtype("f8"), (4 * 10**6, 0), "C"))],)), 2
    ),
    UnsafePickleError,
    r"dict\(\) with arguments",
  ),
  (
    "sparse",  # an empty 8000 x 8000 coo matrix: 512 MB dense
    pickle.dumps(sp.coo_matrix((8000, 8000)), 2),
    OversizeError,
    r"coo matrix of shape \(8000, 8000\) needs 512,000,000 bytes dense",
  ),
]


@pytest.mark.parametrize(
  "name, data, error, match", _GREEDY_PICKLES, ids=[c[0] for c in _GREEDY_PICKLES]
)
def test_pickles_cannot_make_the_unpickler_allocate(name, data, error, match):
  assert len(data) < 500
  if name == "sparse":
    stub = safe_load_pickle(data, source="m.pkl")
    _assert_refused(lambda: np.asarray(stub), error, rf"m\.pkl: a pickled {match}")
    return
  e, peak = _traced_peak(lambda: safe_load_pickle(data, source="m.pkl"))
  if error is None:
    assert e is None  # a valid pickle, but it must not cost 512 MB
  else:
    assert isinstance(e, error) and re.search(rf"^m\.pkl: .*{match}", str(e)), repr(e)
  assert peak < SMALL, f"{peak:,} bytes allocated"


def test_forged_numpy_states_are_refused_without_a_crash(tmp_path):
  # numpy trusts these states and crashes (or reads object pointers from the file's bytes); a
  # subprocess keeps a regression from taking the test session down.
  forged_object_dtype = _Reduce(
    np.dtype, ("O8", False, True), (3, "|", None, None, None, -1, -1, 0)
  )
  forged_subarray = _Reduce(
    np.dtype, ("V8", False, True), (3, "|", (np.dtype("O"), (1,)), None, None, 8, 1, 0)
  )
  forged_itemsize = _Reduce(np.dtype, ("U1", False, True), (3, "<", None, None, None, 3, 4, 8))
  cases = {
    "short_list": _Reduce(
      _RECONSTRUCT, (np.ndarray, (0,), b"b"), (1, (5,), np.dtype("O"), False, [1])
    ),
    "flags": _Reduce(_FROMBUFFER, (b"A" * 8, forged_object_dtype, (1,), "C")),
    "subarray": _Reduce(_FROMBUFFER, (b"A" * 8, forged_subarray, (1,), "C")),
    "itemsize": _Reduce(_FROMBUFFER, (b"abc", forged_itemsize, (1,), "C")),
  }
  for name, obj in cases.items():
    (tmp_path / f"{name}.pkl").write_bytes(pickle.dumps(obj, 2))
  script = (
    "import sys, numpy as np\n"
    "from frappe_jax._pickle import safe_load_pickle\n"
    "for path in sys.argv[1:]:\n"
    "  try:\n"
    "    a = safe_load_pickle(open(path, 'rb').read(), source=path)\n"
    "    print('loaded', np.asarray(a).tolist(), flush=True)\n"
    "  except ValueError as e:\n"
    "    print('refused', type(e).__name__, e, flush=True)\n"
  )
  paths = [str(tmp_path / f"{name}.pkl") for name in cases]
  run = subprocess.run([sys.executable, "-c", script, *paths], capture_output=True, text=True)
  assert run.returncode == 0, (run.returncode, run.stdout, run.stderr)
  lines = run.stdout.splitlines()
  assert len(lines) == 4 and all(line.startswith("refused") for line in lines), lines
  assert (
    "short_list.pkl: not a readable pickle: a object array of shape (5,) holds 1 of its 5"
    in lines[0]
  )
  assert all("UnsafePickleError" in line and "dtype state" in line for line in lines[1:]), lines


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_every_plain_dtype_round_trips_through_the_checks(protocol):
  arrays = [
    np.arange(4).astype(dt)
    for dt in ("<f2", ">f4", "<f8", "c16", "i1", ">i4", "<u8", "?", "M8[s]", "m8[ms]")
  ]
  arrays += [np.array(["ab", "cde"]), np.array([b"x", b"yz"]), np.zeros(2, "V3")]
  data = pickle.dumps(arrays, protocol=protocol)
  out = safe_load_pickle(data, source="d.pkl")
  for a, b, ref in zip(arrays, out, pickle.loads(data)):  # numpy itself drops '>' below protocol 5
    assert b.dtype.str == ref.dtype.str
    np.testing.assert_array_equal(a, b)


def test_npy_headers_must_fit_the_file(tmp_path):
  def npy(name, shape, descr="<f8", payload=b"\0" * 100):
    with open(tmp_path / name, "wb") as f:
      np.lib.format.write_array_header_1_0(
        f, {"descr": descr, "fortran_order": False, "shape": shape}
      )
      f.write(payload)
    return tmp_path / name

  huge = npy("keypoints.npy", (10**12, 24, 3))
  _assert_refused(
    lambda: load_pickled_npy(huge, field="keypoints"),
    ValueError,
    r"keypoints\.npy: field 'keypoints': not a readable \.npy file: its header declares a float64 "
    r"array of shape \(1000000000000, 24, 3\) \(576,000,000,000,000 bytes\) but only 100 bytes",
  )
  big = npy("big.npy", (BIG // 8,))
  _assert_refused(lambda: load_pickled_npy(big), ValueError, r"big\.npy: .*but only 100 bytes")
  # smpl.npy: a 0-d object array whose pickle calls bytearray(BIG).
  np.save(tmp_path / "smpl.npy", {"betas": _Reduce(bytearray, (BIG,))}, allow_pickle=True)
  assert (tmp_path / "smpl.npy").stat().st_size < 400
  _assert_refused(
    lambda: load_pickled_npy(tmp_path / "smpl.npy"), OversizeError, r"smpl\.npy: bytearray"
  )
  # A Fortran-order array and a big-endian one still read back exactly.
  for a in (np.asfortranarray(np.arange(12.0).reshape(3, 4)), np.arange(5, dtype=">i4")):
    np.save(tmp_path / "ok.npy", a)
    np.testing.assert_array_equal(load_pickled_npy(tmp_path / "ok.npy"), a)


def _deflated_zeros(prefix: bytes, mebibytes: int):
  """``(raw deflate stream, size)`` of ``prefix`` then ``mebibytes`` MiB of zeros, cheaply: after a
  full flush over zeros the compressor's window is all zeros again, so one block repeats."""
  c = zlib.compressobj(9, zlib.DEFLATED, -15)
  chunk = bytes(1 << 20)
  head = c.compress(prefix) + c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
  block = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
  assert c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH) == block
  return head + block * (mebibytes - 1) + c.flush(), len(prefix) + mebibytes * len(chunk)


def _write_zip(path, members):
  """A zip written by hand from ``(name, method, stored bytes, declared size)`` members, so that
  the stored bytes can be a ready deflate stream and the declared size a lie. The CRC is that of
  the stored bytes (right for stored members; the deflated ones here are refused unread)."""
  out, central = bytearray(), bytearray()
  for name, method, payload, size in members:
    n, crc = name.encode(), zlib.crc32(payload)
    fields = (method, 0, 0x21, crc, len(payload), size, len(n), 0)
    central += struct.pack(
      "<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, *fields, 0, 0, 0, 0, len(out)
    )
    out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, *fields) + n + payload
    central += n
  count = len(members)
  out += central + struct.pack(
    "<IHHHHIIH", 0x06054B50, 0, 0, count, count, len(central), len(out), 0
  )
  path.write_bytes(bytes(out))
  return path


def _npy_header(shape, descr="|u1"):
  buf = io.BytesIO()
  np.lib.format.write_array_header_1_0(
    buf, {"descr": descr, "fortran_order": False, "shape": shape}
  )
  return buf.getvalue()


def test_npz_members_are_checked_before_they_are_read(tmp_path):
  bomb, size = _deflated_zeros(_npy_header((400 << 20,)), 400)  # 400 MiB of zeros in ~400 KB
  path = _write_zip(tmp_path / "pressure.npz", [("pressure.npy", 8, bomb, size)])
  assert path.stat().st_size < 500_000
  archive = NpzArchive(path)
  assert archive.files == ["pressure"]
  _assert_refused(
    lambda: archive["pressure"],
    OversizeError,
    r"pressure\.npz: member 'pressure\.npy' needs 419,430,\d+ bytes, more than an archive of ",
  )
  # A header claiming more than its (stored, small) member holds; a declared size that deflate
  # could not reach; a compression method that is not read.
  header = _npy_header((BIG,), "<f8") + b"\0" * 64
  lying = zlib.compressobj(9, zlib.DEFLATED, -15)
  lying = lying.compress(header) + lying.flush()
  cases = [
    ("stored", 0, header, len(header), ValueError, r"its header declares a float64 array of shape"),
    ("ratio", 8, lying, 2**32 - 1, OversizeError, r"beyond deflate's 1032:1"),
    ("bzip2", 12, header, len(header), ValueError, r"compression method 12"),
  ]
  for name, method, payload, declared, error, match in cases:
    path = _write_zip(tmp_path / f"{name}.npz", [("a.npy", method, payload, declared)])
    with NpzArchive(path) as archive:
      _assert_refused(
        lambda: archive["a"], error, rf"{name}\.npz: (cannot read key 'a'|member).*{match}"
      )
  # What np.savez and np.savez_compressed write reads back exactly.
  arrays = {"a": np.arange(6.0).reshape(2, 3), "b": np.array([True, False]), "c": np.zeros((0, 4))}
  for save in (np.savez, np.savez_compressed):
    save(tmp_path / "ok.npz", **arrays)
    with NpzArchive(tmp_path / "ok.npz") as archive:
      assert archive.files == ["a", "b", "c"]
      for key, value in arrays.items():
        assert archive[key].dtype == value.dtype
        np.testing.assert_array_equal(archive[key], value)
  np.save(tmp_path / "plain.npy", np.zeros(3))
  with pytest.raises(ValueError, match=r"plain\.npy: a plain \.npy file, expected an \.npz"):
    NpzArchive(tmp_path / "plain.npy")


def test_body_model_files_cannot_make_the_loader_allocate(tmp_path):
  arrays = _smpl_arrays()
  with _fake_chumpy():
    obj = _smpl_pkl_dict(arrays)
    obj["J_regressor_prior"] = _Reduce(bytearray, (BIG,))  # a key the loader ignores
    path = _write(tmp_path / "SMPL_BIG.pkl", pickle.dumps(obj, protocol=2))
  _assert_refused(lambda: load_body_model(path), OversizeError, r"SMPL_BIG\.pkl: bytearray\(")
  obj["J_regressor_prior"] = None
  with _fake_chumpy():
    obj["J_regressor"] = sp.coo_matrix((24, BIG // 192))  # 24 x 2083333 float64: 400 MB dense
    path = _write(tmp_path / "SMPL_WIDE.pkl", pickle.dumps(obj, protocol=2))
  _assert_refused(
    lambda: load_body_model(path),
    OversizeError,
    r"SMPL_WIDE\.pkl: key 'J_regressor': a pickled coo",
  )
  # An .npz whose v_template is a zip bomb: refused before it is inflated.
  np.savez(tmp_path / "m.npz", **arrays)
  with zipfile.ZipFile(tmp_path / "m.npz") as z:
    members = [(i.filename, 0, z.read(i), i.file_size) for i in z.infolist()]
  bomb, size = _deflated_zeros(_npy_header((50 << 20, 1), "<f8"), 400)
  members = [m if m[0] != "v_template.npy" else (m[0], 8, bomb, size) for m in members]
  path = _write_zip(tmp_path / "bomb.npz", members)
  _assert_refused(lambda: load_body_model(path), OversizeError, r"bomb\.npz: member 'v_template")


def _pth(path, pickle_text: bytes, storage: bytes, method=0, declared=None):
  declared = len(storage) if declared is None else declared
  members = [
    ("archive/data.pkl", 0, pickle_text, len(pickle_text)),
    ("archive/byteorder", 0, b"little", 6),
    ("archive/data/0", method, storage, declared),
  ]
  return _write_zip(path, members)


def _views(numel, size, stride, count=1):
  """data.pkl (protocol-0 text) of a list of ``count`` tensors of ``size`` and ``stride``, all
  views of one FloatStorage of ``numel`` elements (the rebuild function, storage, size and stride
  come from the memo after the first)."""
  ints = lambda xs: b"(" + b"".join(b"I%d\n" % x for x in xs) + b"t"  # noqa: E731
  first = (
    b"ctorch._utils\n_rebuild_tensor_v2\np0\n("
    + b"(S'storage'\nctorch\nFloatStorage\nS'0'\nS'cpu'\nI%d\ntQp1\n" % numel
    + b"I0\n"
    + ints(size)
    + b"p2\n"
    + ints(stride)
    + b"p3\nI00\ntR"
  )
  return b"(" + first + b"g0\n(g1\nI0\ng2\ng3\nI00\ntR" * (count - 1) + b"l."


def test_pth_tensors_and_storages_are_checked_before_they_are_read(tmp_path):
  four = np.arange(4, dtype=np.float32).tobytes()
  ok = _pth(tmp_path / "ok.pth", _views(4, (2, 2), (2, 1), count=3), four)
  assert [a.tolist() for a in load_pth(ok)] == [[[0, 1], [2, 3]]] * 3
  zero = _pth(tmp_path / "zero.pth", _views(4, (10_000, 10_000), (0, 0)), four)
  assert zero.stat().st_size < 700
  _assert_refused(
    lambda: load_pth(zero),
    ValueError,
    r"zero\.pth: a tensor of size \(10000, 10000\), stride \(0, 0\) has 100,000,000 elements, "
    r"more than its storage's 4",
  )
  # 400 views of one 1 MiB storage: 400 MiB of copies from a 10 KB pickle.
  mib = bytes(1 << 20)
  many = _pth(tmp_path / "many.pth", _views(1 << 18, (1 << 18,), (1,), count=400), mib)
  _assert_refused(
    lambda: load_pth(many), OversizeError, r"many\.pth: a tensor of size \(262144,\) needs"
  )
  # A storage whose id claims 10**8 elements but whose member holds 16 bytes; a storage that is a
  # zip bomb.
  short = _pth(tmp_path / "short.pth", _views(BIG // 4, (2,), (1,)), four)
  _assert_refused(
    lambda: load_pth(short),
    ValueError,
    r"short\.pth: storage '0' holds 16 bytes, expected 100000000 x 4",
  )
  bomb, size = _deflated_zeros(b"", 400)
  boom = _pth(tmp_path / "boom.pth", _views(size // 4, (2,), (1,)), bomb, method=8, declared=size)
  _assert_refused(
    lambda: load_pth(boom), OversizeError, r"boom\.pth: member 'archive/data/0' needs"
  )


def test_state_dict_of_peels_the_first_wrapper_and_checks_names_and_tensors():
  w = np.zeros((2, 3), np.float32)
  wrappers = ("model_state_dict", "model")
  got = state_dict_of({"model": {"fc.weight": w}}, "ck.pth", wrappers=wrappers, wrapped="W")
  assert list(got) == ["fc.weight"] and got["fc.weight"] is w
  assert state_dict_of({"a": w}, "ck.pth", wrappers=wrappers, wrapped="W") == {"a": w}
  with pytest.raises(
    ValueError, match=r"ck\.pth: expected a torch state dict \(or W\), got dict \(empty\)"
  ):
    state_dict_of({"model": {}}, "ck.pth", wrappers=wrappers, wrapped="W")
  with pytest.raises(ValueError, match=r"ck\.pth: expected .* got list"):
    state_dict_of([w], "ck.pth", wrappers=wrappers, wrapped="W")
  with pytest.raises(ValueError, match=r"ck\.pth: .* but 'step' holds a int"):
    state_dict_of({"a": w, "step": 3}, "ck.pth", wrappers=wrappers, wrapped="W")


# --------------------------------------------------------------------------- amplification

# Seconds and traced bytes within which an amplifier is refused. Unrefused, the attacks below
# run for minutes and gigabytes; refused they take milliseconds quiet, and about 3 s under a
# line-coverage tracer on a loaded machine: the bound leaves room for both.
FAST, LEAN = 10.0, 100 << 20


def _shared_lists(levels, width=2, call=b"cbuiltins\nstr\n"):
  """Protocol-2 opcodes, by hand: ``levels`` nested lists, each holding the one below ``width``
  times (memo references, not copies), then ``call`` (a GLOBAL) of the top one. Each level is
  ~10 bytes of pickle; the top one's text is ``width ** levels`` copies of the bottom's."""
  out = b"\x80\x02" + call + b"]q\x000"  # the callable; L0 = [] into memo 0, popped
  for i in range(1, levels + 1):
    gets = (b"h" + bytes([i - 1])) * width  # BINGET the level below, width times
    out += b"](" + gets + b"eq" + bytes([i]) + b"0"  # APPENDS into a new list, BINPUT, POP
  return out + b"h" + bytes([levels]) + b"\x85R."  # (top,) then REDUCE, STOP


def _self_appended(levels):
  """A list appended to itself, then ``levels`` lists each holding the one below twice."""
  out = b"\x80\x02cbuiltins\nstr\n]q\x00h\x00a0"  # L0 = [L0]
  for i in range(1, levels + 1):
    out += b"](h" + bytes([i - 1]) + b"h" + bytes([i - 1]) + b"eq" + bytes([i]) + b"0"
  return out + b"h" + bytes([levels]) + b"\x85R."


def _assert_quickly_refused(fn, error, match):
  """``fn()`` raises ``error`` matching ``match`` within ``FAST`` seconds (timed untraced: tracing
  slows Python's allocations several times over) and ``LEAN`` traced bytes."""
  start = time.perf_counter()
  with pytest.raises(error, match=match):
    fn()
  seconds = time.perf_counter() - start
  assert seconds < FAST, f"refused after {seconds:.2f} s"
  e, peak = _traced_peak(fn)
  assert isinstance(e, error), repr(e)
  assert peak < LEAN, f"{peak:,} bytes allocated before {e!r}"


def _object_npy(path, payload: bytes):
  """An .npy whose header declares a 0-d object array (what np.save writes for a dict)."""
  with open(path, "wb") as f:
    np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
    f.write(payload)
  return path


def test_shared_lists_pickle_is_what_the_attack_was():
  # 5 levels, by the unrestricted unpickler: 2**5 empty lists in the text of str().
  data = _shared_lists(5)
  assert pickle.loads(data).count("[]") == 2**5
  assert len(_shared_lists(30)) < 330  # the reported attack: 268 bytes, 1.37 GB of text


@pytest.mark.parametrize(
  "data",
  [_shared_lists(30), _shared_lists(60), _shared_lists(30, width=8), _self_appended(40)],
  ids=["30-levels", "60-levels", "30-levels-8-wide", "self-appended"],
)
def test_str_of_shared_lists_is_refused_quickly_by_every_reader(data, tmp_path):
  match = r"refusing to unpickle str\(\) of a list"
  _assert_quickly_refused(
    lambda: safe_load_pickle(data, source="a.pkl"), UnsafePickleError, rf"^a\.pkl: {match}"
  )
  pkl = _write(tmp_path / "SMPL_NEUTRAL.pkl", data)  # convert-smpl
  _assert_quickly_refused(lambda: load_body_model(pkl), UnsafePickleError, match)
  npy = _object_npy(tmp_path / "smpl.npy", data)  # label-contacts, prepare
  _assert_quickly_refused(lambda: load_pickled_npy(npy), UnsafePickleError, rf"smpl\.npy: {match}")
  pth = _pth(tmp_path / "feature_hrnet.pth", data, b"")  # features --weights, import-torch
  _assert_quickly_refused(lambda: load_pth(pth), UnsafePickleError, rf"hrnet\.pth: {match}")


@pytest.mark.parametrize(
  "call, match",
  [
    (b"cbuiltins\nbytes\n", r"bytes\(a list"),
    (b"cbuiltins\nbytearray\n", r"bytearray\(a list"),
    (b"cbuiltins\nset\n", r"a list of 2 items as a dict key or set item"),
    (b"cbuiltins\ncomplex\n", r"complex\(a list"),
    (b"c_codecs\nencode\n", r"_codecs\.encode\(a list"),
    (b"cnumpy\ndtype\n", r"numpy\.dtype\(a list"),
    (b"c__builtin__\nunicode\n", r"str\(\) of a list"),
  ],
)
def test_no_allowed_callable_formats_or_iterates_shared_lists(call, match):
  _assert_quickly_refused(
    lambda: safe_load_pickle(_shared_lists(40, call=call), source="a.pkl"), UnsafePickleError, match
  )


def test_list_copies_are_charged():
  # list(L) of a 20,000-item list L, 4,000 times over by memo: 640 MB of copies from 64 KB.
  data = b"\x80\x02cbuiltins\nlist\nq\x01]q\x00(" + b"K\x01" * 20_000 + b"e0"
  data += b"(" + b"h\x01h\x00\x85R" * 4000 + b"l."
  assert len(data) < 70_000
  _assert_quickly_refused(
    lambda: safe_load_pickle(data, source="a.pkl"),
    OversizeError,
    r"^a\.pkl: a list of 20,000 needs 160,064 bytes, more than a pickle of",
  )


def test_every_opcode_is_charged_before_it_runs():
  # 200 KB of EMPTY_LIST and MEMOIZE: 100,000 lists and memo entries, 17.6 MB charged; refused
  # once the budget (8 MB + 32 bytes a byte of pickle) is spent, 82,000 lists in.
  data = b"\x80\x04" + b"]\x94" * 100_000 + b"."
  _assert_quickly_refused(
    lambda: safe_load_pickle(data, source="a.pkl"), OversizeError, r"^a\.pkl: what it builds needs"
  )


def test_keys_memo_indices_and_extensions_are_restricted():
  cases = {
    # {(1, 2): 0}: tuples hash recursively (a deep one overflows the C stack)
    b"\x80\x02}K\x01K\x02\x86K\x00s.": r"\(1, 2\) as a dict key",
    b"\x80\x02}}K\x00s.": r"a dict of 0 items as a dict key",
    b"\x80\x02\x8f(]\x90.": r"\[\] as a dict key or set item",
    b"\x80\x02(]\x91.": r"\[\] as a dict key or set item",
    b"\x80\x02}\x8a\x09" + bytes(8) + b"\x01K\x00s.": r"an int of 65 bits as a dict key",
    b"\x80\x02\x82\x01.": r"an extension code",
  }
  for data, match in cases.items():
    with pytest.raises(UnsafePickleError, match=match):
      safe_load_pickle(data, source="k.pkl")
  # Text memo indices: ints of any size, which can be made to collide in the memo dict.
  for data in (b"(lp4294967296\n.", b"(lp-1\n.", b"(lp1\ng" + b"9" * 30 + b"\n."):
    with pytest.raises(ValueError, match=r"k\.pkl: not a readable pickle: memo index"):
      safe_load_pickle(data, source="k.pkl")
  assert safe_load_pickle(b"(lp4294967295\ng4294967295\n.", source="k.pkl") == []


def test_deep_keys_and_object_array_chains_are_refused_without_a_crash(tmp_path):
  # A tuple 100,000 deep as a dict key (hashing it overflows the C stack); object arrays nested
  # directly in each other (freeing a chain 100,000 deep does; the checked depth is far less). A
  # subprocess keeps a regression from taking the session down.
  deep_key = b"\x80\x02}" + b")" + b"\x85" * 100_000 + b"K\x00s."
  (tmp_path / "key.pkl").write_bytes(deep_key)
  chain = np.empty(1, dtype=object)
  for _ in range(MAX_OBJECT_NESTING + 5):
    outer = np.empty(1, dtype=object)
    outer[0], chain = chain, outer
  (tmp_path / "chain.pkl").write_bytes(pickle.dumps(chain, protocol=2))
  ok = np.empty(1, dtype=object)
  for _ in range(MAX_OBJECT_NESTING - 1):
    outer = np.empty(1, dtype=object)
    outer[0], ok = ok, outer
  (tmp_path / "ok.pkl").write_bytes(pickle.dumps(ok, protocol=2))
  script = (
    "import sys\n"
    "from frappe_jax._pickle import safe_load_pickle\n"
    "for path in sys.argv[1:]:\n"
    "  try:\n"
    "    safe_load_pickle(open(path, 'rb').read(), source=path)\n"
    "    print('loaded', flush=True)\n"
    "  except ValueError as e:\n"
    "    print('refused', type(e).__name__, e, flush=True)\n"
  )
  paths = [str(tmp_path / n) for n in ("key.pkl", "chain.pkl", "ok.pkl")]
  run = subprocess.run([sys.executable, "-c", script, *paths], capture_output=True, text=True)
  assert run.returncode == 0, (run.returncode, run.stdout, run.stderr)
  lines = run.stdout.splitlines()
  assert "a tuple of 1 items as a dict key" in lines[0], lines
  assert f"object arrays nested {MAX_OBJECT_NESTING + 1} deep" in lines[1], lines
  assert lines[2] == "loaded", lines


def test_pickled_values_become_arrays_only_when_they_are_arrays(tmp_path):
  # np.asarray of 40 levels of [x, x] would be 2**40 elements: the consumers refuse lists.
  nested = _shared_lists(40, call=b"cbuiltins\nlist\n")
  assert len(safe_load_pickle(nested, source="a.pkl")) == 2
  assert plain_array(np.float32(2), "x").dtype == np.float32
  with pytest.raises(ValueError, match=r"^x: holds a list of 2 items, expected an array"):
    plain_array(safe_load_pickle(nested, source="a.pkl"), "x")
  with pytest.raises(ValueError, match=r"^x: holds an array of Python objects"):
    plain_array(np.array([None]), "x")
  arrays = _smpl_arrays()
  body = pickle.dumps({**arrays, "v_template": "NESTED"}, protocol=2)
  body = body.replace(b"X\x06\x00\x00\x00NESTED", nested[2:-1])
  path = _write(tmp_path / "SMPL_LISTS.pkl", body)
  _assert_quickly_refused(
    lambda: load_body_model(path), ValueError, r"SMPL_LISTS\.pkl: key 'v_template': holds a list"
  )
  with _fake_chumpy():
    chumpy_list = pickle.dumps({"x": _FakeCh([1.0, 2.0])}, protocol=2)
  with pytest.raises(ValueError, match=r"chumpy\.ch\.Ch object: holds \[1\.0, 2\.0\], expected an"):
    np.asarray(safe_load_pickle(chumpy_list, source="c.pkl")["x"])


# --------------------------------------------------------------------------- zero-size items


def _npy(path, descr, shape, payload=b"\0" * 8):
  with open(path, "wb") as f:
    np.lib.format.write_array_header_1_0(
      f, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    f.write(payload)
  return path


@pytest.mark.parametrize("descr", ["|S0", "|V0", "<U0", [("a", "|S0")]])
def test_zero_size_dtypes_are_refused(descr, tmp_path):
  # '|S0' of shape (10**12,): 128 bytes that passed the size check (0 bytes of data) and ended
  # in "Unable to allocate 931. GiB" at the first conversion.
  path = _npy(tmp_path / "smpl.npy", descr, (10**12,), b"")
  assert path.stat().st_size == 128
  for read in (load_pickled_npy, load_npy):
    _assert_quickly_refused(
      lambda read=read: read(path), ValueError, r"smpl\.npy: not a readable .npy file: .*no size"
    )
  _write_zip(tmp_path / "p.npz", [("pressure.npy", 0, path.read_bytes(), 128)])
  with NpzArchive(tmp_path / "p.npz") as archive:
    _assert_quickly_refused(lambda: archive["pressure"], ValueError, r"p\.npz: .*have no size")
  # A pickled array of them: numpy's own state for it holds 0 bytes of data.
  state = _Reduce(_RECONSTRUCT, (np.ndarray, (0,), b"b"), (1, (10**12,), np.dtype("S0"), 0, b""))
  with pytest.raises(ValueError, match=r"s\.pkl: .*zero-size dtype"):
    safe_load_pickle(pickle.dumps(state, 2), source="s.pkl")


def test_npy_header_larger_than_the_file_is_refused_before_allocating(tmp_path):
  path = _npy(tmp_path / "keypoints.npy", "<f8", (10**6, 10**6))
  message = (
    r"keypoints\.npy: not a readable \.npy file: its header declares a float64 array of shape "
    r"\(1000000, 1000000\) \(8,000,000,000,000 bytes\) but only 8 bytes follow it"
  )
  for read in (load_pickled_npy, load_npy):
    _assert_quickly_refused(lambda read=read: read(path), BadFileError, message)
  negative = _npy(tmp_path / "neg.npy", "<f8", (-1, 8))
  with pytest.raises(ValueError, match=r"neg\.npy: .*declares shape \(-1, 8\)"):
    load_npy(negative)
  np.save(tmp_path / "objects.npy", np.array([{"a": 1}]), allow_pickle=True)
  with pytest.raises(ValueError, match=r"objects\.npy: field 'boxes': it holds Python objects"):
    load_npy(tmp_path / "objects.npy", field="boxes")
  np.save(tmp_path / "ok.npy", np.arange(6.0).reshape(2, 3))
  np.testing.assert_array_equal(load_npy(tmp_path / "ok.npy"), np.arange(6.0).reshape(2, 3))


@pytest.mark.parametrize(
  "shape", ["(" + "-" * 3000 + "1,)", "[" * 3000], ids=["deep-unary", "unclosed"]
)
def test_npy_headers_that_break_the_parser_name_the_file(shape, tmp_path):
  # numpy parses a header with ast.literal_eval: RecursionError and tokenize's TokenError escape.
  text = ("{'descr': '<f8', 'fortran_order': False, 'shape': " + shape + "}").encode()
  path = _write(
    tmp_path / "keypoints.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text
  )
  for read in (load_pickled_npy, load_npy):
    with pytest.raises(BadFileError, match=r"keypoints\.npy: not a readable \.npy file"):
      read(path)
