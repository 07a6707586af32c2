"""``prepare`` (frappe_jax.data.convert): prepared form, split, mean pose, model-mismatch rule."""

import dataclasses
import json
import os
import pathlib

import numpy as np
import pytest
from test_motionpro import (  # the raw-layout writer (tests/ is on sys.path)
  GEOMETRY,
  fk_joints,
  write_sequence,
)

from frappe_jax import mat
from frappe_jax.body import BODY_DENSITY, body_model_sha256, matrix_to_axis_angle, mesh_volume
from frappe_jax.data import CONTACT_JOINTS, check_geometry, label_contacts, prepare
from frappe_jax.data.synthetic import generate_dataset

# (subject, motion, frames, feature file): 7 participants, so the 5 : 1 rule makes P6 validation.
LAYOUT = [
  ("P1", "walk", 8, "pth"),
  ("P1", "squat", 11, "npy"),
  ("P2", "walk", 9, "npy"),
  ("P3", "lie", 8, "pth"),
  ("P4", "walk", 10, "npy"),
  ("P5", "jump", 8, "npy"),
  ("P6", "walk", 12, "npy"),
  ("P6", "lie", 8, "pth"),
  ("P7", "sit", 9, "npy"),
]
OFFSET = 0.02  # metres added to one keypoint of P4/walk: the deviation prepare must report


def _synthetic_json(root, model, **override):
  meta = {
    "body_model": {"name": model.name, "sha256": body_model_sha256(model)},
    "geometry": GEOMETRY.to_dict(),
    **override,
  }
  (root / "frappe_synthetic.json").write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def raw(tmp_path_factory, builtin_model):
  root = tmp_path_factory.mktemp("raw")
  written = {}
  for i, (subject, motion, frames, feats) in enumerate(LAYOUT):
    folder = root / subject / "d1" / motion
    mass = None if subject == "P2" else 60.0 + i
    w = write_sequence(
      folder, builtin_model, frames=frames, seed=10 + i, features=feats, subject_mass=mass
    )
    if (subject, motion) == ("P4", "walk"):
      w["keypoints"][4, 7, 2] += OFFSET
      np.save(folder / "keypoints.npy", w["keypoints"])
    written[f"{subject}/d1/{motion}"] = w
  _synthetic_json(root, builtin_model)
  return root, written


@pytest.fixture(scope="module")
def prepared(raw, builtin_model, tmp_path_factory):
  root, _ = raw
  out = tmp_path_factory.mktemp("prepared")
  summary = prepare(root, out, body_model=builtin_model)
  return out, summary


def _rodrigues(aa):
  """NumPy reference: axis-angle ``(..., 3)`` -> rotation matrices ``(..., 3, 3)`` (float64)."""
  aa = np.asarray(aa, np.float64)
  t = np.linalg.norm(aa, axis=-1, keepdims=True)
  k = aa / np.where(t > 0, t, 1)
  kx = np.zeros(aa.shape + (3,))
  kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
  kx = kx - np.swapaxes(kx, -1, -2)
  s, c = np.sin(t)[..., None], np.cos(t)[..., None]
  return np.eye(3) + s * kx + (1 - c) * kx @ kx


def test_round_trip_and_index(prepared, raw):
  out, summary = prepared
  _, written = raw
  index = json.loads((out / "index.json").read_text())
  assert index["format"] == "frappe_prepared" and index["version"] == 1
  assert index["num_frames"] == summary["frames"] == sum(f for _, _, f, _ in LAYOUT)
  assert index["synthetic"] and not index["model_mismatch"]
  assert index["feature_dim"] == 16 and index["frame_shape"] is None
  assert index["geometry"] == GEOMETRY.to_dict()
  assert [s["name"] for s in index["sequences"]] == sorted(written)
  arrays = {
    k: np.load(out / f"{k}.npy", mmap_mode="r")
    for k in ("pressure", "theta", "transl", "joints", "contact", "image_features")
  }
  assert all(isinstance(a, np.memmap) for a in arrays.values())
  assert arrays["pressure"].dtype == np.uint8 and arrays["pressure"].shape[1:] == (8, 6)
  assert arrays["contact"].dtype == np.uint8 and arrays["joints"].dtype == np.float32
  offset = 0
  for rec in index["sequences"]:
    w = written[rec["name"]]
    assert rec["offset"] == offset and rec["length"] == w["pressure"].shape[0]
    subject, _, motion = rec["name"].split("/")
    assert (rec["subject"], rec["motion"]) == (subject, motion)
    rows = slice(offset, offset + rec["length"])
    np.testing.assert_array_equal(arrays["pressure"][rows], w["pressure"])
    np.testing.assert_array_equal(arrays["theta"][rows], w["theta"])
    np.testing.assert_array_equal(arrays["transl"][rows], w["transl"])
    np.testing.assert_array_equal(arrays["contact"][rows], w["contact"])
    np.testing.assert_array_equal(arrays["image_features"][rows], w["features"])
    keypoints = w["keypoints"].copy()
    if rec["name"] == "P4/d1/walk":
      keypoints[4, 7, 2] -= OFFSET
    # Recomputed in chunks of 256 frames; the keypoints were computed in chunks of 16.
    np.testing.assert_allclose(arrays["joints"][rows], keypoints, atol=2e-5)
    offset += rec["length"]
  assert summary["max_keypoint_deviation_m"] == pytest.approx(OFFSET, abs=1e-4)
  assert index["max_keypoint_deviation_m"] == summary["max_keypoint_deviation_m"]
  assert summary["worst_sequence"] == "P4/d1/walk"
  assert not list(out.glob(".prepare-*"))


def test_per_sequence_arrays(prepared, raw, builtin_model):
  out, _ = prepared
  _, written = raw
  index = json.loads((out / "index.json").read_text())
  betas, mass = np.load(out / "betas.npy"), np.load(out / "mass.npy")
  cam_r, cam_t = np.load(out / "cam_R.npy"), np.load(out / "cam_T.npy")
  assert betas.shape == (9, 10) and mass.shape == (9,) and cam_r.shape == (9, 3, 3)
  for i, rec in enumerate(index["sequences"]):
    np.testing.assert_array_equal(betas[i], written[rec["name"]]["betas"])
    if rec["subject"] == "P2":  # no subject.json: mesh volume x density
      volume = float(mesh_volume(builtin_model, betas[i]))
      assert mass[i] == pytest.approx(BODY_DENSITY * volume, rel=1e-5)
      assert 40 < mass[i] < 120
    else:
      assert mass[i] == 60.0 + [f"{s}/d1/{m}" for s, m, _, _ in LAYOUT].index(rec["name"])
  np.testing.assert_allclose(
    cam_r, np.broadcast_to(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), (9, 3, 3)), atol=1e-6
  )
  np.testing.assert_allclose(cam_t[0], [0.0, 1.0, 3.5], atol=1e-6)


def test_split_by_participant(prepared):
  out, summary = prepared
  seqs = json.loads((out / "index.json").read_text())["sequences"]
  val = {s["subject"] for s in seqs if s["split"] == "val"}
  train = {s["subject"] for s in seqs if s["split"] == "train"}
  assert val == {"P6"} and not (val & train)
  pairs = {
    split: {(s["subject"], s["motion"]) for s in seqs if s["split"] == split}
    for split in ("train", "val")
  }
  assert not pairs["train"] & pairs["val"]
  assert (summary["train_sequences"], summary["val_sequences"]) == (7, 2)
  assert summary["val_frames"] == 20 and summary["train_frames"] == summary["frames"] - 20


def test_mean_pose_is_the_chordal_mean_of_train(prepared, raw):
  out, _ = prepared
  _, written = raw
  train = [w for name, w in written.items() if not name.startswith("P6/")]
  theta = np.concatenate([w["theta"] for w in train])
  transl = np.concatenate([w["transl"] for w in train])
  mean = _rodrigues(theta).mean(0)  # (24, 3, 3)
  u, _, vt = np.linalg.svd(mean)
  ref = np.empty_like(mean)
  for j in range(24):
    fix = np.diag([1.0, 1.0, np.linalg.det(u[j] @ vt[j])])
    ref[j] = u[j] @ fix @ vt[j]
  with np.load(out / "mean_pose.npz") as m:
    pose6d, mean_transl = m["pose6d"], m["transl"]
  assert pose6d.dtype == np.float32 and pose6d.shape == (24, 6)
  r = pose6d.reshape(24, 3, 2)  # interleaved 6D: the first two columns of R
  np.testing.assert_allclose(r, ref[:, :, :2], atol=1e-5)
  np.testing.assert_allclose(mean_transl, transl.mean(0), atol=1e-6)
  # The mean differs from the val split's (it is not a mean over all frames).
  everything = _rodrigues(np.concatenate([w["theta"] for w in written.values()])).mean(0)
  assert np.abs(everything[:, :, :2] - ref[:, :, :2]).max() > 1e-3


def test_hand_checkable_mean_pose(tmp_path, builtin_model):
  # Two frames rotated by +-0.4 rad about z for every joint: the chordal mean is the identity;
  # for the root, first rotated by 0.3 rad about x (Rx Rz(+-0.4)), it is Rx.
  root = tmp_path / "raw"
  w = write_sequence(root / "A" / "d" / "m", builtin_model, frames=2, features=None)
  theta = np.zeros((2, 24, 3), np.float32)
  theta[0, :, 2], theta[1, :, 2] = 0.4, -0.4
  rx = _rodrigues([0.3, 0.0, 0.0])
  theta[:, 0] = np.asarray(matrix_to_axis_angle(rx @ _rodrigues(theta[:, 0])))
  smpl = {
    "betas": w["betas"],
    "body_pose": theta[:, 1:].reshape(2, 69),
    "global_orient": theta[:, 0],
    "transl": w["transl"],
  }
  np.save(root / "A" / "d" / "m" / "smpl.npy", smpl)
  _synthetic_json(root, builtin_model)
  summary = prepare(root, tmp_path / "out", body_model=builtin_model)
  assert summary["train_sequences"] == 1 and summary["val_sequences"] == 0
  pose6d = np.load(tmp_path / "out" / "mean_pose.npz")["pose6d"].reshape(24, 3, 2)
  eye = np.eye(3)[:, :2]
  np.testing.assert_allclose(pose6d[1:], np.broadcast_to(eye, (23, 3, 2)), atol=1e-6)
  np.testing.assert_allclose(pose6d[0], rx[:, :2], atol=1e-5)


def test_body_model_sha256(builtin_model):
  h = body_model_sha256(builtin_model)
  assert len(h) == 64 and h == body_model_sha256(builtin_model)
  moved = builtin_model.replace(v_template=builtin_model.v_template.at[0, 0].add(1e-3))
  assert body_model_sha256(moved) != h
  assert body_model_sha256(builtin_model.replace(name="other")) == h  # arrays, not the name
  with pytest.raises(TypeError, match="BodyModel"):
    body_model_sha256({"v_template": 0})


@pytest.fixture
def small_raw(tmp_path, builtin_model):
  root = tmp_path / "raw"
  write_sequence(root / "A" / "20240101" / "m", builtin_model, frames=4, features=None)
  return root


def test_builtin_model_on_unmarked_data_is_refused(small_raw, tmp_path, builtin_model):
  out = tmp_path / "out"
  with pytest.raises(
    ValueError,
    match=r"body-model mismatch: the built-in body model "
    r"'builtin-v1' .*allow_model_mismatch=True",
  ):
    prepare(small_raw, out, body_model=builtin_model, geometry=GEOMETRY)
  assert not (out / "index.json").exists()
  summary = prepare(
    small_raw, out, body_model=builtin_model, geometry=GEOMETRY, allow_model_mismatch=True
  )
  index = json.loads((out / "index.json").read_text())
  assert summary["model_mismatch"] and index["model_mismatch"] and not index["synthetic"]
  # Data that record no geometry take the fallback (a trained run's, when it is evaluated).
  prepare(
    small_raw, out, body_model=builtin_model, fallback_geometry=GEOMETRY, allow_model_mismatch=True
  )
  assert json.loads((out / "index.json").read_text())["geometry"] == GEOMETRY.to_dict()


def test_recorded_model_must_match(small_raw, tmp_path, builtin_model):
  _synthetic_json(small_raw, builtin_model, body_model={"name": "builtin-v1", "sha256": "0" * 64})
  recorded = r"frappe_synthetic\.json records body model 'builtin-v1' \(sha256 000000000000\.\.\.\)"
  with pytest.raises(ValueError, match=recorded + " but prepare uses"):
    prepare(small_raw, tmp_path / "out", body_model=builtin_model)
  _synthetic_json(small_raw, builtin_model, body_model="builtin-v1")
  with pytest.raises(ValueError, match=r"field 'body_model' must be"):
    prepare(small_raw, tmp_path / "out", body_model=builtin_model)


def test_failed_prepare_keeps_the_earlier_dataset(raw, tmp_path, builtin_model):
  root, _ = raw
  out = tmp_path / "out"
  copy = tmp_path / "raw"
  for folder in sorted(root.glob("P[67]/d1/*")):  # 3 sequences; the last one gets a NaN
    dst = copy / folder.relative_to(root)
    dst.mkdir(parents=True)
    for f in folder.iterdir():
      (dst / f.name).write_bytes(f.read_bytes())
  (copy / "frappe_synthetic.json").write_bytes((root / "frappe_synthetic.json").read_bytes())
  prepare(copy, out, body_model=builtin_model)
  before = {p.name: p.read_bytes() for p in out.iterdir()}
  # A new sequence for P6 (read second) whose keypoints hold an inf.
  folder = copy / "P6" / "d1" / "run"
  write_sequence(folder, builtin_model, frames=5, seed=99)
  bad = np.load(folder / "keypoints.npy")
  bad[2, 3, 1] = np.inf
  np.save(folder / "keypoints.npy", bad)
  with pytest.raises(ValueError, match=r"P6/d1/run/keypoints\.npy: field 'keypoints' contains"):
    prepare(copy, out, body_model=builtin_model)
  # The earlier prepared dataset is untouched, and no temporary file remains.
  assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_crash_while_renaming_leaves_no_index(raw, tmp_path, builtin_model, monkeypatch):
  root, _ = raw
  out = tmp_path / "out"
  prepare(root, out, body_model=builtin_model)
  real_replace = os.replace
  calls = []

  def replace(src, dst):
    calls.append(pathlib.Path(dst).name)
    if len(calls) == 3:  # two arrays are already replaced, then the machine "crashes"
      raise OSError("disk gone")
    real_replace(src, dst)

  monkeypatch.setattr(os, "replace", replace)
  with pytest.raises(OSError, match="disk gone"):
    prepare(root, out, body_model=builtin_model)
  assert "index.json" not in calls and not (out / "index.json").exists()
  assert not list(out.glob(".prepare-*"))


def test_inconsistent_optional_streams(tmp_path, builtin_model):
  root = tmp_path / "raw"
  write_sequence(root / "A" / "d" / "m", builtin_model, frames=4, features="npy")
  write_sequence(root / "B" / "d" / "m", builtin_model, frames=4, features=None)
  _synthetic_json(root, builtin_model)
  with pytest.raises(ValueError, match=r"B/d/m: image_features are none but .*A/d/m has rows of"):
    prepare(root, tmp_path / "out", body_model=builtin_model)
  with pytest.raises(ValueError, match="no sequence folder"):
    prepare(tmp_path / "out", tmp_path / "out2", body_model=builtin_model)


def test_npy_header_is_standard(prepared):
  out, _ = prepared
  with open(out / "theta.npy", "rb") as f:
    assert np.lib.format.read_magic(f) == (1, 0)
    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    assert f.tell() == 128 and not fortran and dtype == np.float32
  assert shape == (sum(n for _, _, n, _ in LAYOUT), 24, 3)
  assert pathlib.Path(out / "theta.npy").stat().st_size == 128 + 4 * 72 * shape[0]


# --------------------------------------------------------------------------- derived files


def _rule(w, model):
  """The paper's contact rule on a written sequence, computed here from its own arrays."""
  joints = fk_joints(model, w["betas"], w["theta"], w["transl"])
  labels = mat.contact_labels(w["pressure"], joints[:, list(CONTACT_JOINTS)], GEOMETRY)
  return np.asarray(labels, np.float64)


@pytest.fixture
def bare_raw(tmp_path, builtin_model):
  """Two sequences: P1 with every release file, P2 with pressure, smpl and features only."""
  root = tmp_path / "raw"
  full = write_sequence(root / "P1" / "d1" / "walk", builtin_model, frames=8, seed=1)
  bare = write_sequence(root / "P2" / "d1" / "walk", builtin_model, frames=8, seed=2)
  for name in ("keypoints.npy", "contact.npy"):
    (root / "P2" / "d1" / "walk" / name).unlink()
  _synthetic_json(root, builtin_model)
  return root, full, bare


def test_folders_without_keypoints_and_contact_are_prepared(bare_raw, tmp_path, builtin_model):
  root, full, bare = bare_raw
  lines = []
  summary = prepare(root, tmp_path / "out", body_model=builtin_model, out=lines.append)
  assert summary["derived"] == {"P1/d1/walk": [], "P2/d1/walk": ["contact.npy"]}
  assert summary["unchecked"] == ["P2/d1/walk"] and summary["layout"] == "subject/date/motion"
  assert lines[0].startswith("layout subject/date/motion: the generator's")
  assert any(line.strip().startswith("P2/d1/walk: contact.npy derived") for line in lines)
  contact = np.load(tmp_path / "out" / "contact.npy")
  want = _rule(bare, builtin_model)
  assert 0 < want.sum() < want.size  # the rule fires on some joints and frames, not all
  np.testing.assert_array_equal(contact[8:], want)
  np.testing.assert_array_equal(contact[:8], full["contact"])  # P1's own file
  assert summary["max_keypoint_deviation_m"] < 1e-5 and summary["worst_sequence"] == "P1/d1/walk"


def test_label_contacts_writes_the_release_file_and_keeps_existing_ones(bare_raw, builtin_model):
  root, full, bare = bare_raw
  lines = []
  result = label_contacts(root, body_model=builtin_model, out=lines.append)
  assert result == {"written": ["P2/d1/walk"], "kept": ["P1/d1/walk"]}
  assert "P1/d1/walk: contact.npy kept (pass --force" in lines[0]
  written = np.load(root / "P2" / "d1" / "walk" / "contact.npy")
  assert written.dtype == np.float64 and written.shape == (8, 10)
  np.testing.assert_array_equal(written, _rule(bare, builtin_model))
  np.testing.assert_array_equal(
    np.load(root / "P1" / "d1" / "walk" / "contact.npy"), full["contact"]
  )
  result = label_contacts(root, body_model=builtin_model, force=True, out=lambda _: None)
  assert result["written"] == ["P1/d1/walk", "P2/d1/walk"]
  np.testing.assert_array_equal(
    np.load(root / "P1" / "d1" / "walk" / "contact.npy"), _rule(full, builtin_model)
  )
  assert not [p for p in root.rglob("*") if p.name.startswith(".")]  # no temporary file left
  (root / "frappe_synthetic.json").unlink()
  with pytest.raises(ValueError, match="body-model mismatch"):
    label_contacts(root, body_model=builtin_model, geometry=GEOMETRY)


def test_prepare_finds_the_participant_on_a_date_first_tree(tmp_path, builtin_model):
  """The release as the authors' config points at it: csy recorded on two dates stays one
  participant (the validation one of two), lj the other."""
  root = tmp_path / "raw"
  for i, parts in enumerate(
    (("0729", "csy", "walk"), ("0801", "csy", "run"), ("0729", "lj", "walk"))
  ):
    write_sequence(root.joinpath(*parts), builtin_model, frames=4, seed=i, features=None)
  lines = []
  kwargs = dict(body_model=builtin_model, geometry=GEOMETRY, allow_model_mismatch=True)
  summary = prepare(root, tmp_path / "out", out=lines.append, **kwargs)
  assert summary["layout"] == "date/subject/motion"
  assert lines[0] == (
    "layout date/subject/motion: level 1 names are dates (0729, 0801), level 2 names are the "
    "participants (csy, lj)"
  )
  index = json.loads((tmp_path / "out" / "index.json").read_text())
  got = [(s["name"], s["subject"], s["split"]) for s in index["sequences"]]
  assert got == [
    ("0729/csy/walk", "csy", "train"),
    ("0729/lj/walk", "lj", "val"),
    ("0801/csy/run", "csy", "train"),
  ]
  summary = prepare(
    root, tmp_path / "out", layout="subject/date/motion", out=lines.append, **kwargs
  )
  assert lines[-1] == "layout subject/date/motion: as configured"
  (root / "lab" / "x" / "y").mkdir(parents=True)  # a non-date name on the date level
  write_sequence(root / "lab" / "x" / "y", builtin_model, frames=4, features=None)
  with pytest.raises(ValueError, match=r"raw: cannot tell which path level is the participant"):
    prepare(root, tmp_path / "out", **kwargs)


def test_code_init_preset_places_cells_as_the_first_commit():
  """The authors' first commit: after both flips, cell (row j, col i) of a 160 x 120 frame lies
  at ((i + 1/2) s, -(j + 1/2) s) with s = 2.0 / 160; raw cell (r, c) is flipped cell
  (159 - r, 119 - c)."""
  g = mat.get_geometry("motionpro_code_init")
  s = 2.0 / 160
  centres = np.asarray(mat.cell_centers(g), np.float64)
  for r, c in ((0, 0), (159, 119), (10, 100), (80, 3)):
    j, i = 159 - r, 119 - c
    np.testing.assert_allclose(centres[r, c], [(i + 0.5) * s, -(j + 0.5) * s, 0.0], atol=1e-6)
  assert g.bounds == pytest.approx((0.0, -2.0, 1.5, 0.0))


def test_check_geometry_picks_the_placement_the_data_were_made_with(tmp_path, builtin_model):
  """SYNTHETIC walking and marching on a mat placed like the first commit's (corner (0, -2),
  columns reversed): the placement itself fits at least 2.5 times better than its mirrors and the
  centred mat."""
  placed = mat.MatGeometry("placed", 32, 24, 0.0625, origin=(0.0, -2.0), flip_h=True)
  generate_dataset(
    tmp_path / "raw",
    num_subjects=1,
    seconds=2.0,
    motions=["walk", "march"],
    geometry=placed,
    body_model=builtin_model,
    frames=False,
    features=False,
  )
  candidates = [
    dataclasses.replace(placed, name="unflipped", flip_h=False),
    mat.centered_geometry(32, 24, 0.0625, name="centred"),
    placed,
    dataclasses.replace(placed, name="both_flips", flip_v=True),
  ]
  lines = []
  result = check_geometry(tmp_path / "raw", candidates, body_model=builtin_model, out=lines.append)
  assert list(result) == ["unflipped", "centred", "placed", "both_flips"]
  right = result["placed"]
  assert right["median_m"] < 0.05 and right["on_mat"] == 1.0 and right["count"] > 100
  for name in ("unflipped", "centred", "both_flips"):
    assert result[name]["median_m"] > 2.5 * right["median_m"], (name, result)
    assert result[name]["load_to_joint_m"] > 1.5 * right["load_to_joint_m"], (name, result)
  assert lines[-1].startswith("best fit: placed")
  with pytest.raises(ValueError, match="share one frame shape"):
    check_geometry(tmp_path / "raw", [placed, GEOMETRY], body_model=builtin_model)
