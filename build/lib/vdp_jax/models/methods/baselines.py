"""The paper's baselines (Sec. IV, "Baseline") as methods of the same policy core.

    "diffusion_policy"  Diffusion Policy (Chi et al. 2023): per camera ResNet-18 GN + spatial
                        softmax (32 keypoints -> 64 features); the features of every camera and
                        frame, the state of every frame and the language embedding form one
                        global vector that conditions a U-Net-1D through FiLM (unet1d.py).
    "dit_block_policy"  DiT-Block Policy (Dasari et al. 2024): per camera ResNet-18 GN feature maps
                        as tokens (no pooling), plus a proprio and a text token, into the same
                        DiT-Block head VolumeDP uses (decoder.py).

Both take the observation dict every method takes, so the data pipeline, trainer and evaluator
do not know which one runs; camera matrices are checked for every method even where a 2D
baseline does not use them. They have no spatial tokens (no aux loss, no Fig. 4 weights) and
reject a non-default ``config.ablation`` (Table IV ablates VolumeDP's encoder, which they do not
have). All methods use the horizons of Diffusion Policy's image configs (obs 2, action 16,
execute 8), the config defaults.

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

from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from vdp_jax.data import schema
from vdp_jax.models import image_encoders, unet1d
from vdp_jax.models.methods.base import Aux, Method, compute_dtype, dit_head, register_method
from vdp_jax.models.methods.volumedp import Ablation, check_ablation


class _Baseline2D(Method):
  """A 2D baseline: ``config.ablation`` must be the full model's."""

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    ablation = check_ablation(config)
    if ablation.switches != Ablation().switches:
      raise ValueError(
        f"config.ablation: {ablation} changes VolumeDP's encoder, which method {self.name!r} does "
        f"not have; keep the defaults ({Ablation()}) or use 'volumedp' / 'bc'"
      )


class SpatialSoftmaxEncoder(nn.Module):
  """Diffusion Policy's observation encoder: (obs, state (B, T, 8)) -> (global conditioning
  (B, T * (Ncam * feature_dim + 8) + D_text), Aux())."""

  config: ml_collections.ConfigDict

  @nn.compact
  def __call__(self, obs: Mapping[str, jax.Array], state: jax.Array):
    c = self.config
    images = obs[schema.IMAGES]  # (B, T, Ncam, H, W, 3) uint8
    b = images.shape[0]
    per_camera = [
      image_encoders.SpatialSoftmaxEncoder(
        num_keypoints=c.image_encoder.spatial_softmax_keypoints,
        feature_dim=c.image_encoder.feature_dim,
        output_stride=c.image_encoder.output_stride,
        width=c.backbone.width,
        dtype=compute_dtype(c),
        name=f"image_encoders_{cam}",
      )(images[:, :, cam])
      for cam in range(c.num_cameras)
    ]  # (B, T, F) each
    frames = jnp.concatenate(per_camera + [state.astype(per_camera[0].dtype)], axis=-1)
    text = obs[schema.LANGUAGE_EMBEDDING].astype(frames.dtype)
    return jnp.concatenate([frames.reshape(b, -1), text], axis=-1), Aux()


class UNetHead(nn.Module):
  """The FiLM U-Net-1D as an action head: the global vector conditions every step as it is."""

  config: ml_collections.ConfigDict

  def setup(self):
    c = self.config
    self.unet = unet1d.ConditionalUnet1D(
      down_dims=tuple(c.unet.down_dims),
      kernel_size=c.unet.kernel_size,
      n_groups=c.unet.n_groups,
      step_embed_dim=c.unet.step_embed_dim,
      dtype=compute_dtype(c),
    )

  def condition(self, global_cond: jax.Array) -> jax.Array:
    return global_cond

  def __call__(self, actions: jax.Array, timesteps: jax.Array, global_cond: jax.Array) -> jax.Array:
    """eps_theta: (B, Ha, A), (B,) int, (B, G) -> (B, Ha, A)."""
    return self.unet(actions, timesteps, global_cond)


@register_method
class DiffusionPolicy(_Baseline2D):
  """Diffusion Policy (module docstring); conditions on the state of every frame."""

  name = "diffusion_policy"
  state_frames = "all"
  config_blocks = ("backbone", "image_encoder", "unet")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    factor = 2 ** (len(config.unet.down_dims) - 1)
    if config.action_horizon % factor:
      raise ValueError(
        f"config action_horizon={config.action_horizon} must be a multiple of {factor} for the "
        f"{len(config.unet.down_dims) - 1} downsamplings of unet.down_dims={tuple(config.unet.down_dims)}"
      )

  def encoder(self) -> nn.Module:
    return SpatialSoftmaxEncoder(self.config)

  def head(self) -> nn.Module:
    return UNetHead(self.config)


class ImageTokenEncoder(nn.Module):
  """DiT-Block Policy's observation encoder: (obs, state (B, 8)) -> (tokens (B, Ncam * T * h * w
  + 2, D), Aux()), h, w = H, W / output_stride."""

  config: ml_collections.ConfigDict

  @nn.compact
  def __call__(self, obs: Mapping[str, jax.Array], state: jax.Array):
    c = self.config
    dtype: Any = compute_dtype(c)
    images = obs[schema.IMAGES]  # (B, T, Ncam, H, W, 3) uint8
    tokens = [
      image_encoders.ImageTokenEncoder(
        token_dim=c.decoder.width,
        output_stride=c.image_encoder.output_stride,
        width=c.backbone.width,
        dtype=dtype,
        name=f"image_encoders_{cam}",
      )(images[:, :, cam])
      for cam in range(c.num_cameras)
    ]  # (B, T h w, D) each
    tokens.append(nn.Dense(c.decoder.width, dtype=dtype, name="proprio_token")(state)[:, None])
    tokens.append(nn.Dense(c.decoder.width, dtype=dtype, name="text_token")(obs[schema.LANGUAGE_EMBEDDING])[:, None])
    return jnp.concatenate(tokens, axis=1), Aux()


@register_method
class DiTBlockPolicy(_Baseline2D):
  """DiT-Block Policy (module docstring)."""

  name = "dit_block_policy"
  config_blocks = ("backbone", "image_encoder", "decoder")

  def encoder(self) -> nn.Module:
    return ImageTokenEncoder(self.config)

  def head(self) -> nn.Module:
    return dit_head(self.config)
