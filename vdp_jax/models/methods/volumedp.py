"""VolumeDP (the paper's method) and behaviour cloning on its encoder.

    images (t-1, t) --ResNet-18 GN--> F2d --deformable volume-image cross-attention--> F3d
    F3d + text --token source--> M spatial tokens (+ token weights for the aux BCE)
    [M spatial, text, proprio] tokens --DiT-Block head (adaLN-Zero)--> eps(x^k, k)

(VolumeDP paper, Sec. III, Fig. 2.) The token source is the one pluggable part of the encoder;
the paper's learned token generator (Sec. III-B) and every Table IV ablation of it are token
sources, chosen from ``config.ablation`` by `token_source`:

    learned   SpatialTokenLearner on F3d (3D convolutions, softmax over voxels): N tokens and
              their weights (B, N, X, Y, Z). The paper.
    image     (b) the same learner on the backbone's feature maps of all views instead of the
              volume (2D convolutions, softmax over all cells of all views): no volume at all;
              weights (B, N, V, h', w'), the aux mask projected into the views.
    random    (c) N voxels of a fixed random set (`tokens.random_voxel_indices`).
    coarse    (d) every voxel of a coarser grid (block means, ``ablation.coarse_grid``).
    depth     (e) the N voxels holding most ground-truth depth points (observation key DEPTH).
    conv      (h) 3D convolutions compress F3d into one token (`tokens.ConvVolumeToken`).

and the conditioning (``ablation.conditioning``) is "multi_token" (the paper: the head sees every
token) or a single token: "concat" (g) maps the flattened N + 2 tokens to one decoder token by
one linear layer (the plainest reading of "concatenates all tokens along the channel
dimension"); "conv" (h) folds its one volume token with the text and proprio tokens the same way.
Sources (c)-(e) and (h) learn no weights, so they have no aux BCE; (f) is ``tokens.aux_weight =
0``. Parameter names are those of the full network (backbone, volume, token_learner /
token_selector / volume_conv, text_token, proprio_token, single_token, decoder).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vdp_jax import geometry
from vdp_jax.data import schema
from vdp_jax.models import backbone as backbone_lib
from vdp_jax.models import tokens as tokens_lib
from vdp_jax.models import volume as volume_lib
from vdp_jax.models.methods.base import Aux, Method, compute_dtype, dit_head, register_method

ABLATION_OPTIONS = {
  "representation": ("volume", "image"),
  "token_selection": ("learned", "random", "coarse", "depth"),
  "conditioning": ("multi_token", "concat", "conv"),
}


@dataclasses.dataclass(frozen=True)
class Ablation:
  """The validated ``config.ablation`` fields (vdp_jax/presets.py); defaults are the full model."""

  representation: str = "volume"
  token_selection: str = "learned"
  coarse_grid: tuple[int, int, int] = (10, 10, 10)
  conditioning: str = "multi_token"
  random_seed: int = 0

  @property
  def switches(self) -> tuple[str, str, str]:
    """The three choices that change the network (coarse_grid and random_seed parametrise one)."""
    return self.representation, self.token_selection, self.conditioning


def check_ablation(config: ml_collections.ConfigDict) -> Ablation:
  """Validates config.ablation against the model config; ValueError naming the field and options.

  A config without an ``ablation`` block (saved before it existed) is the full model.
  """
  block = config.get("ablation", None) or {}
  defaults = Ablation()
  values = {}
  for field, options in ABLATION_OPTIONS.items():
    value = block.get(field, getattr(defaults, field))
    if value not in options:
      raise ValueError(f"config.ablation.{field}: unknown value {value!r}; expected one of {options}")
    values[field] = value
  ablation = Ablation(
    coarse_grid=tuple(int(n) for n in block.get("coarse_grid", defaults.coarse_grid)),
    random_seed=int(block.get("random_seed", defaults.random_seed)),
    **values,
  )
  grid = tuple(int(n) for n in config.volume.grid_shape)
  selection = ablation.token_selection
  if ablation.representation == "image" and selection != "learned":
    raise ValueError(
      f"config.ablation.token_selection={selection!r} selects voxels and needs representation "
      f"'volume'; the image representation (Table IV b) keeps the learned token generator ('learned')"
    )
  if ablation.conditioning == "conv":
    if ablation.representation != "volume" or selection != "learned":
      raise ValueError(
        f"config.ablation.conditioning='conv' compresses the volume with 3D convolutions in place of "
        f"the token generator; it needs representation 'volume' and token_selection 'learned', got "
        f"{ablation.representation!r} and {selection!r}"
      )
  if selection == "coarse":
    try:
      tokens_lib.check_coarse_grid(grid, ablation.coarse_grid)
    except ValueError as error:
      raise ValueError(f"config.ablation.{error}") from None
  if selection in ("random", "depth") and not 1 <= config.tokens.num_tokens <= int(np.prod(grid)):
    raise ValueError(
      f"config.tokens.num_tokens={config.tokens.num_tokens}: token_selection {selection!r} picks N "
      f"distinct voxels, so N must be in [1, {int(np.prod(grid))}] for grid_shape {grid}"
    )
  return ablation


# ----------------------------------------------------------------------------- token sources
# A token source is called inside the encoder's compact __call__, so the modules it builds (with
# the names given here) are the encoder's own children.


@dataclasses.dataclass(frozen=True)
class LearnedTokens:
  """The spatial token generator (Sec. III-B) on F3d (conv_rank 3) or on the views' feature maps
  (conv_rank 2, Table IV b). Returns (B, N, D) tokens and their weights."""

  conv_rank: int = 3
  pooling: str = "xla"
  conv3d: str = "xla"
  has_token_weights = True

  def __call__(self, config, dtype, representation, obs):
    c = config.tokens
    learner = tokens_lib.SpatialTokenLearner(
      num_tokens=c.num_tokens,
      out_dim=config.decoder.width,
      hidden=c.hidden,
      num_conv_layers=c.num_conv_layers,
      # .get: configs saved before these fields existed used 3^3 kernels throughout.
      kernel=c.get("kernel", 3),
      logit_kernel=c.get("logit_kernel", 3),
      conv_rank=self.conv_rank,
      pooling=self.pooling,
      conv3d=self.conv3d,
      coverage=c.aux_weight != 0,
      dtype=dtype,
      name="token_learner",
    )
    tokens, weights, log_not_picked = learner(representation, obs[schema.LANGUAGE_EMBEDDING])
    # (B, N, D); weights (B, N, X, Y, Z) | (B, N, V, h', w') or log(1 - p) (B, X, Y, Z) | (B, V, h', w')
    return tokens, Aux(token_weights=weights, token_log_not_picked=log_not_picked)


@dataclasses.dataclass(frozen=True)
class SelectedVoxels:
  """Table IV c-e: M voxels of F3d chosen without learned weights (random set, coarse grid, or
  the most ground-truth depth points), each through the token MLP: (B, M, D), no weights."""

  mode: str
  coarse_grid: tuple[int, int, int]
  seed: int
  has_token_weights = False

  def __call__(self, config, dtype, representation, obs):
    selector = tokens_lib.VoxelTokenSelector(
      mode=self.mode,
      num_tokens=config.tokens.num_tokens,
      out_dim=config.decoder.width,
      coarse_grid=self.coarse_grid,
      seed=self.seed,
      dtype=dtype,
      name="token_selector",
    )
    counts = depth_counts(config, obs) if self.mode == "depth" else None
    return selector(representation, counts), Aux()  # (B, M, D)


@dataclasses.dataclass(frozen=True)
class ConvSummary:
  """Table IV h: 3D convolutions compress F3d into one token (B, 1, D), no weights."""

  has_token_weights = False

  def __call__(self, config, dtype, representation, obs):
    del obs
    return tokens_lib.ConvVolumeToken(out_dim=config.decoder.width, dtype=dtype, name="volume_conv")(
      representation
    ), Aux()


def token_source(ablation: Ablation, pooling: str = "xla", conv3d: str = "xla"):
  """The token source the validated ablation names (module docstring); ``pooling`` and ``conv3d``
  are the learned sources' ``tokens.pooling`` and ``tokens.conv3d`` implementations."""
  if ablation.representation == "image":
    return LearnedTokens(conv_rank=2, pooling=pooling)
  if ablation.conditioning == "conv":
    return ConvSummary()
  if ablation.token_selection == "learned":
    return LearnedTokens(conv_rank=3, pooling=pooling, conv3d=conv3d)
  return SelectedVoxels(ablation.token_selection, ablation.coarse_grid, ablation.random_seed)


def depth_counts(config: ml_collections.ConfigDict, obs: Mapping[str, jax.Array]) -> jax.Array:
  """Ground-truth depth points per voxel (B, X, Y, Z) from obs[DEPTH] (B, T, Ncam, H, W).

  Every view the volume sees (all frames and cameras) contributes, so the selection sees what
  the volume sees; pixels with depth 0 (no hit) or outside the bounds do not count.
  """
  depth = obs[schema.DEPTH]
  b, t, ncam, h, w = depth.shape
  points, valid = volume_lib.unproject_depth(
    depth.reshape(b, t * ncam, h, w),
    obs[schema.INTRINSICS].reshape(b, t * ncam, 3, 3),
    obs[schema.EXTRINSICS].reshape(b, t * ncam, 4, 4),
  )  # (B, V, H, W, 3), (B, V, H, W)
  return volume_lib.voxel_point_counts(
    points.reshape(b, -1, 3), valid.reshape(b, -1), config.volume.bounds, tuple(config.volume.grid_shape)
  )


class VolumeDPEncoder(nn.Module):
  """Observation -> conditioning tokens (Sec. III-A, III-B).

  ``__call__(obs, state)``: obs as `vdp_jax.models.policy` states, images uint8 (B, T, Ncam, H, W,
  3); state (B, 8), the current state scaled to [-1, 1]. Returns the tokens (B, M + 2, D)
  [M spatial, text, proprio] (one token (B, 1, D) with single-token conditioning) and Aux with
  the token weights of a learned source.
  """

  config: ml_collections.ConfigDict
  source: Any
  single_token: bool

  @nn.compact
  def __call__(self, obs: Mapping[str, jax.Array], state: jax.Array):
    c = self.config
    dtype = compute_dtype(c)
    images = obs[schema.IMAGES]
    b, t, ncam, h, w, _ = images.shape
    views = t * ncam
    backbone = backbone_lib.ResNet18GN(
      out_channels=c.backbone.channels,
      output_stride=c.backbone.output_stride,
      width=c.backbone.width,
      dtype=dtype,
      name="backbone",
    )
    feats = backbone((images.astype(jnp.float32) / 255.0).reshape(b, views, h, w, 3))  # (B, V, h', w', C)
    if isinstance(self.source, LearnedTokens) and self.source.conv_rank == 2:
      representation = feats  # Table IV b: the feature maps replace F3d
    else:
      volume = volume_lib.VolumeEncoder(
        grid_shape=tuple(c.volume.grid_shape),
        bounds=tuple(map(tuple, c.volume.bounds)),
        channels=c.backbone.channels,
        num_heads=c.volume.num_heads,
        num_points=c.volume.num_points,
        num_layers=c.volume.num_layers,
        ffn_dim=c.volume.ffn_dim,
        remat=c.volume.remat,
        attention_batch_chunk=c.volume.attention_batch_chunk,
        sampler=c.volume.get("sampler", "gather"),
        dtype=dtype,
        name="volume",
      )
      representation = volume(
        feats,
        obs[schema.INTRINSICS].reshape(b, views, 3, 3),
        obs[schema.EXTRINSICS].reshape(b, views, 4, 4),
        image_hw=(h, w),
      )  # F3d (B, X, Y, Z, C)
    spatial, aux = self.source(c, dtype, representation, obs)  # (B, M, D), Aux
    # One text token and one proprio token join the M spatial tokens (Sec. IV-A: 202 tokens).
    text = nn.Dense(c.decoder.width, dtype=dtype, name="text_token")(obs[schema.LANGUAGE_EMBEDDING])
    # parent=None: the layers belong to the Sequential (layers_0, layers_2), not to this module.
    dense = [nn.Dense(c.decoder.width, dtype=dtype, parent=None) for _ in range(2)]
    proprio = nn.Sequential([dense[0], nn.gelu, dense[1]], name="proprio_token")(state)
    tokens = jnp.concatenate([spatial, text[:, None], proprio[:, None]], axis=1)  # (B, M + 2, D)
    if self.single_token:
      # Table IV g, h: (M + 2) * D * D weights (53M at paper size for "concat", 0.8M for "conv").
      tokens = nn.Dense(c.decoder.width, dtype=dtype, name="single_token")(tokens.reshape(b, 1, -1))
    return tokens, aux


@register_method
class VolumeDP(Method):
  """The paper's method: the volume encoder with its token source, the DiT-Block head, DDPM."""

  name = "volumedp"
  config_blocks = ("backbone", "volume", "tokens", "decoder", "ablation")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    geometry.check_bounds(np.asarray(config.volume.bounds, np.float64))
    self.ablation = check_ablation(config)
    self.pooling = config.tokens.get("pooling", "xla")  # configs saved before the switch: XLA
    if self.pooling not in tokens_lib.POOLING_IMPLS:
      raise ValueError(
        f"config.tokens.pooling: unknown value {self.pooling!r}; expected one of {tokens_lib.POOLING_IMPLS}"
      )
    self.conv3d = config.tokens.get("conv3d", "xla")  # configs saved before the switch: XLA
    if self.conv3d not in tokens_lib.CONV3D_IMPLS:
      raise ValueError(
        f"config.tokens.conv3d: unknown value {self.conv3d!r}; expected one of {tokens_lib.CONV3D_IMPLS}"
      )
    self.source = token_source(self.ablation, self.pooling, self.conv3d)
    # Voxel centres are a numpy constant of the config: folded into every compiled program, never
    # an array committed to one device (which a sharded train step would have to copy).
    self.voxel_centers = geometry.voxel_centers(
      np.asarray(config.volume.bounds), grid_shape=tuple(config.volume.grid_shape)
    ).astype(np.float32)

  @property
  def obs_keys(self) -> tuple[str, ...]:
    depth = isinstance(self.source, SelectedVoxels) and self.source.mode == "depth"
    return schema.POLICY_OBS_KEYS + ((schema.DEPTH,) if depth else ())

  @property
  def has_token_weights(self) -> bool:
    return self.source.has_token_weights

  @property
  def token_voxel_centers(self) -> np.ndarray | None:
    volume_weights = self.source.has_token_weights and self.ablation.representation == "volume"
    return self.voxel_centers if volume_weights else None

  def encoder(self) -> nn.Module:
    return VolumeDPEncoder(self.config, self.source, single_token=self.ablation.conditioning != "multi_token")

  def weights_encoder(self) -> nn.Module:
    # The XLA pooling returns the weights; parameters do not depend on the pooling implementation.
    source = token_source(self.ablation, "xla", self.conv3d)
    return VolumeDPEncoder(self.config, source, single_token=self.ablation.conditioning != "multi_token")

  def head(self) -> nn.Module:
    return dit_head(self.config)

  def aux_loss(self, batch: Mapping[str, jax.Array], aux: Aux):
    """tokens.aux_weight x the BCE of the token weights against the proprioceptive mask (Sec.
    III-B), and {aux_loss, aux_mask_fraction}.

    Nothing is computed without learned weights or with tokens.aux_weight = 0 (Table IV f), so no
    value of the mask inputs can reach the loss (0 * NaN would be NaN). For the image
    representation the weights are (B, N, V, h', w') and the mask is projected into the views.
    """
    c = self.config
    if (aux.token_weights is None and aux.token_log_not_picked is None) or c.tokens.aux_weight == 0:
      return None, {}
    weights, log_not_picked = aux.token_weights, aux.token_log_not_picked
    state = batch[schema.STATE][:, -1]
    eef = state[:, :3].astype(jnp.float32)
    points, valid = batch.get(schema.AUX_POINTS), batch.get(schema.AUX_POINTS_VALID)
    tool_offset = tuple(c.tokens.get("aux_tool_offset", ()))
    if tool_offset:  # not in the paper: a rigidly held tool's working end is marked too
      points, valid = tokens_lib.with_tool_point(state, tool_offset, points, valid)
    if self.ablation.representation == "image":
      b, t, n, h, w = batch[schema.IMAGES].shape[:5]
      feature_hw = tuple((weights if weights is not None else log_not_picked).shape[-2:])
      intrinsics = geometry.resize_intrinsics(
        jnp.asarray(batch[schema.INTRINSICS], jnp.float32).reshape(b, t * n, 3, 3), (h, w), feature_hw
      )
      extrinsics = jnp.asarray(batch[schema.EXTRINSICS], jnp.float32).reshape(b, t * n, 4, 4)
      mask = tokens_lib.proprio_mask_image(
        eef, points, valid, intrinsics, extrinsics, feature_hw, radius=c.tokens.aux_radius
      )  # (B, V, h', w')
    else:
      mask = tokens_lib.proprio_mask(self.voxel_centers, eef, points, valid, radius=c.tokens.aux_radius)  # (B, X, Y, Z)
    if weights is not None:
      aux = tokens_lib.aux_bce_loss(weights.astype(jnp.float32), mask)
    else:
      aux = tokens_lib.aux_bce_from_log_not_picked(log_not_picked, mask)
    return c.tokens.aux_weight * aux, {"aux_loss": aux, "aux_mask_fraction": mask.mean()}


@register_method
class BehaviourCloning(VolumeDP):
  """Behaviour cloning on the VolumeDP network (``method='bc'``): MSE regression of the
  normalised action chunk, plus VolumeDP's auxiliary BCE on the token weights (same encoder).

  Head: the VolumeDP DiT-Block decoder itself, run once on an all-zero action input at the fixed
  step ``regression_timestep``. Its learned per-step action positions act as the queries of a
  DETR-style decoder, so each of the Ha steps is read out of the conditioning by attention. BC
  and VolumeDP then have the same network and parameter count, and the comparison isolates the
  training objective (regression vs. diffusion); the decoder also keeps VolumeDP's per-layer
  conditioning, which a pooled-vector MLP would collapse.
  """

  name = "bc"
  objective = "regression"
  # Any fixed step works (its time embedding becomes a learned constant); 0 is the least-noise
  # step, closest to "predict x0".
  regression_timestep = 0
