"""The model-neutral policy core: normalisation, noise schedule, loss, sampling, action chunks.

    policy = make_policy(config)                      # config.method picks the method
    params = policy.init(rng)
    loss, metrics = policy.compute_loss(params, batch, rng)
    actions = policy.sample_actions(params, obs, rng)  # (B, action_horizon, 7), env units

A method (vdp_jax.models.methods) contributes an observation encoder and an action head; this
module owns everything they share. Diffusion methods (VolumeDP paper, Sec. III-C, Eq. 4) train
the head to predict the noise added to the normalised chunk and sample with DDPM / DDIM inside
one jitted program; regression methods run the head once and regress the normalised chunk.

Normalisation: the head works on actions scaled to [-1, 1] (so `clip_sample` is meaningful)
and on a state scaled to [-1, 1]. The min/max statistics (`norm_stats`, computed by the data
pipeline) live in the policy object, so a saved policy serves on its own; without them the
identity is used.

Observation dict (B batch, T = obs_horizon frames oldest first, Ncam cameras; keys named in
vdp_jax.data.schema):
    images             uint8   (B, T, Ncam, H, W, 3)
    intrinsics         float32 (B, T, Ncam, 3, 3)   K of the (H, W) image, OpenCV pinhole
    extrinsics         float32 (B, T, Ncam, 4, 4)   world -> camera, OpenCV axes
    state              float32 (B, T, 8)            eef pos, eef axis-angle, finger qpos
    language_embedding float32 (B, D_text)
    depth              float32 (B, T, Ncam, H, W)   metres (camera z, 0 = no hit); only for a
                                                    method whose obs_keys include it
A training batch adds actions (B, Ha, 7) and optionally action_pad_mask (B, Ha) bool,
aux_points (B, K, 3) and aux_points_valid (B, K) bool (gripper-change positions, Sec. III-B).
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vdp_jax import diffusion, geometry
from vdp_jax.data import schema
from vdp_jax.models.methods import METHODS, Aux

# Half-range given to constant action dimensions: 0 makes them exact constants (normalised to
# 0, unnormalised to the constant whatever the head predicts there; see _minmax).
ACTION_CONSTANT_HALFWIDTH = 0.0


def _minmax(stats: Mapping[str, Any] | None, dim: int, constant_halfwidth: float = 1.0):
  """(low, high) float32 arrays of length dim; identity range [-1, 1] when stats is None.

  A constant dimension (max - min < 1e-6: e.g. the roll and pitch of a yaw-only expert, or a
  gripper that never opens) gets the range [c - constant_halfwidth, c + constant_halfwidth],
  so it normalises to 0 instead of dividing by zero. For inputs (the state) a half-width of 1
  keeps small test-time deviations small. For outputs (actions) it is 0 (`normalize` maps the
  dimension to 0 and `unnormalize` returns the constant): with a half-width of 1 the head's
  residual error on a dimension it learned to be 0 would become up to 1 rad of roll per step.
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


class Policy:
  """A method's encoder and head with the shared schedule, normalisation, loss and sampler.

  Attributes:
    config: the model config (`vdp_jax.presets.model_config`).
    norm_stats: optional {"action": {"min", "max"}, "state": {"min", "max"}} from the data
      pipeline; saved with checkpoints so a policy serves on its own.
    method: the `vdp_jax.models.methods.Method` that ``config.method`` names.
    obs_keys: the observation keys the policy reads.
  """

  # Identity hash (object's): `self` is a static argument of the jitted programs below.

  def __init__(self, config: ml_collections.ConfigDict, norm_stats: Mapping[str, Any] | None = None):
    name = config.get("method", "volumedp")  # configs saved before the field existed: VolumeDP
    if name not in METHODS:
      raise ValueError(f"config.model.method: unknown method {name!r}; expected one of {sorted(METHODS)}")
    self.config = config
    self.norm_stats = norm_stats
    self.method = METHODS[name](config)
    self.obs_keys = self.method.obs_keys
    self.encoder = self.method.encoder()
    self.weights_encoder = self.method.weights_encoder()
    self.head = self.method.head()
    self.schedule = diffusion.make_schedule(config.diffusion.num_train_steps, config.diffusion.beta_schedule)
    stats = norm_stats or {}
    self._action_range = _minmax(
      stats.get("action"), config.action_dim, constant_halfwidth=ACTION_CONSTANT_HALFWIDTH
    )
    self._state_range = _minmax(stats.get("state"), config.state_dim)

  def __repr__(self) -> str:
    return f"Policy(method={self.method.name!r})"

  # ----------------------------------------------------------------------------- inputs
  def obs_spec(self, batch_size: int = 1) -> dict[str, jax.ShapeDtypeStruct]:
    """Shapes and dtypes of the observation dict this config expects."""
    c = self.config
    t, n, (h, w) = c.obs_horizon, c.num_cameras, tuple(c.image_hw)
    f32 = jnp.float32
    spec = {
      schema.IMAGES: jax.ShapeDtypeStruct((batch_size, t, n, h, w, 3), jnp.uint8),
      schema.INTRINSICS: jax.ShapeDtypeStruct((batch_size, t, n, 3, 3), f32),
      schema.EXTRINSICS: jax.ShapeDtypeStruct((batch_size, t, n, 4, 4), f32),
      schema.STATE: jax.ShapeDtypeStruct((batch_size, t, c.state_dim), f32),
      schema.LANGUAGE_EMBEDDING: jax.ShapeDtypeStruct((batch_size, c.text_dim), f32),
    }
    if schema.DEPTH in self.obs_keys:
      spec[schema.DEPTH] = jax.ShapeDtypeStruct((batch_size, t, n, h, w), f32)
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
    # A camera 2 extents away along -y/+z, looking at the centre (OpenCV axes: z forward, y down).
    eye = centre + np.array([0.0, -1.5 * extent, 1.2 * extent])
    fwd = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    rot = np.stack([right, np.cross(fwd, right), fwd])  # rows: camera axes in world coordinates
    extr = np.eye(4)
    extr[:3, :3] = rot
    extr[:3, 3] = -rot @ eye
    f = 0.5 * w / np.tan(np.deg2rad(30))  # 60 degree horizontal field of view
    intr = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    lead = spec[schema.INTRINSICS].shape[:3]
    state = rng.uniform(-0.5, 0.5, spec[schema.STATE].shape).astype(np.float32)
    state[..., :3] = rng.uniform(lo, hi, spec[schema.STATE].shape[:2] + (3,))
    obs = {
      schema.IMAGES: rng.integers(0, 256, spec[schema.IMAGES].shape, dtype=np.uint8),
      schema.INTRINSICS: np.broadcast_to(intr, lead + (3, 3)).astype(np.float32),
      schema.EXTRINSICS: np.broadcast_to(extr, lead + (4, 4)).astype(np.float32),
      schema.STATE: state,
      schema.LANGUAGE_EMBEDDING: rng.standard_normal(spec[schema.LANGUAGE_EMBEDDING].shape).astype(np.float32),
    }
    if schema.DEPTH in spec:
      # Depths within 30% of the volume centre's camera depth, a tenth of the pixels without a
      # hit (0), so that the unprojected points occupy part of the volume.
      centre_depth = float((extr @ np.append(centre, 1.0))[2])
      depth = rng.uniform(0.7, 1.3, spec[schema.DEPTH].shape) * centre_depth
      depth[rng.random(depth.shape) < 0.1] = 0.0
      obs[schema.DEPTH] = depth.astype(np.float32)
    return obs

  def fake_batch(self, batch_size: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    """`fake_obs` plus random actions (in the identity normalisation range) and aux points."""
    c = self.config
    rng = np.random.default_rng(seed + 1)
    batch = self.fake_obs(batch_size, seed)
    lo, hi = np.asarray(c.volume.bounds, np.float64)
    batch[schema.ACTIONS] = rng.uniform(-1, 1, (batch_size, c.action_horizon, c.action_dim)).astype(np.float32)
    batch[schema.ACTION_PAD_MASK] = np.ones((batch_size, c.action_horizon), bool)
    batch[schema.AUX_POINTS] = rng.uniform(lo, hi, (batch_size, 2, 3)).astype(np.float32)
    batch[schema.AUX_POINTS_VALID] = np.array([[True, False]] * batch_size)
    return batch

  def check_obs(self, obs: Mapping[str, Any]) -> None:
    """Validate shapes (against the config) and camera matrices; ValueError naming the key.

    Runs on concrete (numpy or device) arrays, outside jit: call it once on the first batch
    before training or evaluation.
    """
    batch_size = np.shape(obs[schema.IMAGES])[0] if schema.IMAGES in obs else 1
    for key, spec in self.obs_spec(batch_size).items():
      if key not in obs:
        raise ValueError(f"observation: missing key {key!r}; expected keys {self.obs_keys}")
      shape = tuple(np.shape(obs[key]))
      if shape != spec.shape:
        raise ValueError(
          f"observation[{key!r}]: expected shape {spec.shape} (B, T={self.config.obs_horizon}, "
          f"Ncam={self.config.num_cameras}, ...; image_hw={tuple(self.config.image_hw)}), got {shape}"
        )
    geometry.check_camera(
      np.asarray(obs[schema.INTRINSICS]), np.asarray(obs[schema.EXTRINSICS]), name="observation"
    )

  def _check_static(self, obs: Mapping[str, Any]) -> None:
    """Trace-time shape check (static shapes only); full check in `check_obs`."""
    c = self.config
    img = obs[schema.IMAGES]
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
    expected = {
      schema.INTRINSICS: ((b, t, n, 3, 3), ""),
      schema.EXTRINSICS: ((b, t, n, 4, 4), ""),
      schema.STATE: ((b, t, c.state_dim), ""),
      schema.LANGUAGE_EMBEDDING: ((b, c.text_dim), " (config text_dim)"),
    }
    if schema.DEPTH in self.obs_keys:
      if schema.DEPTH not in obs:
        raise ValueError(
          f"observation: missing key {schema.DEPTH!r} (B, T, Ncam, H, W) metres, needed by "
          f"config.ablation.token_selection='depth'"
        )
      expected[schema.DEPTH] = ((b, t, n) + tuple(c.image_hw), "")
    for key, (want, note) in expected.items():
      if tuple(obs[key].shape) != want:
        raise ValueError(f"observation[{key!r}]: expected shape {want}{note}, got {obs[key].shape}")

  def _state_in(self, obs) -> jax.Array:
    """The state the encoder sees, scaled to [-1, 1]: (B, 8) current, or (B, T, 8) every frame."""
    state = obs[schema.STATE].astype(jnp.float32)
    if self.method.state_frames == "current":
      state = state[:, -1]
    return normalize(state, *self._state_range)

  def _normalized_actions(self, batch: Mapping[str, jax.Array]) -> jax.Array:
    """batch['actions'] (B, Ha, 7) in env units -> (B, Ha, 7) in [-1, 1]; shape checked at trace time."""
    c = self.config
    actions = batch[schema.ACTIONS]
    if tuple(actions.shape[1:]) != (c.action_horizon, c.action_dim):
      raise ValueError(
        f"batch['actions']: expected (B, {c.action_horizon}, {c.action_dim}), got {actions.shape}"
      )
    return normalize(actions.astype(jnp.float32), *self._action_range)

  # ----------------------------------------------------------------------------- networks
  def encode(self, params, obs: Mapping[str, jax.Array]) -> tuple[Any, Aux]:
    """(head context, Aux): the encoder, then the head's once-per-observation conditioning
    (DiT head: (depth, B, D); U-Net head: the global vector (B, G)). Traceable; no shape check."""
    cond, aux = self.encoder.apply({"params": params}, obs, self._state_in(obs))
    return self.head.apply({"params": params}, cond, method="condition"), aux

  def denoise(self, params, actions: jax.Array, timesteps: jax.Array, context: Any) -> jax.Array:
    """The head at one diffusion step: (B, Ha, A), (B,) int, context of `encode` -> (B, Ha, A)
    float32 (the predicted noise; the predicted chunk for a regression method)."""
    return self.head.apply({"params": params}, actions, timesteps, context).astype(jnp.float32)

  def _regress(self, params, obs) -> tuple[jax.Array, Aux]:
    """Regression methods: the head once on a zero chunk -> (normalised chunk (B, Ha, A), Aux)."""
    c = self.config
    context, aux = self.encode(params, obs)
    b = obs[schema.IMAGES].shape[0]
    zeros = jnp.zeros((b, c.action_horizon, c.action_dim), jnp.float32)
    steps = jnp.full((b,), self.method.regression_timestep, jnp.int32)
    return self.denoise(params, zeros, steps, context), aux

  # ----------------------------------------------------------------------------- API
  def init(self, rng: jax.Array, batch_size: int = 1):
    """Random parameters (a flat pytree of the encoder's and the head's modules) for this config."""
    c = self.config
    obs = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), self.obs_spec(batch_size))
    state = self._state_in(obs)
    encoder_params = self.encoder.init(rng, obs, state)["params"]
    cond, _ = jax.eval_shape(lambda p: self.encoder.apply({"params": p}, obs, state), encoder_params)
    cond = jnp.zeros(cond.shape, cond.dtype)
    noisy = jnp.zeros((batch_size, c.action_horizon, c.action_dim), jnp.float32)
    t = jnp.zeros((batch_size,), jnp.int32)

    def head_init(head, cond, noisy, t):
      return head(noisy, t, head.condition(cond))

    head_params = self.head.init(rng, cond, noisy, t, method=head_init)["params"]
    shared = set(encoder_params) & set(head_params)
    if shared:
      raise ValueError(f"method {self.method.name!r}: encoder and head both define parameters {sorted(shared)}")
    return {**encoder_params, **head_params}

  def compute_loss(self, params, batch: Mapping[str, jax.Array], rng: jax.Array):
    """The method's objective plus its auxiliary loss.

    Diffusion: the noise-prediction MSE (Eq. 4) at a random step per sample. Regression: the MSE
    of the predicted normalised chunk (rng unused). Both are masked by action_pad_mask.

    Args:
      params: from `init`.
      batch: observation dict plus actions (B, Ha, 7) in env units; optional action_pad_mask
        (B, Ha), aux_points (B, K, 3), aux_points_valid (B, K).
      rng: PRNG key (noise and diffusion steps).

    Returns:
      (loss scalar, metrics): diffusion_loss or bc_loss, plus the method's aux metrics
      (VolumeDP: aux_loss, aux_mask_fraction).
    """
    self._check_static(batch)
    x0 = self._normalized_actions(batch)
    mask = batch.get(schema.ACTION_PAD_MASK)
    if self.method.objective == "regression":
      pred, aux = self._regress(params, batch)
      name, loss = "bc_loss", diffusion.diffusion_loss(pred, x0, mask)  # masked MSE to x0
    else:
      c = self.config
      noise_rng, t_rng = jax.random.split(rng)
      noise = jax.random.normal(noise_rng, x0.shape, jnp.float32)
      t = jax.random.randint(t_rng, (x0.shape[0],), 0, c.diffusion.num_train_steps)
      noisy = diffusion.q_sample(self.schedule, x0, t, noise)
      context, aux = self.encode(params, batch)
      name, loss = "diffusion_loss", diffusion.diffusion_loss(self.denoise(params, noisy, t, context), noise, mask)
    weighted_aux, aux_metrics = self.method.aux_loss(batch, aux)
    total = loss if weighted_aux is None else loss + weighted_aux
    return total, {name: loss, **aux_metrics}

  @functools.partial(jax.jit, static_argnames=("self", "num_steps", "sampler"))
  def _sample(self, params, obs, rng, num_steps, sampler):
    if self.method.objective == "regression":  # one deterministic forward pass
      pred, _ = self._regress(params, obs)
      return unnormalize(jnp.clip(pred, -1.0, 1.0), *self._action_range)
    c = self.config
    context, _ = self.encode(params, obs)
    x0 = diffusion.sample(
      lambda x, t: self.denoise(params, x, t, context),
      self.schedule,
      (obs[schema.IMAGES].shape[0], c.action_horizon, c.action_dim),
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
    """An action chunk: (B, action_horizon, 7) in env units (one jitted program).

    Args:
      params: from `init` / a checkpoint.
      obs: observation dict (module docstring).
      rng: PRNG key for the initial noise (and DDPM's per-step noise).
      num_steps: inference steps; default config.diffusion.num_inference_steps. Regression
        methods ignore it and the sampler, and return their prediction clipped to the
        normalised range the training targets lie in.
      sampler: "ddpm" or "ddim"; default config.diffusion.sampler.
    """
    self._check_static(obs)
    obs = {k: obs[k] for k in self.obs_keys}
    c = self.config.diffusion
    return self._sample(params, obs, rng, num_steps or c.num_inference_steps, sampler or c.sampler)

  @property
  def has_token_weights(self) -> bool:
    """Whether `token_weights` exists for this method and ablation (learned spatial tokens)."""
    return self.method.has_token_weights

  @property
  def token_voxel_centers(self) -> np.ndarray | None:
    """World centres (X, Y, Z, 3) of the voxels the token weights spread over; None where the
    weights spread over image cells (Table IV b) or there are no learned weights."""
    return self.method.token_voxel_centers

  @functools.partial(jax.jit, static_argnames=("self",))
  def _token_weights(self, params, obs):
    _, aux = self.weights_encoder.apply({"params": params}, obs, self._state_in(obs))
    return aux.token_weights

  def token_weights(self, params, obs: Mapping[str, jax.Array]) -> jax.Array:
    """Spatial-token weights (B, N, X, Y, Z) for the picture of paper Fig. 4 (compiled once);
    (B, N, V, h', w') for the image representation. ValueError where the method learns none
    (`has_token_weights` is False: the 2D baselines, token selections c-e, the conv summary h).
    """
    if not self.has_token_weights:
      raise ValueError(
        f"token_weights: method {self.method.name!r} with this config.ablation has no learned token "
        f"weights (check policy.has_token_weights)"
      )
    self._check_static(obs)
    return self._token_weights(params, {k: obs[k] for k in self.obs_keys})


def make_policy(model_config: ml_collections.ConfigDict, norm_stats: Mapping[str, Any] | None = None) -> Policy:
  """The policy for ``model_config.method`` (`vdp_jax.presets.model_config`); a config saved
  before the ``method`` field existed builds VolumeDP. norm_stats: optional min-max statistics."""
  return Policy(model_config, norm_stats=norm_stats)
