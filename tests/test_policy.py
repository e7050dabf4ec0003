"""VolumeDP assembled: jit, no NaN, shapes, overfitting one batch, and input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vdp_jax.presets import model_config
from vdp_jax.models import Aux, make_policy

# conftest.py compiles at XLA:CPU backend optimisation level 0; a program that runs for long is
# compiled with full optimisation instead (these options override XLA_FLAGS for one compile).
FULL_OPTIMIZATION = {"xla_backend_optimization_level": 3, "xla_llvm_disable_expensive_passes": False}


@pytest.fixture(scope="module")
def tiny():
  policy = make_policy(model_config("tiny"))
  params = policy.init(jax.random.key(0))
  return policy, params


def test_loss_and_sampling_shapes_and_finite(tiny):
  policy, params = tiny
  batch = policy.fake_batch(batch_size=2)
  policy.check_obs(batch)
  loss, metrics = jax.jit(policy.compute_loss)(params, batch, jax.random.key(1))
  assert np.isfinite(float(loss))
  assert set(metrics) >= {"diffusion_loss", "aux_loss", "aux_mask_fraction"}
  assert float(metrics["aux_loss"]) > 0
  assert 0 < float(metrics["aux_mask_fraction"]) < 1
  c = policy.config
  for sampler, steps in (("ddpm", None), ("ddim", 5)):
    actions = policy.sample_actions(params, batch, jax.random.key(2), num_steps=steps, sampler=sampler)
    assert actions.shape == (2, c.action_horizon, c.action_dim)
    assert np.all(np.isfinite(np.asarray(actions)))
    # Clipped samples in normalised space stay inside the (identity) action range.
    assert np.all(np.abs(np.asarray(actions)) <= 1.0 + 1e-5)
  weights = policy.token_weights(params, batch)
  assert weights.shape == (2, c.tokens.num_tokens) + tuple(c.volume.grid_shape)
  np.testing.assert_allclose(np.asarray(weights).reshape(2, c.tokens.num_tokens, -1).sum(-1), 1.0, rtol=1e-4)


def test_norm_stats_map_actions_into_env_units():
  c = model_config("tiny")
  stats = {
    "action": {"min": np.full(7, -0.05), "max": np.full(7, 0.05)},
    "state": {"min": np.full(8, -1.0), "max": np.full(8, 1.0)},
  }
  policy = make_policy(c, norm_stats=stats)
  params = policy.init(jax.random.key(0))
  obs = policy.fake_obs(batch_size=1)
  actions = np.asarray(policy.sample_actions(params, obs, jax.random.key(3), num_steps=4, sampler="ddim"))
  assert np.all(np.abs(actions) <= 0.05 + 1e-6)


def test_constant_action_dimensions_come_out_constant():
  """A yaw-only expert never rolls or pitches and never opens the gripper: whatever an
  (untrained) denoiser predicts on those dimensions, the executed action must be that constant
  (with a +-1 half-range it was up to 1 rad of roll per step)."""
  c = model_config("tiny")
  low = np.array([-0.02, -0.02, -0.02, 0.0, 0.0, -0.15, 1.0])
  high = np.array([0.02, 0.02, 0.02, 0.0, 0.0, 0.15, 1.0])
  stats = {"action": {"min": low, "max": high}, "state": {"min": np.full(8, -1.0), "max": np.full(8, 1.0)}}
  policy = make_policy(c, norm_stats=stats)
  params = policy.init(jax.random.key(0))
  actions = np.asarray(
    policy.sample_actions(
      params, policy.fake_obs(batch_size=2), jax.random.key(1), num_steps=3, sampler="ddim"
    )
  )
  np.testing.assert_allclose(
    actions[..., [3, 4, 6]], np.broadcast_to([0.0, 0.0, 1.0], actions[..., :3].shape), atol=0
  )
  assert np.ptp(actions[..., 5]) > 1e-3  # the varying dimensions still vary
  # Training targets: the constant dimensions normalise to exactly 0.
  from vdp_jax.data import transforms

  target = transforms.normalize(low, stats["action"], constant_halfwidth=0.0)
  np.testing.assert_array_equal(target[[3, 4, 6]], 0.0)
  np.testing.assert_allclose(target[[0, 5]], -1.0, atol=1e-6)


def test_tiny_model_overfits_one_batch(tiny):
  """The diffusion loss on one fixed batch falls by >= 90% in 300 steps: the model can fit data at all.

  The fixed batch is 4 observations/action chunks, each with 8 fixed (noise, diffusion step)
  draws: with fresh noise every step, epsilon prediction at small k needs x0 to ~1e-2, which
  takes thousands of steps; a fixed set of draws isolates "can every part of the model learn".
  """
  policy, params = tiny
  batch = jax.tree.map(jnp.asarray, policy.fake_batch(batch_size=4, seed=3))
  tx = optax.adamw(3e-3, weight_decay=0.0)
  opt_state = tx.init(params)
  eval_keys = jax.random.split(jax.random.key(7), 8)

  @jax.jit
  def eval_loss(p):
    losses = jax.vmap(lambda k: policy.compute_loss(p, batch, k)[1]["diffusion_loss"])(eval_keys)
    return losses.mean()

  def train(p, s):
    def step(carry, i):
      p, s = carry
      grads = jax.grad(lambda q: policy.compute_loss(q, batch, eval_keys[i % 8])[0])(p)
      updates, s = tx.update(grads, s, p)
      return (optax.apply_updates(p, updates), s), None

    (p, s), _ = jax.lax.scan(step, (p, s), jnp.arange(300))
    return p, s

  before = float(eval_loss(params))
  # 300 steps: the one program here whose run time outweighs its compile time.
  trained, _ = jax.jit(train).lower(params, opt_state).compile(FULL_OPTIMIZATION)(params, opt_state)
  after = float(eval_loss(trained))
  assert before > 0.5, before  # eps ~ N(0, 1): an untrained model's MSE is about 1
  assert after < 0.1 * before, (before, after)


def test_wrong_camera_matrix_shape_is_named(tiny):
  policy, _ = tiny
  obs = policy.fake_obs(batch_size=1)
  obs["intrinsics"] = obs["intrinsics"][..., :2, :]
  with pytest.raises(ValueError, match="intrinsics"):
    policy.check_obs(obs)


def test_non_finite_intrinsics_is_named(tiny):
  policy, _ = tiny
  obs = policy.fake_obs(batch_size=1)
  obs["intrinsics"] = obs["intrinsics"].copy()
  obs["intrinsics"][0, 0, 0, 0, 0] = np.nan
  with pytest.raises(ValueError, match="intrinsics"):
    policy.check_obs(obs)


def test_bounds_min_not_below_max_rejected():
  c = model_config("tiny")
  c.volume.bounds = ((0.0, -0.3, 0.8), (0.0, 0.3, 1.2))  # x: min == max
  with pytest.raises(ValueError, match="bounds"):
    make_policy(c)


def test_unexpected_image_size_is_named(tiny):
  policy, params = tiny
  c = policy.config
  obs = policy.fake_obs(batch_size=1)
  obs["images"] = np.zeros((1, c.obs_horizon, c.num_cameras, 40, 32, 3), np.uint8)
  with pytest.raises(ValueError, match="image_hw"):
    policy.sample_actions(params, obs, jax.random.key(0))
  with pytest.raises(ValueError, match="image_hw|images"):
    policy.check_obs(obs)


def test_paper_config_builds_abstractly():
  """The paper configuration (40^3 voxels, C=32, N=200, width 512, 256x256, 2 frames) builds."""
  c = model_config("paper")
  policy = make_policy(c)
  shapes = jax.eval_shape(policy.init, jax.random.key(0))
  n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
  assert n_params > 1_000_000
  assert c.volume.grid_shape == (40, 40, 40) and c.tokens.num_tokens == 200 and c.decoder.width == 512


def test_bfloat16_compute_tracks_float32_loss_and_gradients(tiny):
  """bf16 compute (the fast training setting, float32 weights) gives the float32 loss and
  gradients up to bf16 rounding."""
  policy32, params = tiny
  batch = policy32.fake_batch(batch_size=2)

  def loss_and_grads(dtype):
    c = model_config("tiny")
    c.dtype = dtype
    policy = make_policy(c)
    grad_fn = jax.jit(jax.value_and_grad(lambda p: policy.compute_loss(p, batch, jax.random.key(1))[0]))
    return grad_fn(params)

  loss32, grads32 = loss_and_grads("float32")
  loss16, grads16 = loss_and_grads("bfloat16")
  assert np.isfinite(float(loss16))
  np.testing.assert_allclose(float(loss16), float(loss32), rtol=0.01)  # measured ratio 0.9997
  flat32 = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads32)])
  flat16 = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads16)])
  assert flat16.dtype == np.float32 and np.all(np.isfinite(flat16))
  # Direction and size of the whole gradient agree (single entries may differ by more).
  cosine = flat16 @ flat32 / (np.linalg.norm(flat16) * np.linalg.norm(flat32))
  assert cosine > 0.995, cosine  # measured 0.9996
  np.testing.assert_allclose(np.linalg.norm(flat16), np.linalg.norm(flat32), rtol=0.02)  # measured 0.996


def test_aux_tool_offset_marks_the_tool_end_too():
  """tokens.aux_tool_offset (our extension): the aux mask is the union of the balls around the
  eef and around eef + offset (axis-angle 0 here, so the offset is a world offset), by a count."""
  c = model_config("tiny")
  policy = make_policy(c)
  batch = dict(policy.fake_batch(batch_size=1))
  batch.pop("aux_points", None), batch.pop("aux_points_valid", None)
  lo, hi = np.asarray(c.volume.bounds, np.float64)
  eef = lo + 0.3 * (hi - lo)
  state = np.zeros(batch["state"].shape, np.float32)
  state[..., :3] = eef
  batch["state"] = jnp.asarray(state)
  grid = tuple(c.volume.grid_shape)
  weights = jnp.full((1, c.tokens.num_tokens) + grid, 1.0 / np.prod(grid))
  offset = tuple(float(x) for x in 0.4 * (hi - lo))
  centers = np.asarray(policy.token_voxel_centers, np.float64).reshape(-1, 3)
  radius = 1.5 * float(np.max((hi - lo) / np.array(grid)))
  with c.unlocked():
    c.tokens.aux_radius = radius
  near_eef = np.linalg.norm(centers - eef, axis=-1) <= radius
  near_tool = np.linalg.norm(centers - (eef + np.array(offset)), axis=-1) <= radius
  _, plain = make_policy(c).method.aux_loss(batch, Aux(token_weights=weights))
  with c.unlocked():
    c.tokens.aux_tool_offset = offset
  _, tool = make_policy(c).method.aux_loss(batch, Aux(token_weights=weights))
  assert near_tool.any() and not (near_eef & near_tool).any()
  np.testing.assert_allclose(float(plain["aux_mask_fraction"]), near_eef.mean(), rtol=1e-6)
  np.testing.assert_allclose(float(tool["aux_mask_fraction"]), (near_eef | near_tool).mean(), rtol=1e-6)
