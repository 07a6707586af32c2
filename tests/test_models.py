"""Models: shapes, masks (BatchNorm, GRU, attention), batch independence, gradients, counts.

One tiny FRAPPE (ResNet width 4, D 16) is initialised and compiled once per module (eval apply and
a train-mode loss gradient); everything else is traced abstractly with ``jax.eval_shape``.
"""

import importlib.util

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body, losses, train
from frappe_jax.models import (
  FCAM,
  FRAPPE,
  LSAM,
  ImageNet,
  PressureEncoder,
  PressureNet,
  abstract_variables,
  batch_inputs,
  build_model,
  encoders,
  fallback_init,
  load_mean_pose,
  model_config,
  param_counts,
  param_table,
)

TINY = {
  "encoder_width": 4,
  "feature_dim": 16,
  "gru_hidden": 8,
  "num_heads": 2,
  "regressor_hidden": 32,
  "fcam_ff_dim": 16,
}
B, T, H, W, F = 3, 6, 16, 12, 10
LENGTHS = (6, 4, 0)  # a full window, a padded one, one of padding only
# World -> camera rotation of the default frontal camera (docs/conventions.md#cameras):
# x -> x, z -> -y, y -> z.
FRONTAL_R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], np.float32)
RX90 = FRONTAL_R  # the same matrix: Rx(+90 deg) maps canonical y to world z


def _batch(seed=0, lengths=LENGTHS, contact=True):
  rng = np.random.default_rng(seed)
  mask = np.arange(T)[None] < np.asarray(lengths)[:, None]
  m = mask[..., None]
  batch = {
    "pressure": (rng.integers(0, 256, (B, T, H, W)) * m[..., None]).astype(np.uint8),
    "image_features": (rng.normal(size=(B, T, F)) * m).astype(np.float32),
    "theta": (rng.normal(scale=0.3, size=(B, T, 24, 3)) * m[..., None]).astype(np.float32),
    "transl": (rng.normal(scale=0.3, size=(B, T, 3)) * m).astype(np.float32),
    "contact": ((rng.random((B, T, 10)) < 0.5) * m * contact).astype(np.float32),
    "betas": rng.normal(scale=0.5, size=(B, 10)).astype(np.float32),
    "cam_R": np.broadcast_to(FRONTAL_R, (B, 3, 3)).copy(),
    "mask": mask,
  }
  return {k: jnp.asarray(v) for k, v in batch.items()}


def _tiny(kind="frappe", **kw):
  return model_config("small", kind, **{**TINY, **kw})


@pytest.fixture(scope="module")
def frappe():
  """The tiny FRAPPE, its variables, and its jitted eval apply and train-mode loss gradient."""
  model = build_model(_tiny())
  batch = _batch()
  variables = jax.jit(model.init)(jax.random.key(0), **batch_inputs(model, batch))
  apply = jax.jit(lambda v, x: model.apply(v, **x))

  def loss(params, batch_stats, batch, weights, body_model, key):
    config = {"weights": weights, "rho": "squared", "pose_representation": "chordal"}
    constants = variables["constants"]
    return train.loss_fn(
      model, params, batch_stats, batch, key, body_model, constants=constants, loss_config=config
    )

  grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
  return model, variables, apply, grad


def _valid_equal(a, b, mask, atol=1e-5):
  for k in a:
    np.testing.assert_allclose(np.asarray(a[k])[mask], np.asarray(b[k])[mask], atol=atol, err_msg=k)


def test_frappe_output_shapes_and_initial_pose(frappe):
  model, variables, apply, _ = frappe
  out = apply(variables, batch_inputs(model, _batch()))
  assert out["pose6d"].shape == (B, T, 24, 6) and out["transl"].shape == (B, T, 3)
  np.testing.assert_allclose(out["rotmat"], body.rot6d_to_matrix(out["pose6d"]), atol=1e-6)
  assert np.isfinite(np.asarray(out["pose6d"])).all()
  # Near-zero decoders: an untrained model predicts about the fallback pose (root upright, 0.9 m).
  np.testing.assert_allclose(out["transl"], np.broadcast_to([0, 0, 0.9], (B, T, 3)), atol=0.1)
  np.testing.assert_allclose(
    out["rotmat"][..., 0, :, :], np.broadcast_to(RX90, (B, T, 3, 3)), atol=0.1
  )


def test_permuting_the_batch_permutes_the_outputs(frappe):
  """Fails if any attention layer mixes batch items (the published code's defect)."""
  model, variables, apply, _ = frappe
  batch = _batch(1, lengths=(6, 5, 3))
  perm = np.array([2, 0, 1])
  out = apply(variables, batch_inputs(model, batch))
  out_perm = apply(variables, batch_inputs(model, {k: v[perm] for k, v in batch.items()}))
  for k in out:
    np.testing.assert_allclose(out_perm[k], np.asarray(out[k])[perm], atol=1e-5, err_msg=k)


def _scramble_padding(batch, seed=5):
  """The batch with large random values in its padded frames."""
  rng = np.random.default_rng(seed)
  pad = ~np.asarray(batch["mask"])
  pressure = np.asarray(batch["pressure"]).copy()
  pressure[pad] = rng.integers(0, 256, pressure[pad].shape)
  feats = np.asarray(batch["image_features"]).copy()
  feats[pad] = rng.normal(scale=10.0, size=feats[pad].shape)
  return {**batch, "pressure": jnp.asarray(pressure), "image_features": jnp.asarray(feats)}


def test_padded_frames_do_not_change_valid_outputs_in_eval(frappe):
  model, variables, apply, _ = frappe
  batch = _batch()
  mask = np.asarray(batch["mask"])
  out = apply(variables, batch_inputs(model, batch))
  out2 = apply(variables, batch_inputs(model, _scramble_padding(batch)))
  _valid_equal(out, out2, mask)
  assert not np.allclose(np.asarray(out["transl"])[~mask], np.asarray(out2["transl"])[~mask])


def test_train_mode_gradients_finite_and_padding_out_of_batch_statistics(frappe, builtin_model):
  """Finite gradients for every parameter (a window of padding only included); padded frames count
  in no BatchNorm statistic, no valid output, no loss and no gradient."""
  _model, variables, _, grad = frappe
  params, stats = variables["params"], variables["batch_stats"]
  batch, key = _batch(), jax.random.key(3)
  weights = dict(losses.FRAPPE_WEIGHTS)
  (total, (terms, new_stats, out)), g = grad(params, stats, batch, weights, builtin_model, key)
  assert np.isfinite(float(total)) and float(total) > 0
  assert set(terms) == set(losses.TERMS) and all(float(v) > 0 for v in terms.values())
  leaves = jax.tree_util.tree_leaves(g)
  assert len(leaves) == len(jax.tree_util.tree_leaves(params))
  assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
  assert sum(float(jnp.abs(x).sum()) for x in leaves) > 0
  assert not all(
    np.array_equal(a, b)
    for a, b in zip(jax.tree_util.tree_leaves(new_stats), jax.tree_util.tree_leaves(stats))
  )

  (total2, (_, new_stats2, out2)), g2 = grad(
    params, stats, _scramble_padding(batch), weights, builtin_model, key
  )
  jax.tree_util.tree_map(
    lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), new_stats, new_stats2
  )
  _valid_equal(out, out2, np.asarray(batch["mask"]))
  np.testing.assert_allclose(float(total2), float(total), rtol=1e-5)
  jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-6), g, g2)


def test_no_contact_and_all_padding_give_exact_zeros(frappe, builtin_model):
  _model, variables, _, grad = frappe
  params, stats = variables["params"], variables["batch_stats"]
  key = jax.random.key(4)
  only_contact = {t: float(t == "contact") for t in losses.TERMS}
  (total, (terms, _, _)), g = grad(
    params, stats, _batch(contact=False), only_contact, builtin_model, key
  )
  assert float(total) == 0.0 and float(terms["contact"]) == 0.0 and float(terms["pose"]) > 0
  assert all(not np.asarray(x).any() for x in jax.tree_util.tree_leaves(g))

  empty = _batch(lengths=(0, 0, 0))
  (total, (terms, _, _)), g = grad(
    params, stats, empty, dict(losses.FRAPPE_WEIGHTS), builtin_model, key
  )
  assert float(total) == 0.0 and all(float(v) == 0.0 for v in terms.values())
  assert all(not np.asarray(x).any() for x in jax.tree_util.tree_leaves(g))


def _abstract_apply(config, batch=None, **extra):
  model = build_model(config)
  batch = _batch() if batch is None else batch
  inputs = {**batch_inputs(model, batch), **extra}
  out, variables = jax.eval_shape(
    lambda k, x: model.init_with_output(k, **x), jax.random.key(0), inputs
  )
  return variables["params"], out


def test_pressure_net_and_ablations_assemble():
  expected = {"pose6d": (B, T, 24, 6), "rotmat": (B, T, 24, 3, 3), "transl": (B, T, 3)}
  params, out = _abstract_apply(_tiny("pressure"))
  assert (
    type(build_model(_tiny("pressure"))) is PressureNet and type(build_model(_tiny())) is FRAPPE
  )
  assert set(params) == {"pressure_encoder", "pressure_lsam", "regressor"}
  assert {k: v.shape for k, v in out.items()} == expected

  full, _ = _abstract_apply(_tiny())
  assert set(full) == {
    "pressure_encoder",
    "pressure_lsam",
    "image_proj",
    "image_lsam",
    "fusion_block",
    "regressor",
  }
  assert set(full["fusion_block"]) >= {"cross_attention", "ff_in", "norm_ff", "project"}

  no_lsam, out = _abstract_apply(_tiny(use_lsam=False))
  assert set(no_lsam) == {"pressure_encoder", "image_proj", "fusion_block", "regressor"}
  assert {k: v.shape for k, v in out.items()} == expected

  shared, _ = _abstract_apply(_tiny(temporal="shared"))
  assert "image_lsam" not in shared and "pressure_lsam" in shared
  assert (
    param_counts(shared)["total"] == param_counts(full)["total"] - param_counts(full)["image_lsam"]
  )

  concat, out = _abstract_apply(_tiny(fusion="concat"))
  assert concat["fusion_block"]["kernel"].shape == (2 * TINY["feature_dim"], TINY["feature_dim"])
  assert {k: v.shape for k, v in out.items()} == expected

  # Features already of width D need no projection.
  d = TINY["feature_dim"]
  wide = {**_batch(), "image_features": jnp.zeros((B, T, d))}
  params, _ = _abstract_apply(_tiny(), wide)
  assert "image_proj" not in params


def test_bad_configs_and_inputs_raise():
  with pytest.raises(ValueError, match="size"):
    model_config("huge")
  with pytest.raises(ValueError, match="kind"):
    model_config("small", "rgb")
  with pytest.raises(ValueError, match="unknown"):
    model_config("small", use_lstm=False)
  with pytest.raises(ValueError, match="fusion"):
    build_model(_tiny(fusion="sum"))
  with pytest.raises(ValueError, match="temporal"):
    build_model(_tiny(temporal="both"))
  with pytest.raises(ValueError, match="gru_hidden"):
    build_model(_tiny(gru_hidden=4))
  with pytest.raises(ValueError, match="init_pose6d"):
    build_model(_tiny(init_pose6d=np.zeros((23, 6)).tolist()))
  batch = _batch()
  with pytest.raises(ValueError, match="exactly one"):
    _abstract_apply(_tiny(), batch, frames=jnp.zeros((B, T, 8, 8), jnp.uint8))
  with pytest.raises(ValueError, match="mask"):
    _abstract_apply(_tiny("pressure"), {**batch, "mask": batch["mask"][:, :3]})
  with pytest.raises(ValueError, match="batch_inputs|image_features|frames"):
    batch_inputs(build_model(_tiny()), {"pressure": batch["pressure"], "mask": batch["mask"]})


def test_fallback_initial_pose_stands_the_body_up(builtin_model):
  pose6d, transl = fallback_init()
  rot = np.asarray(body.rot6d_to_matrix(jnp.asarray(pose6d)))
  np.testing.assert_allclose(rot[0], RX90, atol=1e-7)  # Rx(+90 deg)
  np.testing.assert_allclose(rot[1:], np.broadcast_to(np.eye(3), (23, 3, 3)), atol=1e-7)
  np.testing.assert_allclose(transl, (0.0, 0.0, 0.9))
  joints = np.asarray(
    body.joints_only(builtin_model, jnp.zeros(10), jnp.asarray(rot), jnp.asarray(transl))
  )
  np.testing.assert_allclose(joints[0], (0.0, 0.0, 0.9), atol=1e-6)
  assert joints[15, 2] > 1.4 and abs(joints[10, 2]) < 0.15  # head up, feet at the floor
  _, transl_smpl = fallback_init(rest_pelvis=(0.0, -0.2, 0.03))
  np.testing.assert_allclose(transl_smpl, (0.0, 0.2, 0.87))


def test_mean_pose_file_becomes_the_initial_pose(tmp_path):
  rng = np.random.default_rng(0)
  pose6d, transl = (
    rng.normal(size=(24, 6)).astype(np.float32),
    np.array([0.1, -0.2, 0.8], np.float32),
  )
  path = tmp_path / "mean_pose.npz"
  np.savez(path, pose6d=pose6d, transl=transl)
  p, t = load_mean_pose(path)
  model = build_model(_tiny("pressure", init_pose6d=p, init_transl=t))
  np.testing.assert_allclose(model.init_pose6d, pose6d, rtol=1e-6)
  np.testing.assert_allclose(model.init_transl, transl, rtol=1e-6)
  np.savez(tmp_path / "bad.npz", pose6d=pose6d)
  with pytest.raises(ValueError, match="transl"):
    load_mean_pose(tmp_path / "bad.npz")


def _count(module, *args):
  variables = jax.eval_shape(lambda k, a: module.init(k, *a), jax.random.key(0), args)
  return param_counts(variables["params"])["total"]


def test_published_block_counts_match_hand_formulas():
  """ResNet-18 trunk = torchvision's 11,689,512 less its fc and 7x7x3 stem, plus our 3x3x1 stem."""
  x = jax.ShapeDtypeStruct((1, 2, 16, 12), jnp.uint8)
  m = jax.ShapeDtypeStruct((1, 2), jnp.bool_)
  encoder = _count(PressureEncoder(64, 2048), x, m)
  trunk = 11_689_512 - (512 * 1000 + 1000) - 7 * 7 * 3 * 64 + 3 * 3 * 1 * 64
  assert encoder == trunk + 512 * 2048 + 2048
  d, h = 2048, 1024
  seq = jax.ShapeDtypeStruct((1, 2, d), jnp.float32)
  gru = 3 * (d * h + h) + 3 * h * h + h  # Flax GRUCell: input kernels with biases, recurrent n bias
  attention = 4 * d * d + 4 * d
  assert _count(LSAM(h, 4), seq, m) == 2 * 2 * gru + attention
  assert _count(FCAM(4, 2048), seq, seq, m) == attention + (d * 2048 + 2048) + (
    2048 * d + d
  ) + 4 * d + (2 * d * d + d)
  counts = param_counts(abstract_variables(model_config("published", "frappe"), (16, 12))["params"])
  assert counts["pressure_encoder"] == encoder and counts["image_lsam"] == counts["pressure_lsam"]
  assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
  assert 150e6 < counts["total"] < 170e6


def test_param_counts_and_table():
  params, _ = _abstract_apply(_tiny())
  shallow, deep = param_counts(params), param_counts(params, depth=2)
  assert (
    shallow["total"]
    == deep["total"]
    == sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))
  )
  assert deep["pressure_lsam/self_attention"] == 4 * 16 * 16 + 4 * 16
  table = param_table(_tiny(), frame_shape=(16, 12), feature_dim=F)
  assert "pressure_lsam/gru1_forward" in table and f"{shallow['total']:,d}" in table


@pytest.mark.skipif(
  importlib.util.find_spec("frappe_jax.render.encoder") is None,
  reason="frappe_jax.render.encoder not written yet",
)
def test_frames_go_through_the_frozen_encoder():
  batch = {k: v for k, v in _batch().items() if k != "image_features"}
  batch["frames"] = jnp.zeros((B, T, 32, 32), jnp.uint8)
  params, out = _abstract_apply(_tiny(), batch)
  assert out["transl"].shape == (B, T, 3)
  # The encoder's weights are constants of the forward pass, not parameters: nothing to train.
  blocks = {"pressure_encoder", "pressure_lsam", "image_lsam", "fusion_block", "regressor"}
  assert set(params) - {"image_proj"} == blocks
  assert params["image_proj"]["kernel"].shape == (256, TINY["feature_dim"])  # the encoder's F


def test_init_variables_start_the_regressor_where_the_config_says():
  """``train.init_variables`` compiles ``init`` at the fallback starting point (one program for
  every dataset's mean pose) and puts the model's own in: the variables of the model's ``init``."""
  betas = tuple(float(x) for x in np.linspace(-1.0, 1.0, 10))
  transl = (0.1, -0.2, 0.8)
  config = _tiny("image", init_transl=transl, estimate_shape=True, init_betas=betas)
  model, batch = build_model(config), _batch()
  variables = train.init_variables(model, batch, 3)
  keys = dict(zip(("params", "dropout"), jax.random.split(jax.random.key(3))))
  one = {k: np.asarray(v)[:1] for k, v in batch_inputs(model, batch).items()}
  plain = jax.jit(model.init)(keys, **one)
  assert set(plain) == {"params", "constants"} and variables["batch_stats"] == {}
  for c in plain:
    assert jax.tree.structure(variables[c]) == jax.tree.structure(plain[c]), c
    for a, b in zip(jax.tree.leaves(variables[c]), jax.tree.leaves(plain[c])):
      np.testing.assert_array_equal(a, b, err_msg=c)
  start = variables["constants"]["regressor"]
  np.testing.assert_array_equal(start["init_transl"], np.float32(transl))
  np.testing.assert_array_equal(start["init_betas"], np.float32(betas))
  pose, _ = fallback_init()
  np.testing.assert_allclose(start["init_pose6d"], pose, rtol=1e-6)


def test_image_only_model_has_no_pressure_path_and_ignores_pressure():
  """ImageNet = FRAPPE's image branch, its LSAM and the regressor: hand count from FRAPPE's blocks;
  its outputs do not change with the pressure (which ``batch_inputs`` does not even pass)."""
  config = _tiny("image")
  model = build_model(config)
  assert type(model) is ImageNet
  batch = _batch()
  assert "pressure" not in batch_inputs(model, batch)
  params, out = _abstract_apply(config)
  assert set(params) == {"image_proj", "image_lsam", "regressor"}
  assert {k: v.shape for k, v in out.items()} == {
    "pose6d": (B, T, 24, 6),
    "rotmat": (B, T, 24, 3, 3),
    "transl": (B, T, 3),
  }
  frappe_counts = param_counts(_abstract_apply(_tiny())[0])
  d = TINY["feature_dim"]
  assert param_counts(params)["image_proj"] == F * d + d
  assert param_counts(params)["total"] == sum(
    frappe_counts[k] for k in ("image_proj", "image_lsam", "regressor")
  )
  variables = jax.jit(model.init)(jax.random.key(0), **batch_inputs(model, batch))
  apply = jax.jit(lambda v, x: model.apply(v, **batch_inputs(model, x)))
  a = apply(variables, batch)
  b = apply(variables, {**batch, "pressure": 255 - batch["pressure"]})
  _valid_equal(a, b, np.asarray(batch["mask"]), atol=0)
  counts = param_counts(abstract_variables(model_config("published", "image"), (16, 12))["params"])
  published = param_counts(
    abstract_variables(model_config("published", "frappe"), (16, 12))["params"]
  )
  assert set(counts) == {"image_lsam", "regressor", "total"}  # F = D: no projection
  assert counts["total"] == published["image_lsam"] + published["regressor"]
  release, _ = _abstract_apply(_tiny("image", temporal="release", gru_hidden=16))
  assert set(release) == {"image_proj", "temporal_encoder", "self_attention", "regressor"}
  with pytest.raises(ValueError, match="ImageNet batch needs"):
    _abstract_apply(config, {k: v for k, v in batch.items() if k != "image_features"})


def test_stem_max_pool_equals_flax_max_pool_and_its_gradient():
  # Distinct random values: no ties, where the two gradients may legitimately share differently.
  x = jnp.asarray(
    np.random.default_rng(0).permutation(2 * 5 * 4 * 3).reshape(2, 5, 4, 3), jnp.float32
  )
  want = nn.max_pool(x, (2, 2), strides=(1, 1))
  got = encoders._max_pool_2x2(x)
  np.testing.assert_array_equal(got, want)
  g = jnp.asarray(np.random.default_rng(1).normal(size=want.shape), jnp.float32)
  np.testing.assert_allclose(
    jax.vjp(encoders._max_pool_2x2, x)[1](g)[0],
    jax.vjp(lambda a: nn.max_pool(a, (2, 2), strides=(1, 1)), x)[1](g)[0],
    rtol=1e-6,
  )
