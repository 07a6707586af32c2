"""frappe_jax.vision: the HRNet backbone against torch, its weight import, the crop rule, the
frame and box readers, the features pipeline and ``frappe-jax features``.

The torch fixtures come from tests/data/make_hrnet_fixture.py (SYNTHETIC random weights): a small
HRNet (W4) saved in CLIFF's checkpoint layout with its outputs on fixed crops, and the key list
of the full HRNet-W48.
"""

import json
import pathlib
import sys

import jax
import numpy as np
import pytest

from frappe_jax import cli, vision
from frappe_jax._pickle import load_pth
from frappe_jax.data import motionpro

DATA = pathlib.Path(__file__).resolve().parent / "data"
TINY = DATA / "hrnet_tiny.pth"
TINY_CONFIG = dict(
  width=4, num_blocks=2, num_modules=(1, 1, 2), head_channels=(4, 8, 8, 16), feature_dim=64
)
W48_PARAMETERS = 75_420_864  # HRNet-W48-C's 77.47 M less its 2048 x 1000 + 1000 classifier


@pytest.fixture(scope="module")
def tiny():
  return vision.import_hrnet(TINY)


@pytest.fixture(scope="module")
def tiny_state():
  return load_pth(TINY)


# --------------------------------------------------------------------------- network and weights


def test_import_reproduces_the_torch_network(tiny):
  model, variables = tiny
  assert model == vision.HRNet(**TINY_CONFIG)  # read from the checkpoint's shapes
  io = np.load(DATA / "hrnet_tiny_io.npz")
  out = jax.jit(model.apply)(variables, io["inputs"])
  assert out.shape == (3, 64) and out.dtype == np.float32
  assert np.abs(io["features"]).mean() > 0.1  # the comparison is not of near-zeros
  np.testing.assert_allclose(np.asarray(out), io["features"], atol=1e-4, rtol=1e-4)


def test_leaves_map_to_torch_tensors(tiny, tiny_state):
  _, variables = tiny
  state = tiny_state["model"]
  conv = state["module.encoder.stage4.1.fuse_layers.3.0.2.0.weight"]  # (O, I, kh, kw)
  kernel = variables["params"]["stage4.1"]["fuse_layers.3.0.2.0"]["kernel"]
  np.testing.assert_array_equal(np.asarray(kernel), conv.transpose(2, 3, 1, 0))
  bn = "module.encoder.downsamp_modules.2.1."
  layer = variables["params"]["downsamp_modules.2.1"]
  stats = variables["batch_stats"]["downsamp_modules.2.1"]
  for got, key in (
    (layer["scale"], "weight"),
    (layer["bias"], "bias"),
    (stats["mean"], "running_mean"),
    (stats["var"], "running_var"),
  ):
    np.testing.assert_array_equal(np.asarray(got), state[bn + key])
  bias = variables["params"]["final_layer.0"]["bias"]
  np.testing.assert_array_equal(np.asarray(bias), state["module.encoder.final_layer.0.bias"])


def test_w48_has_cliff_encoders_keys_and_shapes():
  layout = vision.torch_layout(vision.HRNet())
  keys = {k: tuple(s) for k, s in json.loads((DATA / "hrnet_w48_keys.json").read_text())}
  assert {k: s for k, (_, s) in layout.items()} == keys
  params = sum(int(np.prod(s)) for path, s in layout.values() if path[0] == "params")
  assert params == W48_PARAMETERS
  assert vision.infer_config(keys) == vision.HRNet()
  assert vision.HRNet().feature_dim == 2048


def test_bad_image_sizes_are_refused(tiny):
  model, variables = tiny
  with pytest.raises(ValueError, match="multiples of 32"):
    model.apply(variables, np.zeros((1, 96, 48, 3), np.float32))


def _state(tiny_state, drop=(), add=None):
  state = {k: v for k, v in tiny_state["model"].items() if k not in drop}
  state.update(add or {})
  return {"model": state}


def test_missing_key_is_named(tiny_state):
  key = "module.encoder.stage4.1.fuse_layers.3.0.2.1.running_var"
  with pytest.raises(ValueError, match=r"lacks 1 of the \d+ keys needed: 'stage4\.1\.fuse"):
    vision.hrnet_variables(_state(tiny_state, drop=[key]), source="ckpt.pt")


def test_unknown_key_is_named(tiny_state):
  extra = {"module.encoder.stage5.0.conv.weight": np.zeros((4, 4, 1, 1), np.float32)}
  with pytest.raises(ValueError, match=r"1 keys the network does not: 'module\.encoder\.stage5"):
    vision.hrnet_variables(_state(tiny_state, add=extra), source="ckpt.pt")
  # Beside the encoder only CLIFF's regressor is expected.
  extra = {"module.smpl.faces": np.zeros(3, np.float32)}
  with pytest.raises(ValueError, match=r"are neither: 'module\.smpl\.faces'"):
    vision.hrnet_variables(_state(tiny_state, add=extra), source="ckpt.pt")


def test_wrong_shape_is_named(tiny_state):
  bad = {"module.encoder.conv1.weight": np.zeros((64, 3, 5, 5), np.float32)}
  with pytest.raises(
    ValueError, match=r"ckpt\.pt: field 'module\.encoder\.conv1\.weight' has shape"
  ):
    vision.hrnet_variables(_state(tiny_state, add=bad), source="ckpt.pt")


def test_non_finite_weights_are_refused_naming_the_tensor(tiny_state):
  # Issue 28, attack 6: features from NaN weights would be written without a word.
  key = "module.encoder.conv1.weight"
  w = np.array(tiny_state["model"][key])
  w[0, 0, 0, 1] = -np.inf
  with pytest.raises(
    ValueError, match=r"ckpt\.pt: field 'module\.encoder\.conv1\.weight' holds 1 NaN or infin"
  ):
    vision.hrnet_variables(_state(tiny_state, add={key: w}), source="ckpt.pt")


def test_checkpoint_of_another_network_names_keys_that_do_not_fit():
  resnet = {
    "conv1.weight": np.zeros((64, 3, 7, 7), np.float32),
    "layer1.0.conv1.weight": np.zeros((64, 64, 3, 3), np.float32),
    "fc.weight": np.zeros((1000, 2048), np.float32),
  }
  with pytest.raises(ValueError, match=r"not the weights of HRNet\(width=48.*'fc\.weight'"):
    vision.hrnet_variables({"state_dict": resnet}, source="resnet.pth")


def test_a_file_that_is_not_a_state_dict_is_refused():
  # A torch .pth holding one tensor (the features fixture of test_motionpro).
  with pytest.raises(ValueError, match=r"feature_hrnet_8x16\.pth: expected a torch state dict"):
    vision.import_hrnet(DATA / "feature_hrnet_8x16.pth")


# --------------------------------------------------------------------------- crops


def _reference_crop(frame, box, size=(256, 192)):
  """The release's crop written out in NumPy: a zero canvas, then cv2's bilinear resize."""
  x1, y1, x2, y2 = (float(v) for v in box)
  h = 1.1 * max((x2 - x1) * size[0] / size[1], y2 - y1)
  w = h * size[1] / size[0]
  cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
  u0, v0, u1, v1 = round(cx - w / 2), round(cy - h / 2), round(cx + w / 2), round(cy + h / 2)
  v, u = np.arange(v0, v1)[:, None], np.arange(u0, u1)[None, :]
  inside = (v >= 0) & (v < frame.shape[0]) & (u >= 0) & (u < frame.shape[1])
  pixels = frame[np.clip(v, 0, frame.shape[0] - 1), np.clip(u, 0, frame.shape[1] - 1)]
  canvas = np.where(inside[..., None], pixels, 0.0)

  def resize_matrix(n_in, n_out):
    m = np.zeros((n_out, n_in))
    for j in range(n_out):
      s = min(max((j + 0.5) * n_in / n_out - 0.5, 0), n_in - 1)
      lo = int(np.floor(s))
      m[j, lo] += 1 - (s - lo)
      m[j, min(lo + 1, n_in - 1)] += s - lo
    return m

  rows, cols = resize_matrix(v1 - v0, size[0]), resize_matrix(u1 - u0, size[1])
  return np.einsum("iv,vuc,ju->ijc", rows, canvas, cols, optimize=True)


def test_crop_window_by_hand():
  # Box 30 x 71 at centre (45, 65.5): scale max(30 * 4/3, 71) / 200 * 1.1 = 0.3905, so the
  # window is 78.1 pixels tall and 58.575 wide: columns round(15.7125) = 16 .. round(74.2875) =
  # 74, rows round(26.45) = 26 .. round(104.55) = 105.
  assert np.asarray(vision.crop_windows(np.array([30.0, 30.0, 60.0, 101.0]))).tolist() == [
    16,
    26,
    74,
    105,
  ]
  # A wide box: the width sets the scale, 40 * 4/3 * 1.1 = 58.67 pixels tall, 44 wide.
  assert np.asarray(vision.crop_windows(np.array([0.0, 0.0, 40.0, 20.0]))).tolist() == [
    -2,
    -19,
    42,
    39,
  ]


def test_crop_of_a_ramp_by_hand():
  # Channel 0 holds the column, channel 1 the row: bilinear sampling reproduces a ramp exactly,
  # so the crop holds the window's sample positions.
  frame = np.zeros((128, 100, 3), np.uint8)
  frame[..., 0] = np.arange(100)[None, :]
  frame[..., 1] = np.arange(128)[:, None]
  frame[..., 2] = 7
  out = np.asarray(vision.crop(frame, np.array([30.0, 30.0, 60.0, 101.0], np.float32)))
  assert out.shape == (256, 192, 3) and out.dtype == np.float32
  cols = 16 + np.clip((np.arange(192) + 0.5) * 58 / 192 - 0.5, 0, 57)
  rows = 26 + np.clip((np.arange(256) + 0.5) * 79 / 256 - 0.5, 0, 78)
  np.testing.assert_allclose(out[0, :, 0], cols, atol=1e-4)
  np.testing.assert_allclose(out[:, 0, 1], rows, atol=1e-4)
  np.testing.assert_allclose(out[..., 2], 7.0, atol=1e-5)


def test_crops_match_the_release_rule_partly_outside_the_frame():
  rng = np.random.default_rng(3)
  frames = rng.integers(0, 256, (2, 3, 60, 80, 3), dtype=np.uint8)
  boxes = np.array(
    [
      [[-30.3, -10.2, 20.1, 50.4], [60.2, 30.1, 95.3, 75.2], [10.3, 5.7, 41.9, 44.1]],
      [[-100.0, -100.0, -60.0, -40.0], [5.1, 10.2, 75.3, 20.4], [30.2, 0.1, 50.3, 60.2]],
    ],
    np.float32,
  )
  out = np.asarray(vision.crop(frames, boxes))
  assert out.shape == (2, 3, 256, 192, 3) and out.dtype == np.float32
  for index in np.ndindex(2, 3):
    want = _reference_crop(frames[index], boxes[index])
    np.testing.assert_allclose(out[index], want, atol=2e-3, err_msg=str(index))
  assert np.all(out[1, 0] == 0)  # a box wholly outside the frame crops to zeros
  assert np.all(out[0, 0, :, 0] == 0) and np.any(out[0, 0] > 0)  # partly outside: zero padded


def test_crop_shape_mismatch_is_refused():
  with pytest.raises(ValueError, match="leading shape"):
    vision.crop(np.zeros((2, 8, 8, 3), np.uint8), np.zeros((3, 4), np.float32))


def test_normalize_uses_imagenet_mean_and_std():
  out = np.asarray(vision.normalize(np.array([[255.0, 0.0, 127.5]])))
  want = [(1 - 0.485) / 0.229, (0 - 0.456) / 0.224, (0.5 - 0.406) / 0.225]
  np.testing.assert_allclose(out[0], want, rtol=1e-6)


# --------------------------------------------------------------------------- boxes


def test_missing_boxes_repeat_the_last_one():
  nan = [np.nan] * 4
  a, b = [1.0, 2.0, 11.0, 22.0], [5.0, 6.0, 15.0, 26.0]
  out = vision.fill_missing_boxes(np.array([nan, a, nan, nan, b, nan]))
  assert out.dtype == np.float32
  np.testing.assert_array_equal(out, np.array([a, a, a, a, b, b], np.float32))


@pytest.mark.parametrize(
  "rows, match",
  [
    ([[np.nan] * 4] * 3, r"b\.npy: field 'boxes' has no box at all"),
    ([[0, 0, 10, 10], [1, np.nan, 5, 5]], r"b\.npy: field 'boxes' row 1 .* four finite"),
    ([[0, 0, 10, 10], [0, 0, np.inf, 5]], r"row 1 .* four finite"),
    ([[0, 0, 10, 10], [5, 0, 5, 10]], r"row 1 .* x1 < x2 and y1 < y2"),
  ],
)
def test_bad_boxes_are_named(rows, match):
  with pytest.raises(ValueError, match=match):
    vision.fill_missing_boxes(np.array(rows, np.float64), "b.npy")


def test_read_boxes_formats_and_errors(tmp_path):
  boxes = np.array([[1, 2, 11, 22], [np.nan] * 4, [5, 6, 15, 26]], np.float64)
  np.save(tmp_path / "boxes.npy", boxes)
  np.testing.assert_array_equal(vision.read_boxes(tmp_path / "boxes.npy")[1], boxes[0])
  # The release's bbox.npy: [frame, x1, y1, x2, y2, score, 0.99, 0].
  release = np.concatenate([np.arange(3)[:, None], boxes, np.ones((3, 3))], axis=1)
  np.save(tmp_path / "bbox.npy", release)
  np.testing.assert_array_equal(
    vision.read_boxes(tmp_path / "bbox.npy"), vision.read_boxes(tmp_path / "boxes.npy")
  )
  release[1, 0] = 7
  np.save(tmp_path / "bbox.npy", release)
  with pytest.raises(ValueError, match="column 0 is not the frame index"):
    vision.read_boxes(tmp_path / "bbox.npy")
  np.save(tmp_path / "bad.npy", np.zeros((3, 5)))
  with pytest.raises(ValueError, match=r"bad\.npy: field 'boxes' has shape \(3, 5\)"):
    vision.read_boxes(tmp_path / "bad.npy")
  np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
  with pytest.raises(ValueError, match=r"obj\.npy: field 'boxes': it holds Python objects"):
    vision.read_boxes(tmp_path / "obj.npy")


# --------------------------------------------------------------------------- frames


def _frame(t, shape=(48, 64)):
  """A SYNTHETIC frame: a colour that encodes ``t`` and a bright block that moves with it."""
  frame = np.full((*shape, 3), (20 * t, 100, 200 - 20 * t), np.uint8)
  frame[8:24, 4 + 4 * t : 20 + 4 * t] = 250
  return frame


def _write_folder(folder, frames):
  from PIL import Image

  folder.mkdir()
  for t, frame in reversed(list(enumerate(frames))):  # written out of order
    Image.fromarray(frame).save(folder / f"{t:06d}.png")
  (folder / "notes.txt").write_text("not a frame")


def test_image_folder_frames_in_name_order(tmp_path):
  frames = [_frame(t) for t in range(4)]
  _write_folder(tmp_path / "color", frames)
  source = vision.open_frames(tmp_path / "color")
  assert source.count == 4
  got = list(source)
  assert all(g.dtype == np.uint8 and g.shape == (48, 64, 3) for g in got)
  np.testing.assert_array_equal(np.stack(got), np.stack(frames))
  (tmp_path / "empty").mkdir()
  with pytest.raises(ValueError, match="no .png/.jpg/.jpeg images"):
    vision.open_frames(tmp_path / "empty")
  (tmp_path / "color" / "000009.png").write_bytes(b"not a png")
  with pytest.raises(ValueError, match=r"000009\.png: cannot read the image"):
    list(vision.open_frames(tmp_path / "color"))


def test_mp4_frames(tmp_path):
  import av

  frames = [_frame(t) for t in range(5)]
  path = tmp_path / "clip.mp4"
  with av.open(str(path), "w") as container:
    stream = container.add_stream("mpeg4", rate=30)
    stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
    stream.bit_rate = 4_000_000
    for frame in frames:
      container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
    container.mux(stream.encode())
  source = vision.open_frames(path)
  got = np.stack(list(source))
  assert source.count in (None, 5)
  assert got.shape == (5, 48, 64, 3) and got.dtype == np.uint8
  # Lossy (YUV 4:2:0, MPEG-4): each frame is close to its original, far from the others.
  errors = np.abs(got[:, None].astype(float) - np.stack(frames)[None]).mean(axis=(2, 3, 4))
  assert np.all(np.diag(errors) < 6) and np.all(np.argmin(errors, axis=1) == np.arange(5))


def test_video_that_cannot_be_decoded(tmp_path):
  path = tmp_path / "broken.mp4"
  path.write_bytes(b"\x00\x01 this is not a video" * 50)
  with pytest.raises(ValueError, match=r"broken\.mp4: not a video file that can be decoded"):
    vision.open_frames(path)
  with pytest.raises(FileNotFoundError, match="no such video file or image folder"):
    vision.open_frames(tmp_path / "absent.mp4")


def test_video_without_pyav_says_how_to_install(tmp_path, monkeypatch):
  (tmp_path / "clip.mp4").write_bytes(b"")
  monkeypatch.setitem(sys.modules, "av", None)
  with pytest.raises(ImportError, match=r"frappe_jax\[video\]"):
    vision.open_frames(tmp_path / "clip.mp4")


# --------------------------------------------------------------------------- features and the CLI

BOXES = np.array(
  [[4, 6, 30, 40], [-10, 0, 20, 47], [30, 10, 70, 50], [20, 5, 44, 45]], np.float32
)  # the second and third leave the 64 x 48 frame


def test_features_follow_their_frames(tiny):
  model, variables = tiny
  frames = [_frame(t) for t in range(4)]
  done = []
  out = vision.extract_features(frames, BOXES, model, variables, batch_size=3, progress=done.append)
  assert out.shape == (4, 64) and out.dtype == np.float32 and done == [3, 4]
  # Reversed, the last frame lands in a full batch instead of the padded one: rows stay with
  # their frames, whatever the batching.
  rev = vision.extract_features(frames[::-1], BOXES[::-1], model, variables, batch_size=3)
  np.testing.assert_allclose(rev[::-1], out, atol=1e-5)
  assert np.abs(out[0] - out[1]).max() > 1e-3  # different frames, different features
  with pytest.raises(ValueError, match=r"clip: 3 frames, but 4 boxes"):
    vision.extract_features(frames[:3], BOXES, model, variables, batch_size=3, source="clip")
  with pytest.raises(ValueError, match=r"clip: frame 1 is \(48, 32, 3\) uint8, but frame 0"):
    vision.extract_features(
      [frames[0], frames[1][:, :32]], BOXES[:2], model, variables, source="clip"
    )


def test_boxes_outside_the_frame_are_refused_or_counted(tiny):
  # Issue 28, attack 7: boxes that miss the 64 x 48 frame gave features of black crops silently.
  model, variables = tiny
  frames = [_frame(t) for t in range(4)]
  away = BOXES + np.float32([100, 0, 100, 0])  # every box right of the frame (x1 >= 64)
  with pytest.raises(
    ValueError, match=r"clip: all 4 boxes entirely outside the 64 x 48 \(width x height\) frames"
  ):
    vision.extract_features(frames, away, model, variables, batch_size=3, source="clip")
  some = BOXES.copy()
  some[1] = [-30, 0, 0, 47]  # ends on the left edge: no pixel of the frame
  some[3] = [10, 48, 20, 60]  # starts on the bottom edge
  with pytest.warns(
    UserWarning, match=r"clip: 2 of 4 frames have boxes entirely outside .*\[1, 3\]"
  ):
    out = vision.extract_features(frames, some, model, variables, batch_size=3, source="clip")
  assert out.shape == (4, 64)


def test_cli_features_plug_into_prepare(tmp_path, tiny, capsys):
  model, variables = tiny
  frames = [_frame(t) for t in range(4)]
  _write_folder(tmp_path / "color", frames)
  np.save(tmp_path / "bbox.npy", BOXES)
  seq = tmp_path / "seq"
  args = ["features", "--video", str(tmp_path / "color"), "--boxes", str(tmp_path / "bbox.npy")]
  args += ["--weights", str(TINY), "--out", str(seq / "feature_hrnet.npy"), "--batch", "3"]
  assert cli.main(args) == 0
  assert "4 x 64 float32 features" in capsys.readouterr().out
  features, path = motionpro._read_features(seq)
  assert path.name == "feature_hrnet.npy" and features.shape == (4, 64)
  want = vision.extract_features(frames, BOXES, model, variables, batch_size=3)
  np.testing.assert_array_equal(features, want)
  # One box too few: the counts are compared before any weights are read.
  np.save(tmp_path / "short.npy", BOXES[:3])
  args[4] = str(tmp_path / "short.npy")
  assert cli.main(args) == 2
  assert "has 4 frames but" in capsys.readouterr().err
