"""Baselines as configurations: make_policy, Diffusion Policy's U-Net-1D and spatial
softmax, and every method through the policy core's interface (loss, gradients, sampling)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

from vdp_jax.presets import model_config
from vdp_jax.models import image_encoders, unet1d
from vdp_jax.models import METHODS, Method, Policy, make_policy, register_method


def _config(method: str):
  c = model_config("tiny")
  c.method = method
  # Below 'tiny' where only compile time changes: one decoder layer, one token conv, ResNet stages
  # up to stride 4 (8x8 maps) and a one-level U-Net (tiny's three levels are tested on their own).
  c.decoder.depth = 1
  c.tokens.num_conv_layers = 1
  c.backbone.output_stride = c.image_encoder.output_stride = 4
  c.unet.down_dims = (16,)
  return c


def _key(seed: int):
  """A key whose parameter init compiles ~4x faster on CPU than threefry's (values do not matter)."""
  return jax.random.key(seed, impl="unsafe_rbg")


def _compiled_unoptimized(fn, *args):
  """jax.jit(fn) compiled for args with XLA's backend optimisation off: LLVM's passes are about
  half of the CPU compile time and do not pay back in programs this small that run this little."""
  return jax.jit(fn).lower(*args).compile({"xla_backend_optimization_level": 0})


def _grad_norms(grads):
  """Gradient norm of each top-level parameter group."""
  return {name: optax.tree.norm(group) for name, group in grads.items()}


# ----------------------------------------------------------------------------- spatial softmax
def _spatial_softmax_reference(features: np.ndarray, temperature: float) -> np.ndarray:
  """numpy float64: softmax over the H x W cells of each channel, expected (x, y) on linspace grids."""
  f = features.astype(np.float64) / temperature
  _, height, width, channels = f.shape
  xs = -1.0 + 2.0 * np.arange(width) / (width - 1)
  ys = -1.0 + 2.0 * np.arange(height) / (height - 1)
  out = np.zeros((f.shape[0], channels, 2))
  for b in range(f.shape[0]):
    for k in range(channels):
      p = np.exp(f[b, :, :, k] - f[b, :, :, k].max())
      p /= p.sum()
      out[b, k] = (p.sum(axis=0) @ xs, p.sum(axis=1) @ ys)
  return out


def test_spatial_softmax_matches_numpy_float64():
  feats = np.random.default_rng(0).standard_normal((2, 3, 5, 4)).astype(np.float32)  # (B, H, W, K)
  got = np.asarray(image_encoders.spatial_softmax(jnp.asarray(feats), temperature=0.7))
  assert got.shape == (2, 4, 2)
  np.testing.assert_allclose(got, _spatial_softmax_reference(feats, 0.7), atol=1e-6)


def test_spatial_softmax_of_peaked_and_flat_maps():
  feats = np.zeros((4, 5, 3), np.float32)  # H = 4, W = 5
  feats[1, 3, 0] = 60.0  # row 1, column 3: x = -1 + 2 * 3 / 4, y = -1 + 2 * 1 / 3
  feats[3, 0, 1] = 60.0  # bottom-left corner
  keypoints = np.asarray(image_encoders.spatial_softmax(jnp.asarray(feats)))
  np.testing.assert_allclose(keypoints[0], (0.5, -1.0 / 3.0), atol=1e-5)
  np.testing.assert_allclose(keypoints[1], (-1.0, 1.0), atol=1e-5)
  np.testing.assert_allclose(keypoints[2], (0.0, 0.0), atol=1e-6)  # flat map: the grid's centre


def test_spatial_softmax_gradients():
  feats = jnp.asarray(np.random.default_rng(1).standard_normal((3, 2, 2)), jnp.float32)
  check_grads(image_encoders.spatial_softmax, (feats,), order=1, modes=["rev"], atol=1e-2, rtol=1e-2)


# ----------------------------------------------------------------------------- U-Net-1D
def test_upsample1d_is_torch_conv_transpose():
  """out[2 i - 1 + k] += W[k] x[i] + b (torch ConvTranspose1d, kernel 4, stride 2, padding 1)."""
  x = np.random.default_rng(2).standard_normal((1, 5, 3)).astype(np.float32)
  up = unet1d.Upsample1d()
  rng = np.random.default_rng(4)
  params = jax.tree.map(
    lambda s: rng.standard_normal(s.shape).astype(np.float32), jax.eval_shape(up.init, jax.random.key(0), x)
  )
  got = np.asarray(jax.jit(up.apply)(params, x))
  kernel = np.asarray(params["params"]["conv"]["kernel"], np.float64)  # (k, out, in)
  expected = np.tile(np.asarray(params["params"]["conv"]["bias"], np.float64), (10, 1))
  for i in range(5):
    for k in range(4):
      if 0 <= 2 * i - 1 + k < 10:
        expected[2 * i - 1 + k] += kernel[k] @ x[0, i]
  assert got.shape == (1, 10, 3)
  np.testing.assert_allclose(got[0], expected, atol=1e-5)
  assert jax.eval_shape(unet1d.Downsample1d().init_with_output, jax.random.key(0), x)[0].shape == (1, 3, 3)


def test_unet1d_shape_film_and_horizon():
  """Three levels (tiny config) on horizon 16, with random weights drawn in numpy (no init compile)."""
  c = model_config("tiny").unet
  assert len(c.down_dims) == 3
  net = unet1d.ConditionalUnet1D(tuple(c.down_dims), c.kernel_size, c.n_groups, c.step_embed_dim)
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.standard_normal((2, 16, 7)), jnp.float32)  # 16 -> 8 -> 4 and back
  t = jnp.array([3, 50])
  cond = jnp.asarray(rng.standard_normal((2, 12)), jnp.float32)
  shapes = jax.eval_shape(net.init, jax.random.key(0), x, t, cond)
  variables = jax.tree.map(lambda s: jnp.asarray(0.3 * rng.standard_normal(s.shape), s.dtype), shapes)
  apply = _compiled_unoptimized(net.apply, variables, x, t, cond)
  eps = np.asarray(apply(variables, x, t, cond))
  assert eps.shape == (2, 16, 7) and np.all(np.isfinite(eps))
  # FiLM: changing example 0's conditioning changes example 0's output and nothing else.
  eps_cond = np.asarray(apply(variables, x, t, cond.at[0].add(1.0)))
  assert np.abs(eps_cond[0] - eps[0]).max() > 1e-3
  np.testing.assert_allclose(eps_cond[1], eps[1], atol=1e-6)
  assert np.abs(np.asarray(apply(variables, x, t + 1, cond)) - eps).max() > 1e-4  # the step embedding
  with pytest.raises(ValueError, match="horizon"):
    jax.eval_shape(net.apply, variables, x[:, :10], t, cond)


# ----------------------------------------------------------------------------- make_policy
def test_make_policy_dispatch_and_unknown_method():
  assert make_policy(model_config("tiny")).method.name == "volumedp"
  assert set(METHODS) == {"volumedp", "bc", "diffusion_policy", "dit_block_policy"}
  for name in METHODS:
    policy = make_policy(_config(name), norm_stats=None)
    assert type(policy) is Policy and policy.method.name == name and policy.norm_stats is None
    assert policy.has_token_weights == (name in ("volumedp", "bc"))
    assert (policy.token_voxel_centers is not None) == policy.has_token_weights
  with pytest.raises(ValueError, match=r"config.model.method.*'diffusion_policy'"):
    make_policy(_config("gail"))


def test_a_registered_method_is_one_class():
  """A new method is an encoder, a head and a name: the core does the rest (here a linear head on
  the mean state, trained by regression)."""
  import flax.linen as nn

  from vdp_jax.models.methods import Aux

  class MeanState(nn.Module):
    @nn.compact
    def __call__(self, obs, state):
      return nn.Dense(4, name="summary")(state), Aux()

  class Linear(nn.Module):
    def condition(self, cond):
      return cond

    @nn.compact
    def __call__(self, actions, timesteps, cond):
      del timesteps
      return actions + nn.Dense(actions.shape[1] * actions.shape[2], name="out")(cond).reshape(actions.shape)

  @register_method
  class _Probe(Method):
    name = "probe_regression"
    objective = "regression"

    def encoder(self):
      return MeanState()

    def head(self):
      return Linear()

  try:
    c = _config("probe_regression")
    policy = make_policy(c)
    params = policy.init(_key(0))
    assert set(params) == {"summary", "out"}
    batch = policy.fake_batch(2)
    loss, metrics = policy.compute_loss(params, batch, _key(1))
    assert set(metrics) == {"bc_loss"} and np.isfinite(float(loss))
    actions = policy.sample_actions(params, batch, _key(2))
    assert actions.shape == (2, c.action_horizon, c.action_dim)
    with pytest.raises(ValueError, match="registered twice"):
      register_method(type("_Other", (Method,), {"name": "probe_regression"}))
  finally:
    METHODS.pop("probe_regression", None)


def test_2d_baselines_reject_volumedp_ablations():
  c = _config("dit_block_policy")
  c.ablation.conditioning = "concat"
  with pytest.raises(ValueError, match="config.ablation"):
    make_policy(c)
  c.method = "bc"  # same encoder as VolumeDP: its ablations apply
  assert make_policy(c).method.objective == "regression"


def test_diffusion_policy_rejects_horizon_the_unet_cannot_halve():
  c = _config("diffusion_policy")
  c.action_horizon = 6
  c.unet.down_dims = (8, 16, 32)
  with pytest.raises(ValueError, match="action_horizon"):
    make_policy(c)


# ----------------------------------------------------------------------------- every method
@pytest.mark.parametrize("method", ["dit_block_policy", "bc"])
def test_method_loss_gradients_and_sampling(method):
  policy = make_policy(_config(method))
  batch = policy.fake_batch(batch_size=2)
  policy.check_obs(batch)
  # Two copies of one observation: the samples then differ only by the sampler's noise.
  batch = jax.tree.map(lambda x: jnp.asarray(np.concatenate([x[:1], x[:1]])), batch)

  def run(rng):  # one compile for init, loss, gradients and sampling
    params = policy.init(rng)
    (loss, metrics), grads = jax.value_and_grad(policy.compute_loss, has_aux=True)(params, batch, rng)
    actions = policy.sample_actions(params, batch, rng, num_steps=2, sampler="ddim")
    return loss, metrics, _grad_norms(grads), actions

  loss, metrics, norms, actions = jax.device_get(_compiled_unoptimized(run, _key(0))(_key(0)))
  assert np.isfinite(loss)
  if method == "bc":
    assert set(metrics) == {"bc_loss", "aux_loss", "aux_mask_fraction"} and metrics["aux_loss"] > 0
    assert set(norms) >= {"backbone", "volume", "token_learner", "decoder"}
    np.testing.assert_array_equal(actions[0], actions[1])  # a regression: no noise
  else:
    assert set(metrics) == {"diffusion_loss"}
    assert set(norms) == {"image_encoders_0", "proprio_token", "text_token", "decoder"}
    assert np.abs(actions[0] - actions[1]).max() > 1e-3
  for name, norm in norms.items():
    assert np.isfinite(norm) and norm > 0, (name, norm)
  c = policy.config
  assert actions.shape == (2, c.action_horizon, c.action_dim) and np.all(np.abs(actions) <= 1 + 1e-5)


def test_diffusion_policy_trains_and_samples():
  """Init, then 40 Adam steps on one fixed batch of 2 with 4 fixed (noise, step) draws (as
  tests/test_policy.py), then sampling, in one compiled program: gradients reach the image encoder
  and the U-Net, and the loss falls below 30% of its start."""
  policy = make_policy(_config("diffusion_policy"))
  batch = jax.tree.map(jnp.asarray, policy.fake_batch(batch_size=2, seed=3))
  draws = jax.random.split(jax.random.key(7), 4)
  tx = optax.adam(1e-2)

  def run(rng):
    params = policy.init(rng)

    def step(carry, i):
      p, s = carry
      (loss, metrics), grads = jax.value_and_grad(policy.compute_loss, has_aux=True)(p, batch, draws[i % 4])
      updates, s = tx.update(grads, s, p)
      norms = _grad_norms(grads)
      norms["image_backbone"] = optax.tree.norm(grads["image_encoders_0"]["backbone"])
      return (optax.apply_updates(p, updates), s), (loss, metrics, norms)

    (params, _), (losses, metrics, norms) = jax.lax.scan(step, (params, tx.init(params)), jnp.arange(40))
    actions = policy.sample_actions(params, batch, rng, num_steps=3, sampler="ddim")
    return losses, metrics, jax.tree.map(lambda x: x[0], norms), actions

  losses, metrics, norms, actions = jax.device_get(_compiled_unoptimized(run, _key(0))(_key(0)))
  assert set(metrics) == {"diffusion_loss"}
  assert set(norms) == {"image_encoders_0", "unet", "image_backbone"}
  for name, norm in norms.items():
    assert np.isfinite(norm) and norm > 0, (name, norm)
  before, after = losses[:4].mean(), losses[-4:].mean()
  assert before > 0.5, before  # eps ~ N(0, 1): an untrained model's MSE is about 1
  assert after < 0.3 * before, (before, after)
  assert actions.shape == (2, policy.config.action_horizon, 7) and np.all(np.isfinite(actions))
