"""The authors' release reproduced: parameter counts, the configs, the torch-free weight import
against torch's own outputs, the torchvision encoder start, the release's training protocol, the
``import-torch`` command and the first-frame heading alignment of the pose table.

The torch fixtures (``tests/data/release_tiny*.pth``, ``release_tiny_io.npz``,
``torchvision_resnet18_tiny.pth``) come from ``tests/data/make_release_fixtures.py``: the release's
forward pass written in torch at D = 16 with random (SYNTHETIC) weights.
"""

import collections
import math
import os
import pathlib
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from frappe_jax.configs._base import base_config
from frappe_jax.configs.frappe_release import release_protocol

from frappe_jax import body, cli, mat, metrics, train
from frappe_jax._log import read_log
from frappe_jax._pickle import UnsafePickleError, load_pth, safe_load_pickle
from frappe_jax.data import pipeline, prepare
from frappe_jax.data.synthetic import generate_dataset
from frappe_jax.models import (
  abstract_variables,
  build_model,
  encoder_from_torchvision,
  import_torch_state_dict,
  model_config,
  param_counts,
)

DATA = pathlib.Path(__file__).resolve().parent / "data"
# The fixture's widths (make_release_fixtures.py): D 16 with 16 per GRU direction, 4 heads.
TINY = dict(
  encoder_width=2, feature_dim=16, gru_hidden=16, num_heads=4, regressor_hidden=32, fcam_ff_dim=16
)
OUTPUTS = ("pose6d", "betas", "transl")


def _release(kind="frappe", size="small", **overrides):
  config = release_protocol(base_config(kind, size))
  config.model.update(TINY, **overrides)
  return config


# --------------------------------------------------------------------------- configs and counts


def test_frappe_release_has_the_releases_parameter_count():
  config = train.load_config("frappe_release")
  counts = param_counts(abstract_variables(config.model)["params"])
  # The release's counts per block, from the layer shapes of its lib/model/FRAPPE.py.
  gru = 2 * (3 * 2048 * (2048 + 2048) + 6 * 2048) + 2 * (3 * 2048 * (4096 + 2048) + 6 * 2048)
  attention = 4 * 2048 * 2048 + 4 * 2048
  ffn = 2 * (2048 * 2048 + 2048) + 2 * 2048
  fc_output = 4096 * 2048 + 2048
  regressor = (2205 * 1024 + 1024) + (1024 * 1024 + 1024) + 1024 * 157 + 157
  assert gru + 4096 * 2048 + 2048 == 134_268_928
  assert counts["temporal_encoder"] == 134_268_928
  assert counts["self_attention"] == attention == 16_785_408
  assert counts["fusion_block"] == attention + ffn + fc_output
  assert counts["regressor"] == regressor == 3_469_469
  assert counts["pressure_encoder"] == 12_218_304
  assert counts["total"] == 200_314_973
  pressure = param_counts(abstract_variables(train.load_config("pressure_release").model)["params"])
  assert pressure["total"] == 200_314_973 - counts["fusion_block"]
  # The paper-text model is unchanged.
  assert param_counts(abstract_variables(model_config("published", "frappe"))["params"])[
    "total"
  ] == (158_345_299)


RELEASE_FIELDS = [
  "data.eval_stride",
  "data.shuffle",
  "loss.pose_representation",
  "loss.rho.joints3d",
  "loss.rho.proj2d",
  "loss.rho.trans",
  "model.attention_axis",
  "model.estimate_shape",
  "model.ffn_activation",
  "model.ffn_dropout",
  "model.fusion_norm",
  "model.gru_hidden",
  "model.regressor_activation",
  "model.shared_self_attention",
  "model.stem_padding",
  "model.temporal",
  "optim.plateau_every",
]


def test_release_configs_differ_from_the_paper_text_ones_only_in_the_release_fields(config_diff):
  for paper, release in (("frappe", "frappe_release"), ("pressure_only", "pressure_release")):
    a, b = train.load_config(paper).to_dict(), train.load_config(release).to_dict()
    assert sorted(config_diff(a, b)) == RELEASE_FIELDS, release
  c = train.load_config("frappe_release")
  assert c.model.regressor_activation is None and c.model.gru_hidden == 2048
  assert dict(c.loss.rho) == {
    "pose": "squared",
    "joints3d": "huber",
    "proj2d": "huber",
    "trans": "huber",
    "contact": "squared",
  }
  assert (c.data.eval_stride, c.data.shuffle, c.optim.plateau_every) == (20, False, "epoch")


def test_stored_config_keeps_the_release_types(tmp_path):
  config = train.load_config("frappe_release")
  train.save_config(config, tmp_path)
  stored = train.stored_config(tmp_path)
  assert stored.to_dict() == config.to_dict() and stored.model.regressor_activation is None
  # A None field takes a string back, and a per-term rho is set term by term.
  stored = train.apply_overrides(stored, ["model.regressor_activation=relu", "loss.rho.pose=huber"])
  assert stored.model.regressor_activation == "relu" and stored.loss.rho.pose == "huber"
  with pytest.raises(ValueError, match="loss.rho' is a section"):
    train.apply_overrides(stored, ["loss.rho=huber"])
  # A run stored before rho became a section: its one penalty applies to every term.
  text = (tmp_path / "config.json").read_text()
  old = text.replace('"rho": {', '"rho": "huber", "rho_was": {')
  (tmp_path / "config.json").write_text(old)
  assert set(train.stored_config(tmp_path).loss.rho.values()) == {"huber"}


def test_bad_release_switches_are_refused():
  for field, value, match in (
    ("attention_axis", "batch", "attention_axis"),
    ("ffn_activation", "tanh", "ffn_activation"),
    ("regressor_activation", "gelu", "regressor_activation"),
    ("ffn_dropout", 1.0, "ffn_dropout"),
    ("stem_padding", -1, "stem_padding"),
  ):
    config = _release().model
    config[field] = value
    with pytest.raises(ValueError, match=match):
      build_model(config)


# --------------------------------------------------------------------------- the weight import


@pytest.fixture(scope="module")
def fixture_io():
  with np.load(DATA / "release_tiny_io.npz") as f:
    return dict(f)


@pytest.fixture(scope="module")
def imported():
  return import_torch_state_dict(DATA / "release_tiny.pth", _release().model)


def _apply(config, variables, io, kind="frappe", batch=slice(None)):
  pressure = jnp.asarray(io["pressure"][batch].astype(np.uint8))
  mask = jnp.ones(pressure.shape[:2], bool)
  extra = {"image_features": jnp.asarray(io["image_features"][batch])} if kind == "frappe" else {}
  out = build_model(config).apply(variables, pressure, mask, **extra, train=False)
  return jax.tree.map(np.asarray, out)


def _assert_release_outputs(out, io, prefix=""):
  for key in OUTPUTS:
    np.testing.assert_allclose(out[key], io[prefix + key], rtol=1e-5, atol=1e-5, err_msg=key)
  # rotmat is Gram-Schmidt of pose6d (the same formula on both sides); the normalisation of short
  # 6D columns amplifies the last-bit differences of pose6d a little.
  np.testing.assert_allclose(out["rotmat"], io[prefix + "rotmat"], atol=5e-5)


def test_import_reproduces_the_releases_outputs(imported, fixture_io):
  config, variables = imported
  # The regressor's starting point comes from the file's buffers.
  state = load_pth(DATA / "release_tiny.pth")["model_state_dict"]
  np.testing.assert_allclose(
    np.asarray(config.init_pose6d).reshape(-1), state["module.regressor.init_pose"][0], rtol=1e-6
  )
  np.testing.assert_allclose(config.init_betas, state["module.regressor.init_shape"][0], rtol=1e-6)
  np.testing.assert_allclose(config.init_transl, state["module.regressor.init_trans"][0], rtol=1e-6)
  out = _apply(config, variables, fixture_io)
  _assert_release_outputs(out, fixture_io)
  assert out["betas"].shape == (5, 6, 10)


def test_windows_attention_depends_on_the_batch_and_time_attention_does_not(imported, fixture_io):
  config, variables = imported
  full = _apply(config, variables, fixture_io)
  first4 = _apply(config, variables, fixture_io, batch=slice(0, 4))
  # Attention over the windows axis: the same window in another batch gives other outputs.
  assert np.abs(first4["transl"] - full["transl"][:4]).max() > 1e-3
  timed = config.copy_and_resolve_references()
  timed.attention_axis = "time"
  t_full = _apply(timed, variables, fixture_io)
  t_first4 = _apply(timed, variables, fixture_io, batch=slice(0, 4))
  np.testing.assert_allclose(t_first4["transl"], t_full["transl"][:4], rtol=1e-5, atol=1e-6)
  assert np.abs(t_full["transl"] - fixture_io["transl"]).max() > 1e-3


def test_import_of_the_pressure_path_from_a_bare_state_dict(fixture_io):
  config, variables = import_torch_state_dict(
    DATA / "release_tiny_pressure.pth", _release("pressure").model
  )
  assert set(variables["params"]) == {
    "pressure_encoder",
    "temporal_encoder",
    "self_attention",
    "regressor",
  }
  _assert_release_outputs(
    _apply(config, variables, fixture_io, "pressure"), fixture_io, "pressure_"
  )


@pytest.fixture(scope="module")
def state_dict():
  return dict(load_pth(DATA / "release_tiny.pth")["model_state_dict"])


def test_state_dicts_that_do_not_fit_name_the_key(state_dict):
  config = _release().model
  # A missing key, an unexpected one, a wrong shape: each named (with both shapes).
  missing = {k: v for k, v in state_dict.items() if k != "module.gru.gru.bias_hh_l1_reverse"}
  with pytest.raises(
    ValueError, match=r"lacks 1 of the 149 keys it needs: 'gru\.gru\.bias_hh_l1_reverse'$"
  ):
    import_torch_state_dict(missing, config)
  extra = {**state_dict, "module.extra.weight": np.zeros(3, np.float32)}
  with pytest.raises(ValueError, match=r"1 of its keys are not in it: 'extra\.weight'$"):
    import_torch_state_dict(extra, config)
  bad = dict(state_dict)
  bad["module.ffn.w_1.weight"] = np.zeros((16, 17), np.float32)
  with pytest.raises(ValueError, match=r"'ffn\.w_1\.weight' has shape \(16, 17\), .* \(16, 16\)"):
    import_torch_state_dict(bad, config)
  ints = {**state_dict, "module.fc_output.bias": np.zeros(16, np.int64)}
  with pytest.raises(ValueError, match=r"'fc_output\.bias' is int64"):
    import_torch_state_dict(ints, config)
  # The same weights against a config that differs: the first keys that do not fit are named.
  with pytest.raises(
    ValueError, match=r"network at D=16: it lacks 2 .*: 'fusion_norm\.bias', 'fusion_norm\.weight'$"
  ):
    import_torch_state_dict(state_dict, _release(fusion_norm=True).model)
  with pytest.raises(
    ValueError, match=r"'resnet\.layer1\.\S+' has shape \(2,\), .* expects \(4,\)"
  ):
    import_torch_state_dict(state_dict, _release(encoder_width=4).model)
  with pytest.raises(ValueError, match="model.temporal must be 'release'"):
    import_torch_state_dict(
      state_dict, model_config("small", "frappe", **{**TINY, "gru_hidden": 8})
    )
  with pytest.raises(ValueError, match="expected a torch state dict"):
    import_torch_state_dict({"model_state_dict": {}}, config)


def test_non_finite_weights_are_refused_naming_the_first_tensor(state_dict):
  # Issue 28, attack 6: NaN weights were imported ("imported 32,971 parameters") without a word.
  config = _release().model
  bad = dict(state_dict)
  w = np.array(bad["module.ffn.w_1.weight"])
  w[3, 5], w[7, 0] = np.nan, np.inf
  bad["module.ffn.w_1.weight"] = w
  with pytest.raises(
    ValueError,
    match=r"state dict: field 'ffn\.w_1\.weight' holds 2 NaN or infinite weights "
    r"\(first at index \(3, 5\): nan\)",
  ):
    import_torch_state_dict(bad, config)
  # float64 weights beyond float32's range would import as inf: refused the same way.
  big = {**state_dict, "module.fc_output.bias": np.full(16, 1e300)}
  with pytest.raises(ValueError, match=r"'fc_output\.bias' holds 16 NaN or infinite .*1e\+300"):
    import_torch_state_dict(big, config)


def test_a_checkpoint_of_another_network_names_the_keys_that_do_not_fit():
  with pytest.raises(
    ValueError,
    match=r"hrnet_tiny\.pth: not the weights .* lacks 149 of .*'encoder\.conv1\.weight'.* another",
  ):
    import_torch_state_dict(DATA / "hrnet_tiny.pth", _release().model)


def test_a_pth_holding_code_is_refused_and_runs_nothing(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  with pytest.raises(UnsafePickleError, match=r"malicious\.pth: refusing .*'os\.system'"):
    import_torch_state_dict(DATA / "malicious.pth", _release().model)
  assert not (tmp_path / "frappe_pth_pwned").exists()


# --------------------------------------------------------------------------- torchvision start


def test_the_pressure_encoder_starts_from_torchvision_weights():
  config = _release().model
  model = build_model(config)
  x = jnp.zeros((1, 2, 24, 20), jnp.uint8)
  variables = model.init(
    jax.random.key(0), x, jnp.ones((1, 2), bool), image_features=jnp.zeros((1, 2, 16))
  )
  state = load_pth(DATA / "torchvision_resnet18_tiny.pth")
  out = encoder_from_torchvision(variables, DATA / "torchvision_resnet18_tiny.pth")
  enc, fresh = out["params"]["pressure_encoder"], variables["params"]["pressure_encoder"]
  np.testing.assert_array_equal(
    enc["stage2_block1"]["Conv_2"]["kernel"],
    state["layer2.0.downsample.0.weight"].transpose(2, 3, 1, 0),
  )
  np.testing.assert_array_equal(
    enc["stage4_block2"]["BatchNorm_1"]["scale"], state["layer4.1.bn2.weight"]
  )
  np.testing.assert_array_equal(enc["stem_norm"]["bias"], state["bn1.bias"])
  stats = out["batch_stats"]["pressure_encoder"]
  np.testing.assert_array_equal(stats["stem_norm"]["var"], state["bn1.running_var"])
  np.testing.assert_array_equal(
    stats["stage1_block1"]["BatchNorm_0"]["mean"], state["layer1.0.bn1.running_mean"]
  )
  # The one-channel stem convolution, the head and every other block stay as initialised.
  for name in ("stem_conv", "head"):
    assert all(
      np.array_equal(a, b) for a, b in zip(jax.tree.leaves(enc[name]), jax.tree.leaves(fresh[name]))
    )
  assert all(
    a is b
    for a, b in zip(
      jax.tree.leaves(out["params"]["regressor"]), jax.tree.leaves(variables["params"]["regressor"])
    )
  )
  # An encoder of another width names a key and both shapes.
  wide = _release(encoder_width=4).model
  wide_vars = build_model(wide).init(
    jax.random.key(0), x, jnp.ones((1, 2), bool), image_features=jnp.zeros((1, 2, 16))
  )
  with pytest.raises(ValueError, match=r"model\.encoder_init: .* 'bn1\.weight' has shape \(2,\)"):
    encoder_from_torchvision(wide_vars, DATA / "torchvision_resnet18_tiny.pth")
  with pytest.raises(ValueError, match=r"lacks 1 .*'layer3\.1\.conv2\.weight'"):
    encoder_from_torchvision(
      variables, {k: v for k, v in state.items() if k != "layer3.1.conv2.weight"}
    )


# --------------------------------------------------------------------------- training protocol

GEOMETRY = mat.centered_geometry(16, 12, 0.125, name="test_16x12")


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory, builtin_model):
  root = tmp_path_factory.mktemp("release_data")
  generate_dataset(
    root / "raw",
    num_subjects=6,
    seconds=0.5,
    motions=["stand", "walk"],
    geometry=GEOMETRY,
    body_model=builtin_model,
    frames=False,
    features=False,
  )
  prepare(root / "raw", root / "prepared", body_model=builtin_model)
  return str(root / "prepared")


def _pressure_release_run_config(**optim):
  config = train.load_config("smoke:pressure")
  config = release_protocol(config)
  config.model.update(encoder_width=2, gru_hidden=config.model.feature_dim)
  config.data.eval_stride = config.data.window  # the release's non-overlapping windows
  config.optim.update(optim)
  return config


def test_the_release_protocol_trains_with_the_plateau_fed_once_per_epoch(dataset_path, tmp_path):
  # Patience 0 (+1) and rtol 1: no value counts as an improvement, so every feed halves the rate.
  config = _pressure_release_run_config(plateau_patience=0, plateau_rtol=1.0)
  config.model.encoder_init = str(DATA / "torchvision_resnet18_tiny.pth")
  config.train.update(num_steps=7, eval_every=7, log_every=1)
  run = train.build_run(config, tmp_path / "probe", data=dataset_path)
  state = load_pth(DATA / "torchvision_resnet18_tiny.pth")
  np.testing.assert_array_equal(
    run.untrained["params"]["pressure_encoder"]["stage1_block1"]["Conv_0"]["kernel"],
    state["layer1.0.conv1.weight"].transpose(2, 3, 1, 0),
  )
  windows = len(pipeline.WindowSource(dataset_path, "train", 8, 8))
  epoch = math.ceil(windows / config.data.batch_size)
  assert 2 <= epoch < 7, (windows, epoch)  # a boundary within the 7 steps, not at every step
  result = train.train(config, tmp_path / "run", data=dataset_path, progress=False, out=lambda s: 0)
  lrs = [r["lr"] for r in read_log(tmp_path / "run" / "log.jsonl") if r["kind"] == "train"]
  # The logged rate is the one applied at that step: halved after each completed epoch.
  want = [config.optim.learning_rate * 0.5 ** ((step - 1) // epoch) for step in range(1, 8)]
  np.testing.assert_allclose(lrs, want, rtol=1e-6)
  # The evaluation at step 7 feeds nothing with plateau_every="epoch": its scale is the epochs'.
  assert result.final["lr_scale"] == pytest.approx(0.5 ** (6 // epoch))
  assert math.isfinite(result.final["val/loss"]) and result.nonfinite == 0


# --------------------------------------------------------------------------- the command


def test_import_torch_writes_a_work_directory_that_eval_accepts(dataset_path, tmp_path, capsys):
  config_file = tmp_path / "tiny_release.py"
  config_file.write_text(
    "from frappe_jax.configs import pressure_release\n\n\ndef get_config():\n"
    "  c = pressure_release.get_config()\n"
    f"  c.model.update({TINY!r})\n"
    "  c.data.update(window=8, stride=8, batch_size=4, eval_stride=8, eval_batch_size=8)\n"
    "  return c\n"
  )
  work = tmp_path / "imported"
  args = ["import-torch", str(DATA / "release_tiny_pressure.pth"), "--config", str(config_file)]
  assert cli.main([*args, "--workdir", str(work)]) == 0
  assert "imported" in capsys.readouterr().out
  stored = train.stored_config(work)
  assert stored.model.init_betas is not None and stored.model.temporal == "release"
  assert cli.main([*args, "--workdir", str(work)]) == 2
  assert "already holds checkpoints" in capsys.readouterr().err
  assert cli.main(["eval", "--workdir", str(work), "--data", dataset_path, "--no-figures"]) == 0
  assert "pressure (published, step 0)" in capsys.readouterr().out
  assert (
    cli.main(
      [
        "import-torch",
        str(DATA / "release_tiny.pth"),
        "--config",
        "frappe",
        "--workdir",
        str(tmp_path / "x"),
      ]
    )
    == 2
  )
  assert "not the release's network" in capsys.readouterr().err
  # Issue 28: the run's files stay inside --workdir; a link there leading out is refused.
  elsewhere = tmp_path / "elsewhere"
  elsewhere.mkdir()
  planted = tmp_path / "planted"
  planted.mkdir()
  (planted / "checkpoints").symlink_to(elsewhere)
  assert cli.main([*args, "--workdir", str(planted)]) == 2
  err = capsys.readouterr().err
  assert f"{planted / 'checkpoints'} is a symlink to {elsewhere}, which leads out" in err
  assert not any(elsewhere.iterdir()) and sorted(os.listdir(planted)) == ["checkpoints"]


# --------------------------------------------------------------------------- heading alignment


def _rz(theta):
  c, s = np.cos(theta), np.sin(theta)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _np_aligned_mpjpe(pred, target, mask):
  """NumPy reference: per sequence, the heading fitted at the first valid frame by brute force
  over angles refined with the closed form, then MPJPE (mm)."""
  out = np.zeros(mask.shape)
  for i in range(pred.shape[0]):
    p = pred[i] - pred[i][:, :1]
    g = target[i] - target[i][:, :1]
    f = int(np.argmax(mask[i]))
    grid = np.linspace(-np.pi, np.pi, 3601)
    cost = [np.sum((p[f] @ _rz(a).T - g[f]) ** 2) for a in grid]
    theta = grid[int(np.argmin(cost))]
    # refine: the minimiser of a sum of squares over a rotation about z has a closed form
    num = np.sum(p[f, :, 0] * g[f, :, 1] - p[f, :, 1] * g[f, :, 0])
    den = np.sum(p[f, :, 0] * g[f, :, 0] + p[f, :, 1] * g[f, :, 1])
    exact = np.arctan2(num, den)
    assert abs(np.angle(np.exp(1j * (exact - theta)))) < 2e-3
    out[i] = np.linalg.norm(p @ _rz(exact).T - g, axis=-1).mean(-1) * 1000 * mask[i]
  return out


def test_first_frame_heading_alignment_matches_numpy():
  rng = np.random.default_rng(0)
  n, t, j = 3, 7, 24
  target = rng.normal(scale=0.3, size=(n, t, j, 3)) + np.array([0.0, 0.0, 0.9])
  yaws = np.array([0.7, -2.5, 3.0])
  noise = rng.normal(scale=0.01, size=target.shape)
  pred = np.stack([target[i] @ _rz(-yaws[i]).T for i in range(n)]) + noise + 0.2
  mask = np.ones((n, t), bool)
  mask[1, :2] = False  # the first valid frame of sequence 1 is frame 2
  mask[2, 5:] = False
  got = metrics.mpjpe(pred, target, mask, align="first_frame")
  np.testing.assert_allclose(got, _np_aligned_mpjpe(pred, target, mask), rtol=1e-4, atol=1e-3)
  assert float(np.max(got)) < 40 < float(np.min(metrics.mpjpe(pred, target, mask)[mask]))
  # Exactly turned predictions align to zero error; the rotation is the turn back.
  exact = np.stack([target[i] @ _rz(-yaws[i]).T for i in range(n)])
  np.testing.assert_allclose(metrics.mpjpe(exact, target, align="first_frame"), 0, atol=1e-3)
  rot = np.asarray(metrics.heading_alignment(exact, target))
  np.testing.assert_allclose(rot, np.stack([_rz(y) for y in yaws]), atol=1e-5)
  # One rotation per sequence, fitted on every joint, is what the lower-body and accel columns
  # apply (turning about the origin and then subtracting the root is turning the root-relative
  # joints).
  turned = np.einsum(
    "nij,ntkj->ntki", np.asarray(metrics.heading_alignment(pred, target, mask)), pred
  )
  for fn in (metrics.lower_body_mpjpe, metrics.accel_error):
    np.testing.assert_allclose(
      fn(pred, target, mask, align="first_frame"), fn(turned, target, mask), atol=1e-3
    )
  # PVE: the vertices turn with the heading of their joints.
  verts = rng.normal(scale=0.3, size=(n, t, 50, 3))
  pverts = np.stack([verts[i] @ _rz(-yaws[i]).T for i in range(n)])
  kw = {"pred_joints": exact, "target_joints": target}
  np.testing.assert_allclose(metrics.pve(pverts, verts, **kw, align="first_frame"), 0, atol=1e-3)
  assert float(np.min(metrics.pve(pverts, verts, **kw))) > 100
  # PA-MPJPE fits its own rotation per frame: no alignment applies.
  np.testing.assert_allclose(metrics.pa_mpjpe(exact, target), 0, atol=1e-2)


def test_heading_alignment_is_safe_where_undefined():
  flat = jnp.zeros((2, 4, 24, 3))  # every joint at the root: no heading to fit
  target = jnp.asarray(np.random.default_rng(1).normal(size=(2, 4, 24, 3)), jnp.float32)
  np.testing.assert_allclose(
    metrics.heading_alignment(flat, target), np.broadcast_to(np.eye(3), (2, 3, 3))
  )
  grad = jax.grad(lambda p: jnp.sum(metrics.heading_alignment(p, target)))(flat)
  assert np.isfinite(np.asarray(grad)).all()
  with pytest.raises(ValueError, match="align must be one of"):
    metrics.mpjpe(flat, target, align="yaw")
  with pytest.raises(ValueError, match="align needs a root"):
    metrics.mpjpe(flat, target, root=None, align="first_frame")


def test_evaluate_adds_first_frame_aligned_pose_columns(builtin_model):
  rng = np.random.default_rng(3)
  preds, gts, refs = [], [], {"mpjpe_ff": [], "pve_ff": [], "accel_ff": [], "mpjpe": []}
  for t, yaw in ((40, 0.8), (70, -2.0)):
    theta = rng.normal(scale=0.3, size=(t, 24, 3)).astype(np.float32)
    noisy = theta + rng.normal(scale=0.05, size=theta.shape).astype(np.float32)
    rot = np.array(body.axis_angle_to_matrix(noisy))
    rot[:, 0] = (_rz(yaw) @ rot[:, 0]).astype(np.float32)  # the whole body turned about z
    betas = rng.normal(scale=0.5, size=10).astype(np.float32)
    transl = rng.normal(scale=0.3, size=(t, 3)).astype(np.float32)
    preds.append({"betas": betas, "pose": rot, "transl": transl})
    gts.append({"betas": betas, "pose": theta, "transl": transl})
    pb = np.broadcast_to(betas, (t, 10))
    p, g = (
      body.forward(builtin_model, pb, rot, transl),
      body.forward(builtin_model, pb, theta, transl),
    )
    kw = {"return_valid": True}
    refs["mpjpe"].append(metrics.mpjpe(p.joints, g.joints, **kw))
    refs["mpjpe_ff"].append(metrics.mpjpe(p.joints, g.joints, align="first_frame", **kw))
    refs["accel_ff"].append(metrics.accel_error(p.joints, g.joints, align="first_frame", **kw))
    refs["pve_ff"].append(
      metrics.pve(
        p.vertices,
        g.vertices,
        pred_joints=p.joints,
        target_joints=g.joints,
        align="first_frame",
        **kw,
      )
    )
  # Chunks of 16 frames: the sequences' first frames are in the first chunk only.
  rep = metrics.evaluate(builtin_model, preds, gts, tables=("fusion",), chunk=16)
  fusion = rep.tables["fusion"]
  for column, key in (("MPJPE-FF", "mpjpe_ff"), ("PVE-FF", "pve_ff"), ("Accel-FF", "accel_ff")):
    values = np.concatenate([np.asarray(v)[np.asarray(ok)] for v, ok in refs[key]])
    assert fusion[column].count == values.size, column
    np.testing.assert_allclose(fusion[column].mean, values.mean(), rtol=2e-5, err_msg=column)
  assert fusion["MPJPE-FF"].mean < 0.5 * fusion["MPJPE"].mean
  np.testing.assert_allclose(
    fusion["MPJPE"].mean,
    np.concatenate([np.asarray(v)[np.asarray(ok)] for v, ok in refs["mpjpe"]]).mean(),
    rtol=2e-5,
  )
  assert "MPJPE-FF" in metrics.markdown_tables([rep]) and "-FF: heading aligned" in rep.markdown()


def test_a_torch_state_dicts_metadata_is_dropped_and_no_other_state_is_built():
  # torch's state_dict() pickles its _metadata attribute as the OrderedDict's BUILD state (the
  # fixtures are real state_dict()s, so every import above reads one).
  od = collections.OrderedDict(w=np.ones(2, np.float32))
  od._metadata = collections.OrderedDict({"": {"version": 1}})
  got = safe_load_pickle(pickle.dumps(od, protocol=2), source="sd.pkl")
  assert list(got) == ["w"] and not hasattr(got, "_metadata")
  od = collections.OrderedDict(w=1)
  od.extra = "x"
  with pytest.raises(UnsafePickleError, match="a state for a OrderedDict object"):
    safe_load_pickle(pickle.dumps(od, protocol=2), source="bad.pkl")
