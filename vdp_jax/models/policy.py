"""VolumeDP assembled (paper Sec. III, Fig. 2).

    images (t-1, t) --ResNet-18 GN--> F2d --deformable volume-image cross-attention--> F3d
    F3d + text --spatial token generation--> N spatial tokens (+ aux BCE on the weights)
    [N spatial, text, proprio] tokens --DiT-Block decoder (adaLN-Zero)--> eps(x^k, k)
    DDPM (100 steps) / DDIM sampling of the action chunk, one jitted lax.scan.

`VolumeDPModel` is the Flax module (parameters are a pytree); `VolumeDPPolicy` wraps it with the
three functions users call:

    policy = VolumeDPPolicy(config)                    # config: configs/common.py model_config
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
Training batch adds actions (B, Ha, 7) and optionally action_pad_mask (B, Ha) bool,
aux_points (B, K, 3) and aux_points_valid (B, K) bool (gripper-change positions, Sec. III-B).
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


def _dtype(name: str):
  return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[name]


class VolumeDPModel(nn.Module):
  """The VolumeDP network: observation encoder (Sec. III-A, III-B) and noise predictor (III-C)."""

  config: ml_collections.ConfigDict

  def setup(self):
    c = self.config
    dtype = _dtype(c.dtype)
    self.backbone = backbone_lib.ResNet18GN(
      out_channels=c.backbone.channels,
      output_stride=c.backbone.output_stride,
      width=c.backbone.width,
      dtype=dtype,
    )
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
      dtype=dtype,
    )
    self.token_learner = tokens_lib.SpatialTokenLearner(
      num_tokens=c.tokens.num_tokens,
      out_dim=c.decoder.width,
      hidden=c.tokens.hidden,
      num_conv_layers=c.tokens.num_conv_layers,
      dtype=dtype,
    )
    # One text token and one proprio token join the N spatial tokens (Sec. IV-A: 202 tokens).
    self.text_token = nn.Dense(c.decoder.width, dtype=dtype, name="text_token")
    self.proprio_token = nn.Sequential(
      [nn.Dense(c.decoder.width, dtype=dtype), nn.gelu, nn.Dense(c.decoder.width, dtype=dtype)],
      name="proprio_token",
    )
    self.decoder = decoder_lib.DiTBlockDecoder(
      width=c.decoder.width,
      depth=c.decoder.depth,
      num_heads=c.decoder.num_heads,
      mlp_ratio=c.decoder.mlp_ratio,
      dtype=dtype,
    )

  def encode(self, obs: Mapping[str, jax.Array], state_normalized: jax.Array):
    """Observation -> conditioning tokens.

    Args:
      obs: the observation dict (module docstring), images uint8 (B, T, Ncam, H, W, 3).
      state_normalized: (B, 8) current state scaled to [-1, 1].

    Returns:
      pooled decoder conditioning (depth, B, width) computed from the N + 2 tokens
      [N spatial, text, proprio], token weights (B, N, X, Y, Z), F3d (B, X, Y, Z, C).
    """
    images = obs["images"]
    b, t, ncam, h, w, _ = images.shape
    views = t * ncam
    x = images.astype(jnp.float32) / 255.0
    feats = self.backbone(x.reshape(b, views, h, w, 3))  # (B, V, h', w', C)
    intr = obs["intrinsics"].reshape(b, views, 3, 3)
    extr = obs["extrinsics"].reshape(b, views, 4, 4)
    f3d = self.volume(feats, intr, extr, image_hw=(h, w))  # (B, X, Y, Z, C)
    spatial, weights = self.token_learner(f3d, obs["language_embedding"])  # (B,N,D), (B,N,X,Y,Z)
    text = self.text_token(obs["language_embedding"])[:, None]  # (B, 1, D)
    proprio = self.proprio_token(state_normalized)[:, None]  # (B, 1, D)
    tokens = jnp.concatenate([spatial, text, proprio], axis=1)  # (B, N + 2, D)
    # The decoder's observation encoder runs once per observation, not once per diffusion step.
    cond = self.decoder.encode(tokens)  # (depth, B, D)
    return cond, weights, f3d

  def denoise(self, noisy_actions: jax.Array, timesteps: jax.Array, cond: jax.Array):
    """eps_theta(x^k, k, F_s, z, F_text) (Eq. 4): (B, Ha, A), (B,) int, (depth, B, D) -> (B, Ha, A)."""
    return self.decoder.denoise(noisy_actions, timesteps, cond)

  def __call__(self, obs, state_normalized, noisy_actions, timesteps):
    """Init / one-shot path: encode then denoise; returns (eps (B, Ha, A), weights)."""
    cond, weights, _ = self.encode(obs, state_normalized)
    return self.denoise(noisy_actions, timesteps, cond), weights


def _minmax(stats: Mapping[str, Any] | None, dim: int):
  """(low, high) float32 arrays of length dim; identity range [-1, 1] when stats is None."""
  if stats is None:
    return np.full((dim,), -1.0, np.float32), np.full((dim,), 1.0, np.float32)
  low = np.asarray(stats["min"], np.float32).reshape(-1)
  high = np.asarray(stats["max"], np.float32).reshape(-1)
  if low.shape != (dim,) or high.shape != (dim,):
    raise ValueError(f"norm_stats: expected min/max of shape ({dim},), got {low.shape}, {high.shape}")
  # A constant dimension (e.g. an unused rotation axis) maps to 0 instead of dividing by zero.
  same = (high - low) < 1e-6
  return np.where(same, low - 1.0, low), np.where(same, low + 1.0, high)


def normalize(x, low, high):
  """Map [low, high] -> [-1, 1] per dimension (last axis)."""
  return 2.0 * (x - low) / (high - low) - 1.0


def unnormalize(y, low, high):
  """Inverse of `normalize`."""
  return (y + 1.0) * 0.5 * (high - low) + low


@dataclasses.dataclass(eq=False)  # identity hash: `self` is a static jit argument
class VolumeDPPolicy:
  """VolumeDP with its diffusion schedule and normalisation: init / compute_loss / sample_actions.

  Attributes:
    config: model config (configs/common.py `model_config`).
    norm_stats: optional {"action": {"min", "max"}, "state": {"min", "max"}} from the data
      pipeline; saved with checkpoints so a policy serves on its own.
  """

  config: ml_collections.ConfigDict
  norm_stats: Mapping[str, Any] | None = None

  def __post_init__(self):
    c = self.config
    geometry.check_bounds(np.asarray(c.volume.bounds, np.float64))
    self.model = VolumeDPModel(c)
    self.schedule = diffusion.make_schedule(c.diffusion.num_train_steps, c.diffusion.beta_schedule)
    stats = self.norm_stats or {}
    self._action_range = _minmax(stats.get("action"), c.action_dim)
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
    return {
      "images": jax.ShapeDtypeStruct((batch_size, t, n, h, w, 3), jnp.uint8),
      "intrinsics": jax.ShapeDtypeStruct((batch_size, t, n, 3, 3), f32),
      "extrinsics": jax.ShapeDtypeStruct((batch_size, t, n, 4, 4), f32),
      "state": jax.ShapeDtypeStruct((batch_size, t, c.state_dim), f32),
      "language_embedding": jax.ShapeDtypeStruct((batch_size, c.text_dim), f32),
    }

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
    return {
      "images": rng.integers(0, 256, spec["images"].shape, dtype=np.uint8),
      "intrinsics": np.broadcast_to(intr, lead + (3, 3)).astype(np.float32),
      "extrinsics": np.broadcast_to(extr, lead + (4, 4)).astype(np.float32),
      "state": state,
      "language_embedding": rng.standard_normal(spec["language_embedding"].shape).astype(np.float32),
    }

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
        raise ValueError(f"observation: missing key {key!r}; expected keys {OBS_KEYS}")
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
    return self.model.init(rng, obs, jnp.zeros((batch_size, c.state_dim)), noisy, t)["params"]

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
    actions = batch["actions"]
    if tuple(actions.shape[1:]) != (c.action_horizon, c.action_dim):
      raise ValueError(
        f"batch['actions']: expected (B, {c.action_horizon}, {c.action_dim}), got {actions.shape}"
      )
    b = actions.shape[0]
    x0 = normalize(actions.astype(jnp.float32), *self._action_range)
    noise_rng, t_rng = jax.random.split(rng)
    noise = jax.random.normal(noise_rng, x0.shape, jnp.float32)
    t = jax.random.randint(t_rng, (b,), 0, c.diffusion.num_train_steps)
    noisy = diffusion.q_sample(self.schedule, x0, t, noise)
    eps, weights = self.model.apply({"params": params}, batch, self._state_in(batch), noisy, t)
    diff_loss = diffusion.diffusion_loss(eps.astype(jnp.float32), noise, batch.get("action_pad_mask"))

    mask = tokens_lib.proprio_mask(
      self.voxel_centers,
      batch["state"][:, -1, :3].astype(jnp.float32),
      batch.get("aux_points"),
      batch.get("aux_points_valid"),
      radius=c.tokens.aux_radius,
    )  # (B, X, Y, Z)
    aux = tokens_lib.aux_bce_loss(weights.astype(jnp.float32), mask)
    loss = diff_loss + c.tokens.aux_weight * aux
    metrics = {"diffusion_loss": diff_loss, "aux_loss": aux, "aux_mask_fraction": mask.mean()}
    return loss, metrics

  @functools.partial(jax.jit, static_argnames=("self", "num_steps", "sampler"))
  def _sample(self, params, obs, rng, num_steps, sampler):
    c = self.config
    b = obs["images"].shape[0]
    cond, _, _ = self.model.apply({"params": params}, obs, self._state_in(obs), method=VolumeDPModel.encode)

    def denoise_fn(x, t):
      return self.model.apply({"params": params}, x, t, cond, method=VolumeDPModel.denoise).astype(
        jnp.float32
      )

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
    obs = {k: obs[k] for k in OBS_KEYS}
    c = self.config.diffusion
    return self._sample(params, obs, rng, num_steps or c.num_inference_steps, sampler or c.sampler)

  @functools.partial(jax.jit, static_argnames=("self",))
  def _token_weights(self, params, obs):
    _, weights, _ = self.model.apply(
      {"params": params}, obs, self._state_in(obs), method=VolumeDPModel.encode
    )
    return weights

  def token_weights(self, params, obs: Mapping[str, jax.Array]) -> jax.Array:
    """Spatial-token weights (B, N, X, Y, Z) for the picture of paper Fig. 4 (compiled once)."""
    self._check_static(obs)
    return self._token_weights(params, {k: obs[k] for k in OBS_KEYS})
