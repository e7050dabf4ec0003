"""Tests for vdp_jax.diffusion against independent float64 numpy re-implementations of the
diffusers formulas, hand-computed values and an oracle denoiser."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vdp_jax import diffusion


# ---------------------------------------------------------------------------------------------
# Independent float64 references, written from diffusers' scheduler source (not from
# vdp_jax.diffusion): betas_for_alpha_bar, DDPMScheduler.step, DDIMScheduler.step.
# ---------------------------------------------------------------------------------------------


def ref_cosine_betas(num_steps, max_beta=0.999):
  def alpha_bar(s):
    return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

  return np.array(
    [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta) for i in range(num_steps)],
    dtype=np.float64,
  )


def ref_ddpm_step(alphas_cumprod, x_t, eps, t, prev_t, noise, clip=True):
  a = alphas_cumprod[t]
  a_prev = alphas_cumprod[prev_t] if prev_t >= 0 else 1.0
  beta_prod_t, beta_prod_prev = 1 - a, 1 - a_prev
  current_alpha = a / a_prev
  current_beta = 1 - current_alpha
  x0 = (x_t - beta_prod_t**0.5 * eps) / a**0.5
  if clip:
    x0 = np.clip(x0, -1.0, 1.0)
  x0_coeff = (a_prev**0.5 * current_beta) / beta_prod_t
  xt_coeff = current_alpha**0.5 * beta_prod_prev / beta_prod_t
  prev = x0_coeff * x0 + xt_coeff * x_t
  if t > 0:
    variance = max(beta_prod_prev / beta_prod_t * current_beta, 1e-20)
    prev = prev + variance**0.5 * noise
  return prev


def ref_ddim_step(alphas_cumprod, x_t, eps, t, prev_t, eta=0.0, noise=None, clip=True):
  a = alphas_cumprod[t]
  a_prev = alphas_cumprod[prev_t] if prev_t >= 0 else 1.0
  beta_prod_t = 1 - a
  x0 = (x_t - beta_prod_t**0.5 * eps) / a**0.5
  if clip:
    x0 = np.clip(x0, -1.0, 1.0)
  variance = (1 - a_prev) / beta_prod_t * (1 - a / a_prev)
  std = eta * variance**0.5
  prev = a_prev**0.5 * x0 + (1 - a_prev - std**2) ** 0.5 * eps
  if eta > 0:
    prev = prev + std * noise
  return prev


# ---------------------------------------------------------------------------------------------
# Schedules
# ---------------------------------------------------------------------------------------------


def test_cosine_betas_match_float64_reference():
  schedule = diffusion.make_schedule(100, "squaredcos_cap_v2")
  ref = ref_cosine_betas(100)
  np.testing.assert_allclose(np.asarray(schedule.betas), ref, rtol=2e-6, atol=1e-9)
  np.testing.assert_allclose(np.asarray(schedule.alphas_cumprod), np.cumprod(1 - ref), rtol=1e-5, atol=1e-9)
  np.testing.assert_allclose(
    np.asarray(schedule.sqrt_one_minus_alphas_cumprod),
    np.sqrt(1 - np.cumprod(1 - ref)),
    rtol=1e-5,
  )
  assert schedule.betas.dtype == jnp.float32 and schedule.betas.shape == (100,)


def test_cosine_betas_hand_checked_values():
  schedule = diffusion.make_schedule(100, "squaredcos_cap_v2")
  # beta_0 = 1 - cos^2(0.018/1.008 * pi/2) / cos^2(0.008/1.008 * pi/2)
  #        = 1 - cos^2(0.0280499) / cos^2(0.0124666) = 1 - 0.9992134 / 0.9998446 = 6.3128e-4.
  assert float(schedule.betas[0]) == pytest.approx(6.3128e-4, abs=2e-8)
  # abar(1) = cos^2(pi/2) = 0 so the uncapped last beta is 1; the cap makes it 0.999.
  assert float(schedule.betas[-1]) == pytest.approx(0.999, abs=1e-7)
  assert np.all(np.diff(np.asarray(schedule.betas)) > 0)


def test_linear_betas():
  schedule = diffusion.make_schedule(10, "linear")
  np.testing.assert_allclose(np.asarray(schedule.betas), 1e-4 + np.arange(10) * (0.02 - 1e-4) / 9, rtol=1e-6)


def test_make_schedule_rejects_bad_arguments():
  with pytest.raises(ValueError, match="beta_schedule"):
    diffusion.make_schedule(100, "cosine")
  with pytest.raises(ValueError, match="num_train_steps"):
    diffusion.make_schedule(0)


# ---------------------------------------------------------------------------------------------
# Forward process and loss
# ---------------------------------------------------------------------------------------------


def test_q_sample_statistics():
  schedule = diffusion.make_schedule(100)
  t = jnp.array([0, 30, 70, 99], jnp.int32)
  x0 = jnp.broadcast_to(jnp.array([0.5, -0.3, 0.8, 1.0])[:, None, None], (4, 20000, 2))
  noise = jax.random.normal(jax.random.key(0), x0.shape)
  x_t = diffusion.q_sample(schedule, x0, t, noise)
  abar = np.cumprod(1 - ref_cosine_betas(100))[np.asarray(t)]
  x0_np = np.array([0.5, -0.3, 0.8, 1.0])
  samples = np.asarray(x_t).reshape(4, -1)
  np.testing.assert_allclose(samples.mean(1), np.sqrt(abar) * x0_np, atol=0.02)
  np.testing.assert_allclose(samples.var(1), 1 - abar, rtol=0.03, atol=2e-4)
  # With the noise fixed the map is exact.
  np.testing.assert_allclose(
    np.asarray(x_t),
    np.sqrt(abar)[:, None, None] * np.asarray(x0) + np.sqrt(1 - abar)[:, None, None] * np.asarray(noise),
    rtol=1e-5,
    atol=1e-6,
  )


def test_q_sample_rejects_bad_shapes():
  schedule = diffusion.make_schedule(10)
  x0 = jnp.zeros((3, 4, 2))
  with pytest.raises(ValueError, match="noise"):
    diffusion.q_sample(schedule, x0, jnp.zeros((3,), jnp.int32), jnp.zeros((3, 4, 1)))
  with pytest.raises(ValueError, match=r"\(B,\)"):
    diffusion.q_sample(schedule, x0, jnp.zeros((2,), jnp.int32), x0)


def test_diffusion_loss_with_and_without_mask():
  eps = jnp.array([[[1.0, 2.0], [3.0, 4.0]]])
  noise = jnp.zeros_like(eps)
  assert float(diffusion.diffusion_loss(eps, noise)) == pytest.approx((1 + 4 + 9 + 16) / 4)
  mask = jnp.array([[1.0, 0.0]])
  assert float(diffusion.diffusion_loss(eps, noise, mask)) == pytest.approx((1 + 4) / 2)
  with pytest.raises(ValueError, match="mask"):
    diffusion.diffusion_loss(eps, noise, jnp.ones((1, 3)))


# ---------------------------------------------------------------------------------------------
# Reverse steps against the float64 references
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("t, prev_t", [(99, 98), (50, 49), (1, 0), (0, -1), (60, 50)])
def test_ddpm_step_matches_reference(t, prev_t):
  schedule = diffusion.make_schedule(100)
  abar = np.cumprod(1 - ref_cosine_betas(100))
  rng_x, rng_eps, rng_step = jax.random.split(jax.random.key(t), 3)
  x_t = 1.5 * jax.random.normal(rng_x, (3, 5, 2))
  eps = jax.random.normal(rng_eps, (3, 5, 2))
  # The contract: the added noise is jax.random.normal(rng, x_t.shape, x_t.dtype).
  z = np.asarray(jax.random.normal(rng_step, x_t.shape), np.float64)
  for clip in (True, False):
    out = diffusion.ddpm_step(
      schedule, x_t, eps, jnp.int32(t), rng_step, clip_sample=clip, t_prev=jnp.int32(prev_t)
    )
    ref = ref_ddpm_step(abar, np.asarray(x_t, np.float64), np.asarray(eps, np.float64), t, prev_t, z, clip)
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-4, atol=1e-4)


def test_ddpm_step_per_example_timesteps():
  schedule = diffusion.make_schedule(100)
  abar = np.cumprod(1 - ref_cosine_betas(100))
  x_t = jax.random.normal(jax.random.key(1), (2, 4, 3))
  eps = jax.random.normal(jax.random.key(2), (2, 4, 3))
  rng = jax.random.key(3)
  t = jnp.array([10, 0], jnp.int32)
  out = diffusion.ddpm_step(schedule, x_t, eps, t, rng)
  z = np.asarray(jax.random.normal(rng, x_t.shape), np.float64)
  for b, tb in enumerate([10, 0]):
    ref = ref_ddpm_step(
      abar, np.asarray(x_t[b], np.float64), np.asarray(eps[b], np.float64), tb, tb - 1, z[b]
    )
    np.testing.assert_allclose(np.asarray(out[b]), ref, rtol=1e-4, atol=1e-5)


def test_ddpm_step_adds_no_noise_at_t0():
  schedule = diffusion.make_schedule(100)
  x_t = jax.random.normal(jax.random.key(1), (2, 4, 3))
  eps = jax.random.normal(jax.random.key(2), (2, 4, 3))
  a = diffusion.ddpm_step(schedule, x_t, eps, jnp.int32(0), jax.random.key(5))
  b = diffusion.ddpm_step(schedule, x_t, eps, jnp.int32(0), jax.random.key(6))
  np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  c = diffusion.ddpm_step(schedule, x_t, eps, jnp.int32(5), jax.random.key(5))
  d = diffusion.ddpm_step(schedule, x_t, eps, jnp.int32(5), jax.random.key(6))
  assert not np.allclose(np.asarray(c), np.asarray(d))


@pytest.mark.parametrize("t, prev_t, eta", [(90, 80, 0.0), (10, 0, 0.0), (0, -10, 0.0), (50, 40, 1.0)])
def test_ddim_step_matches_reference(t, prev_t, eta):
  schedule = diffusion.make_schedule(100)
  abar = np.cumprod(1 - ref_cosine_betas(100))
  rng_x, rng_eps, rng_step = jax.random.split(jax.random.key(7 + t), 3)
  x_t = 1.5 * jax.random.normal(rng_x, (3, 5, 2))
  eps = jax.random.normal(rng_eps, (3, 5, 2))
  z = np.asarray(jax.random.normal(rng_step, x_t.shape), np.float64)
  out = diffusion.ddim_step(schedule, x_t, eps, jnp.int32(t), jnp.int32(prev_t), eta=eta, rng=rng_step)
  ref = ref_ddim_step(abar, np.asarray(x_t, np.float64), np.asarray(eps, np.float64), t, prev_t, eta, z)
  np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-4, atol=1e-4)


def test_ddim_step_needs_rng_when_stochastic():
  schedule = diffusion.make_schedule(10)
  x = jnp.zeros((1, 2, 2))
  with pytest.raises(ValueError, match="rng"):
    diffusion.ddim_step(schedule, x, x, jnp.int32(5), jnp.int32(4), eta=0.5)


def test_inference_timesteps_leading_spacing():
  np.testing.assert_array_equal(
    diffusion.inference_timesteps(100, 10), [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
  )
  np.testing.assert_array_equal(diffusion.inference_timesteps(10, 10), np.arange(10)[::-1])
  with pytest.raises(ValueError, match="num_inference_steps"):
    diffusion.inference_timesteps(100, 101)


# ---------------------------------------------------------------------------------------------
# End to end: sampling with an oracle denoiser
# ---------------------------------------------------------------------------------------------

TARGET = jnp.array([[0.7, -0.2, 0.0], [-0.9, 0.35, 0.5]])  # data x0 = c, shape (Ha, A)


def oracle_denoiser(schedule):
  """For data concentrated at c the exact eps is (x_t - sqrt(abar) c) / sqrt(1 - abar)."""

  def denoise(x_t, t):
    assert t.shape == (x_t.shape[0],) and t.dtype == jnp.int32
    sqrt_abar = schedule.sqrt_alphas_cumprod[t][:, None, None]
    sqrt_one_minus = schedule.sqrt_one_minus_alphas_cumprod[t][:, None, None]
    return (x_t - sqrt_abar * TARGET[None]) / sqrt_one_minus

  return denoise


@pytest.mark.parametrize("method, steps", [("ddpm", None), ("ddim", 10), ("ddpm", 20)])
def test_sampling_with_oracle_recovers_data(method, steps):
  schedule = diffusion.make_schedule(100)
  run = jax.jit(
    lambda rng: diffusion.sample(
      oracle_denoiser(schedule),
      schedule,
      (4,) + TARGET.shape,
      rng,
      num_inference_steps=steps,
      method=method,
    )
  )
  x0 = run(jax.random.key(0))
  assert x0.shape == (4,) + TARGET.shape
  assert np.all(np.isfinite(np.asarray(x0)))
  np.testing.assert_allclose(np.asarray(x0), np.broadcast_to(np.asarray(TARGET), x0.shape), atol=1e-3)


def test_sampling_is_one_scanned_program():
  schedule = diffusion.make_schedule(100)
  oracle = oracle_denoiser(schedule)
  traces = []

  def counting_denoiser(x_t, t):
    traces.append(t.shape)
    return oracle(x_t, t)

  fn = jax.jit(lambda rng: diffusion.sample(counting_denoiser, schedule, (2, 2, 3), rng))
  jaxpr = str(jax.make_jaxpr(fn)(jax.random.key(0)))
  assert "scan" in jaxpr or "while" in jaxpr
  # The denoiser is traced once for the loop body, not once per step (no Python unroll).
  assert traces == [(2,)]


def test_ddim_eta0_is_deterministic_given_initial_noise():
  schedule = diffusion.make_schedule(100)
  noisy_denoiser = lambda x, t: 0.3 * x + 0.01 * t[:, None, None]  # noqa: E731
  x_init = jax.random.normal(jax.random.key(9), (2, 3, 2))

  @functools.partial(jax.jit, static_argnames="method")
  def run(rng, method):
    return diffusion.sample(
      noisy_denoiser,
      schedule,
      x_init.shape,
      rng,
      num_inference_steps=10,
      method=method,
      x_init=x_init,
    )

  outs = {
    method: [np.asarray(run(jax.random.key(seed), method)) for seed in (1, 2)] for method in ("ddim", "ddpm")
  }
  np.testing.assert_array_equal(outs["ddim"][0], outs["ddim"][1])
  assert not np.allclose(outs["ddpm"][0], outs["ddpm"][1])


def test_sample_rejects_bad_arguments():
  schedule = diffusion.make_schedule(10)
  denoise = lambda x, t: x  # noqa: E731
  with pytest.raises(ValueError, match="method"):
    diffusion.sample(denoise, schedule, (1, 2, 2), jax.random.key(0), method="euler")
  with pytest.raises(ValueError, match="x_init"):
    diffusion.sample(denoise, schedule, (1, 2, 2), jax.random.key(0), x_init=jnp.zeros((2, 2)))
  with pytest.raises(ValueError, match="denoise_fn"):
    diffusion.sample(lambda x, t: x[:, :1], schedule, (1, 2, 2), jax.random.key(0))
