"""Prediction with a trained run (frappe_jax.predict): recordings without ground truth, the run's
stored initial pose, geometry and image input, live streaming, animations, bad input.

One tiny FRAPPE (the ``smoke`` config, 2 steps) is trained once on a SYNTHETIC dataset of 6
subjects on a 16 x 12 mat and shared by every test (module fixture); one test trains a tiny
image-only run on the same data.
"""

import dataclasses
import json
import pathlib
import shutil

import av
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from frappe_jax import body, mat, predict, train, viz
from frappe_jax.data import pipeline, read_sequence
from frappe_jax.train import runinfo

GEOMETRY = mat.centered_geometry(16, 12, 0.125, name="test_16x12")
QUIET = dict(progress=False, log=lambda _: None)


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_dataset, builtin_model):
  """``(root, workdir)``: the session's raw SYNTHETIC data under ``root / "raw"`` (read only) and
  a run trained on it."""
  root = pathlib.Path(tiny_dataset.path).parent
  assert tiny_dataset.geometry == GEOMETRY
  work = tmp_path_factory.mktemp("predict") / "run"
  data = train.prepare_if_raw(str(root / "raw"), work, body_model=builtin_model, out=lambda _: 0)
  config = train.load_config("smoke")
  config.train.update(num_steps=2, eval_every=2)
  train.train(config, work, data=data, progress=False, out=lambda _: None)
  return root, work


def _recording(root, src, dst, files=("pressure.npz", "feature_hrnet.npy")):
  """A copy of the raw sequence ``src`` holding only ``files`` (no ground truth)."""
  dst.mkdir(parents=True)
  for name in files:
    shutil.copy(root / "raw" / src / name, dst / name)
  return dst


VAL = "S06/synth/walk"  # the validation subject (6th of 6)


def test_run_json_records_what_prediction_needs(run, builtin_model):
  root, work = run
  info = json.loads((work / "run.json").read_text())
  assert info["geometry"] == GEOMETRY.to_dict()
  assert info["body_model"] == {
    "name": builtin_model.name,
    "sha256": body.body_model_sha256(builtin_model),
  }
  assert info["image"] == {"input": "image_features", "feature_dim": 256}
  stored = json.loads((work / "config.json").read_text())["model"]
  mean = pipeline.PreparedDataset(work / "prepared").mean_pose()
  np.testing.assert_allclose(stored["init_pose6d"], mean["pose6d"], atol=1e-6)
  np.testing.assert_allclose(stored["init_transl"], mean["transl"], atol=1e-6)


def test_predict_on_pressure_only_folders_gives_release_files(run, tmp_path, builtin_model):
  root, work = run
  data = tmp_path / "recordings"
  _recording(root, VAL, data / "alice" / "walk")
  logs = []
  betas = np.linspace(-0.5, 0.5, 10)
  summary = predict.predict(
    work, data, tmp_path / "out", betas=betas, progress=False, log=logs.append
  )
  assert summary["step"] == 2 and summary["sequences"][0]["betas_from"] == "betas argument"
  out = np.load(tmp_path / "out" / "alice" / "walk" / "pred_smpl.npz")
  t = 15
  shapes = {k: out[k].shape for k in out.files}
  assert shapes == {
    "betas": (10,),
    "global_orient": (t, 3),
    "body_pose": (t, 69),
    "transl": (t, 3),
    "joints": (t, 24, 3),
    "contact": (t, 10),
  }
  assert out["contact"].dtype == np.uint8 and set(np.unique(out["contact"])) <= {0, 1}
  np.testing.assert_allclose(out["betas"], betas, atol=1e-7)
  assert json.loads((tmp_path / "out" / "predict.json").read_text()) == json.loads(
    json.dumps(summary)
  )
  # The same windows and stitching as evaluation: the run's own validation predictions.
  trained_run = train.build_run(train.stored_config(work), work)
  variables, _ = train.restore_variables(trained_run, "best")
  preds = trained_run.predict(variables)
  sid = [trained_run.dataset.sequences[i].name for i in preds.seq_ids].index(VAL)
  np.testing.assert_allclose(out["transl"], preds.transl[sid], atol=1e-5)
  rot = np.asarray(body.axis_angle_to_matrix(jnp.asarray(out["global_orient"])))
  np.testing.assert_allclose(rot, preds.rotmat[sid][:, 0], atol=1e-4)
  # joints and contact follow from the predicted pose, the betas and the pressure.
  theta = np.concatenate([out["global_orient"][:, None], out["body_pose"].reshape(t, 23, 3)], 1)
  joints = body.joints_only(builtin_model, out["betas"], jnp.asarray(theta), out["transl"])
  np.testing.assert_allclose(out["joints"], joints, atol=1e-4)
  pressure = np.load(data / "alice" / "walk" / "pressure.npz")["pressure"]
  contact = mat.contact_labels(pressure, out["joints"][:, list(body.CONTACT_JOINTS)], GEOMETRY)
  np.testing.assert_array_equal(out["contact"], np.asarray(contact))
  # A read_sequence-style loader takes the fields as a release smpl.npy.
  smpl = {k: out[k] for k in ("betas", "body_pose", "global_orient", "transl")}
  np.save(data / "alice" / "walk" / "smpl.npy", smpl, allow_pickle=True)
  seq = read_sequence(data / "alice" / "walk", geometry=GEOMETRY)
  np.testing.assert_allclose(seq.theta, theta, atol=0)
  # smplx's SMPL forward takes (B, 10) betas, (B, 69) body_pose, (B, 3) global_orient, transl.
  assert out["body_pose"].shape[1] == 69 and np.broadcast_to(out["betas"], (t, 10)).shape


def test_betas_come_from_the_folder_first_then_neutral_with_a_warning(run, tmp_path):
  root, work = run
  data = tmp_path / "recordings"
  _recording(root, VAL, data / "a", ("pressure.npz", "feature_hrnet.npy", "subject.json"))
  _recording(root, VAL, data / "b")
  logs = []
  summary = predict.predict(work, data, tmp_path / "out", progress=False, log=logs.append)
  froms = {s["name"]: s["betas_from"] for s in summary["sequences"]}
  assert froms == {"a": str(data / "a" / "subject.json"), "b": "neutral"}
  assert any("WARNING" in line and "neutral shape" in line and "/b" in line for line in logs)
  subject = json.loads((root / "raw" / VAL / "subject.json").read_text())
  np.testing.assert_allclose(
    np.load(tmp_path / "out" / "a" / "pred_smpl.npz")["betas"], subject["betas"], atol=1e-6
  )
  np.testing.assert_array_equal(np.load(tmp_path / "out" / "b" / "pred_smpl.npz")["betas"], 0)


def test_stored_initial_pose_is_used_after_the_prepared_data_are_deleted(run, tmp_path):
  root, work = run
  data = _recording(root, VAL, tmp_path / "rec" / "x")
  before = dict(np.load(_predict_one(work, data, tmp_path / "before")))
  mean = pipeline.PreparedDataset(work / "prepared").mean_pose()
  moved = tmp_path / "prepared_elsewhere"
  shutil.move(work / "prepared", moved)
  try:
    trained = predict.load_trained(work)
    np.testing.assert_allclose(trained.model.init_pose6d, mean["pose6d"], atol=1e-6)
    np.testing.assert_allclose(trained.model.init_transl, mean["transl"], atol=1e-6)
    after = dict(np.load(_predict_one(work, data, tmp_path / "after")))
  finally:
    shutil.move(moved, work / "prepared")
  for key in before:
    np.testing.assert_array_equal(after[key], before[key], err_msg=key)
  # Evaluated on other data (another training split, another mean pose), the run keeps its own.
  other = tmp_path / "other"
  shutil.copytree(root / "raw", other / "raw")
  shutil.rmtree(other / "raw" / "S01")
  data_path = train.prepare_if_raw(str(other / "raw"), other, body_model=trained.body_model)
  other_mean = pipeline.PreparedDataset(data_path).mean_pose()
  assert np.abs(other_mean["transl"] - mean["transl"]).max() > 1e-4
  rebuilt = train.build_run(train.stored_config(work), work, data=data_path)
  np.testing.assert_allclose(rebuilt.config.model.init_pose6d, mean["pose6d"], atol=1e-6)


def _predict_one(work, data, out):
  """Predict one sequence folder: its output is named after the folder."""
  predict.predict(work, data, out, **QUIET)
  return out / data.name / "pred_smpl.npz"


def test_a_run_refuses_data_of_another_geometry(run, tmp_path):
  root, work = run
  shifted = dataclasses.replace(GEOMETRY, name="shifted", origin=(0.0, 0.0))
  # Raw data that record another placement of a mat with the same cells.
  raw = tmp_path / "raw"
  shutil.copytree(root / "raw" / "S06", raw / "S06")
  meta = json.loads((root / "raw" / "frappe_synthetic.json").read_text())
  meta["geometry"] = shifted.to_dict()
  (raw / "frappe_synthetic.json").write_text(json.dumps(meta))
  pattern = (
    r"frappe_synthetic\.json: field 'geometry': mat geometry 'shifted' \(16x12 cells of 125 mm, "
    r"origin \(0, 0\).*differs from the geometry 'test_16x12' \(16x12 cells of 125 mm, origin "
    r"\(-0\.75, -1\).*that the run .* was trained on"
  )
  with pytest.raises(ValueError, match=pattern):
    predict.predict(work, raw, tmp_path / "out", **QUIET)
  assert not (tmp_path / "out").exists()
  # A prepared dataset of another geometry: eval (a rebuilt run) refuses it the same way.
  prepared = tmp_path / "prepared"
  shutil.copytree(work / "prepared", prepared)
  index = json.loads((prepared / "index.json").read_text())
  index["geometry"] = shifted.to_dict()
  (prepared / "index.json").write_text(json.dumps(index))
  with pytest.raises(ValueError, match=r"index\.json: mat geometry 'shifted'.*'test_16x12'"):
    train.evaluate_workdir(work, data=str(prepared), out=lambda _: None)
  # Frames of another shape than the run's mat.
  rec = _recording(root, VAL, tmp_path / "rec" / "x")
  np.savez(rec / "pressure.npz", pressure=np.zeros((15, 12, 16), np.uint8))
  with pytest.raises(
    ValueError, match=r"x/pressure\.npz: field 'pressure': pressure frames are 12x16 .*16x12"
  ):
    predict.predict(work, rec, tmp_path / "out", **QUIET)


def test_bad_input_is_named_and_nothing_is_half_written(run, tmp_path):
  root, work = run
  data = tmp_path / "rec"
  good = _recording(root, VAL, data / "a_good")
  bad = _recording(root, VAL, data / "b_bad")
  pressure = np.load(good / "pressure.npz")["pressure"].astype(np.float32)
  out = tmp_path / "out"
  for values, pattern in (
    (np.where(pressure > 0, np.nan, pressure), r"field 'pressure' contains NaN"),
    (pressure - 1, r"field 'pressure' must hold uint8 readings 0\.\.255.*-1"),
  ):
    np.savez(bad / "pressure.npz", pressure=values)
    with pytest.raises(ValueError, match=r"b_bad/pressure\.npz: " + pattern):
      predict.predict(work, data, out, **QUIET)
    # The good sequence before it is complete; no temporary file, no summary.
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["pred_smpl.npz"]
    np.load(out / "a_good" / "pred_smpl.npz")["transl"]
  shutil.copy(good / "pressure.npz", bad / "pressure.npz")
  (bad / "feature_hrnet.npy").unlink()
  with pytest.raises(
    ValueError,
    match=r"b_bad/feature_hrnet\.pth \(or feature_hrnet\.npy\): no image features \(field "
    r"'image_features'\); the run .* was trained on features of width F = 256",
  ):
    predict.predict(work, data, out, **QUIET)
  np.save(bad / "feature_hrnet.npy", np.zeros((15, 64), np.float32))
  with pytest.raises(ValueError, match=r"b_bad/feature_hrnet\.npy: .*F = 64, but .*F = 256"):
    predict.predict(work, data, out, **QUIET)
  empty = tmp_path / "untrained"
  empty.mkdir()
  for name in ("config.json", "run.json"):
    shutil.copy(work / name, empty / name)
  with pytest.raises(FileNotFoundError, match="holds no complete checkpoint"):
    predict.predict(empty, data, out, **QUIET)
  old = json.loads((empty / "run.json").read_text()) | {"version": 1}
  (empty / "run.json").write_text(json.dumps(old))
  with pytest.raises(ValueError, match=r"'version' must be 3, got 1: .* cannot restore; retrain"):
    predict.load_trained(empty)
  (empty / "run.json").unlink()
  with pytest.raises(FileNotFoundError, match=r"holds no run\.json"):
    predict.load_trained(empty)
  with pytest.raises(FileNotFoundError, match=r"holds no config\.json"):
    predict.load_trained(tmp_path / "nowhere")
  with pytest.raises(ValueError, match="render must be"):
    predict.predict(work, data, out, render="avi", **QUIET)


def test_streaming_equals_offline_prediction_for_the_windows_last_frame(run):
  """Frame f of the stream equals the last frame of the offline prediction of frames
  max(0, f - window + 1) .. f: both see the same window (the offline sequence is one window,
  padded while the stream is filling), whatever the stitching of longer recordings does."""
  root, work = run
  pressure = np.load(root / "raw" / VAL / "pressure.npz")["pressure"]
  features = np.load(root / "raw" / VAL / "feature_hrnet.npy")
  betas = np.asarray(json.loads((root / "raw" / VAL / "subject.json").read_text())["betas"])
  stream = predict.Streaming(work, betas=betas)
  trained = predict.load_trained(work)
  assert stream.window == 8
  for f in range(pressure.shape[0]):
    live = stream.push(pressure[f], features[f])
    assert live["frame"] == f
    if f not in (0, 3, 7, 8, 14):
      continue
    lo = max(0, f - stream.window + 1)
    offline = predict.predict_arrays(
      trained, pressure[lo : f + 1], betas=betas, image_features=features[lo : f + 1]
    )
    for key in ("global_orient", "body_pose", "transl", "joints"):
      np.testing.assert_allclose(live[key], offline[key][-1], atol=2e-5, err_msg=(f, key))
    np.testing.assert_array_equal(live["contact"], offline["contact"][-1])
  assert stream._newest._cache_size() == 1  # one compiled function for every frame
  stream.reset()
  again = stream.push(pressure[0], features[0])
  assert again["frame"] == 0
  first = predict.predict_arrays(trained, pressure[:1], betas=betas, image_features=features[:1])
  np.testing.assert_allclose(again["transl"], first["transl"][0], atol=2e-5)
  with pytest.raises(ValueError, match=r"field 'pressure_frame' has shape \(12, 16\)"):
    stream.push(pressure[0].T, features[0])
  with pytest.raises(ValueError, match=r"field 'pressure_frame' must hold finite"):
    stream.push(np.full((16, 12), np.nan), features[0])
  with pytest.raises(ValueError, match=r"field 'pressure_frame' must hold integer readings"):
    stream.push(np.full((16, 12), -2.0), features[0])
  with pytest.raises(ValueError, match=r"field 'features' is missing"):
    stream.push(pressure[0])
  with pytest.raises(ValueError, match=r"field 'features' has shape \(3,\)"):
    stream.push(pressure[0], np.zeros(3))
  assert stream.frames_seen == 1  # refused frames are not counted


def test_animations_gif_and_mp4(tmp_path, builtin_model):
  rng = np.random.default_rng(0)
  pressure = rng.integers(0, 40, (4, *GEOMETRY.shape)).astype(np.uint8)
  pressure[2] = 0  # an empty frame: no centre of pressure is drawn
  rest = np.asarray(body.rest_joints(builtin_model, jnp.zeros(10)))
  joints = rest[None] + np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.01, (4, 24, 3))
  gif = viz.animate_prediction(tmp_path / "a.gif", pressure, joints, geometry=GEOMETRY)
  with Image.open(gif) as im:
    assert im.n_frames == 4 and im.size == (800, 420)
    durations = []
    for k in range(4):
      im.seek(k)
      durations.append(im.info["duration"])
  assert durations == [30, 40, 30, 30]  # whole centiseconds adding up to real time: 133 ms
  mp4 = viz.animate_prediction(
    tmp_path / "a.mp4", pressure, joints, geometry=GEOMETRY, stride=2, title="x"
  )
  with av.open(mp4) as video:
    frames = [f.to_ndarray(format="rgb24") for f in video.decode(video=0)]
  assert len(frames) == 2 and frames[0].shape == (420, 800, 3)
  assert np.abs(frames[0].astype(int) - frames[1]).max() > 0  # the frames differ
  with pytest.raises(ValueError, match=r"\.gif or an \.mp4"):
    viz.animate_prediction(tmp_path / "a.avi", pressure, joints, geometry=GEOMETRY)
  with pytest.raises(ValueError, match="pressure frames are 12x16"):
    viz.animate_prediction(
      tmp_path / "b.gif", pressure.transpose(0, 2, 1), joints, geometry=GEOMETRY
    )
  assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4"]


def test_another_body_model_is_refused_naming_both(run, builtin_model):
  _, work = run
  info = runinfo.load_run_info(work)
  moved = builtin_model.replace(
    name="moved", v_template=builtin_model.v_template.at[0, 0].add(1e-3)
  )
  ours, theirs = body.body_model_sha256(builtin_model)[:12], body.body_model_sha256(moved)[:12]
  with pytest.raises(
    ValueError,
    match=rf"body model 'moved' \(sha256 {theirs}\.\.\.\) is not the model 'builtin-v1' "
    rf"\(sha256 {ours}\.\.\.\) that the run .* was trained with \(run\.json\)",
  ):
    runinfo.check_body_model(info, moved, workdir=work)
  runinfo.check_body_model(info, builtin_model.replace(name="renamed"), workdir=work)


def test_an_image_only_run_predicts_offline_and_live_without_using_pressure(
  run, tmp_path, builtin_model
):
  root, _ = run
  work = tmp_path / "image"
  data = train.prepare_if_raw(str(root / "raw"), work, body_model=builtin_model, out=lambda _: 0)
  config = train.load_config("smoke:image")
  config.train.update(num_steps=2, eval_every=2)
  train.train(config, work, data=data, progress=False, out=lambda _: None)
  pressure = np.load(root / "raw" / VAL / "pressure.npz")["pressure"]
  features = np.load(root / "raw" / VAL / "feature_hrnet.npy")
  betas = np.zeros(10)
  trained = predict.load_trained(work)
  offline = predict.predict_arrays(trained, pressure, betas=betas, image_features=features)
  other = predict.predict_arrays(trained, 255 - pressure, betas=betas, image_features=features)
  for key in ("global_orient", "body_pose", "transl", "joints"):  # the pose ignores the mat
    np.testing.assert_array_equal(offline[key], other[key], err_msg=key)
  stream = predict.Streaming(work, betas=betas)
  for f in range(stream.window):
    live = stream.push(pressure[f], features[f])
  window = predict.predict_arrays(trained, pressure[:8], betas=betas, image_features=features[:8])
  for key in ("global_orient", "body_pose", "transl", "joints"):
    np.testing.assert_allclose(live[key], window[key][-1], atol=2e-5, err_msg=key)
