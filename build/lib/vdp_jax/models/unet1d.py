"""Diffusion Policy's noise network: a 1D temporal U-Net with FiLM conditioning (paper Sec. IV,
baseline "Diffusion Policy"; Chi et al. 2023, Sec. III-B and Fig. 2b).

eps_theta(x^k, k, O) for an action chunk x^k of shape (Ha, A): convolutions run along the
action-time axis, and every residual block is modulated by the global conditioning vector

    g = [step_embedding(k), observation features O]          (B, step_embed_dim + G)

through FiLM (Perez et al. 2018): a per-channel scale and bias ``Linear(Mish(g))``.

This module reproduces ``diffusion_policy/model/diffusion/conditional_unet1d.py``
(``ConditionalUnet1D``, ``ConditionalResidualBlock1D``) and ``conv1d_components.py``
(``Conv1dBlock``, ``Downsample1d``, ``Upsample1d``) of github.com/real-stanford/diffusion_policy
with ``cond_predict_scale=True`` (the image configs' setting) and no local conditioning:

* ``Conv1dBlock``: Conv1d(kernel, 'same' padding) -> GroupNorm(n_groups) -> Mish.
* ``ConditionalResidualBlock1D``: h = block1(x); h = scale(g) * h + bias(g); h = block2(h);
  out = h + residual(x), residual a 1x1 conv when the channel count changes. The scale
  multiplies directly (no ``1 + scale``), as in the reference.
* Down path: for each of ``down_dims`` two residual blocks, then ``Downsample1d`` (conv 3,
  stride 2, padding 1) except after the last level; the output of every level is kept for the
  skip connections. Mid: two residual blocks at ``down_dims[-1]``.
* Up path: for the levels in reverse, except the first one, concatenate the skip, two residual
  blocks, then ``Upsample1d`` (ConvTranspose 4, stride 2, padding 1: exactly doubles the length).
  As in the reference, the first level's skip is never consumed and the up path upsamples after
  every one of its levels, so that the output is back at the input horizon.
* Final: Conv1dBlock(down_dims[0]) then a 1x1 conv to the action dimension.
* Step embedding (``SinusoidalPosEmb`` + MLP): frequencies ``exp(-i log(10000) / (half - 1))``,
  features ``[sin, cos]``, then Linear(4 * d) -> Mish -> Linear(d).

The horizon is halved ``len(down_dims) - 1`` times, so it must be a multiple of
``2 ** (len(down_dims) - 1)`` (16 with three levels goes 16 -> 8 -> 4).

Layout is channel-last (B, Ha, C) throughout; PyTorch's (B, C, Ha) transposes are not needed.
Convolutions and linears use PyTorch's default initialisation (uniform, bound 1/sqrt(fan_in)) for
the weights; biases start at zero (a simplification, as in decoder.py).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from vdp_jax.models import decoder as decoder_lib

# torch.nn.Conv1d / Linear default weight init: kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in)).
_torch_default_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _conv(module: nn.Module, features: int, kernel: int, name: str, **kwargs) -> nn.Conv:
  """A 1D convolution in ``module``'s dtypes with PyTorch's default weight init."""
  return nn.Conv(
    features,
    (kernel,),
    kernel_init=_torch_default_init,
    dtype=module.dtype,
    param_dtype=module.param_dtype,
    name=name,
    **kwargs,
  )


class SinusoidalStepEmbedding(nn.Module):
  """Diffusion-step encoder of Diffusion Policy: sinusoidal features [sin, cos] of k (width d),
  then Linear(4 d) -> Mish -> Linear(d) (``SinusoidalPosEmb`` + ``diffusion_step_encoder``)."""

  dim: int = 256
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, timesteps: jax.Array) -> jax.Array:
    """timesteps[B] int (or float) -> embedding[B, dim]."""
    # decoder_lib's features are [cos, sin]; SinusoidalPosEmb puts sin first.
    features = jnp.roll(decoder_lib.timestep_features(timesteps, self.dim), self.dim // 2, axis=-1)
    dense = lambda width, name: nn.Dense(  # noqa: E731
      width, kernel_init=_torch_default_init, dtype=self.dtype, param_dtype=self.param_dtype, name=name
    )
    return dense(self.dim, "linear2")(
      jax.nn.mish(dense(4 * self.dim, "linear1")(features.astype(self.dtype)))
    )


class Conv1dBlock(nn.Module):
  """Conv1d ('same' padding) -> GroupNorm(n_groups) -> Mish (Diffusion Policy's ``Conv1dBlock``)."""

  features: int
  kernel_size: int = 5
  n_groups: int = 8
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """x[B, L, Cin] -> [B, L, features]."""
    pad = self.kernel_size // 2
    x = _conv(self, self.features, self.kernel_size, "conv", padding=((pad, pad),))(x)
    norm = nn.GroupNorm(
      self.n_groups, epsilon=1e-5, dtype=self.dtype, param_dtype=self.param_dtype, name="norm"
    )
    return jax.nn.mish(norm(x))


class Downsample1d(nn.Module):
  """Conv1d(C, C, kernel 3, stride 2, padding 1): halves the horizon (``Downsample1d``)."""

  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """x[B, L, C] -> [B, ceil(L / 2), C]."""
    return _conv(self, x.shape[-1], 3, "conv", strides=(2,), padding=((1, 1),))(x)


class Upsample1d(nn.Module):
  """ConvTranspose1d(C, C, kernel 4, stride 2, padding 1): doubles the horizon (``Upsample1d``).

  PyTorch's transposed convolution, out[2 i - 1 + k] += W[k] x[i], is a stride-2 transposed conv
  whose dilated input is padded by kernel - 1 - padding = 2 on each side, with the kernel
  stored (k, out, in) and applied unflipped (``transpose_kernel=True``).
  """

  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """x[B, L, C] -> [B, 2 L, C]."""
    up = nn.ConvTranspose(
      x.shape[-1],
      (4,),
      strides=(2,),
      padding=((2, 2),),
      transpose_kernel=True,
      kernel_init=_torch_default_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="conv",
    )
    return up(x)


class ConditionalResidualBlock1D(nn.Module):
  """Two Conv1dBlocks with FiLM between them and a residual connection
  (Diffusion Policy's ``ConditionalResidualBlock1D`` with ``cond_predict_scale=True``):

      h = Conv1dBlock(x);  [scale, bias] = Linear(Mish(g));  h = scale * h + bias
      out = Conv1dBlock(h) + residual(x)      (residual: 1x1 conv if Cin != features)
  """

  features: int
  kernel_size: int = 5
  n_groups: int = 8
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
    """x[B, L, Cin], cond[B, G] (global conditioning) -> [B, L, features]."""
    if cond.ndim != 2 or cond.shape[0] != x.shape[0]:
      raise ValueError(f"cond must have shape (B={x.shape[0]}, G), got {tuple(cond.shape)}")
    block = lambda name: Conv1dBlock(  # noqa: E731
      self.features, self.kernel_size, self.n_groups, self.dtype, self.param_dtype, name=name
    )
    h = block("block1")(x)
    film = nn.Dense(
      2 * self.features,
      kernel_init=_torch_default_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="film",
    )(jax.nn.mish(cond.astype(self.dtype)))
    scale, bias = jnp.split(film[:, None, :], 2, axis=-1)  # each (B, 1, features)
    h = block("block2")(scale * h + bias)
    residual = x if x.shape[-1] == self.features else _conv(self, self.features, 1, "residual_conv")(x)
    return h + residual


class ConditionalUnet1D(nn.Module):
  """Diffusion Policy's U-Net-1D noise predictor (module docstring).

  Attributes:
    down_dims: channels of each level (reference image configs: (512, 1024, 2048)).
    kernel_size: temporal kernel of the residual blocks (5).
    n_groups: GroupNorm groups (8); every entry of ``down_dims`` must be divisible by it.
    step_embed_dim: width of the diffusion-step embedding concatenated to the conditioning.
  """

  down_dims: Sequence[int] = (512, 1024, 2048)
  kernel_size: int = 5
  n_groups: int = 8
  step_embed_dim: int = 256
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, noisy_actions: jax.Array, timesteps: jax.Array, global_cond: jax.Array) -> jax.Array:
    """Predicts the noise of an action chunk.

    Args:
      noisy_actions: x^k [B, Ha, A]; Ha a multiple of 2 ** (len(down_dims) - 1).
      timesteps: k [B] int.
      global_cond: observation features [B, G].

    Returns:
      eps [B, Ha, A] float32.
    """
    if noisy_actions.ndim != 3:
      raise ValueError(f"noisy_actions must have shape (B, Ha, A), got {tuple(noisy_actions.shape)}")
    batch, horizon, action_dim = noisy_actions.shape
    if timesteps.shape != (batch,):
      raise ValueError(f"timesteps must have shape (B,) = ({batch},), got {tuple(timesteps.shape)}")
    if global_cond.ndim != 2 or global_cond.shape[0] != batch:
      raise ValueError(f"global_cond must have shape (B={batch}, G), got {tuple(global_cond.shape)}")
    dims = tuple(int(d) for d in self.down_dims)
    if not dims:
      raise ValueError("down_dims must name at least one level")
    bad = [d for d in dims if d % self.n_groups]
    if bad:
      raise ValueError(
        f"down_dims {dims}: every entry must be divisible by n_groups={self.n_groups}, got {bad}"
      )
    factor = 2 ** (len(dims) - 1)
    if horizon % factor:
      raise ValueError(
        f"noisy_actions: horizon {horizon} must be a multiple of {factor} to survive the "
        f"{len(dims) - 1} downsamplings of down_dims {dims} (config action_horizon / unet.down_dims)"
      )
    kwargs = dict(
      kernel_size=self.kernel_size, n_groups=self.n_groups, dtype=self.dtype, param_dtype=self.param_dtype
    )

    step = SinusoidalStepEmbedding(self.step_embed_dim, self.dtype, self.param_dtype, name="step_embedding")
    cond = jnp.concatenate([step(timesteps), global_cond.astype(self.dtype)], axis=-1)

    x = noisy_actions.astype(self.dtype)
    skips = []
    for level, width in enumerate(dims):
      x = ConditionalResidualBlock1D(width, **kwargs, name=f"down{level}_block1")(x, cond)
      x = ConditionalResidualBlock1D(width, **kwargs, name=f"down{level}_block2")(x, cond)
      skips.append(x)
      if level < len(dims) - 1:
        x = Downsample1d(self.dtype, self.param_dtype, name=f"down{level}_downsample")(x)

    for block in range(2):
      x = ConditionalResidualBlock1D(dims[-1], **kwargs, name=f"mid_block{block + 1}")(x, cond)

    for level in reversed(range(len(dims) - 1)):
      x = jnp.concatenate([x, skips.pop()], axis=-1)
      width = dims[level]
      x = ConditionalResidualBlock1D(width, **kwargs, name=f"up{level}_block1")(x, cond)
      x = ConditionalResidualBlock1D(width, **kwargs, name=f"up{level}_block2")(x, cond)
      x = Upsample1d(self.dtype, self.param_dtype, name=f"up{level}_upsample")(x)

    x = Conv1dBlock(dims[0], **kwargs, name="final_block")(x)
    eps = _conv(self, action_dim, 1, "final_conv")(x)
    return eps.astype(jnp.float32)
