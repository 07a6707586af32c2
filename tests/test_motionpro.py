"""The MotionPRO reader (frappe_jax.data.motionpro) and torch-free ``.pth`` reading (load_pth).

Raw datasets are written here with NumPy in the layout of docs/data.md#layout; the ``.pth`` fixtures
in tests/data/ were written once with torch (tests/data/make_pth_fixtures.py) and are read with
torch made unimportable.
"""

import builtins
import contextlib
import json
import os
import pathlib
import pickle
import shutil
import signal
import sys
import zipfile

import jax
import numpy as np
import pytest

from frappe_jax import mat
from frappe_jax._pickle import (
  NpzArchive,
  UnsafePickleError,
  load_pickled_npy,
  load_pth,
  read_json_object,
)
from frappe_jax.body import joints_only, load_body_model
from frappe_jax.data import (
  CONTACT_JOINTS,
  SequencePath,
  detect_layout,
  find_sequences,
  layout_of,
  read_recording,
  read_sequence,
  split_subjects,
)
from frappe_jax.render.camera import camera_to_json, default_camera, look_at

DATA = pathlib.Path(__file__).resolve().parent / "data"
GEOMETRY = mat.centered_geometry(8, 6, 0.1, name="test_8x6")
PAD = 16  # every generated sequence is at most this long: one compile of the joints function
FEATURE_DIM = 16


def pth_features() -> np.ndarray:
  """The closed-form values of tests/data/feature_hrnet_8x16.pth."""
  return (np.arange(128, dtype=np.float32).reshape(8, 16) * 0.25 - 3).astype(np.float32)


_joints = jax.jit(joints_only)


def fk_joints(model, betas, theta, transl) -> np.ndarray:
  """``(T, 24, 3)`` joints of the built-in model, T <= PAD, through one compiled program."""
  n = theta.shape[0]
  pad = ((0, PAD - n),)
  theta, transl = np.pad(theta, pad + ((0, 0), (0, 0))), np.pad(transl, pad + ((0, 0),))
  out = _joints(model, betas, theta, transl)
  return np.array(out[:n])


def write_sequence(
  folder,
  model,
  *,
  frames=8,
  seed=0,
  features="npy",
  subject_mass=None,
  camera=None,
  betas_len=10,
  contact_k=10,
):
  """Write one raw sequence; returns the arrays written (theta assembled as the reader will)."""
  folder = pathlib.Path(folder)
  folder.mkdir(parents=True, exist_ok=True)
  rng = np.random.default_rng(seed)
  t = frames
  pressure = rng.integers(0, 256, (t, *GEOMETRY.shape), dtype=np.uint8)
  np.savez_compressed(folder / "pressure.npz", pressure=pressure)
  betas = (rng.normal(size=betas_len) * 0.5).astype(np.float32)
  theta = (rng.normal(size=(t, 24, 3)) * 0.3).astype(np.float32)
  theta[:, 0] += np.array([np.pi / 2, 0.0, 0.0], np.float32)
  transl = (rng.normal(size=(t, 3)) * 0.2).astype(np.float32)
  smpl = {
    "betas": betas,
    "body_pose": theta[:, 1:].reshape(t, 69),
    "global_orient": theta[:, 0],
    "transl": transl,
  }
  np.save(folder / "smpl.npy", smpl, allow_pickle=True)  # a 0-d object array, as released
  keypoints = fk_joints(model, betas[:10], theta, transl)
  np.save(folder / "keypoints.npy", keypoints)
  contact = rng.integers(0, 2, (t, contact_k)).astype(np.int64)
  np.save(folder / "contact.npy", contact)
  feats = None
  if features == "npy":
    feats = rng.normal(size=(t, FEATURE_DIM)).astype(np.float32)
    np.save(folder / "feature_hrnet.npy", feats)
  elif features == "pth":
    assert t == 8
    shutil.copy(DATA / "feature_hrnet_8x16.pth", folder / "feature_hrnet.pth")
    feats = pth_features()
  if subject_mass is not None:
    (folder / "subject.json").write_text(json.dumps({"mass": subject_mass, "stature": 1.7}))
  if camera is not None:
    (folder / "camera.json").write_text(json.dumps(camera_to_json(camera)))
  return {
    "pressure": pressure,
    "betas": betas[:10],
    "theta": theta,
    "transl": transl,
    "keypoints": keypoints,
    "contact": contact,
    "features": feats,
  }


class _RunsCommand:
  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def no_torch(monkeypatch):
  """Make ``import torch`` fail, proving the readers never need it."""
  real_import = builtins.__import__

  def guarded(name, *args, **kwargs):
    if name == "torch" or name.startswith("torch."):
      raise ImportError(f"torch is blocked in this test ({name})")
    return real_import(name, *args, **kwargs)

  for name in [m for m in sys.modules if m == "torch" or m.startswith("torch.")]:
    monkeypatch.delitem(sys.modules, name)
  monkeypatch.setitem(sys.modules, "torch", None)
  monkeypatch.setattr(builtins, "__import__", guarded)
  with pytest.raises(ImportError):
    import torch  # noqa: F401
  return None


@pytest.fixture
def seq_dir(tmp_path, builtin_model):
  folder = tmp_path / "S01" / "20240101" / "walk"
  written = write_sequence(folder, builtin_model, features="pth")
  return folder, written


# --------------------------------------------------------------------------- .pth without torch


def test_pth_fixture_reads_without_torch(no_torch):
  a = load_pth(DATA / "feature_hrnet_8x16.pth")
  assert a.dtype == np.float32 and a.shape == (8, 16)
  np.testing.assert_array_equal(a, pth_features())
  assert a[2, 3] == 0.25 * 35 - 3


def test_pth_honours_stride_offset_and_dtype(no_torch):
  d = load_pth(DATA / "strided.pth")
  base = np.arange(24, dtype=np.float64).reshape(4, 6)
  np.testing.assert_array_equal(d["t"], base.T)
  np.testing.assert_array_equal(d["col"], base[1:3, 2])
  assert d["ids"].dtype == np.int64 and d["ids"].tolist() == [5, -1, 7]
  assert d["t"].flags.c_contiguous and d["t"].flags.writeable


def _pth_zip(path, pkl: bytes, storage: bytes):
  with zipfile.ZipFile(path, "w") as z:
    z.writestr("archive/data.pkl", pkl)
    z.writestr("archive/byteorder", "little")
    z.writestr("archive/data/0", storage)
  return path


def _tensor_pickle(size, stride, offset=0, numel=4, storage="FloatStorage"):
  # Protocol-0 text of torch._utils._rebuild_tensor_v2(storage, offset, size, stride, False),
  # the storage a persistent id ('storage', torch.<storage>, '0', 'cpu', numel) (BINPERSID).
  ints = lambda xs: b"(" + b"".join(b"I%d\n" % x for x in xs) + b"t"  # noqa: E731
  return (
    b"ctorch._utils\n_rebuild_tensor_v2\n("
    + b"(S'storage'\nctorch\n"
    + storage.encode()
    + b"\nS'0'\nS'cpu'\nI%d\ntQ" % numel
    + b"I%d\n" % offset
    + ints(size)
    + ints(stride)
    + b"I00\ntR."
  )


def test_pth_hand_made_tensor_and_bounds(tmp_path, no_torch):
  storage = np.arange(4, dtype=np.float32).tobytes()
  ok = _pth_zip(tmp_path / "ok.pth", _tensor_pickle((2, 2), (1, 2)), storage)
  np.testing.assert_array_equal(load_pth(ok), [[0, 2], [1, 3]])
  off = _pth_zip(tmp_path / "off.pth", _tensor_pickle((2,), (2,), offset=1), storage)
  np.testing.assert_array_equal(load_pth(off), [1, 3])
  # A view reaching element 4 of a 4-element storage would read beyond the buffer.
  bad = _pth_zip(tmp_path / "oob.pth", _tensor_pickle((2, 2), (3, 1)), storage)
  with pytest.raises(ValueError, match=r"oob\.pth: .*reaches element 4 of a storage holding 4"):
    load_pth(bad)
  short = _pth_zip(tmp_path / "short.pth", _tensor_pickle((2,), (1,), numel=8), storage)
  with pytest.raises(ValueError, match=r"short\.pth: .*storage '0' holds 16 bytes, expected 8"):
    load_pth(short)
  neg = _pth_zip(tmp_path / "neg.pth", _tensor_pickle((2,), (-1,)), storage)
  with pytest.raises(ValueError, match=r"neg\.pth: .*stride is \(-1,\)"):
    load_pth(neg)
  other = _pth_zip(tmp_path / "t.pth", _tensor_pickle((2,), (1,), storage="TypedStorage"), storage)
  with pytest.raises(UnsafePickleError, match=r"t\.pth: refusing .*torch\.TypedStorage"):
    load_pth(other)


def test_pth_not_a_zip_is_a_clear_error(tmp_path, no_torch):
  path = tmp_path / "legacy.pth"
  path.write_bytes(pickle.dumps({"a": 1}))
  with pytest.raises(ValueError, match=r"legacy\.pth: not a torch zip \.pth file"):
    load_pth(path)
  cut = tmp_path / "cut.pth"
  cut.write_bytes((DATA / "feature_hrnet_8x16.pth").read_bytes()[:900])
  with pytest.raises(ValueError, match=r"cut\.pth"):
    load_pth(cut)


def test_malicious_pth_is_refused_and_runs_nothing(tmp_path, monkeypatch, no_torch, seq_dir):
  monkeypatch.chdir(tmp_path)  # the payload would touch frappe_pth_pwned in the working directory
  payload = zipfile.ZipFile(DATA / "malicious.pth").read("malicious/data.pkl")
  assert b"os\nsystem" in payload and b"touch frappe_pth_pwned" in payload
  with pytest.raises(UnsafePickleError, match=r"malicious\.pth: refusing .*'os\.system'"):
    load_pth(DATA / "malicious.pth")
  folder, _ = seq_dir
  shutil.copy(DATA / "malicious.pth", folder / "feature_hrnet.pth")
  with pytest.raises(UnsafePickleError, match=r"feature_hrnet\.pth: refusing .*system"):
    read_sequence(folder, geometry=GEOMETRY)
  assert not (tmp_path / "frappe_pth_pwned").exists()


# --------------------------------------------------------------------------- reader


def test_read_sequence_round_trip(seq_dir, no_torch):
  folder, w = seq_dir
  s = read_sequence(folder, geometry=GEOMETRY)
  assert (s.path.subject, s.path.date, s.path.motion) == ("S01", "20240101", "walk")
  assert s.pressure.dtype == np.uint8 and s.num_frames == 8
  np.testing.assert_array_equal(s.pressure, w["pressure"])
  np.testing.assert_array_equal(s.theta, w["theta"])
  np.testing.assert_array_equal(s.transl, w["transl"])
  np.testing.assert_array_equal(s.betas, w["betas"])
  np.testing.assert_array_equal(s.keypoints, w["keypoints"])
  assert s.contact.dtype == np.float32 and s.contact.shape == (8, 10)
  np.testing.assert_array_equal(s.contact, w["contact"])
  np.testing.assert_array_equal(s.image_features, pth_features())
  assert s.frames is None and s.subject_info is None and not s.repaired
  np.testing.assert_allclose(s.camera.R, default_camera().R)
  np.testing.assert_allclose(s.camera.T, [0.0, 1.0, 3.5], atol=1e-6)  # -R (0, -3.5, 1)


def test_optional_files_and_contact_layouts(tmp_path, builtin_model):
  cam = look_at((1.0, -3.0, 1.2), (0.0, 0.0, 1.0), width=64, height=48)
  folder = tmp_path / "S02" / "d" / "jump"
  w = write_sequence(
    folder, builtin_model, frames=6, seed=3, subject_mass=71.5, camera=cam, contact_k=24
  )
  frames = np.arange(6 * 5 * 4, dtype=np.uint8).reshape(6, 5, 4)
  np.save(folder / "frames.npy", frames)
  s = read_sequence(folder, geometry=GEOMETRY)
  np.testing.assert_array_equal(s.contact, w["contact"][:, list(CONTACT_JOINTS)])
  np.testing.assert_array_equal(s.frames, frames)
  np.testing.assert_array_equal(s.image_features, w["features"])
  assert s.subject_info == {"mass": 71.5, "stature": 1.7}
  np.testing.assert_allclose(s.camera.R, cam.R, atol=1e-6)
  assert (s.camera.width, s.camera.height) == (64, 48)
  for dtype in (bool, np.float64, np.uint8):
    np.save(folder / "contact.npy", w["contact"].astype(dtype))
    c = read_sequence(folder, geometry=GEOMETRY).contact
    np.testing.assert_array_equal(c, w["contact"][:, list(CONTACT_JOINTS)])


def test_long_betas_are_truncated_with_a_warning(tmp_path, builtin_model):
  folder = tmp_path / "S03" / "d" / "sit"
  w = write_sequence(folder, builtin_model, betas_len=16)
  with pytest.warns(UserWarning, match=r"smpl\.npy: field 'betas' holds 16 .* first 10"):
    s = read_sequence(folder, geometry=GEOMETRY)
  np.testing.assert_array_equal(s.betas, w["betas"])


def test_one_short_streams_need_a_repair(seq_dir):
  """smpl.npy, keypoints.npy and contact.npy one frame short of pressure.npz (8 frames) and the
  8-frame features: drop-last pairs pressure f with pose f and drops the last frame of the
  full-length streams, duplicate-first duplicates pose frame 0."""
  folder, w = seq_dir
  theta, transl = w["theta"][:7], w["transl"][:7]
  smpl = {
    "betas": w["betas"],
    "body_pose": theta[:, 1:].reshape(7, 69),
    "global_orient": theta[:, 0],
    "transl": transl,
  }
  np.save(folder / "smpl.npy", smpl, allow_pickle=True)
  np.save(folder / "keypoints.npy", w["keypoints"][:7])
  np.save(folder / "contact.npy", w["contact"][:7])
  with pytest.raises(
    ValueError,
    match=r"smpl\.npy has 7 frames but .*pressure\.npz has 8: the release's known off-by-one; "
    r"pass repair='drop-last' .*training reader.* repair='duplicate-first' .*contact-label",
  ):
    read_sequence(folder, geometry=GEOMETRY)

  s = read_sequence(folder, geometry=GEOMETRY, repair="drop-last")
  assert s.repaired and s.num_frames == 7
  np.testing.assert_array_equal(s.pressure, w["pressure"][:7])
  np.testing.assert_array_equal(s.theta, theta)
  np.testing.assert_array_equal(s.transl, transl)
  np.testing.assert_array_equal(s.keypoints, w["keypoints"][:7])
  np.testing.assert_array_equal(s.contact, w["contact"][:7])
  np.testing.assert_array_equal(s.image_features, pth_features()[:7])

  s = read_sequence(folder, geometry=GEOMETRY, repair="duplicate-first")
  assert s.repaired and s.num_frames == 8
  np.testing.assert_array_equal(s.pressure, w["pressure"])
  np.testing.assert_array_equal(s.theta, theta[[0, 0, 1, 2, 3, 4, 5, 6]])
  np.testing.assert_array_equal(s.keypoints[:2], w["keypoints"][[0, 0]])
  np.testing.assert_array_equal(s.contact[1:], w["contact"][:7])
  np.testing.assert_array_equal(s.image_features, pth_features())

  # A full-length contact.npy (the release's contact script writes one row per pressure frame)
  # loses its last row under drop-last like the pressure.
  np.save(folder / "contact.npy", w["contact"])
  s = read_sequence(folder, geometry=GEOMETRY, repair="drop-last")
  np.testing.assert_array_equal(s.contact, w["contact"][:7])
  # drop-last only applies to a one-short fit: a short keypoints.npy under a full fit is an error.
  np.save(folder / "smpl.npy", {**smpl, **_full_smpl(w)}, allow_pickle=True)
  with pytest.raises(ValueError, match=r"keypoints\.npy has 7 frames.*drop-last' applies when"):
    read_sequence(folder, geometry=GEOMETRY, repair="drop-last")
  with pytest.raises(ValueError, match="repair must be one of"):
    read_sequence(folder, geometry=GEOMETRY, repair="drop-first")


def _full_smpl(w):
  return {
    "betas": w["betas"],
    "body_pose": w["theta"][:, 1:].reshape(-1, 69),
    "global_orient": w["theta"][:, 0],
    "transl": w["transl"],
  }


def test_keypoints_and_contact_are_optional(seq_dir):
  folder, w = seq_dir
  (folder / "keypoints.npy").unlink()
  (folder / "contact.npy").unlink()
  s = read_sequence(folder, geometry=GEOMETRY)
  assert s.keypoints is None and s.contact is None
  np.testing.assert_array_equal(s.theta, w["theta"])


def test_read_recording_needs_only_pressure(seq_dir, tmp_path):
  folder, w = seq_dir
  rec = read_recording(folder, geometry=GEOMETRY)
  np.testing.assert_array_equal(rec.pressure, w["pressure"])
  np.testing.assert_array_equal(rec.betas, w["betas"])
  assert rec.betas_file.name == "smpl.npy" and rec.feature_file.name == "feature_hrnet.pth"
  (folder / "subject.json").write_text(json.dumps({"betas": [0.5] * 10 + [9.0], "mass": 70}))
  with pytest.warns(UserWarning, match=r"subject\.json: field 'betas' holds 11"):
    rec = read_recording(folder, geometry=GEOMETRY)
  np.testing.assert_array_equal(rec.betas, np.full(10, 0.5, np.float32))
  bare = tmp_path / "bare"
  bare.mkdir()
  (bare / "pressure.npz").write_bytes((folder / "pressure.npz").read_bytes())
  rec = read_recording(bare, geometry=GEOMETRY)
  assert rec.betas is None and rec.image_features is None and rec.frames is None
  np.save(bare / "feature_hrnet.npy", np.zeros((5, 4), np.float32))
  with pytest.raises(ValueError, match=r"feature_hrnet\.npy has 5 frames but .*has 8"):
    read_recording(bare, geometry=GEOMETRY)
  (bare / "feature_hrnet.npy").unlink()
  for bad, pattern in (
    (np.full((8, 8, 6), np.nan), r"field 'pressure' contains NaN"),
    (np.full((8, 8, 6), -1.0), r"field 'pressure' must hold uint8 readings 0\.\.255.*-1"),
  ):
    np.savez(bare / "pressure.npz", pressure=bad)
    with pytest.raises(ValueError, match=r"bare/pressure\.npz: " + pattern):
      read_recording(bare, geometry=GEOMETRY)
  (bare / "pressure.npz").unlink()
  with pytest.raises(ValueError, match=r"pressure\.npz: missing"):
    read_recording(bare, geometry=GEOMETRY)


def _bad(folder, w):
  """(description, mutate(folder), error pattern) for each bad input; each names file and field."""
  nan_pose = w["theta"][:, 1:].reshape(8, 69).copy()
  nan_pose[3, 5] = np.nan
  smpl = {
    "betas": w["betas"],
    "body_pose": w["theta"][:, 1:].reshape(8, 69),
    "global_orient": w["theta"][:, 0],
    "transl": w["transl"],
  }
  raw = (folder / "pressure.npz").read_bytes()
  return [
    (
      "truncated npz",
      lambda: (folder / "pressure.npz").write_bytes(raw[: len(raw) // 2]),
      r"pressure\.npz: not a readable \.npz archive",
    ),
    (
      "npz key",
      lambda: np.savez(folder / "pressure.npz", pressur=w["pressure"]),
      r"pressure\.npz: missing key 'pressure' \(found pressur\)",
    ),
    (
      "smpl key",
      lambda: np.save(folder / "smpl.npy", {k: v for k, v in smpl.items() if k != "transl"}),
      r"smpl\.npy: missing key 'transl'",
    ),
    (
      "NaN",
      lambda: np.save(folder / "smpl.npy", {**smpl, "body_pose": nan_pose}),
      r"smpl\.npy: field 'body_pose' contains NaN or inf \(first at index 3\)",
    ),
    (
      "keypoint frames",
      lambda: np.save(folder / "keypoints.npy", w["keypoints"][:5]),
      r"keypoints\.npy has 5 frames but .*pressure\.npz has 8",
    ),
    (
      "contact frames",
      lambda: np.save(folder / "contact.npy", w["contact"][:7]),
      r"contact\.npy has 7 frames but .*pressure\.npz has 8: the release's known off-by-one",
    ),
    (
      "feature frames",
      lambda: np.save(folder / "feature_hrnet.npy", np.zeros((9, 4), np.float32)),
      r"feature_hrnet\.npy has 9 frames but .*pressure\.npz has 8; every stream",
    ),
    (
      "mat shape",
      lambda: np.savez(folder / "pressure.npz", pressure=np.zeros((8, 6, 8), np.uint8)),
      r"pressure\.npz: field 'pressure': pressure frames are 6x8 \(rows x cols\) \(transposed\?\) "
      r"but mat geometry 'test_8x6' has 8x6",
    ),
    (
      "contact K",
      lambda: np.save(folder / "contact.npy", np.zeros((8, 7), np.int8)),
      r"contact\.npy: field 'contact' has shape \(8, 7\), expected \(T, 10\)",
    ),
    (
      "contact value",
      lambda: np.save(folder / "contact.npy", np.full((8, 10), 0.5)),
      r"contact\.npy: field 'contact' must hold only 0 and 1, found 0\.5 at frame 0, column 0",
    ),
    (
      "keypoint shape",
      lambda: np.save(folder / "keypoints.npy", np.zeros((8, 17, 3))),
      r"keypoints\.npy: field 'keypoints' has shape \(8, 17, 3\), expected \(T, J, 3\) with J >= "
      r"22",
    ),
    (
      "pose shape",
      lambda: np.save(folder / "smpl.npy", {**smpl, "body_pose": np.zeros((8, 63))}),
      r"smpl\.npy: field 'body_pose' has shape \(8, 63\)",
    ),
    ("missing file", lambda: (folder / "smpl.npy").unlink(), r"smpl\.npy: missing"),
  ]


@pytest.mark.parametrize("case", range(13))
def test_bad_inputs_name_file_and_field(seq_dir, case):
  folder, w = seq_dir
  if case >= 6:  # these cases exercise the .npy feature path, the others the committed .pth
    (folder / "feature_hrnet.pth").unlink()
    np.save(folder / "feature_hrnet.npy", np.zeros((8, 4), np.float32))
  cases = _bad(folder, w)
  assert len(cases) == 13
  _, mutate, pattern = cases[case]
  mutate()
  with pytest.raises(ValueError, match=pattern):
    read_sequence(folder, geometry=GEOMETRY)


def test_malicious_smpl_npy_is_refused_and_runs_nothing(seq_dir, tmp_path):
  folder, _ = seq_dir
  marker = tmp_path / "smpl_pwned"
  payload = pickle.dumps({"betas": _RunsCommand(marker)}, protocol=2)
  with open(folder / "smpl.npy", "wb") as f:
    np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
    f.write(payload)
  with pytest.raises(UnsafePickleError, match=r"smpl\.npy: refusing to unpickle .*system"):
    read_sequence(folder, geometry=GEOMETRY)
  assert not marker.exists()
  pickle.loads(payload)  # the same bytes through an unrestricted unpickler do run the command
  assert marker.exists()


def test_find_sequences_is_sorted_and_named(tmp_path, builtin_model):
  for sub, motion in (("S2", "b"), ("S1", "z"), ("S1", "a")):
    write_sequence(tmp_path / sub / "0729" / motion, builtin_model, frames=2, features=None)
  (tmp_path / "S1" / "0729" / "notes").mkdir()
  (tmp_path / ".hidden" / "x" / "y").mkdir(parents=True)
  (tmp_path / ".hidden" / "x" / "y" / "pressure.npz").write_bytes(b"")
  found = find_sequences(tmp_path)
  assert [s.name for s in found] == ["S1/0729/a", "S1/0729/z", "S2/0729/b"]
  assert found[2] == SequencePath(tmp_path / "S2" / "0729" / "b", "S2/0729/b", "S2", "0729", "b")
  # Forced the other way, the dates become the participant.
  forced = find_sequences(tmp_path, "date/subject/motion")
  assert [(s.subject, s.date) for s in forced] == [("0729", "S1")] * 2 + [("0729", "S2")]
  with pytest.raises(ValueError, match="not a directory"):
    find_sequences(tmp_path / "nope")
  with pytest.raises(ValueError, match="layout must be one of"):
    find_sequences(tmp_path, "motion/subject")


def test_layout_is_decided_from_the_names():
  # The release as the authors' config points at it: <date>/<subject>/<motion>.
  release = ["0729/csy/walk", "0729/lj/squat", "0801/csy/run", "0801/wz/walk"]
  layout, why = detect_layout(release)
  assert layout == "date/subject/motion"
  assert "level 1 names are dates (0729, 0801)" in why and "(csy, lj, wz)" in why
  layout, why = detect_layout(["S01/20240729/walk", "S02/2024-07-30/walk"])
  assert layout == "subject/date/motion" and "level 2 names are dates" in why
  # Two levels: no date level, the first is the participant.
  assert detect_layout(["S01/walk", "S02/walk"])[0] == "subject/date/motion"
  for names, what in (
    (["S01/synth/walk", "S02/synth/walk"], "neither looks like dates"),
    (["0729/0801/walk"], "both look like dates"),
    (["0729/csy/walk", "lab/csy/run"], "neither looks like dates"),  # one odd name: no date level
  ):
    with pytest.raises(
      ValueError, match=what + r".*choose layout 'subject/date/motion' or 'date/subject/motion'"
    ):
      detect_layout(names)


def test_the_generators_tree_needs_no_dates(tmp_path, builtin_model):
  write_sequence(tmp_path / "S01" / "synth" / "walk", builtin_model, frames=2, features=None)
  with pytest.raises(ValueError, match="neither looks like dates"):
    find_sequences(tmp_path)
  (tmp_path / "frappe_synthetic.json").write_text("{}")
  assert layout_of(tmp_path, ["S01/synth/walk"])[0] == "subject/date/motion"
  assert find_sequences(tmp_path)[0].subject == "S01"


def test_the_split_follows_the_participant_on_both_layouts(tmp_path, builtin_model):
  """Six participants, one of them (the validation one) recorded on two dates: whatever the
  layout, all of their sequences share one split, and the split is 5 : 1 by participant."""
  people = ["p1", "p2", "p3", "p4", "p5", "p6"]
  recordings = [(person, "0729") for person in people] + [("p6", "0801")]
  for order in ("subject/date/motion", "date/subject/motion"):
    root = tmp_path / order.replace("/", "_")
    for i, (person, date) in enumerate(recordings):
      parts = (person, date) if order == "subject/date/motion" else (date, person)
      write_sequence(root.joinpath(*parts, "walk"), builtin_model, frames=2, seed=i, features=None)
    found = find_sequences(root)  # auto
    assert {s.subject for s in found} == set(people)
    split = split_subjects(s.subject for s in found)
    sets = {name: {split[s.subject] for s in found if s.subject == name} for name in people}
    assert sets == {**{p: {"train"} for p in people[:5]}, "p6": {"val"}}, order
    assert sorted(s.date for s in found if s.subject == "p6") == ["0729", "0801"]
    # Read with the wrong layout, the dates would be the "participants": p6 in both sets.
    wrong = "date/subject/motion" if order == "subject/date/motion" else "subject/date/motion"
    assert {s.subject for s in find_sequences(root, wrong)} == {"0729", "0801"}


def test_split_is_five_to_one_by_participant():
  subjects = [f"P{i:02d}" for i in range(12)]
  split = split_subjects(subjects[::-1] + subjects)  # order and repeats do not matter
  assert [s for s in subjects if split[s] == "val"] == ["P05", "P11"]
  assert split_subjects(["b", "a", "c"]) == {"a": "train", "b": "train", "c": "val"}
  assert split_subjects(["only"]) == {"only": "train"}
  with pytest.raises(ValueError, match="val_every"):
    split_subjects(subjects, val_every=1)


def test_huge_npy_header_is_a_clean_error(seq_dir):
  folder, _ = seq_dir
  with open(folder / "keypoints.npy", "wb") as f:  # 576 TB claimed, 72 bytes held
    header = {"descr": "<f8", "fortran_order": False, "shape": (10**12, 24, 3)}
    np.lib.format.write_array_header_1_0(f, header)
    f.write(np.zeros(9).tobytes())
  with pytest.raises(
    ValueError,
    match=r"keypoints\.npy: field 'keypoints': not a readable \.npy file: its header declares a "
    r"float64 array of shape \(1000000000000, 24, 3\) \(576,000,000,000,000 bytes\) but only 72",
  ):
    read_sequence(folder, geometry=GEOMETRY)


@contextlib.contextmanager
def _deadline(seconds):
  """Raise TimeoutError in the block after ``seconds`` (a reader blocked on a FIFO would hang the
  test session instead of failing it)."""

  def expire(*_):
    raise TimeoutError(f"still blocked after {seconds} s")

  previous = signal.signal(signal.SIGALRM, expire)
  signal.alarm(seconds)
  try:
    yield
  finally:
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def test_fifos_are_refused_not_read(seq_dir, tmp_path):
  folder, _ = seq_dir
  (folder / "feature_hrnet.pth").unlink()
  os.mkfifo(folder / "feature_hrnet.pth")
  with _deadline(20):
    with pytest.raises(ValueError, match=r"feature_hrnet\.pth: not a regular file"):
      read_sequence(folder, geometry=GEOMETRY)
    fifo = folder / "feature_hrnet.pth"
    for read in (load_pth, load_pickled_npy, NpzArchive, load_body_model, read_json_object):
      with pytest.raises(ValueError, match=r"feature_hrnet\.pth: is a FIFO, not a regular file"):
        read(fifo)
    (folder / "feature_hrnet.pth").unlink()
    os.mkfifo(folder / "contact.npy.fifo")
    (folder / "contact.npy").unlink()
    (folder / "contact.npy").symlink_to(folder / "contact.npy.fifo")
    with pytest.raises(ValueError, match=r"contact\.npy: not a regular file"):
      read_sequence(folder, geometry=GEOMETRY)
  with pytest.raises(ValueError, match=r"is a directory, not a regular file"):
    load_pickled_npy(tmp_path)


def test_symlinked_folders_are_followed_once(tmp_path, builtin_model):
  root, elsewhere = tmp_path / "root", tmp_path / "elsewhere"
  write_sequence(root / "S1" / "day" / "a", builtin_model, features=None)
  write_sequence(elsewhere / "S2" / "day" / "b", builtin_model, features=None)
  (root / "S2").symlink_to(elsewhere / "S2", target_is_directory=True)  # a linked subject
  (root / "S1" / "loop").symlink_to(root, target_is_directory=True)  # a link loop
  (root / "S3").symlink_to(root / "S1", target_is_directory=True)  # a second name for S1
  with pytest.warns(UserWarning) as caught:
    found = find_sequences(root, "subject/date/motion")
  assert [s.name for s in found] == ["S1/day/a", "S2/day/b"]
  assert found[1].path == root / "S2" / "day" / "b" and found[1].subject == "S2"
  skipped = sorted(str(w.message).split(":")[0] for w in caught)
  assert skipped == [str(root / "S1" / "loop"), str(root / "S3")]
  assert all("the same folder as" in str(w.message) for w in caught)


def test_deeply_nested_json_is_a_clean_error(tmp_path):
  path = tmp_path / "frappe_synthetic.json"
  path.write_text("[" * 200_000 + "]" * 200_000)
  with pytest.raises(ValueError, match=r"frappe_synthetic\.json: JSON nested too deeply"):
    read_json_object(path)
  path.write_text('{"a": ' * 50 + "1" + "}" * 50)
  assert read_json_object(path)["a"]["a"]["a"]["a"]
