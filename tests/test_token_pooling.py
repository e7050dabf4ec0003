"""softmax_pool and softmax_pool_coverage (vdp_jax.ops.token_pooling): XLA reference and Pallas
(interpret mode) against float64 numpy, and the token learner on either implementation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vdp_jax.models import make_policy
from vdp_jax.ops.token_pooling import (
  W_MAX_GAP,
  default_blocks,
  softmax_pool,
  softmax_pool_coverage,
  softmax_pool_reference,
)
from vdp_jax.presets import model_config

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
    ((2, 6, 96), (2, 96, 8), 0, 32, r"block_n \(0\) must be positive"),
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


# ------------------------------------------------------------------ pooling + coverage (aux BCE)
def _np_coverage(logits, features):
  """(pooled, log_not_picked) in float64: log(1 - p_v) = sum_n log1p(-min(w, 1 - gap))."""
  w, pooled = _np_forward(logits, features)
  return w, pooled, np.sum(np.log1p(-np.minimum(w, 1.0 - W_MAX_GAP)), axis=1)


def _np_coverage_vjp(logits, features, g, h):
  """Hand-derived VJP in float64: u = g . f - h / (1 - w_c), d_logits = w (u - sum_v w u)."""
  w, _, _ = _np_coverage(logits, features)
  g, h = g.astype(np.float64), h.astype(np.float64)
  u = np.einsum("bnc,bvc->bnv", g, features.astype(np.float64)) - h[:, None, :] / (
    1.0 - np.minimum(w, 1.0 - W_MAX_GAP)
  )
  d_logits = w * (u - np.sum(w * u, axis=-1, keepdims=True))
  return d_logits, np.einsum("bnv,bnc->bvc", w, g)


def _coverage(impl, block_n, block_v):
  return lambda l, f: softmax_pool_coverage(l, f, impl=impl, block_n=block_n, block_v=block_v, interpret=True)


# (B, N, V, C, block_n, block_v): several token and voxel tiles; one token tile of odd N.
COVERAGE_SHAPES = [(2, 6, 64, 4, 2, 16), (1, 5, 96, 3, None, None)]


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", COVERAGE_SHAPES)
def test_coverage_forward_and_vjp_match_float64(impl, shape):
  b, n, v, c, block_n, block_v = shape
  logits, features, g = _inputs(b, n, v, c, seed=6)
  h = np.random.default_rng(7).standard_normal((b, v)).astype(np.float32)
  (pooled, log_not), vjp = jax.vjp(_coverage(impl, block_n, block_v), jnp.asarray(logits), jnp.asarray(features))
  _, want_pooled, want_log_not = _np_coverage(logits, features)
  assert pooled.shape == (b, n, c) and log_not.shape == (b, v) and log_not.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(pooled), want_pooled, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(log_not), want_log_not, rtol=1e-5, atol=1e-6)
  d_logits, d_features = vjp((jnp.asarray(g), jnp.asarray(h)))
  want_logits, want_features = _np_coverage_vjp(logits, features, g, h)
  np.testing.assert_allclose(np.asarray(d_logits), want_logits, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(np.asarray(d_features), want_features, rtol=1e-4, atol=1e-5)


def test_float64_coverage_vjp_matches_finite_differences():
  # Guards the hand-derived coverage gradient (no weight near the clip, so it is the exact one).
  logits, features, g = (a.astype(np.float64) for a in _inputs(1, 3, 16, 4, seed=8))
  h = np.random.default_rng(9).standard_normal((1, 16))
  d_logits, d_features = _np_coverage_vjp(logits, features, g, h)

  def loss(l, f):
    _, pooled, log_not = _np_coverage(l, f)
    return np.sum(pooled * g) + np.sum(log_not * h)

  eps = 1e-6
  for which, grad, indices in ((0, d_logits, [(0, 0, 0), (0, 1, 7), (0, 2, 15)]), (1, d_features, [(0, 3, 1), (0, 15, 3)])):
    for idx in indices:
      up, down = [logits.copy(), features.copy()], [logits.copy(), features.copy()]
      up[which][idx] += eps
      down[which][idx] -= eps
      np.testing.assert_allclose(grad[idx], (loss(*up) - loss(*down)) / (2 * eps), rtol=1e-6, atol=1e-8)


def test_coverage_check_grads_pallas():
  logits, features, _ = _inputs(1, 4, 32, 3, seed=10)
  h = jnp.asarray(np.random.default_rng(11).standard_normal((1, 32)), jnp.float32)
  # One scalar of both outputs, so both cotangents are exercised.
  fn = lambda l, f: (lambda out: jnp.sum(out[0] ** 2) + jnp.sum(out[1] * h))(_coverage("pallas", 2, 8)(l, f))
  check_grads(fn, (jnp.asarray(logits) / 3.0, jnp.asarray(features)), order=1, modes=["rev"], eps=1e-2, atol=2e-2, rtol=2e-2)


def test_coverage_saturated_token_matches_reference():
  # A token with all its mass on one voxel hits the clip (w = 1 > 1 - gap): the value is clipped,
  # the gradient straight-through, identically on both paths.
  logits, features, g = _inputs(1, 4, 32, 3, seed=12)
  logits[0, 1] = -30.0
  logits[0, 1, 5] = 30.0
  h = np.random.default_rng(13).standard_normal((1, 32)).astype(np.float32)
  results = []
  for impl in IMPLS:
    out, vjp = jax.vjp(_coverage(impl, 2, 8), jnp.asarray(logits), jnp.asarray(features))
    results.append((out, vjp((jnp.asarray(g), jnp.asarray(h)))))
  (xla_out, xla_grads), (pallas_out, pallas_grads) = results
  assert np.isfinite(np.asarray(pallas_out[1])).all() and np.asarray(pallas_out[1])[0, 5] < np.log(2 * W_MAX_GAP)
  for want, got in zip(jax.tree.leaves((xla_out, xla_grads)), jax.tree.leaves((pallas_out, pallas_grads))):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4)


def test_default_blocks_are_powers_of_two_that_divide():
  assert default_blocks(200, 64000) == (16, 512)
  assert default_blocks(8, 512) == (16, 512)
  assert default_blocks(5, 96) == (16, 32)
  with pytest.raises(ValueError, match=r"block_v \(24\).*V \(64\)"):
    softmax_pool_coverage(jnp.zeros((1, 2, 64)), jnp.zeros((1, 64, 3)), block_v=24)


# ------------------------------------------------------------------ the token learner on either path
def _tiny_config(pooling, representation="volume"):
  c = model_config("tiny")
  c.decoder.depth = 1
  c.tokens.num_conv_layers = 1
  c.backbone.output_stride = 4
  c.tokens.pooling = pooling
  c.ablation.representation = representation
  return c


@pytest.mark.parametrize("representation", ["volume", "image"])
def test_policy_loss_and_gradients_match_between_poolings(representation):
  """The whole VolumeDP loss (diffusion + aux BCE) and every parameter gradient agree between the
  XLA pooling and the Pallas kernels (interpret mode), on the same parameters and batch."""
  policies = {p: make_policy(_tiny_config(p, representation)) for p in ("xla", "pallas")}
  batch = jax.tree.map(jnp.asarray, policies["xla"].fake_batch(batch_size=2, seed=1))
  rng = jax.random.key(0)
  params = jax.jit(policies["xla"].init)(rng)
  results = {}
  for name, policy in policies.items():
    grad_fn = jax.jit(jax.value_and_grad(policy.compute_loss, has_aux=True))
    results[name] = jax.device_get(grad_fn(params, batch, rng))
  (xla_loss, xla_metrics), xla_grads = results["xla"]
  (pallas_loss, pallas_metrics), pallas_grads = results["pallas"]
  assert xla_metrics["aux_loss"] > 0
  np.testing.assert_allclose(pallas_metrics["aux_loss"], xla_metrics["aux_loss"], rtol=1e-5)
  np.testing.assert_allclose(pallas_loss, xla_loss, rtol=1e-5)
  flat_xla = jax.tree_util.tree_leaves_with_path(xla_grads)
  for (path, want), got in zip(flat_xla, jax.tree.leaves(pallas_grads)):
    scale = max(float(np.abs(want).max()), 1e-3)  # leaves whose gradient is ~0 compare absolutely
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-4 * scale, err_msg=jax.tree_util.keystr(path))
  # The picture of the weights (Fig. 4) still works: it runs the XLA pooling on the same params.
  weights = policies["pallas"].token_weights(params, batch)
  np.testing.assert_allclose(np.asarray(weights).sum(axis=tuple(range(2, weights.ndim))), 1.0, rtol=1e-5)


def test_unknown_pooling_is_named():
  with pytest.raises(ValueError, match=r"config.tokens.pooling.*'triton'.*\('xla', 'pallas'\)"):
    make_policy(_tiny_config("triton"))


def test_token_pooling_bench_small(tmp_path):
  # bench/token_pooling.py end to end on CPU (interpret mode): every row agrees with XLA and is timed.
  import json

  import scripts

  bench = scripts.load("token_pooling", "bench")
  out = tmp_path / "token_pooling.json"
  assert bench.main(["--size=small", "--iters=1", f"--out={out}"]) == 0
  result = json.loads(out.read_text())
  assert result["all_agree"] and len(result["rows"]) == 8
  for row in result["rows"]:
    assert row["agrees"] and row["ms"] > 0 and row["floor_ms"] > 0 and "error" not in row, row
  # fwd+bwd moves the logits three times at least; the floor says so.
  pool = {r["mode"]: r["floor_bytes"] for r in result["rows"] if r["op"] == "pool" and r["impl"] == "xla"}
  assert pool["fwd+bwd"] > 2 * pool["fwd"]


# jax 0.12 deprecates the Pallas Triton backend (it still lowers); the GPU machines run jax 0.11.
@pytest.mark.filterwarnings("ignore:The Pallas Triton backend is deprecated")
@pytest.mark.parametrize("op", ["pool", "coverage"])
def test_kernels_lower_to_triton_for_an_h100(op):
  """Forward and backward lower through Pallas's Triton backend for an (abstract) H100: the
  power-of-two tiles and dot sizes the backend checks hold at the paper's N = 200 (padded to 208)."""
  h100 = jax.sharding.AbstractDevice(device_kind="NVIDIA H100 80GB HBM3", num_cores=132, platform="gpu")
  mesh = jax.sharding.AbstractMesh((1,), ("x",), abstract_device=h100)
  logits = jax.ShapeDtypeStruct((2, 200, 4096), jnp.bfloat16)
  features = jax.ShapeDtypeStruct((2, 4096, 32), jnp.float32)
  if op == "pool":
    fn = lambda l, f: (softmax_pool(l, f, interpret=False),)
  else:
    fn = lambda l, f: softmax_pool_coverage(l, f, interpret=False)
  loss = lambda l, f: sum(jnp.sum(out) for out in fn(l, f))
  with jax.sharding.use_abstract_mesh(mesh):
    program = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    text = program.trace(logits, features).lower(lowering_platforms=("cuda",)).as_text()
  # Every kernel is one Triton custom call: pooling fwd + bwd; coverage adds its fwd and row kernels.
  assert text.count("custom_call @__gpu$xla.gpu.triton") == (2 if op == "pool" else 4)


def test_unknown_conv3d_is_named():
  c = _tiny_config("xla")
  c.tokens.conv3d = "cudnn"
  with pytest.raises(ValueError, match=r"config.tokens.conv3d.*'cudnn'.*\('xla', 'stacked2d'\)"):
    make_policy(c)
