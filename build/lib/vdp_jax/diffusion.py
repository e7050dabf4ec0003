"""DDPM / DDIM noise schedules, training loss and a jitted sampling loop (paper Sec. III-C).

The decoder is an epsilon-predicting conditional DDPM (Ho et al. 2020). Training minimises
``||eps - eps_theta(x_k, k, cond)||^2`` (the objective under Eq. 4); sampling iterates Eq. 4,
``x^{k-1} = alpha (x^k - gamma eps_theta) + N(0, sigma^2 I)``, from ``x^K ~ N(0, I)``.

Everything here is a pure function of jnp arrays so it can be traced into one XLA program.
The formulas reproduce HuggingFace diffusers, which Diffusion Policy and DiT-Block Policy use:

* ``make_schedule(beta_schedule='squaredcos_cap_v2')`` is
  ``diffusers.schedulers.scheduling_ddpm.betas_for_alpha_bar(alpha_transform_type='cosine')``
  (the "improved DDPM" cosine schedule, betas capped at 0.999); ``'linear'`` is
  ``linspace(1e-4, 0.02, T)``. The schedule is computed in float64 with numpy and stored as
  float32 (diffusers computes it in float32; the difference is < 1e-6 relative).
* ``ddpm_step`` is ``DDPMScheduler.step`` with ``prediction_type='epsilon'``,
  ``variance_type='fixed_small'`` and ``clip_sample`` (Diffusion Policy's settings).
* ``ddim_step`` is ``DDIMScheduler.step`` with ``set_alpha_to_one=True`` and
  ``use_clipped_model_output=False`` (DiT-Block Policy's settings).
* Inference timesteps follow diffusers' ``timestep_spacing='leading'`` with
  ``steps_offset=0``: ``arange(n) * (T // n)``, reversed, and the step from ``t`` goes to
  ``t - T // n``. DDPM accepts ``num_inference_steps < T`` too, exactly as
  ``DDPMScheduler.set_timesteps`` does (the posterior is then taken between the strided
  timesteps); with the default ``None`` it runs all ``T`` steps, which is what the paper uses.

Timesteps are 0-based: ``t`` in ``[0, T)`` indexes ``betas[t]``, ``t = 0`` is the least noisy.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
SAMPLING_METHODS = ("ddpm", "ddim")


@struct.dataclass
class NoiseSchedule:
  """Per-timestep DDPM coefficients, all float32 arrays of shape (T,).

  ``alphas_cumprod[t]`` is alpha-bar_t = prod_{s <= t} (1 - beta_s), so that
  ``q(x_t | x_0) = N(sqrt(alphas_cumprod[t]) x_0, (1 - alphas_cumprod[t]) I)``.
  """

  betas: jax.Array
  alphas: jax.Array
  alphas_cumprod: jax.Array
  sqrt_alphas_cumprod: jax.Array
  sqrt_one_minus_alphas_cumprod: jax.Array
  num_train_steps: int = struct.field(pytree_node=False)
  beta_schedule: str = struct.field(pytree_node=False)


def _cosine_alpha_bar(s: np.ndarray) -> np.ndarray:
  """Nichol & Dhariwal's alpha-bar(s) for s in [0, 1], offset 0.008 as in diffusers."""
  return np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2


def make_schedule(
  num_train_steps: int = 100,
  beta_schedule: str = "squaredcos_cap_v2",
  beta_start: float = 1e-4,
  beta_end: float = 0.02,
  max_beta: float = 0.999,
) -> NoiseSchedule:
  """Builds the noise schedule used for training and sampling.

  Args:
    num_train_steps: T, the number of diffusion steps (100 in the paper).
    beta_schedule: ``'squaredcos_cap_v2'``: ``beta_t = min(1 - abar((t+1)/T) / abar(t/T),
      max_beta)`` with ``abar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2``; ``'linear'``:
      ``beta_t = linspace(beta_start, beta_end, T)``.
    beta_start, beta_end: ends of the linear schedule (ignored by the cosine one).
    max_beta: cap of the cosine schedule (the last beta would otherwise be 1).

  Returns:
    A ``NoiseSchedule`` (a pytree; pass it through ``jax.jit`` as an argument or close
    over it).
  """
  if not isinstance(num_train_steps, (int, np.integer)) or num_train_steps < 1:
    raise ValueError(f"num_train_steps must be a positive int, got {num_train_steps!r}")
  steps = np.arange(num_train_steps, dtype=np.float64)
  if beta_schedule == "squaredcos_cap_v2":
    ratio = _cosine_alpha_bar((steps + 1) / num_train_steps) / _cosine_alpha_bar(steps / num_train_steps)
    betas = np.minimum(1.0 - ratio, max_beta)
  elif beta_schedule == "linear":
    betas = np.linspace(beta_start, beta_end, num_train_steps, dtype=np.float64)
  else:
    raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {beta_schedule!r}")
  alphas = 1.0 - betas
  alphas_cumprod = np.cumprod(alphas)
  f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
  return NoiseSchedule(
    betas=f32(betas),
    alphas=f32(alphas),
    alphas_cumprod=f32(alphas_cumprod),
    sqrt_alphas_cumprod=f32(np.sqrt(alphas_cumprod)),
    sqrt_one_minus_alphas_cumprod=f32(np.sqrt(1.0 - alphas_cumprod)),
    num_train_steps=int(num_train_steps),
    beta_schedule=beta_schedule,
  )


def _per_example(coeff: jax.Array, x: jax.Array) -> jax.Array:
  """Reshapes a coefficient of shape () or (B,) to broadcast against x[B, ...]."""
  return jnp.reshape(coeff, coeff.shape + (1,) * (x.ndim - coeff.ndim)).astype(x.dtype)


def _check_timesteps(t: jax.Array, x: jax.Array, name: str) -> jax.Array:
  t = jnp.asarray(t)
  if t.ndim > 1 or (t.ndim == 1 and (x.ndim == 0 or t.shape[0] != x.shape[0])):
    raise ValueError(
      f"{name} must be a scalar or have shape (B,) = ({x.shape[0] if x.ndim else '?'},) "
      f"matching the batch of x{tuple(x.shape)}, got shape {tuple(t.shape)}"
    )
  if not jnp.issubdtype(t.dtype, jnp.integer):
    raise ValueError(f"{name} must be an integer array, got dtype {t.dtype}")
  return t


def q_sample(schedule: NoiseSchedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
  """Forward noising q(x_t | x_0): ``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``.

  Args:
    schedule: from ``make_schedule``.
    x0: clean samples [B, ...] (actions [B, Ha, A], normalised to [-1, 1]).
    t: int timesteps, shape () or (B,), in [0, T).
    noise: standard normal, same shape as x0.

  Returns:
    x_t with the shape and dtype of x0 (diffusers' ``add_noise``).
  """
  if noise.shape != x0.shape:
    raise ValueError(f"noise must have the shape of x0 {x0.shape}, got {noise.shape}")
  t = _check_timesteps(t, x0, "t")
  mean_coeff = _per_example(schedule.sqrt_alphas_cumprod[t], x0)
  noise_coeff = _per_example(schedule.sqrt_one_minus_alphas_cumprod[t], x0)
  return mean_coeff * x0 + noise_coeff * noise


def diffusion_loss(eps_pred: jax.Array, noise: jax.Array, mask: jax.Array | None = None) -> jax.Array:
  """Epsilon-prediction MSE, the training objective of Sec. III-C: mean ||eps - eps_theta||^2.

  Args:
    eps_pred: predicted noise [B, Ha, A].
    noise: the noise used in ``q_sample``, same shape.
    mask: optional validity of action steps, shape [B, Ha] (broadcast over A) or [B, Ha, A];
      padded steps (past the episode end) get 0 and are left out of the mean.

  Returns:
    Scalar float32: the mean squared error over all (valid) elements. With a mask it is
    ``sum(mask * se) / max(sum(mask broadcast to eps), 1)``, so a batch with fewer valid
    steps is not down-weighted per element (DiT-Block Policy instead sums over the chunk).
  """
  if eps_pred.shape != noise.shape:
    raise ValueError(f"eps_pred {eps_pred.shape} and noise {noise.shape} must have the same shape")
  squared_error = jnp.square(eps_pred.astype(jnp.float32) - noise.astype(jnp.float32))
  if mask is None:
    return jnp.mean(squared_error)
  if mask.shape == eps_pred.shape[:-1]:
    mask = mask[..., None]
  elif mask.shape != eps_pred.shape:
    raise ValueError(
      f"mask must have shape {eps_pred.shape[:-1]} (B, Ha) or {eps_pred.shape}, got {mask.shape}"
    )
  weights = jnp.broadcast_to(mask.astype(jnp.float32), squared_error.shape)
  return jnp.sum(weights * squared_error) / jnp.maximum(jnp.sum(weights), 1.0)


def _alpha_cumprod_prev(schedule: NoiseSchedule, t_prev: jax.Array) -> jax.Array:
  """abar at t_prev, and 1.0 for t_prev < 0 (diffusers' ``one`` / set_alpha_to_one=True)."""
  safe = jnp.clip(t_prev, 0, schedule.num_train_steps - 1)
  return jnp.where(t_prev >= 0, schedule.alphas_cumprod[safe], 1.0)


def _predict_x0(x_t, eps, alpha_prod_t, clip_sample, clip_range):
  x0 = (x_t - jnp.sqrt(1.0 - alpha_prod_t) * eps) / jnp.sqrt(alpha_prod_t)
  if clip_sample:
    x0 = jnp.clip(x0, -clip_range, clip_range)
  return x0


def ddpm_step(
  schedule: NoiseSchedule,
  x_t: jax.Array,
  eps: jax.Array,
  t: jax.Array,
  rng: jax.Array,
  clip_sample: bool = True,
  clip_range: float = 1.0,
  t_prev: jax.Array | None = None,
) -> jax.Array:
  """One ancestral DDPM step x_t -> x_{t_prev} (Eq. 4), as diffusers ``DDPMScheduler.step``.

  With abar = alphas_cumprod, a = abar_t, a' = abar_{t_prev} (1 for t_prev < 0),
  beta = 1 - a / a':
    x0_hat = clip((x_t - sqrt(1 - a) eps) / sqrt(a))
    mean   = sqrt(a') beta / (1 - a) * x0_hat + sqrt(a / a') (1 - a') / (1 - a) * x_t
    var    = max((1 - a') / (1 - a) * beta, 1e-20)           ('fixed_small')
    x_prev = mean + sqrt(var) * z,  z = jax.random.normal(rng, x_t.shape), only where t > 0.

  Args:
    schedule: from ``make_schedule``.
    x_t: noisy samples [B, ...].
    eps: predicted noise, same shape.
    t: int timestep, shape () or (B,).
    rng: PRNG key for the added noise (unused at t = 0).
    clip_sample: clip x0_hat to [-clip_range, clip_range] (True in Diffusion Policy).
    clip_range: the clipping bound.
    t_prev: the timestep stepped to; default ``t - 1``. For strided inference pass
      ``t - T // num_inference_steps`` (diffusers' ``previous_timestep``).

  Returns:
    x_{t_prev}, same shape and dtype as x_t.
  """
  if eps.shape != x_t.shape:
    raise ValueError(f"eps must have the shape of x_t {x_t.shape}, got {eps.shape}")
  t = _check_timesteps(t, x_t, "t")
  t_prev = t - 1 if t_prev is None else _check_timesteps(t_prev, x_t, "t_prev")
  alpha_prod_t = schedule.alphas_cumprod[t]
  alpha_prod_prev = _alpha_cumprod_prev(schedule, t_prev)
  current_alpha = alpha_prod_t / alpha_prod_prev
  current_beta = 1.0 - current_alpha
  x0_coeff = jnp.sqrt(alpha_prod_prev) * current_beta / (1.0 - alpha_prod_t)
  xt_coeff = jnp.sqrt(current_alpha) * (1.0 - alpha_prod_prev) / (1.0 - alpha_prod_t)
  variance = jnp.maximum((1.0 - alpha_prod_prev) / (1.0 - alpha_prod_t) * current_beta, 1e-20)

  x0_hat = _predict_x0(x_t, eps, _per_example(alpha_prod_t, x_t), clip_sample, clip_range)
  mean = _per_example(x0_coeff, x_t) * x0_hat + _per_example(xt_coeff, x_t) * x_t
  noise = jax.random.normal(rng, x_t.shape, x_t.dtype)
  # The last step (t = 0) returns the posterior mean, i.e. x0_hat itself.
  std = jnp.where(t > 0, jnp.sqrt(variance), 0.0)
  return mean + _per_example(std, x_t) * noise


def ddim_step(
  schedule: NoiseSchedule,
  x_t: jax.Array,
  eps: jax.Array,
  t: jax.Array,
  t_prev: jax.Array,
  eta: float = 0.0,
  clip_sample: bool = True,
  clip_range: float = 1.0,
  rng: jax.Array | None = None,
) -> jax.Array:
  """One DDIM step x_t -> x_{t_prev}, as diffusers ``DDIMScheduler.step``.

  With a = abar_t, a' = abar_{t_prev} (1 for t_prev < 0, set_alpha_to_one=True):
    x0_hat = clip((x_t - sqrt(1 - a) eps) / sqrt(a))
    sigma  = eta * sqrt((1 - a') / (1 - a) * (1 - a / a'))
    x_prev = sqrt(a') x0_hat + sqrt(1 - a' - sigma^2) eps + sigma z
  The direction term uses the model's eps, not the one implied by the clipped x0_hat
  (diffusers' ``use_clipped_model_output=False``).

  Args:
    schedule: from ``make_schedule``.
    x_t: noisy samples [B, ...].
    eps: predicted noise, same shape.
    t, t_prev: int timesteps, shape () or (B,); t_prev = t - T // num_inference_steps.
    eta: 0 gives deterministic DDIM; 1 gives DDPM-like ancestral noise.
    clip_sample, clip_range: clipping of x0_hat.
    rng: PRNG key, required when eta > 0.

  Returns:
    x_{t_prev}, same shape and dtype as x_t.
  """
  if eps.shape != x_t.shape:
    raise ValueError(f"eps must have the shape of x_t {x_t.shape}, got {eps.shape}")
  if eta < 0:
    raise ValueError(f"eta must be >= 0, got {eta}")
  if eta > 0 and rng is None:
    raise ValueError("ddim_step with eta > 0 needs an rng key for the added noise")
  t = _check_timesteps(t, x_t, "t")
  t_prev = _check_timesteps(t_prev, x_t, "t_prev")
  alpha_prod_t = schedule.alphas_cumprod[t]
  alpha_prod_prev = _alpha_cumprod_prev(schedule, t_prev)
  variance = (1.0 - alpha_prod_prev) / (1.0 - alpha_prod_t) * (1.0 - alpha_prod_t / alpha_prod_prev)
  std = eta * jnp.sqrt(variance)

  x0_hat = _predict_x0(x_t, eps, _per_example(alpha_prod_t, x_t), clip_sample, clip_range)
  direction = _per_example(jnp.sqrt(1.0 - alpha_prod_prev - std**2), x_t) * eps
  x_prev = _per_example(jnp.sqrt(alpha_prod_prev), x_t) * x0_hat + direction
  if eta > 0:
    x_prev = x_prev + _per_example(std, x_t) * jax.random.normal(rng, x_t.shape, x_t.dtype)
  return x_prev


def inference_timesteps(num_train_steps: int, num_inference_steps: int) -> np.ndarray:
  """diffusers' 'leading' spacing: ``arange(n) * (T // n)`` reversed, as int32 numpy."""
  if not 1 <= num_inference_steps <= num_train_steps:
    raise ValueError(
      f"num_inference_steps must be in [1, num_train_steps={num_train_steps}], got {num_inference_steps}"
    )
  step_ratio = num_train_steps // num_inference_steps
  return (np.arange(num_inference_steps) * step_ratio)[::-1].astype(np.int32)


def sample(
  denoise_fn: Callable[[jax.Array, jax.Array], jax.Array],
  schedule: NoiseSchedule,
  shape: tuple[int, ...],
  rng: jax.Array,
  num_inference_steps: int | None = None,
  method: str = "ddpm",
  clip_sample: bool = True,
  clip_range: float = 1.0,
  eta: float = 0.0,
  x_init: jax.Array | None = None,
) -> jax.Array:
  """Runs the reverse process from x_K ~ N(0, I) to x_0 inside one ``jax.lax.scan``.

  Args:
    denoise_fn: ``denoise_fn(x_t[B, ...], t[B] int32) -> eps[B, ...]``; close over the
      parameters and the (precomputed) observation conditioning.
    schedule: from ``make_schedule``.
    shape: static output shape (B, Ha, A).
    rng: PRNG key; split into the initial noise and one key per step.
    num_inference_steps: None means T (all training steps). Fewer steps use the 'leading'
      spacing, for DDPM as well as DDIM (DDIM-10 is the usual fast option).
    method: ``'ddpm'`` (ancestral, Eq. 4) or ``'ddim'``.
    clip_sample, clip_range: clipping of the predicted x0 at each step.
    eta: DDIM noise scale (ignored by DDPM).
    x_init: optional initial noise of ``shape`` (for reproducibility tests and
      deterministic DDIM); drawn from ``rng`` when None.

  Returns:
    x_0 with ``shape``, float32 (the dtype of x_init when given).
  """
  if method not in SAMPLING_METHODS:
    raise ValueError(f"method must be one of {SAMPLING_METHODS}, got {method!r}")
  shape = tuple(int(s) for s in shape)
  if len(shape) < 1:
    raise ValueError(f"shape must start with the batch size, got {shape}")
  n = schedule.num_train_steps if num_inference_steps is None else int(num_inference_steps)
  timesteps = inference_timesteps(schedule.num_train_steps, n)
  prev_timesteps = timesteps - schedule.num_train_steps // n

  init_rng, steps_rng = jax.random.split(rng)
  if x_init is None:
    x_init = jax.random.normal(init_rng, shape, jnp.float32)
  elif tuple(x_init.shape) != shape:
    raise ValueError(f"x_init must have shape {shape}, got {tuple(x_init.shape)}")
  step_rngs = jax.random.split(steps_rng, n)
  batch = shape[0]

  def body(x_t, step):
    t, t_prev, step_rng = step
    eps = denoise_fn(x_t, jnp.full((batch,), t, jnp.int32))
    if eps.shape != x_t.shape:
      raise ValueError(f"denoise_fn must return eps of shape {x_t.shape}, got {eps.shape}")
    eps = eps.astype(x_t.dtype)
    if method == "ddpm":
      x_prev = ddpm_step(schedule, x_t, eps, t, step_rng, clip_sample, clip_range, t_prev=t_prev)
    else:
      x_prev = ddim_step(schedule, x_t, eps, t, t_prev, eta, clip_sample, clip_range, rng=step_rng)
    return x_prev, None

  x0, _ = jax.lax.scan(body, x_init, (jnp.asarray(timesteps), jnp.asarray(prev_timesteps), step_rngs))
  return x0
