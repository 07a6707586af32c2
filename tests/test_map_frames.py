"""body.map_frames: chunked calls equal one call on the whole sequence, one compile for any length."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from frappe_jax import body

CHUNK = 8


@jax.jit
def _joints(model, pose, transl, *, betas):
  return {"joints": body.joints_only(model, betas, pose, transl), "first": pose[:, 0, 0]}


def test_chunks_equal_the_whole_sequence_and_compile_once(builtin_model):
  rng = np.random.default_rng(0)
  betas = rng.normal(size=10).astype(np.float32) * 0.5
  before = _joints._cache_size()
  for t in (1, CHUNK - 1, CHUNK, CHUNK + 1, 3 * CHUNK + 5):
    pose = (rng.normal(size=(t, 24, 3)) * 0.3).astype(np.float32)
    transl = rng.normal(size=(t, 3)).astype(np.float32)
    out = body.map_frames(_joints, builtin_model, pose, transl, chunk=CHUNK, betas=betas)
    want = np.asarray(body.joints_only(builtin_model, jnp.asarray(betas), pose, transl))
    assert isinstance(out["joints"], np.ndarray) and out["joints"].shape == (t, 24, 3)
    np.testing.assert_allclose(out["joints"], want, atol=2e-6)
    np.testing.assert_array_equal(out["first"], pose[:, 0, 0])  # the padding is trimmed off
  assert _joints._cache_size() - before == 1  # every call saw (CHUNK, ...) arrays


def test_padding_repeats_the_last_frame():
  seen = []

  def record(model, x):
    seen.append(np.asarray(x))
    return x * 2

  out = body.map_frames(record, None, np.arange(5.0), chunk=4)
  np.testing.assert_array_equal(out, np.arange(5.0) * 2)
  np.testing.assert_array_equal(seen[1], [4.0, 4.0, 4.0, 4.0])


def test_bad_arguments():
  with pytest.raises(ValueError, match="same frame count"):
    body.map_frames(lambda m, a, b: a, None, np.zeros(3), np.zeros(4))
  with pytest.raises(ValueError, match="T >= 1"):
    body.map_frames(lambda m, a: a, None, np.zeros((0, 2)))
  with pytest.raises(ValueError, match="at least one"):
    body.map_frames(lambda m: m, None)
  with pytest.raises(ValueError, match="chunk"):
    body.map_frames(lambda m, a: a, None, np.zeros(3), chunk=0)
