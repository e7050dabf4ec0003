"""softmax_pool (vdp_jax.ops.token_pooling): XLA reference and Pallas (interpret mode) against float64 numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vdp_jax.ops.token_pooling import softmax_pool, softmax_pool_reference

# (B, N, V, C, block_n, block_v): one token block with several voxel blocks, and several of each.
SHAPES = [(2, 5, 96, 8, None, 32), (2, 6, 64, 4, 2, 16)]
IMPLS = ["xla", "pallas"]


def _inputs(b, n, v, c, seed=0):
  rng = np.random.default_rng(seed)
  # Logits spread over several units so the softmax is far from uniform and the running max moves.
  logits = (3.0 * rng.standard_normal((b, n, v))).astype(np.float32)
  features = rng.standard_normal((b, v, c)).astype(np.float32)
  cotangent = rng.standard_normal((b, n, c)).astype(np.float32)
  return logits, features, cotangent


def _np_forward(logits, features):
  x = logits.astype(np.float64)
  w = np.exp(x - x.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  return w, np.einsum("bnv,bvc->bnc", w, features.astype(np.float64))


def _np_vjp(logits, features, g):
  """d_logits = w * (g . f - g . pooled), d_features = w^T g, in float64."""
  w, pooled = _np_forward(logits, features)
  g = g.astype(np.float64)
  gf = np.einsum("bnc,bvc->bnv", g, features.astype(np.float64))
  delta = np.sum(g * pooled, axis=-1, keepdims=True)
  return w * (gf - delta), np.einsum("bnv,bnc->bvc", w, g)


def _pool(impl, block_n, block_v):
  return lambda l, f: softmax_pool(l, f, impl=impl, block_n=block_n, block_v=block_v, interpret=True)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", SHAPES)
def test_forward_matches_float64(impl, shape):
  b, n, v, c, block_n, block_v = shape
  logits, features, _ = _inputs(b, n, v, c)
  out = _pool(impl, block_n, block_v)(jnp.asarray(logits), jnp.asarray(features))
  assert out.shape == (b, n, c) and out.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(out), _np_forward(logits, features)[1], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", SHAPES)
def test_vjp_matches_float64(impl, shape):
  b, n, v, c, block_n, block_v = shape
  logits, features, g = _inputs(b, n, v, c, seed=1)
  _, vjp = jax.vjp(_pool(impl, block_n, block_v), jnp.asarray(logits), jnp.asarray(features))
  d_logits, d_features = vjp(jnp.asarray(g))
  want_logits, want_features = _np_vjp(logits, features, g)
  np.testing.assert_allclose(np.asarray(d_logits), want_logits, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(np.asarray(d_features), want_features, rtol=1e-4, atol=1e-5)


def test_float64_vjp_matches_finite_differences():
  # Guards the hand-derived reference gradient the other tests compare against.
  logits, features, g = (a.astype(np.float64) for a in _inputs(1, 3, 16, 4, seed=2))
  d_logits, d_features = _np_vjp(logits, features, g)
  loss = lambda l, f: np.sum(_np_forward(l, f)[1] * g)
  eps = 1e-6
  for which, grad, indices in (
    (0, d_logits, [(0, 0, 0), (0, 1, 3), (0, 2, 15), (0, 2, 1)]),
    (1, d_features, [(0, 0, 0), (0, 3, 1), (0, 15, 3), (0, 7, 2)]),
  ):
    for idx in indices:
      up, down = [logits.copy(), features.copy()], [logits.copy(), features.copy()]
      up[which][idx] += eps
      down[which][idx] -= eps
      fd = (loss(*up) - loss(*down)) / (2 * eps)
      np.testing.assert_allclose(grad[idx], fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("impl", IMPLS)
def test_check_grads(impl):
  b, n, v, c, block_n, block_v = SHAPES[1]
  logits, features, _ = _inputs(b, n, v, c, seed=3)
  # float32 central differences: eps and tolerances sized for single precision.
  check_grads(
    _pool(impl, block_n, block_v),
    (jnp.asarray(logits) / 3.0, jnp.asarray(features)),
    order=1,
    modes=["rev"],
    eps=1e-2,
    atol=2e-2,
    rtol=2e-2,
  )


@pytest.mark.parametrize("impl", IMPLS)
def test_bf16_logits(impl):
  # bf16 logits are upcast before the softmax, so the only error is bf16 rounding of the inputs:
  # compare against float64 on the same rounded logits (tight) and on the unrounded ones (loose,
  # bf16's 8-bit mantissa on logits of size ~3 moves each weight by up to ~1-2%).
  b, n, v, c, block_n, block_v = SHAPES[0]
  logits, features, g = _inputs(b, n, v, c, seed=4)
  logits_bf16 = jnp.asarray(logits, jnp.bfloat16)
  rounded = np.asarray(logits_bf16.astype(jnp.float32))
  out, vjp = jax.vjp(_pool(impl, block_n, block_v), logits_bf16, jnp.asarray(features))
  assert out.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(out), _np_forward(rounded, features)[1], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(out), _np_forward(logits, features)[1], rtol=5e-2, atol=5e-2)
  d_logits, d_features = vjp(jnp.asarray(g))
  assert d_logits.dtype == jnp.bfloat16
  want_logits, want_features = _np_vjp(rounded, features, g)
  # d_logits is returned in bf16: one bf16 rounding (relative 2^-8) of each entry.
  np.testing.assert_allclose(np.asarray(d_logits.astype(jnp.float32)), want_logits, rtol=1e-2, atol=1e-3)
  np.testing.assert_allclose(np.asarray(d_features), want_features, rtol=1e-4, atol=1e-5)


def test_pallas_matches_reference_jitted():
  logits, features, _ = _inputs(2, 5, 96, 8, seed=5)
  args = jnp.asarray(logits), jnp.asarray(features)
  got = jax.jit(_pool("pallas", None, 32))(*args)
  np.testing.assert_allclose(np.asarray(got), np.asarray(softmax_pool_reference(*args)), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
  "logits_shape, features_shape, block_n, block_v, match",
  [
    ((2, 5, 96), (2, 96, 8), None, 40, r"block_v \(40\).*V \(96\)"),
    ((2, 6, 96), (2, 96, 8), 4, 32, r"block_n \(4\).*N \(6\)"),
    ((2, 5, 96), (2, 64, 8), None, 32, r"features.*\(2, 96, C\).*\(2, 64, 8\)"),
    ((2, 5, 96), (3, 96, 8), None, 32, r"features.*\(3, 96, 8\)"),
    ((5, 96), (2, 96, 8), None, 32, r"logits.*\(B, N, V\).*\(5, 96\)"),
    ((2, 5, 96), (96, 8), None, 32, r"features.*\(B, V, C\).*\(96, 8\)"),
  ],
)
def test_bad_shapes_raise(logits_shape, features_shape, block_n, block_v, match):
  logits, features = jnp.zeros(logits_shape), jnp.zeros(features_shape)
  with pytest.raises(ValueError, match=match):
    softmax_pool(logits, features, impl="pallas", block_n=block_n, block_v=block_v)
  if block_n is None and block_v == 32:
    # Shape mismatches are caught on the XLA path too (block sizes are a Pallas-only argument).
    with pytest.raises(ValueError, match=match):
      softmax_pool(logits, features, impl="xla")


def test_unknown_impl_raises():
  with pytest.raises(ValueError, match="impl"):
    softmax_pool(jnp.zeros((1, 2, 4)), jnp.zeros((1, 4, 3)), impl="triton")
