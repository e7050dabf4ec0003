"""The paper's baselines as configurations of one trainer and evaluator (paper Sec. IV, "Baseline";
DESIGN.md model item 6).

    policy = make_policy(config.model, norm_stats)      # picks config.model.method

    "volumedp"          VolumeDPPolicy (policy.py): the paper's method.
    "diffusion_policy"  DiffusionPolicy (Chi et al. 2023): per camera ResNet-18 GN + spatial
                        softmax (32 keypoints -> 64 features); the features of every camera and
                        frame, the state of every frame and the language embedding form one
                        global vector that conditions a U-Net-1D through FiLM (unet1d.py).
    "dit_block_policy"  DiTBlockPolicy (Dasari et al. 2024): per camera ResNet-18 GN feature maps
                        as tokens (no pooling), plus a proprio and a text token, into the same
                        DiT-Block decoder VolumeDP uses (decoder.py).
    "bc"                BCPolicy: the VolumeDP network trained by regression (no diffusion).

Every policy has VolumeDPPolicy's interface (init, compute_loss, sample_actions, obs_spec,
fake_obs, fake_batch, check_obs, ``config``, ``norm_stats``) because it subclasses it: the action
and state normalisation, the diffusion loss, the jitted DDPM / DDIM sampling loop and the
observation checks are VolumeDP's code; a baseline only swaps the Flax module (``self.model``,
with VolumeDPModel's ``encode`` / ``denoise`` / ``__call__`` contract). All methods take the
same observation dict, so the data pipeline, trainer and evaluator do not know which one runs;
camera matrices are checked for every method even where a 2D baseline does not use them.

The 2D baselines have no spatial tokens: ``hasattr(policy, "token_weights")`` is False for them,
their loss metrics are ``diffusion_loss`` only, and they reject a non-default ``config.ablation``
(Table IV ablates VolumeDP's encoder; BC keeps it, so the ablations apply to BC). All methods use
the horizons of Diffusion Policy's image configs (obs 2, action 16, execute 8), the config defaults.

Diffusion Policy details (from ``diffusion_unet_hybrid_image_policy.py`` with
``obs_as_global_cond=True`` and robomimic's observation encoder): one encoder per camera
(robomimic does not share weights between image keys), shared across the T frames; the low-dim
observation (our 8-D state, min-max normalised) enters raw for each of the T frames. The frozen
language embedding is concatenated once, as DROID's Diffusion Policy adds its language embedding
as a low-dim observation; the original Diffusion Policy has no language input, but LIBERO's
multi-task suites need it (the paper feeds the instruction to every method, Sec. IV-A).

DiT-Block Policy details (data4robotics ``DiffusionTransformerAgent`` with ``use_obs='add_token'``,
``share_cam_features=False``, the ``resnet_gn_nopool`` features and ``token_dim`` = decoder
width): token order [camera 0 frames, camera 1 frames, ..., proprio, text], the proprio and text
tokens are linear maps of the current normalised state and of the language embedding (the
reference's two stacked linears, ``_obs_proc`` then ``post_proc``, compose to one). Dropout is left
out, as in our VolumeDP decoder.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from vdp_jax import diffusion
from vdp_jax.models import decoder as decoder_lib
from vdp_jax.models import image_encoders
from vdp_jax.models import unet1d
from vdp_jax.models.policy import Ablation, VolumeDPPolicy, normalize, unnormalize

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}

# The diffusion step at which BC runs the decoder once (any fixed value works: the time
# embedding becomes a learned constant; 0 is the least-noise step, closest to "predict x0").
BC_TIMESTEP = 0


class _EncodeThenDenoise(nn.Module):
  """VolumeDPModel's contract for a noise network: ``encode`` (once per observation),
  ``denoise`` (once per diffusion step) and ``__call__`` (both, for init and training)."""

  config: ml_collections.ConfigDict

  def __call__(self, obs, state_normalized, noisy_actions, timesteps):
    """Init / training path: (eps (B, Ha, A), None) -- no token weights in a 2D baseline."""
    cond, _, _ = self.encode(obs, state_normalized)
    return self.denoise(noisy_actions, timesteps, cond), None


class DiffusionPolicyModel(_EncodeThenDenoise):
  """Diffusion Policy (Chi et al. 2023): spatial-softmax image features + state + text as the
  global conditioning of a FiLM U-Net-1D (module docstring)."""

  def setup(self):
    c = self.config
    dtype = _DTYPES[c.dtype]
    self.image_encoders = [
      image_encoders.SpatialSoftmaxEncoder(
        num_keypoints=c.image_encoder.spatial_softmax_keypoints,
        feature_dim=c.image_encoder.feature_dim,
        output_stride=c.image_encoder.output_stride,
        width=c.backbone.width,
        dtype=dtype,
      )
      for _ in range(c.num_cameras)
    ]
    self.unet = unet1d.ConditionalUnet1D(
      down_dims=tuple(c.unet.down_dims),
      kernel_size=c.unet.kernel_size,
      n_groups=c.unet.n_groups,
      step_embed_dim=c.unet.step_embed_dim,
      dtype=dtype,
    )

  def encode(self, obs: Mapping[str, jax.Array], state_normalized: jax.Array):
    """Observation -> (global conditioning (B, T * (Ncam * feature_dim + 8) + D_text), None, None).

    Args:
      obs: the observation dict (policy.py), images uint8 (B, T, Ncam, H, W, 3).
      state_normalized: (B, T, 8), every frame's state scaled to [-1, 1].
    """
    images = obs["images"]
    b = images.shape[0]
    per_camera = [encoder(images[:, :, cam]) for cam, encoder in enumerate(self.image_encoders)]  # (B, T, F)
    frames = jnp.concatenate(per_camera + [state_normalized.astype(per_camera[0].dtype)], axis=-1)
    text = obs["language_embedding"].astype(frames.dtype)
    return jnp.concatenate([frames.reshape(b, -1), text], axis=-1), None, None

  def denoise(self, noisy_actions: jax.Array, timesteps: jax.Array, cond: jax.Array):
    """eps_theta: (B, Ha, A), (B,) int, (B, G) -> (B, Ha, A) float32."""
    return self.unet(noisy_actions, timesteps, cond)


class DiTBlockPolicyModel(_EncodeThenDenoise):
  """DiT-Block Policy (Dasari et al. 2024): ResNet feature-map tokens + proprio + text tokens into
  the DiT-Block decoder's transformer encoder; adaLN-Zero decoder (module docstring)."""

  def setup(self):
    c = self.config
    dtype = _DTYPES[c.dtype]
    self.image_encoders = [
      image_encoders.ImageTokenEncoder(
        token_dim=c.decoder.width,
        output_stride=c.image_encoder.output_stride,
        width=c.backbone.width,
        dtype=dtype,
      )
      for _ in range(c.num_cameras)
    ]
    self.proprio_token = nn.Dense(c.decoder.width, dtype=dtype)
    self.text_token = nn.Dense(c.decoder.width, dtype=dtype)
    d = c.decoder  # the decoder VolumeDP uses
    self.decoder = decoder_lib.DiTBlockDecoder(d.width, d.depth, d.num_heads, d.mlp_ratio, dtype=dtype)

  def encode(self, obs: Mapping[str, jax.Array], state_normalized: jax.Array):
    """Observation -> (pooled decoder conditioning (depth, B, D), None, None).

    Args:
      obs: the observation dict (policy.py), images uint8 (B, T, Ncam, H, W, 3).
      state_normalized: (B, 8), the current state scaled to [-1, 1].

    The decoder sees Ncam * T * h * w image tokens (h, w = H, W / output_stride) + 2.
    """
    images = obs["images"]
    tokens = [encoder(images[:, :, cam]) for cam, encoder in enumerate(self.image_encoders)]  # (B, T h w, D)
    tokens.append(self.proprio_token(state_normalized)[:, None])
    tokens.append(self.text_token(obs["language_embedding"])[:, None])
    return self.decoder.encode(jnp.concatenate(tokens, axis=1)), None, None

  def denoise(self, noisy_actions: jax.Array, timesteps: jax.Array, cond: jax.Array):
    """eps_theta: (B, Ha, A), (B,) int, (depth, B, D) -> (B, Ha, A) float32."""
    return self.decoder.denoise(noisy_actions, timesteps, cond)


class _Baseline2D:
  """Mixin for the 2D baselines (before VolumeDPPolicy in the bases): ``config.ablation`` must be
  the full model's (Table IV ablates VolumeDP's encoder, which they do not have), and
  ``token_weights`` (Fig. 4) does not exist, so ``hasattr(policy, 'token_weights')`` is False."""

  def __post_init__(self):
    super().__post_init__()
    # Only the switches matter; coarse_grid / random_seed are parameters of switched-off options.
    full = Ablation(coarse_grid=self.ablation.coarse_grid, random_seed=self.ablation.random_seed)
    if self.ablation != full:
      raise ValueError(
        f"config.ablation: {self.ablation} changes VolumeDP's encoder, which method "
        f"{self.config.method!r} does not have; keep the defaults ({Ablation()}) or use 'volumedp' / 'bc'"
      )

  @property
  def token_weights(self):
    raise AttributeError(
      f"{type(self).__name__} has no spatial tokens; token_weights exists for the methods on the "
      f"VolumeDP encoder ('volumedp', 'bc')"
    )


class DiffusionPolicy(_Baseline2D, VolumeDPPolicy):
  """Diffusion Policy baseline (``method='diffusion_policy'``): VolumeDPPolicy's loss, sampler and
  normalisation around ``DiffusionPolicyModel``; conditions on the state of every frame."""

  def __post_init__(self):
    super().__post_init__()
    c = self.config
    factor = 2 ** (len(c.unet.down_dims) - 1)
    if c.action_horizon % factor:
      raise ValueError(
        f"config action_horizon={c.action_horizon} must be a multiple of {factor} for the "
        f"{len(c.unet.down_dims) - 1} downsamplings of unet.down_dims={tuple(c.unet.down_dims)}"
      )
    self.model = DiffusionPolicyModel(c)

  def _state_in(self, obs):
    """Every frame's state (B, T, 8) scaled to [-1, 1] (Diffusion Policy's obs steps)."""
    return normalize(obs["state"].astype(jnp.float32), *self._state_range)


class DiTBlockPolicy(_Baseline2D, VolumeDPPolicy):
  """DiT-Block Policy baseline (``method='dit_block_policy'``): VolumeDPPolicy's loss, sampler and
  normalisation around ``DiTBlockPolicyModel``."""

  def __post_init__(self):
    super().__post_init__()
    self.model = DiTBlockPolicyModel(self.config)


class BCPolicy(VolumeDPPolicy):
  """Behaviour cloning on the VolumeDP network (``method='bc'``): MSE regression of the
  normalised action chunk, plus VolumeDP's auxiliary BCE on the token weights (same encoder).

  Head: the VolumeDP DiT-Block decoder itself, run once on an all-zero action input at the
  fixed step ``BC_TIMESTEP``. Its learned per-step action positions act as the queries of a
  DETR-style decoder, so each of the Ha steps is read out of the conditioning by attention.
  This was chosen over an MLP on the pooled conditioning because BC and VolumeDP then have the
  same network and parameter count, and the comparison isolates the training objective
  (regression vs. diffusion); the decoder also keeps VolumeDP's per-layer conditioning, which a
  pooled-vector MLP would collapse. ``sample_actions`` returns the regression, clipped to the
  normalised range [-1, 1] that the training targets lie in, and ignores num_steps / sampler.
  """

  def _regress(self, params, obs):
    """(normalised action chunk (B, Ha, 7) float32, token weights (B, N, X, Y, Z))."""
    c = self.config
    b = obs["images"].shape[0]
    zeros = jnp.zeros((b, c.action_horizon, c.action_dim), jnp.float32)
    steps = jnp.full((b,), BC_TIMESTEP, jnp.int32)
    pred, weights = self.model.apply({"params": params}, obs, self._state_in(obs), zeros, steps)
    return pred.astype(jnp.float32), weights

  def compute_loss(self, params, batch: Mapping[str, jax.Array], rng: jax.Array):
    """MSE to the normalised actions (masked by action_pad_mask) + aux_weight * token BCE.

    Args:
      params: from `init`.
      batch: as VolumeDPPolicy.compute_loss.
      rng: unused (the regression is deterministic); kept for the shared interface.

    Returns:
      (loss scalar, metrics dict with bc_loss, and aux_loss, aux_mask_fraction where the aux term
      applies: learned token weights and tokens.aux_weight > 0).
    """
    del rng
    self._check_static(batch)
    x0 = self._normalized_actions(batch)
    pred, weights = self._regress(params, batch)
    # diffusion_loss is the masked mean squared error; here its target is x0, not the noise.
    bc_loss = diffusion.diffusion_loss(pred, x0, batch.get("action_pad_mask"))
    if weights is None:
      return bc_loss, {"bc_loss": bc_loss}
    aux, aux_metrics = self._aux_loss(batch, weights)
    return bc_loss + self.config.tokens.aux_weight * aux, {"bc_loss": bc_loss, **aux_metrics}

  @functools.partial(jax.jit, static_argnames=("self", "num_steps", "sampler"))
  def _sample(self, params, obs, rng, num_steps, sampler):
    del rng, num_steps, sampler  # one deterministic forward pass
    pred, _ = self._regress(params, obs)
    return unnormalize(jnp.clip(pred, -1.0, 1.0), *self._action_range)


POLICIES = {
  "volumedp": VolumeDPPolicy,
  "diffusion_policy": DiffusionPolicy,
  "dit_block_policy": DiTBlockPolicy,
  "bc": BCPolicy,
}


def make_policy(model_config: ml_collections.ConfigDict, norm_stats: Mapping[str, Any] | None = None):
  """The policy object for ``model_config.method`` (vdp_jax/presets.py model_config).

  Args:
    model_config: the model config (``config.model``). A config saved before the ``method`` field
      existed builds VolumeDP.
    norm_stats: optional action / state min-max statistics (VolumeDPPolicy).

  Returns:
    A policy with VolumeDPPolicy's interface (module docstring).
  """
  method = model_config.get("method", "volumedp")
  if method not in POLICIES:
    raise ValueError(f"config.model.method: unknown method {method!r}; expected one of {sorted(POLICIES)}")
  return POLICIES[method](model_config, norm_stats=norm_stats)
