"""Synthetic generator with frames and features (frappe_jax.render's renderer and encoder)."""

import numpy as np

from frappe_jax import body, mat, render
from frappe_jax.data import synthetic


def test_frames_and_features_files(tmp_path, builtin_model):
  from frappe_jax.data.motionpro import read_sequence

  synthetic.generate_dataset(
    tmp_path,
    num_subjects=1,
    seconds=0.5,
    motions=["squat"],
    seed=2,
    frames=True,
    features=True,
    body_model=builtin_model,
  )
  folder = tmp_path / "S01" / "synth" / "squat"
  frames = np.load(folder / "frames.npy")
  assert frames.dtype == np.uint8 and frames.shape == (15, 128, 128)
  feats = np.load(folder / "feature_hrnet.npy")
  assert feats.dtype == np.float32 and feats.shape[0] == 15 and np.all(np.isfinite(feats))
  # The frames show this body: its silhouette centroid is the projected pelvis, within pixels.
  seq = read_sequence(folder, geometry=mat.get_geometry("motionpro_paper"))
  pelvis = np.asarray(body.joints_only(builtin_model, seq.betas, seq.theta, seq.transl))[:, 0]
  uv, _ = render.project(seq.camera, pelvis[:, None])
  rows, cols = np.nonzero(frames[0])
  assert abs(cols.mean() - float(uv[0, 0, 0])) < 4 and abs(rows.mean() - float(uv[0, 0, 1])) < 8
  assert seq.image_features is not None and seq.image_features.shape == feats.shape
  # Deeper squat frames differ from the first: the frames carry the pose.
  assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).sum() > 0
