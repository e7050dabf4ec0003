"""Tests for the DiT-Block-Policy decoder (adaLN-Zero, paper Sec. III-C). Tiny configs."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vdp_jax.models.decoder import (
  AdaLNZeroBlock,
  DiTBlockDecoder,
  ObservationEncoder,
  TimestepEmbedding,
  sinusoidal_positions,
)

WIDTH, DEPTH, HEADS = 32, 2, 4
BATCH, HORIZON, ACTION_DIM, NUM_TOKENS = 2, 4, 3, 5


def _fast_key(seed):
  """'rbg' keys draw with one XLA RngBitGenerator op; threefry's expansion takes ~2x longer
  to compile on CPU, per draw. Same distributions, so the tests mean the same."""
  return jax.random.key(seed, impl="rbg")


def _inputs(seed=0):
  # numpy draws: jax.random ops of new shapes each cost a compile on CPU.
  rng = np.random.default_rng(seed)
  noisy = jnp.asarray(rng.standard_normal((BATCH, HORIZON, ACTION_DIM)), jnp.float32)
  cond = jnp.asarray(rng.standard_normal((BATCH, NUM_TOKENS, WIDTH)), jnp.float32)
  timesteps = jnp.array([3, 71], jnp.int32)
  return noisy, timesteps, cond


@pytest.fixture(scope="module")
def model_and_params():
  # Dropout 0.5 is only active with train=True, so this one model serves every test; one
  # jitted apply is shared because each new program costs seconds to compile on CPU.
  model = DiTBlockDecoder(width=WIDTH, depth=DEPTH, num_heads=HEADS, dropout=0.5)
  noisy, timesteps, cond = _inputs()
  params = jax.jit(model.init)(_fast_key(1), noisy, timesteps, cond)
  apply = jax.jit(model.apply, static_argnames=("train",))
  return model, params, apply


def _perturb(params, seed, scale=0.1):
  """Adds N(0, scale^2) to every parameter, opening the zero-initialised gates."""
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(
    lambda p: p + jnp.asarray(scale * rng.standard_normal(p.shape), p.dtype), params
  )


def _capture_blocks(model, params, noisy, timesteps, cond):
  """Returns (eps, action tokens entering block 0, [output of each block])."""
  eps, state = model.apply(
    params,
    noisy,
    timesteps,
    cond,
    capture_intermediates=lambda module, method: isinstance(module, AdaLNZeroBlock),
    mutable=["intermediates"],
  )
  inter = state["intermediates"]["denoiser"]
  blocks = [inter[f"block{i}"]["__call__"][0] for i in range(DEPTH)]
  return eps, inter["action_tokens"][0], blocks


def test_output_shape_and_finite(model_and_params):
  _, params, apply = model_and_params
  noisy, timesteps, cond = _inputs()
  eps = apply(params, noisy, timesteps, cond)
  assert eps.shape == (BATCH, HORIZON, ACTION_DIM) and eps.dtype == jnp.float32
  assert np.all(np.isfinite(np.asarray(eps)))
  # The reference's final layer is not zero-initialised, so eps is not trivially zero.
  assert float(jnp.abs(eps).max()) > 0


def test_block_is_identity_at_init(model_and_params):
  _, params, _ = model_and_params
  # The block module alone, with the parameters the decoder's init gave its first block.
  block = AdaLNZeroBlock(num_heads=HEADS)
  variables = {"params": params["params"]["denoiser"]["block0"]}
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((BATCH, HORIZON, WIDTH)), jnp.float32)
  c = jnp.asarray(rng.standard_normal((BATCH, WIDTH)), jnp.float32)
  apply = jax.jit(block.apply)
  np.testing.assert_array_equal(np.asarray(apply(variables, x, c)), np.asarray(x))
  for gate in ("attn_gate", "mlp_gate"):
    np.testing.assert_array_equal(np.asarray(variables["params"][gate]["kernel"]), 0.0)
    np.testing.assert_array_equal(np.asarray(variables["params"][gate]["bias"]), 0.0)
  # The scale/shift modulations are not zero (Xavier), only the gates are.
  assert float(jnp.abs(variables["params"]["attn_scale"]["kernel"]).max()) > 0
  # With non-zero gates the block is no longer the identity.
  perturbed = _perturb(variables, seed=3)
  assert not np.allclose(np.asarray(apply(perturbed, x, c)), np.asarray(x), atol=1e-3)


def test_every_decoder_block_is_identity_at_init(model_and_params):
  model, params, _ = model_and_params
  capture = jax.jit(functools.partial(_capture_blocks, model))
  _, tokens, blocks = capture(params, *_inputs())
  for out in blocks:
    np.testing.assert_array_equal(np.asarray(out), np.asarray(tokens))


def test_output_depends_on_cond_timesteps_and_positions(model_and_params):
  _, params, apply = model_and_params
  params = _perturb(params, seed=4)
  noisy, timesteps, cond = _inputs()
  base = np.asarray(apply(params, noisy, timesteps, cond))
  assert np.all(np.isfinite(base))

  changed_cond = np.asarray(apply(params, noisy, timesteps, cond.at[:, 2].add(1.0)))
  assert not np.allclose(changed_cond, base, atol=1e-4)
  changed_time = np.asarray(apply(params, noisy, timesteps + 20, cond))
  assert not np.allclose(changed_time, base, atol=1e-4)

  # Learned action positions break permutation equivariance over the action steps...
  perm = np.array([2, 0, 3, 1])
  permuted_out = np.asarray(apply(params, noisy[:, perm], timesteps, cond))
  assert not np.allclose(permuted_out, base[:, perm], atol=1e-4)
  # ...and they are what breaks it: without them self-attention is equivariant.
  no_positions = jax.tree_util.tree_map(lambda p: p, params)
  positions = no_positions["params"]["denoiser"]["action_positions"]
  no_positions["params"]["denoiser"]["action_positions"] = jnp.zeros_like(positions)
  base_np = np.asarray(apply(no_positions, noisy, timesteps, cond))
  permuted_np = np.asarray(apply(no_positions, noisy[:, perm], timesteps, cond))
  np.testing.assert_allclose(permuted_np, base_np[:, perm], rtol=1e-4, atol=1e-5)


def test_zero_init_does_not_block_learning(model_and_params):
  model, params, _ = model_and_params
  noisy, timesteps, cond = _inputs()
  target = jnp.asarray(np.random.default_rng(5).standard_normal(noisy.shape), jnp.float32)

  def block_readout(p, c):
    _, _, blocks = _capture_blocks(model, p, noisy, timesteps, c)
    return jnp.sum(blocks[-1] * jnp.linspace(-1.0, 1.0, WIDTH))

  readout_grad = jax.jit(jax.grad(block_readout, argnums=1))
  # At init the blocks are the identity, so their output ignores the condition tokens...
  grad_at_init = readout_grad(params, cond)
  np.testing.assert_array_equal(np.asarray(grad_at_init), 0.0)

  # ...but the loss gradient reaches the zero-initialised gates, so one step opens them.
  optimizer = optax.adam(1e-3)

  @jax.jit
  def train_step(p):
    def loss_fn(q):
      return jnp.mean((model.apply(q, noisy, timesteps, cond) - target) ** 2)

    grads = jax.grad(loss_fn)(p)
    updates, _ = optimizer.update(grads, optimizer.init(p), p)
    return grads, optax.apply_updates(p, updates)

  grads, stepped = train_step(params)
  for block in range(DEPTH):
    for gate in ("attn_gate", "mlp_gate"):
      gate_grad = grads["params"]["denoiser"][f"block{block}"][gate]["kernel"]
      assert float(jnp.abs(gate_grad).max()) > 0, (block, gate)

  grad_after_step = np.asarray(readout_grad(stepped, cond))
  assert np.all(np.isfinite(grad_after_step))
  assert np.abs(grad_after_step).max() > 0


def test_encode_denoise_split_matches_call_and_single_token(model_and_params):
  model, params, _ = model_and_params
  params = _perturb(params, seed=6)
  noisy, timesteps, cond = _inputs()
  # The parameters do not depend on M; the single-token ('concat') ablation is M = 1.
  single = cond[:, :1]
  full = model.apply(params, noisy, timesteps, single)
  assert full.shape == noisy.shape
  pooled = model.apply(params, single, method=DiTBlockDecoder.encode)
  assert pooled.shape == (DEPTH, BATCH, WIDTH)
  split = model.apply(params, noisy, timesteps, pooled, method=DiTBlockDecoder.denoise)
  np.testing.assert_allclose(np.asarray(split), np.asarray(full), rtol=1e-6, atol=1e-6)


def test_dropout_in_train_mode(model_and_params):
  _, params, apply = model_and_params
  params = _perturb(params, seed=7)
  noisy, timesteps, cond = _inputs()
  eval_out = apply(params, noisy, timesteps, cond)
  train_out = apply(params, noisy, timesteps, cond, train=True, rngs={"dropout": _fast_key(8)})
  assert np.all(np.isfinite(np.asarray(train_out)))
  assert not np.allclose(np.asarray(train_out), np.asarray(eval_out))


def test_timestep_embedding_features():
  embed = TimestepEmbedding(width=8, frequency_dim=4)
  t = jnp.array([0, 5], jnp.int32)
  variables = embed.init(_fast_key(0), t)
  out = embed.apply(variables, t)
  assert out.shape == (2, 8)
  # Hand-computed features for frequency_dim 4: w = [1, 1e-4], features [cos, cos, sin, sin].
  p = variables["params"]
  feats = np.array([[1, 1, 0, 0], [np.cos(5), np.cos(5e-4), np.sin(5), np.sin(5e-4)]])
  hidden = feats @ np.asarray(p["out_1"]["kernel"]) + np.asarray(p["out_1"]["bias"])
  hidden = hidden / (1 + np.exp(-hidden))
  ref = hidden @ np.asarray(p["out_2"]["kernel"]) + np.asarray(p["out_2"]["bias"])
  np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-6)


def test_sinusoidal_positions_and_encoder_shapes():
  table = sinusoidal_positions(3, 4)
  np.testing.assert_allclose(table[0], [0, 1, 0, 1], atol=1e-7)
  np.testing.assert_allclose(table[2], [np.sin(2), np.cos(2), np.sin(0.02), np.cos(0.02)], rtol=1e-6)
  encoder = ObservationEncoder(depth=2, num_heads=HEADS)
  tokens = jnp.ones((BATCH, NUM_TOKENS, WIDTH))
  out = jax.eval_shape(lambda: encoder.init_with_output(jax.random.key(0), tokens)[0])
  assert out.shape == (2, BATCH, NUM_TOKENS, WIDTH)


def test_rejects_bad_shapes(model_and_params):
  model, params, _ = model_and_params
  noisy, timesteps, cond = _inputs()
  with pytest.raises(ValueError, match="cond_tokens"):
    model.apply(params, noisy, timesteps, cond[..., :16])
  with pytest.raises(ValueError, match="timesteps"):
    model.apply(params, noisy, timesteps[:1], cond)
  with pytest.raises(ValueError, match="noisy_actions"):
    model.apply(params, noisy[0], timesteps, cond)
  with pytest.raises(ValueError, match="num_heads"):
    DiTBlockDecoder(width=30, num_heads=4).init(jax.random.key(0), noisy, timesteps, cond[..., :30])


def test_param_count_matches_dit_policy_reference():
  """_DiTNoiseNet(ac_dim=7, ac_chunk=16, hidden_dim=512, num_blocks=6, dim_feedforward=2048)
  counted layer by layer from the reference's module definitions (without its fixed,
  non-trainable time frequencies)."""
  d, ff, blocks, ac_dim, chunk, time_dim = 512, 2048, 6, 7, 16, 256
  linear = lambda i, o: i * o + o  # noqa: E731
  attention = 3 * d * d + 3 * d + linear(d, d)  # packed in_proj + out_proj
  encoder_layer = attention + linear(d, ff) + linear(ff, d) + 2 * 2 * d
  decoder_layer = encoder_layer + 2 * 2 * linear(d, d) + 2 * linear(d, d)
  time_net = linear(time_dim, d) + linear(d, d)
  ac_proj = linear(ac_dim, ac_dim) + linear(ac_dim, d)
  final = linear(d, ac_dim) + linear(d, 2 * d)
  expected = blocks * (encoder_layer + decoder_layer) + time_net + ac_proj + chunk * d + final

  model = DiTBlockDecoder(width=d, depth=blocks, num_heads=8, mlp_ratio=4)
  shapes = jax.eval_shape(
    model.init,
    jax.random.key(0),
    jnp.zeros((2, chunk, ac_dim)),
    jnp.zeros((2,), jnp.int32),
    jnp.zeros((2, 9, d)),
  )
  count = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(shapes))
  assert count == expected == 48_219_711
