"""VolumeDP assembled (paper Sec. III, Fig. 2).

    images (t-1, t) --ResNet-18 GN--> F2d --deformable volume-image cross-attention--> F3d
    F3d + text --spatial token generation--> N spatial tokens (+ aux BCE on the weights)
    [N spatial, text, proprio] tokens --DiT-Block decoder (adaLN-Zero)--> eps(x^k, k)
    DDPM (100 steps) / DDIM sampling of the action chunk, one jitted lax.scan.

`VolumeDPModel` is the Flax module (parameters are a pytree); `VolumeDPPolicy` wraps it with the
three functions users call:

    policy = VolumeDPPolicy(config)                    # config: vdp_jax/presets.py model_config
    params = policy.init(rng)
    loss, metrics = policy.compute_loss(params, batch, rng)
    actions = policy.sample_actions(params, obs, rng)  # (B, action_horizon, 7), env units

Normalisation: the diffusion model works on actions scaled to [-1, 1] (so `clip_sample` is
meaningful) and on a state scaled to [-1, 1]. The min/max statistics (`norm_stats`, computed by
the data pipeline) live in the policy object, so a saved policy serves on its own; without them
the identity is used.

Observation dict (B batch, T = obs_horizon frames oldest first, Ncam cameras):
    images             uint8   (B, T, Ncam, H, W, 3)
    intrinsics         float32 (B, T, Ncam, 3, 3)   K of the (H, W) image, OpenCV pinhole
    extrinsics         float32 (B, T, Ncam, 4, 4)   world -> camera, OpenCV axes
    state              float32 (B, T, 8)            eef pos, eef axis-angle, finger qpos
    language_embedding float32 (B, D_text)
    depth              float32 (B, T, Ncam, H, W)   metres (camera z, 0 = no hit); only with
                                                    ablation.token_selection = "depth"
Training batch adds actions (B, Ha, 7) and optionally action_pad_mask (B, Ha) bool,
aux_points (B, K, 3) and aux_points_valid (B, K) bool (gripper-change positions, Sec. III-B).

Ablations of Table IV (config.ablation, checked by `check_ablation` when the policy is built)
switch parts of this one network; every other part stays as above:
    (b) representation "image": the backbone's feature maps of all views (B, V, h', w', C) replace
        F3d in the same token learner (2D convolutions, softmax over all pixels of all views, same
        N); the aux mask is projected into the views (tokens.proprio_mask_image).
    (c, d, e) token_selection "random" / "coarse" / "depth": tokens.VoxelTokenSelector instead of
        the learner; no token weights, so no aux BCE.
    (f) tokens.aux_weight = 0: the BCE is not computed.
    (g) conditioning "concat": the N + 2 tokens, flattened to one (N + 2) * D vector, are projected
        to one decoder token (a single-token decoder) by one linear map, the plainest reading of
        the paper's "concatenates all tokens along the channel dimension".
    (h) conditioning "conv": tokens.ConvVolumeToken compresses F3d into one token; it and the text
        and proprio tokens are folded into one decoder token as in (g), so (g) and (h) both ablate
        the multi-token decoder and differ only in how the volume is summarised. No token
        weights, so no aux BCE.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vdp_jax import diffusion, geometry
from vdp_jax.models import backbone as backbone_lib
from vdp_jax.models import decoder as decoder_lib
from vdp_jax.models import tokens as tokens_lib
from vdp_jax.models import volume as volume_lib

OBS_KEYS = ("images", "intrinsics", "extrinsics", "state", "language_embedding")
# The GT-depth ablation (Table IV e) also reads observation["depth"] (B, T, Ncam, H, W).
DEPTH_KEY = "depth"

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
  def has_token_weights(self) -> bool:
    """Whether the tokens come from learned weights (the aux BCE and Fig. 4 need them)."""
    return self.token_selection == "learned" and self.conditioning != "conv"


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


def _dtype(name: str):
  return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[name]


class VolumeDPModel(nn.Module):
  """The VolumeDP network: observation encoder (Sec. III-A, III-B) and noise predictor (III-C)."""

  config: ml_collections.ConfigDict

  def setup(self):
    c = self.config
    dtype = _dtype(c.dtype)
    ablation = check_ablation(c)
    self.backbone = backbone_lib.ResNet18GN(
      out_channels=c.backbone.channels,
      output_stride=c.backbone.output_stride,
      width=c.backbone.width,
      dtype=dtype,
    )
    if ablation.representation == "volume":  # Table IV b feeds the feature maps instead
      self.volume = volume_lib.VolumeEncoder(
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
      )
    if ablation.conditioning == "conv":
      self.volume_conv = tokens_lib.ConvVolumeToken(out_dim=c.decoder.width, dtype=dtype)
    elif ablation.token_selection == "learned":
      self.token_learner = tokens_lib.SpatialTokenLearner(
        num_tokens=c.tokens.num_tokens,
        out_dim=c.decoder.width,
        hidden=c.tokens.hidden,
        num_conv_layers=c.tokens.num_conv_layers,
        # .get: configs saved before these fields existed used 3^3 kernels throughout.
        kernel=c.tokens.get("kernel", 3),
        logit_kernel=c.tokens.get("logit_kernel", 3),
        conv_rank=3 if ablation.representation == "volume" else 2,
        dtype=dtype,
      )
    else:
      self.token_selector = tokens_lib.VoxelTokenSelector(
        mode=ablation.token_selection,
        num_tokens=c.tokens.num_tokens,
        out_dim=c.decoder.width,
        coarse_grid=ablation.coarse_grid,
        seed=ablation.random_seed,
        dtype=dtype,
      )
    # One text token and one proprio token join the N spatial tokens (Sec. IV-A: 202 tokens).
    self.text_token = nn.Dense(c.decoder.width, dtype=dtype, name="text_token")
    self.proprio_token = nn.Sequential(
      [nn.Dense(c.decoder.width, dtype=dtype), nn.gelu, nn.Dense(c.decoder.width, dtype=dtype)],
      name="proprio_token",
    )
    if ablation.conditioning != "multi_token":
      # Table IV g, h: the flattened tokens -> one decoder token. The paper says only "concatenates
      # all tokens along the channel dimension"; one linear map is the plainest single-token
      # decoder input ((N + 2) * D * D weights: 53M at paper size for "concat", 0.8M for "conv").
      self.single_token = nn.Dense(c.decoder.width, dtype=dtype, name="single_token")
    self.decoder = decoder_lib.DiTBlockDecoder(
      width=c.decoder.width,
      depth=c.decoder.depth,
      num_heads=c.decoder.num_heads,
      mlp_ratio=c.decoder.mlp_ratio,
      dtype=dtype,
    )
    self.ablation = ablation

  def encode(self, obs: Mapping[str, jax.Array], state_normalized: jax.Array):
    """Observation -> conditioning tokens.

    Args:
      obs: the observation dict (module docstring), images uint8 (B, T, Ncam, H, W, 3).
      state_normalized: (B, 8) current state scaled to [-1, 1].

    Returns:
      pooled decoder conditioning (depth, B, width) computed from the N + 2 tokens
      [N spatial, text, proprio], token weights (B, N, X, Y, Z), F3d (B, X, Y, Z, C).
      Ablations (module docstring): M spatial tokens instead of N (M = prod(coarse_grid) for
      "coarse", 1 for "conv"), one decoder token for "concat" / "conv"; weights (B, N, V, h', w')
      and the feature maps (B, V, h', w', C) instead of F3d for the image representation;
      weights None where no learned weights exist (token_selection != "learned", "conv").
    """
    ablation = self.ablation
    images = obs["images"]
    b, t, ncam, h, w, _ = images.shape
    views = t * ncam
    x = images.astype(jnp.float32) / 255.0
    feats = self.backbone(x.reshape(b, views, h, w, 3))  # (B, V, h', w', C)
    intr = obs["intrinsics"].reshape(b, views, 3, 3)
    extr = obs["extrinsics"].reshape(b, views, 4, 4)
    weights = None
    if ablation.representation == "image":
      representation = feats
      spatial, weights = self.token_learner(feats, obs["language_embedding"])  # (B,N,D), (B,N,V,h',w')
    else:
      representation = self.volume(feats, intr, extr, image_hw=(h, w))  # F3d (B, X, Y, Z, C)
      if ablation.conditioning == "conv":
        spatial = self.volume_conv(representation)  # (B, 1, D)
      elif ablation.token_selection == "learned":
        spatial, weights = self.token_learner(
          representation, obs["language_embedding"]
        )  # (B,N,D), (B,N,X,Y,Z)
      else:
        counts = self._depth_counts(obs) if ablation.token_selection == "depth" else None
        spatial = self.token_selector(representation, counts)  # (B, M, D)
    text = self.text_token(obs["language_embedding"])[:, None]  # (B, 1, D)
    proprio = self.proprio_token(state_normalized)[:, None]  # (B, 1, D)
    tokens = jnp.concatenate([spatial, text, proprio], axis=1)  # (B, N + 2, D)
    if ablation.conditioning != "multi_token":
      tokens = self.single_token(tokens.reshape(b, 1, -1))  # (B, 1, D)
    # The decoder's observation encoder runs once per observation, not once per diffusion step.
    cond = self.decoder.encode(tokens)  # (depth, B, D)
    return cond, weights, representation

  def _depth_counts(self, obs: Mapping[str, jax.Array]) -> jax.Array:
    """Ground-truth depth points per voxel (B, X, Y, Z) from obs['depth'] (B, T, Ncam, H, W).

    Every view the volume sees (all frames and cameras) contributes, so the selection sees what
    the volume sees; pixels with depth 0 (no hit) or outside the bounds do not count.
    """
    c = self.config
    depth = obs[DEPTH_KEY]
    b, t, ncam, h, w = depth.shape
    points, valid = volume_lib.unproject_depth(
      depth.reshape(b, t * ncam, h, w),
      obs["intrinsics"].reshape(b, t * ncam, 3, 3),
      obs["extrinsics"].reshape(b, t * ncam, 4, 4),
    )  # (B, V, H, W, 3), (B, V, H, W)
    return volume_lib.voxel_point_counts(
      points.reshape(b, -1, 3), valid.reshape(b, -1), c.volume.bounds, tuple(c.volume.grid_shape)
    )

  def denoise(self, noisy_actions: jax.Array, timesteps: jax.Array, cond: jax.Array):
    """eps_theta(x^k, k, F_s, z, F_text) (Eq. 4): (B, Ha, A), (B,) int, (depth, B, D) -> (B, Ha, A)."""
    return self.decoder.denoise(noisy_actions, timesteps, cond)

  def __call__(self, obs, state_normalized, noisy_actions, timesteps):
    """Init / one-shot path: encode then denoise; returns (eps (B, Ha, A), weights)."""
    cond, weights, _ = self.encode(obs, state_normalized)
    return self.denoise(noisy_actions, timesteps, cond), weights


# Half-range given to constant action dimensions: 0 makes them exact constants (normalised to
# 0, unnormalised to the constant whatever the denoiser predicts there; see _minmax).
ACTION_CONSTANT_HALFWIDTH = 0.0


def _minmax(stats: Mapping[str, Any] | None, dim: int, constant_halfwidth: float = 1.0):
  """(low, high) float32 arrays of length dim; identity range [-1, 1] when stats is None.

  A constant dimension (max - min < 1e-6: e.g. the roll and pitch of a yaw-only expert, or a
  gripper that never opens) gets the range [c - constant_halfwidth, c + constant_halfwidth],
  so it normalises to 0 instead of dividing by zero. For inputs (the state) a half-width of 1
  keeps small test-time deviations small. For outputs (actions) it is 0 (`normalize` maps the
  dimension to 0 and `unnormalize` returns the constant): with +-1 the denoiser's residual
  error on a dimension it learned to be 0 became up to 1 rad of roll per step (the quickstart's
  gripper spun out of view).
  """
  if stats is None:
    return np.full((dim,), -1.0, np.float32), np.full((dim,), 1.0, np.float32)
  low = np.asarray(stats["min"], np.float32).reshape(-1)
  high = np.asarray(stats["max"], np.float32).reshape(-1)
  if low.shape != (dim,) or high.shape != (dim,):
    raise ValueError(f"norm_stats: expected min/max of shape ({dim},), got {low.shape}, {high.shape}")
  same = (high - low) < 1e-6
  return np.where(same, low - constant_halfwidth, low), np.where(same, low + constant_halfwidth, high)


def normalize(x, low, high):
  """Map [low, high] -> [-1, 1] per dimension (last axis); a dimension with low == high -> 0."""
  span = high - low
  return jnp.where(span > 0, 2.0 * (x - low) / jnp.where(span > 0, span, 1.0) - 1.0, 0.0)


def unnormalize(y, low, high):
  """Inverse of `normalize`; a dimension with low == high returns low whatever y is."""
  return (y + 1.0) * 0.5 * (high - low) + low


@dataclasses.dataclass(eq=False)  # identity hash: `self` is a static jit argument
class VolumeDPPolicy:
  """VolumeDP with its diffusion schedule and normalisation: init / compute_loss / sample_actions.

  Attributes:
    config: model config (vdp_jax/presets.py `model_config`).
    norm_stats: optional {"action": {"min", "max"}, "state": {"min", "max"}} from the data
      pipeline; saved with checkpoints so a policy serves on its own.
  """

  config: ml_collections.ConfigDict
  norm_stats: Mapping[str, Any] | None = None

  def __post_init__(self):
    c = self.config
    geometry.check_bounds(np.asarray(c.volume.bounds, np.float64))
    self.ablation = check_ablation(c)
    # Keys the policy reads from an observation (depth only for the GT-depth ablation).
    self.obs_keys = OBS_KEYS + ((DEPTH_KEY,) if self.ablation.token_selection == "depth" else ())
    self.model = VolumeDPModel(c)
    self.schedule = diffusion.make_schedule(c.diffusion.num_train_steps, c.diffusion.beta_schedule)
    stats = self.norm_stats or {}
    self._action_range = _minmax(
      stats.get("action"), c.action_dim, constant_halfwidth=ACTION_CONSTANT_HALFWIDTH
    )
    self._state_range = _minmax(stats.get("state"), c.state_dim)
    self.voxel_centers = jnp.asarray(
      geometry.voxel_centers(np.asarray(c.volume.bounds), grid_shape=tuple(c.volume.grid_shape))
    )

  # ----------------------------------------------------------------------------- inputs
  def obs_spec(self, batch_size: int = 1) -> dict[str, jax.ShapeDtypeStruct]:
    """Shapes and dtypes of the observation dict this config expects."""
    c = self.config
    t, n, (h, w) = c.obs_horizon, c.num_cameras, tuple(c.image_hw)
    f32 = jnp.float32
    spec = {
      "images": jax.ShapeDtypeStruct((batch_size, t, n, h, w, 3), jnp.uint8),
      "intrinsics": jax.ShapeDtypeStruct((batch_size, t, n, 3, 3), f32),
      "extrinsics": jax.ShapeDtypeStruct((batch_size, t, n, 4, 4), f32),
      "state": jax.ShapeDtypeStruct((batch_size, t, c.state_dim), f32),
      "language_embedding": jax.ShapeDtypeStruct((batch_size, c.text_dim), f32),
    }
    if DEPTH_KEY in self.obs_keys:
      spec[DEPTH_KEY] = jax.ShapeDtypeStruct((batch_size, t, n, h, w), f32)
    return spec

  def fake_obs(self, batch_size: int = 1, seed: int = 0) -> dict[str, np.ndarray]:
    """A valid observation (random images, a camera looking at the volume centre) for tests."""
    c = self.config
    rng = np.random.default_rng(seed)
    spec = self.obs_spec(batch_size)
    h, w = tuple(c.image_hw)
    lo, hi = np.asarray(c.volume.bounds, np.float64)
    centre = (lo + hi) / 2
    extent = float(np.max(hi - lo))
    # Camera 2 extents away along -y/+z, looking at the centre (OpenCV axes: z forward, y down).
    eye = centre + np.array([0.0, -1.5 * extent, 1.2 * extent])
    fwd = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    rot = np.stack([right, down, fwd])  # rows: camera axes in world coordinates
    extr = np.eye(4)
    extr[:3, :3] = rot
    extr[:3, 3] = -rot @ eye
    f = 0.5 * w / np.tan(np.deg2rad(30))  # 60 degree horizontal field of view
    intr = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    lead = spec["intrinsics"].shape[:3]
    state = rng.uniform(-0.5, 0.5, spec["state"].shape).astype(np.float32)
    state[..., :3] = rng.uniform(lo, hi, spec["state"].shape[:2] + (3,))
    obs = {
      "images": rng.integers(0, 256, spec["images"].shape, dtype=np.uint8),
      "intrinsics": np.broadcast_to(intr, lead + (3, 3)).astype(np.float32),
      "extrinsics": np.broadcast_to(extr, lead + (4, 4)).astype(np.float32),
      "state": state,
      "language_embedding": rng.standard_normal(spec["language_embedding"].shape).astype(np.float32),
    }
    if DEPTH_KEY in spec:
      # Depths within 30% of the volume centre's camera depth, a tenth of the pixels without a
      # hit (0), so that the unprojected points occupy part of the volume.
      centre_depth = float((extr @ np.append(centre, 1.0))[2])
      depth = rng.uniform(0.7, 1.3, spec[DEPTH_KEY].shape) * centre_depth
      depth[rng.random(depth.shape) < 0.1] = 0.0
      obs[DEPTH_KEY] = depth.astype(np.float32)
    return obs

  def fake_batch(self, batch_size: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    """`fake_obs` plus random actions (in the identity normalisation range) and aux points."""
    c = self.config
    rng = np.random.default_rng(seed + 1)
    batch = self.fake_obs(batch_size, seed)
    lo, hi = np.asarray(c.volume.bounds, np.float64)
    batch["actions"] = rng.uniform(-1, 1, (batch_size, c.action_horizon, c.action_dim)).astype(np.float32)
    batch["action_pad_mask"] = np.ones((batch_size, c.action_horizon), bool)
    batch["aux_points"] = rng.uniform(lo, hi, (batch_size, 2, 3)).astype(np.float32)
    batch["aux_points_valid"] = np.array([[True, False]] * batch_size)
    return batch

  def check_obs(self, obs: Mapping[str, Any]) -> None:
    """Validate shapes (against the config) and camera matrices; ValueError naming the key.

    Runs on concrete (numpy or device) arrays, outside jit: call it once on the first batch
    before training or evaluation.
    """
    for key, spec in self.obs_spec(np.shape(obs["images"])[0] if "images" in obs else 1).items():
      if key not in obs:
        raise ValueError(f"observation: missing key {key!r}; expected keys {self.obs_keys}")
      shape = tuple(np.shape(obs[key]))
      if shape != spec.shape:
        raise ValueError(
          f"observation[{key!r}]: expected shape {spec.shape} (B, T={self.config.obs_horizon}, "
          f"Ncam={self.config.num_cameras}, ...; image_hw={tuple(self.config.image_hw)}), got {shape}"
        )
    geometry.check_camera(np.asarray(obs["intrinsics"]), np.asarray(obs["extrinsics"]), name="observation")

  def _check_static(self, obs: Mapping[str, Any]) -> None:
    """Trace-time shape check (static shapes only); full check in `check_obs`."""
    c = self.config
    img = obs["images"]
    if img.ndim != 6 or img.shape[-1] != 3:
      raise ValueError(f"observation['images']: expected (B, T, Ncam, H, W, 3), got {img.shape}")
    if tuple(img.shape[3:5]) != tuple(c.image_hw):
      raise ValueError(
        f"observation['images']: image size {tuple(img.shape[3:5])} does not match the config's "
        f"image_hw {tuple(c.image_hw)}; resize in the data pipeline (and update K) or set "
        f"config.image_hw"
      )
    b, t, n = img.shape[:3]
    if (t, n) != (c.obs_horizon, c.num_cameras):
      raise ValueError(
        f"observation['images']: expected T={c.obs_horizon} frames and Ncam={c.num_cameras} "
        f"cameras (config obs_horizon, num_cameras), got T={t}, Ncam={n}"
      )
    for key, tail in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
      if tuple(obs[key].shape) != (b, t, n) + tail:
        raise ValueError(f"observation[{key!r}]: expected shape {(b, t, n) + tail}, got {obs[key].shape}")
    if tuple(obs["state"].shape) != (b, t, c.state_dim):
      raise ValueError(
        f"observation['state']: expected shape {(b, t, c.state_dim)}, got {obs['state'].shape}"
      )
    if tuple(obs["language_embedding"].shape) != (b, c.text_dim):
      raise ValueError(
        f"observation['language_embedding']: expected shape {(b, c.text_dim)} (config text_dim), "
        f"got {obs['language_embedding'].shape}"
      )
    if DEPTH_KEY in self.obs_keys:
      if DEPTH_KEY not in obs:
        raise ValueError(
          f"observation: missing key {DEPTH_KEY!r} (B, T, Ncam, H, W) metres, needed by "
          f"config.ablation.token_selection='depth'"
        )
      want = (b, t, n) + tuple(c.image_hw)
      if tuple(obs[DEPTH_KEY].shape) != want:
        raise ValueError(f"observation[{DEPTH_KEY!r}]: expected shape {want}, got {obs[DEPTH_KEY].shape}")

  def _state_in(self, obs):
    """Current state (B, 8) scaled to [-1, 1]."""
    return normalize(obs["state"][:, -1].astype(jnp.float32), *self._state_range)

  # ----------------------------------------------------------------------------- API
  def init(self, rng: jax.Array, batch_size: int = 1):
    """Random parameters (a pytree) for this config."""
    obs = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), self.obs_spec(batch_size))
    c = self.config
    noisy = jnp.zeros((batch_size, c.action_horizon, c.action_dim), jnp.float32)
    t = jnp.zeros((batch_size,), jnp.int32)
    return self.model.init(rng, obs, self._state_in(obs), noisy, t)["params"]

  def compute_loss(self, params, batch: Mapping[str, jax.Array], rng: jax.Array):
    """Diffusion loss (Eq. 4) plus the auxiliary token-weight BCE (Sec. III-B).

    Args:
      params: from `init`.
      batch: observation dict plus actions (B, Ha, 7) in env units; optional action_pad_mask
        (B, Ha), aux_points (B, K, 3), aux_points_valid (B, K).
      rng: PRNG key (noise and diffusion steps).

    Returns:
      (loss scalar, metrics dict with diffusion_loss, aux_loss, aux_mask_fraction).
    """
    self._check_static(batch)
    c = self.config
    x0 = self._normalized_actions(batch)
    noise_rng, t_rng = jax.random.split(rng)
    noise = jax.random.normal(noise_rng, x0.shape, jnp.float32)
    t = jax.random.randint(t_rng, (x0.shape[0],), 0, c.diffusion.num_train_steps)
    noisy = diffusion.q_sample(self.schedule, x0, t, noise)
    eps, weights = self.model.apply({"params": params}, batch, self._state_in(batch), noisy, t)
    diff_loss = diffusion.diffusion_loss(eps.astype(jnp.float32), noise, batch.get("action_pad_mask"))
    if weights is None:  # a model without spatial tokens (the 2D baselines of methods.py)
      return diff_loss, {"diffusion_loss": diff_loss}
    aux, aux_metrics = self._aux_loss(batch, weights)
    return diff_loss + c.tokens.aux_weight * aux, {"diffusion_loss": diff_loss, **aux_metrics}

  def _normalized_actions(self, batch: Mapping[str, jax.Array]) -> jax.Array:
    """batch['actions'] (B, Ha, 7) in env units -> (B, Ha, 7) in [-1, 1]; shape checked at trace time."""
    c = self.config
    actions = batch["actions"]
    if tuple(actions.shape[1:]) != (c.action_horizon, c.action_dim):
      raise ValueError(
        f"batch['actions']: expected (B, {c.action_horizon}, {c.action_dim}), got {actions.shape}"
      )
    return normalize(actions.astype(jnp.float32), *self._action_range)

  def _aux_loss(self, batch: Mapping[str, jax.Array], weights: jax.Array):
    """Auxiliary BCE of the token weights (B, N, X, Y, Z) against the proprioceptive mask
    (Sec. III-B): (aux scalar, {aux_loss, aux_mask_fraction}).

    With tokens.aux_weight = 0 (Table IV f) nothing is computed: (0, {}), so no value of the
    mask inputs can reach the loss (0 * NaN would be NaN). For the image representation the
    weights are (B, N, V, h', w') and the mask is projected into the views.
    """
    c = self.config
    if c.tokens.aux_weight == 0:
      return jnp.zeros((), jnp.float32), {}
    eef = batch["state"][:, -1, :3].astype(jnp.float32)
    points, valid = batch.get("aux_points"), batch.get("aux_points_valid")
    tool_offset = tuple(c.tokens.get("aux_tool_offset", ()))
    if tool_offset:  # our extension: a rigidly held tool's working end is marked too
      points, valid = tokens_lib.with_tool_point(batch["state"][:, -1], tool_offset, points, valid)
    if self.ablation.representation == "image":
      b, t, n, h, w = batch["images"].shape[:5]
      feature_hw = tuple(weights.shape[-2:])
      intrinsics = geometry.resize_intrinsics(
        jnp.asarray(batch["intrinsics"], jnp.float32).reshape(b, t * n, 3, 3), (h, w), feature_hw
      )
      mask = tokens_lib.proprio_mask_image(
        eef,
        points,
        valid,
        intrinsics,
        jnp.asarray(batch["extrinsics"], jnp.float32).reshape(b, t * n, 4, 4),
        feature_hw,
        radius=c.tokens.aux_radius,
      )  # (B, V, h', w')
    else:
      mask = tokens_lib.proprio_mask(
        self.voxel_centers,
        eef,
        points,
        valid,
        radius=c.tokens.aux_radius,
      )  # (B, X, Y, Z)
    aux = tokens_lib.aux_bce_loss(weights.astype(jnp.float32), mask)
    return aux, {"aux_loss": aux, "aux_mask_fraction": mask.mean()}

  @functools.partial(jax.jit, static_argnames=("self", "num_steps", "sampler"))
  def _sample(self, params, obs, rng, num_steps, sampler):
    c = self.config
    b = obs["images"].shape[0]
    # Methods by name, so that subclasses with another module (methods.py) reuse this loop.
    cond, _, _ = self.model.apply({"params": params}, obs, self._state_in(obs), method="encode")

    def denoise_fn(x, t):
      return self.model.apply({"params": params}, x, t, cond, method="denoise").astype(jnp.float32)

    x0 = diffusion.sample(
      denoise_fn,
      self.schedule,
      (b, c.action_horizon, c.action_dim),
      rng,
      num_inference_steps=num_steps,
      method=sampler,
      clip_sample=c.diffusion.clip_sample,
    )
    return unnormalize(x0, *self._action_range)

  def sample_actions(
    self,
    params,
    obs: Mapping[str, jax.Array],
    rng: jax.Array,
    num_steps: int | None = None,
    sampler: str | None = None,
  ) -> jax.Array:
    """Denoise an action chunk: (B, action_horizon, 7) in env units (one jitted program).

    Args:
      params: from `init` / a checkpoint.
      obs: observation dict (module docstring).
      rng: PRNG key for the initial noise (and DDPM's per-step noise).
      num_steps: inference steps; default config.diffusion.num_inference_steps.
      sampler: "ddpm" or "ddim"; default config.diffusion.sampler.
    """
    self._check_static(obs)
    obs = {k: obs[k] for k in self.obs_keys}
    c = self.config.diffusion
    return self._sample(params, obs, rng, num_steps or c.num_inference_steps, sampler or c.sampler)

  @functools.partial(jax.jit, static_argnames=("self",))
  def _token_weights(self, params, obs):
    _, weights, _ = self.model.apply({"params": params}, obs, self._state_in(obs), method="encode")
    return weights

  @property
  def token_weights(self):
    """``token_weights(params, obs)``: spatial-token weights (B, N, X, Y, Z) for the picture of
    paper Fig. 4 (compiled once); (B, N, V, h', w') for the image representation.

    Ablations without learned weights (token_selection != "learned", conditioning "conv") have
    no such attribute (``hasattr`` is False), as the 2D baselines of methods.py.
    """
    if not self.ablation.has_token_weights:
      raise AttributeError(
        f"token_weights: config.ablation (token_selection={self.ablation.token_selection!r}, "
        f"conditioning={self.ablation.conditioning!r}) has no learned token weights"
      )
    return self._token_weights_of

  def _token_weights_of(self, params, obs: Mapping[str, jax.Array]) -> jax.Array:
    self._check_static(obs)
    return self._token_weights(params, {k: obs[k] for k in self.obs_keys})
