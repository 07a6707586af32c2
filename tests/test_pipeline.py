"""The Grain pipeline: windows, padding, masks, batch shapes and dtypes, seeds, shards, resume."""

import json
import os
import pickle

import grain
import numpy as np
import orbax.checkpoint as ocp
import pytest

from frappe_jax.data import pipeline
from frappe_jax.mat import centered_geometry

ROWS, COLS, FEATURES, FRAME_HW = 6, 4, 5, (3, 2)
# name, split, length: windows of 20 at stride 20 -> train (0,0) (0,20) (0,40) (2,0), val (1,0).
SEQUENCES = (("s0", "train", 45), ("s1", "val", 20), ("s2", "train", 7))
T = 20


def write_prepared(root, sequences=SEQUENCES, features=True, frames=True, seed=0) -> dict:
  """A prepared dataset in the format of docs/data.md#the-prepared-form, random contents; returns
  arrays."""
  rng = np.random.default_rng(seed)
  lengths = [n for _, _, n in sequences]
  n, s = sum(lengths), len(sequences)
  offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
  arrays = {
    "pressure": rng.integers(1, 256, (n, ROWS, COLS), dtype=np.uint8),  # no zero: padding shows
    "theta": rng.normal(size=(n, 24, 3)).astype(np.float32),
    "transl": rng.normal(size=(n, 3)).astype(np.float32),
    "joints": rng.normal(size=(n, 24, 3)).astype(np.float32),
    "contact": rng.integers(0, 2, (n, 10), dtype=np.uint8),
    "betas": rng.normal(size=(s, 10)).astype(np.float32),
    "mass": rng.uniform(50, 90, s).astype(np.float32),
    "cam_R": rng.normal(size=(s, 3, 3)).astype(np.float32),
    "cam_T": rng.normal(size=(s, 3)).astype(np.float32),
  }
  if features:
    arrays["image_features"] = rng.normal(size=(n, FEATURES)).astype(np.float32)
  if frames:
    arrays["frames"] = rng.integers(1, 256, (n, *FRAME_HW), dtype=np.uint8)
  os.makedirs(root, exist_ok=True)
  for name, value in arrays.items():
    np.save(os.path.join(root, f"{name}.npy"), value)
  np.savez(
    os.path.join(root, "mean_pose.npz"),
    pose6d=np.zeros((24, 6), np.float32),
    transl=np.zeros(3, np.float32),
  )
  index = {
    "format": "frappe_prepared",
    "version": 1,
    "num_frames": int(n),
    "sequences": [
      {
        "name": f"subj/day/{name}",
        "subject": "subj",
        "motion": name,
        "split": split,
        "offset": int(o),
        "length": int(length),
      }
      for (name, split, length), o in zip(sequences, offsets)
    ],
    "geometry": centered_geometry(ROWS, COLS, 0.05).to_dict(),
    "body_model": {"name": "builtin", "sha256": "0" * 64},
    "synthetic": True,
    "model_mismatch": False,
    "feature_dim": FEATURES if features else None,
    "frame_shape": list(FRAME_HW) if frames else None,
    "max_keypoint_deviation_m": None,
    "source": "generated",
  }
  with open(os.path.join(root, "index.json"), "w") as f:
    json.dump(index, f)
  arrays["offsets"] = offsets
  return arrays


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("prepared"))
  return root, write_prepared(root)


def expected_window(arrays, seq_id, start):
  """The window by hand: frames ``start ..`` of the sequence, zero past its end."""
  length = SEQUENCES[seq_id][2]
  first = arrays["offsets"][seq_id] + start
  valid = min(T, length - start)
  out = {}
  for name in ("pressure", "image_features", "frames", "theta", "transl", "joints", "contact"):
    value = np.zeros((T, *arrays[name].shape[1:]), arrays[name].dtype)
    value[:valid] = arrays[name][first : first + valid]
    out[name] = value.astype(np.float32) if name == "contact" else value
  for name in ("betas", "mass", "cam_R", "cam_T"):
    out[name] = arrays[name][seq_id]
  out["mask"] = np.arange(T) < valid
  out["seq_id"], out["start"] = np.int32(seq_id), np.int32(start)
  return out


def assert_trees_equal(a, b):
  assert sorted(a) == sorted(b)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def pairs(batches):
  """``(seq_id, start)`` of every real window of a list of batches."""
  return [(int(i), int(s)) for b in batches for i, s in zip(b["seq_id"], b["start"])]


def take(it, n):
  return [next(it) for _ in range(n)]


def test_window_starts():
  np.testing.assert_array_equal(pipeline.window_starts(45, 20, 20), [0, 20, 40])
  np.testing.assert_array_equal(pipeline.window_starts(45, 20, 10), [0, 10, 20, 30])
  np.testing.assert_array_equal(pipeline.window_starts(40, 20, 20), [0, 20])
  np.testing.assert_array_equal(pipeline.window_starts(20, 20, 10), [0])
  np.testing.assert_array_equal(pipeline.window_starts(7, 20, 20), [0])
  np.testing.assert_array_equal(pipeline.window_starts(45, 20, 1), np.arange(26))


def test_dataset_fields_and_pickle(prepared):
  root, _ = prepared
  ds = pipeline.PreparedDataset(root)
  assert ds.num_frames == 72 and ds.feature_dim == FEATURES and ds.frame_shape == FRAME_HW
  assert ds.geometry.shape == (ROWS, COLS) and ds.synthetic
  assert ds.split("train") == (0, 2) and ds.split("val") == (1,)
  assert ds.sequences[2] == pipeline.SequenceInfo("subj/day/s2", "subj", "s2", "train", 65, 7)
  assert isinstance(ds.array("pressure"), np.memmap)
  assert ds.mean_pose()["pose6d"].shape == (24, 6)
  blob = pickle.dumps(ds)
  assert len(blob) < 4000  # the memory maps stay behind (pickling one copies its array)
  again = pickle.loads(blob)
  np.testing.assert_array_equal(again.array("joints"), ds.array("joints"))


@pytest.mark.parametrize(
  "edit, match",
  [
    (lambda ix, r: ix.update(format="other"), "index.json: format"),
    (lambda ix, r: ix["sequences"][1].update(split="test"), r"sequences\[1\].split"),
    (lambda ix, r: ix["sequences"][2].update(length=8), r"sequences\[2\].*runs past num_frames"),
    (lambda ix, r: ix.update(feature_dim=6), r"image_features.npy: expected float32 \(72, 6\)"),
    (
      lambda ix, r: np.save(os.path.join(r, "contact.npy"), np.zeros((72, 10), np.float32)),
      r"contact.npy: expected uint8 \(72, 10\), got float32",
    ),
    (lambda ix, r: os.remove(os.path.join(r, "cam_T.npy")), "missing cam_T.npy"),
  ],
)
def test_bad_dataset_errors(tmp_path, edit, match):
  root = str(tmp_path)
  write_prepared(root)
  with open(os.path.join(root, "index.json")) as f:
    index = json.load(f)
  edit(index, root)
  with open(os.path.join(root, "index.json"), "w") as f:
    json.dump(index, f)
  with pytest.raises((ValueError, FileNotFoundError), match=match):
    pipeline.PreparedDataset(root)


def test_windows_contents_padding_and_mask(prepared):
  root, arrays = prepared
  src = pipeline.WindowSource(root, split=None, window=T, stride=T)
  np.testing.assert_array_equal(src.windows, [[0, 0], [0, 20], [0, 40], [1, 0], [2, 0]])
  for i, (seq_id, start) in enumerate(src.windows):
    assert_trees_equal(src[i], expected_window(arrays, seq_id, start))
  last = src[2]  # sequence 0, frames 40..44 then padding
  np.testing.assert_array_equal(last["mask"], [True] * 5 + [False] * 15)
  assert last["pressure"][4].min() > 0 and not last["pressure"][5:].any()
  assert not last["theta"][5:].any() and not last["image_features"][5:].any()
  assert src[3]["mask"].all()  # exactly one full window
  assert src[4]["mask"].sum() == 7
  with pytest.raises(IndexError):
    src[5]
  assert len(pipeline.WindowSource(root, split="train", window=T, stride=1)) == 26 + 1
  with pytest.raises(ValueError, match="stride"):
    pipeline.WindowSource(root, window=10, stride=11)


def test_batch_shapes_and_dtypes(prepared):
  root, _ = prepared
  b = next(pipeline.make_train_iterator(root, batch_size=3, stride=5))
  B = 3
  expect = {
    "pressure": (np.uint8, (B, T, ROWS, COLS)),
    "image_features": (np.float32, (B, T, FEATURES)),
    "frames": (np.uint8, (B, T, *FRAME_HW)),
    "theta": (np.float32, (B, T, 24, 3)),
    "transl": (np.float32, (B, T, 3)),
    "joints": (np.float32, (B, T, 24, 3)),
    "contact": (np.float32, (B, T, 10)),
    "betas": (np.float32, (B, 10)),
    "mass": (np.float32, (B,)),
    "cam_R": (np.float32, (B, 3, 3)),
    "cam_T": (np.float32, (B, 3)),
    "mask": (np.bool_, (B, T)),
    "seq_id": (np.int32, (B,)),
    "start": (np.int32, (B,)),
  }
  assert sorted(b) == sorted(expect)
  for k, (dtype, shape) in expect.items():
    assert b[k].dtype == dtype and b[k].shape == shape, k
  assert set(np.unique(b["contact"])) <= {0.0, 1.0}


def test_batches_hold_the_right_windows(prepared):
  root, arrays = prepared
  it = pipeline.make_train_iterator(root, batch_size=3, stride=5, seed=2)
  batches = take(it, 3)  # 9 > 7 windows: all of epoch 0, the padded ones included
  assert set(pairs(batches)) == {(0, s) for s in range(0, 30, 5)} | {(2, 0)}
  for b in batches:
    for j, (seq_id, start) in enumerate(zip(b["seq_id"], b["start"])):
      assert_trees_equal({k: v[j] for k, v in b.items()}, expected_window(arrays, seq_id, start))


def test_dataset_without_features_or_frames(tmp_path):
  root = str(tmp_path)
  write_prepared(root, features=False, frames=False)
  b = pipeline.WindowSource(root)[0]
  assert "image_features" not in b and "frames" not in b and b["pressure"].shape == (T, ROWS, COLS)


def test_seeded_order_and_epoch_coverage(prepared):
  root, _ = prepared
  kw = dict(batch_size=4, stride=1, num_epochs=2, drop_remainder=False)  # 27 windows per epoch
  every = sorted(map(tuple, pipeline.WindowSource(root, stride=1).windows.tolist()))
  a = list(pipeline.make_train_iterator(root, seed=3, **kw))
  b = list(pipeline.make_train_iterator(root, seed=3, **kw))
  c = list(pipeline.make_train_iterator(root, seed=4, **kw))
  assert len(a) == 14 and a[-1]["seq_id"].shape == (2,)  # 54 windows = 13 x 4 + 2
  for x, y in zip(a, b):
    assert_trees_equal(x, y)
  order_a, order_c = pairs(a), pairs(c)
  assert sorted(order_a[:27]) == every and sorted(order_a[27:]) == every
  assert order_a[:27] != order_a[27:]  # a new permutation each epoch
  assert order_a != order_c and sorted(order_c[:27]) == every
  assert order_a[:27] != sorted(order_a[:27])  # shuffled at all
  plain = pairs(pipeline.make_train_iterator(root, shuffle=False, **kw))
  assert plain[:27] == every
  full = list(pipeline.make_train_iterator(root, seed=3, **{**kw, "drop_remainder": True}))
  assert len(full) == 13


def test_shards_take_their_rows_of_the_same_global_batches(prepared):
  root, _ = prepared
  kw = dict(batch_size=4, stride=1, num_epochs=1, drop_remainder=True, seed=1)
  whole = list(pipeline.make_train_iterator(root, shard_index=0, shard_count=1, **kw))
  s0 = list(pipeline.make_train_iterator(root, shard_index=0, shard_count=2, **kw))
  s1 = list(pipeline.make_train_iterator(root, shard_index=1, shard_count=2, **kw))
  assert len(whole) == len(s0) == len(s1) == 6  # 27 windows: 6 global batches of 4
  for b, x, y in zip(whole, s0, s1):
    assert x["seq_id"].shape == (2,)
    assert_trees_equal({k: np.concatenate([x[k], y[k]]) for k in b}, b)
  every = sorted(map(tuple, pipeline.WindowSource(root, stride=1).windows.tolist()))
  assert len(set(pairs(s0 + s1))) == 24 and set(pairs(s0 + s1)) <= set(every)
  one = dict(kw, num_epochs=None)
  assert pairs(take(pipeline.make_train_iterator(root, **one), 6)) == pairs(whole)  # one process
  with pytest.raises(ValueError, match="shard_index"):
    pipeline.make_train_iterator(root, shard_index=2, shard_count=2)
  with pytest.raises(ValueError, match="both"):
    pipeline.make_train_iterator(root, shard_index=0)
  with pytest.raises(ValueError, match="batch_size .3, the global batch. must divide by shard"):
    pipeline.make_train_iterator(root, batch_size=3, shard_index=0, shard_count=2)
  with pytest.raises(ValueError, match="drop_remainder=True"):
    pipeline.make_train_iterator(
      root, **dict(kw, drop_remainder=False), shard_index=0, shard_count=2
    )


def test_exact_resume_from_state(prepared):
  root, _ = prepared
  kw = dict(batch_size=4, stride=1, seed=7)  # endless; 27 windows, so batch 9 crosses epoch 1
  it = pipeline.make_train_iterator(root, **kw)
  take(it, 5)
  state = it.get_state()
  json.dumps(state)  # a small JSON document
  ahead = take(it, 4)
  again = pipeline.make_train_iterator(root, **kw)
  again.set_state(state)
  for x, y in zip(ahead, take(again, 4)):
    assert_trees_equal(x, y)


def test_exact_resume_through_orbax(prepared, tmp_path):
  root, _ = prepared
  kw = dict(batch_size=4, stride=2, seed=11)
  it = pipeline.make_train_iterator(root, **kw)
  take(it, 3)
  mngr = ocp.CheckpointManager(str(tmp_path / "ckpt"), item_names=("data",))
  mngr.save(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
  mngr.wait_until_finished()
  ahead = take(it, 3)
  fresh = pipeline.make_train_iterator(root, **kw)
  restored = ocp.CheckpointManager(str(tmp_path / "ckpt"), item_names=("data",)).restore(
    3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh))
  )["data"]
  for x, y in zip(ahead, take(restored, 3)):
    assert_trees_equal(x, y)


def test_eval_windows_ordered_and_padded(prepared):
  root, arrays = prepared
  ds = pipeline.make_eval_windows(root, split="train", window=T, stride=10, batch_size=3)
  assert len(ds) == 2  # windows (0,0) (0,10) (0,20) (0,30) (2,0), then one filler
  batches = [ds[0], ds[1]]
  assert pairs(batches) == [(0, 0), (0, 10), (0, 20), (0, 30), (2, 0), (-1, 0)]
  last = batches[1]
  assert not last["mask"][2].any() and not last["pressure"][2].any() and not last["betas"][2].any()
  for k, v in expected_window(arrays, 2, 0).items():
    np.testing.assert_array_equal(last[k][1], v, err_msg=k)
  for x, y in zip(batches, list(ds)):
    assert_trees_equal(x, y)


def test_one_worker_process_gives_the_same_batches_and_resumes(prepared):
  root, _ = prepared
  kw = dict(batch_size=4, stride=1, seed=5, worker_count=1)
  local = take(pipeline.make_train_iterator(root, **{**kw, "worker_count": 0}), 4)
  it = pipeline.make_train_iterator(root, **kw)
  try:
    got = take(it, 2)
    state = it.get_state()
    got += take(it, 2)
  finally:
    it.close()
  resumed = pipeline.make_train_iterator(root, **kw)  # the state's layout depends on workers
  try:
    resumed.set_state(state)
    got += take(resumed, 2)
  finally:
    resumed.close()
  for x, y in zip(local + local[2:], got):
    assert_trees_equal(x, y)


def test_neighbouring_seeds_do_not_share_epochs(prepared):
  root = prepared[0]
  kw = dict(batch_size=1, stride=1, num_epochs=2, drop_remainder=False)
  a = [
    int(b["seq_id"][0]) * 1000 + int(b["start"][0])
    for b in pipeline.make_train_iterator(root, seed=0, **kw)
  ]
  b = [
    int(b["seq_id"][0]) * 1000 + int(b["start"][0])
    for b in pipeline.make_train_iterator(root, seed=1, **kw)
  ]
  half = len(a) // 2
  assert sorted(a[:half]) == sorted(a[half:])  # each epoch covers every window once
  assert a[half:] != b[:half]  # epoch 2 of seed 0 is not epoch 1 of seed 1


def test_random_batch_layout_and_padding():
  from frappe_jax.data.pipeline import random_batch

  b = random_batch(3, 5, (4, 6), feature_dim=7, lengths=[5, 2, 0], seed=1)
  shapes = {k: v.shape for k, v in b.items()}
  assert shapes == {
    "pressure": (3, 5, 4, 6),
    "theta": (3, 5, 24, 3),
    "transl": (3, 5, 3),
    "contact": (3, 5, 10),
    "betas": (3, 10),
    "cam_R": (3, 3, 3),
    "mask": (3, 5),
    "seq_id": (3,),
    "start": (3,),
    "image_features": (3, 5, 7),
  }
  assert b["pressure"].dtype == np.uint8 and b["mask"].dtype == bool
  np.testing.assert_array_equal(b["mask"].sum(1), [5, 2, 0])
  for k in ("pressure", "theta", "transl", "contact", "image_features"):
    assert not np.any(b[k][~b["mask"]]), k  # padding is zero
    assert np.any(b[k][b["mask"]]), k
  np.testing.assert_array_equal(random_batch(2, 4, (3, 3))["mask"].sum(1), [4, 2])
  with pytest.raises(ValueError, match="lengths"):
    random_batch(2, 4, (3, 3), lengths=[1, 2, 3])
