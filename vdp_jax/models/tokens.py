"""Spatial token generation and its auxiliary proprioceptive supervision (paper Sec. III-B).

``SpatialTokenLearner`` compresses the volume F3d (X, Y, Z, C) into N spatial tokens, as in
TokenLearner (Ryoo et al. 2021) but in 3D and goal-aware: the text token is broadcast to
every voxel and concatenated (F^g_3d, 2C channels), 3D convolutions map it to N logit maps,
a softmax over the X*Y*Z voxels turns each map into weights W_n (a categorical
distribution over voxels), and token n = sum_v W_n[v] F3d[v] (N x C), then an MLP projects
the tokens to the decoder width.

The auxiliary supervision (last paragraph of Sec. III-B) comes from proprioception only:
``gripper_change_points`` finds where the gripper opens/closes in an episode (host side,
numpy, once per episode), ``pad_points`` pads them to a fixed K, ``proprio_mask`` marks the
voxels within a radius of the end effector and of those points, and ``aux_bce_loss`` is a
class-balanced BCE between the mask and the probability that some token selects a voxel.
The paper says only "a binary cross-entropy loss encourages high weights in these regions
and low weights elsewhere"; the exact formulation below is ours (see ``aux_bce_loss``).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = Any

# Weights are clipped to 1 - _W_MAX_GAP inside log1p(-W) so that a token putting all its
# mass on one voxel gives a finite log(1 - p); float32 resolves 1 - 1e-6 (ulp ~6e-8).
_W_MAX_GAP = 1e-6
# log(1 - p) is clipped to <= -_LOG_NOT_MIN_GAP inside log(-expm1(.)) so that a voxel with
# all weights exactly 0 gives log p = log(1e-20) ~ -46 instead of -inf.
_LOG_NOT_MIN_GAP = 1e-20


class SpatialTokenLearner(nn.Module):
  """Goal-aware volume -> N spatial tokens and their voxel weights (Sec. III-B).

  Memory at paper size (B = 64, 40^3 voxels, C = 32, N = 200, hidden 64): the weights
  (B, N, X*Y*Z) float32 are 3.3 GB (the logits and the returned transposed copy are the
  same size again), F^g_3d (B, X, Y, Z, 2C) and the hidden conv activations 1.0 GB each.

  Attributes:
    num_tokens: N spatial tokens (200 in the paper).
    out_dim: width of the output tokens (the decoder width; 512 in the paper).
    hidden: channels of the intermediate 3D convolutions (default 64 = 2C at C = 32).
    num_conv_layers: 3D convolutions in total; the first num_conv_layers - 1 map to
      ``hidden`` and are followed by GroupNorm + GELU, the last maps to N logits. With 1,
      a single convolution maps F^g_3d to the logits.
    kernel: cubic kernel size of the convolutions (SAME padding).
    norm_groups: GroupNorm groups; must divide ``hidden``.
    dtype: compute dtype of the convolutions and MLP; the softmax and the weighted sum
      over voxels are float32.
    param_dtype: parameter dtype.
  """

  num_tokens: int
  out_dim: int
  hidden: int = 64
  num_conv_layers: int = 2
  kernel: int = 3
  norm_groups: int = 8
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, f3d: jax.Array, text: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Computes spatial tokens.

    Args:
      f3d: (B, X, Y, Z, C) volumetric features.
      text: (B, C_text) text embedding; projected to C by a Dense layer if C_text != C.

    Returns:
      tokens: (B, N, out_dim) spatial tokens after the MLP (``dtype``). The pooled tokens
        before the MLP, (B, N, C) float32, are sown as intermediates/'pooled_tokens'.
      weights: (B, N, X, Y, Z) float32, each token's softmax over the voxels (sums to 1).
    """
    f3d = jnp.asarray(f3d)
    text = jnp.asarray(text)
    if f3d.ndim != 5:
      raise ValueError(f"f3d: expected (B, X, Y, Z, C), got {tuple(f3d.shape)}")
    b, gx, gy, gz, channels = f3d.shape
    if text.ndim != 2 or text.shape[0] != b:
      raise ValueError(f"text: expected (B, C_text) with B = {b}, got {tuple(text.shape)}")
    if self.num_conv_layers < 1:
      raise ValueError(f"num_conv_layers must be >= 1, got {self.num_conv_layers}")
    if self.num_conv_layers > 1 and self.hidden % self.norm_groups:
      raise ValueError(f"hidden ({self.hidden}) must be divisible by norm_groups ({self.norm_groups})")
    num_voxels = gx * gy * gz

    if text.shape[-1] != channels:
      text = nn.Dense(channels, dtype=self.dtype, param_dtype=self.param_dtype, name="text_proj")(text)
    text_volume = jnp.broadcast_to(text.astype(self.dtype)[:, None, None, None, :], (b, gx, gy, gz, channels))
    x = jnp.concatenate([f3d.astype(self.dtype), text_volume], axis=-1)  # F^g_3d (2C)

    conv = lambda feats, name: nn.Conv(
      feats, (self.kernel,) * 3, padding="SAME", dtype=self.dtype, param_dtype=self.param_dtype, name=name
    )
    for layer in range(self.num_conv_layers - 1):
      x = conv(self.hidden, f"conv_{layer}")(x)
      x = nn.GroupNorm(
        num_groups=self.norm_groups, dtype=self.dtype, param_dtype=self.param_dtype, name=f"norm_{layer}"
      )(x)
      x = nn.gelu(x)
    logits = conv(self.num_tokens, f"conv_{self.num_conv_layers - 1}")(x)  # (B,X,Y,Z,N)

    # Softmax over voxels in float32: at 64,000 voxels a weight is ~1.6e-5 on average,
    # below bf16's resolution near the typical max.
    logits = logits.reshape(b, num_voxels, self.num_tokens).astype(jnp.float32)
    weights = jax.nn.softmax(logits, axis=1)  # (B, V, N)
    pooled = jnp.einsum(
      "bvn,bvc->bnc",
      weights,
      f3d.reshape(b, num_voxels, channels).astype(jnp.float32),
      precision=jax.lax.Precision.HIGHEST,
    )
    self.sow("intermediates", "pooled_tokens", pooled)

    tokens = nn.Dense(self.out_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="mlp_in")(
      pooled.astype(self.dtype)
    )
    tokens = nn.Dense(self.out_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="mlp_out")(
      nn.gelu(tokens)
    )
    weights = jnp.transpose(weights, (0, 2, 1)).reshape(b, self.num_tokens, gx, gy, gz)
    return tokens, weights


# --------------------------------------------------------------------- auxiliary mask


def gripper_opening_width(states: np.ndarray) -> np.ndarray:
  """Gripper opening |q6| + |q7| from the 8-D state (eef pos 3, axis-angle 3, finger qpos 2).

  The sum of absolute finger positions is the opening width for both sign conventions in
  use: robosuite/LIBERO's Panda fingers move symmetrically with opposite signs (+q, -q) and
  ManiSkill's with equal signs (+q, +q).

  Args:
    states: (T, 8) states.

  Returns:
    (T,) float64 widths.
  """
  states = np.asarray(states, dtype=np.float64)
  return np.abs(states[:, 6]) + np.abs(states[:, 7])


def gripper_change_points(states: np.ndarray, min_width_range: float = 0.01) -> np.ndarray:
  """End-effector positions where the gripper switches between open and closed.

  The opening width (``gripper_opening_width``) is binarised at the midpoint between the
  episode's min and max width (closed = below it); a change point is a step t >= 1 whose
  state differs from step t - 1, and its position is the eef position states[t, :3] at
  that step. If the width varies by less than ``min_width_range`` over the episode the
  gripper never really moved (only sensor noise) and no change is reported.

  Args:
    states: (T, 8) per-step states of one episode (host numpy).
    min_width_range: minimum max - min opening width (metres of finger travel, summed
      over both fingers) for any change to be detected. The Panda's full range is 0.08.

  Returns:
    (K, 3) float32 positions in time order; (0, 3) when the gripper never changes.
  """
  states = np.asarray(states, dtype=np.float64)
  if states.ndim != 2 or states.shape[1] != 8:
    raise ValueError(
      f"states: expected (T, 8) = eef pos (3), axis-angle (3), gripper qpos (2), got {states.shape}"
    )
  if states.shape[0] < 2:
    return np.zeros((0, 3), np.float32)
  width = gripper_opening_width(states)
  low, high = width.min(), width.max()
  if high - low < min_width_range:
    return np.zeros((0, 3), np.float32)
  closed = width < 0.5 * (low + high)
  steps = np.nonzero(closed[1:] != closed[:-1])[0] + 1
  return states[steps, :3].astype(np.float32)


def pad_points(points: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
  """Pads (k, 3) points to a fixed (K, 3) with a validity mask (host numpy).

  Args:
    points: (k, 3) points, k <= num_points.
    num_points: K.

  Returns:
    points (K, 3) float32 (zeros after the first k), valid (K,) bool.

  Raises:
    ValueError: if k > K (raise K rather than silently dropping supervision).
  """
  points = np.asarray(points, dtype=np.float32)
  if points.size == 0:
    points = np.zeros((0, 3), np.float32)
  elif points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"points: expected (k, 3), got {points.shape}")
  if points.shape[0] > num_points:
    raise ValueError(
      f"points: got {points.shape[0]} points, more than num_points = {num_points}; increase num_points"
    )
  padded = np.zeros((num_points, 3), np.float32)
  padded[: points.shape[0]] = points
  valid = np.arange(num_points) < points.shape[0]
  return padded, valid


def proprio_mask(
  voxel_centers: jax.Array,
  eef_pos: jax.Array,
  event_points: jax.Array | None,
  event_valid: jax.Array | None,
  radius: float,
) -> jax.Array:
  """Voxels within ``radius`` of the end effector or of a gripper-change point.

  mask[b, v] = 1 if ||c_v - eef[b]|| <= radius or ||c_v - e[b, k]|| <= radius for some
  valid event point k, else 0 (Euclidean balls around the points).

  Args:
    voxel_centers: (X, Y, Z, 3) world voxel centres (``geometry.voxel_centers``).
    eef_pos: (B, 3) current end-effector positions.
    event_points: (B, K, 3) gripper-change positions of each sample's episode, or None.
    event_valid: (B, K) bool, False for padding; None means all valid (only allowed
      together with event_points or when both are None).
    radius: metres.

  Returns:
    (B, X, Y, Z) float32 mask in {0, 1}.
  """
  centers = jnp.asarray(voxel_centers, jnp.float32)
  eef_pos = jnp.asarray(eef_pos, jnp.float32)
  if centers.ndim != 4 or centers.shape[-1] != 3:
    raise ValueError(f"voxel_centers: expected (X, Y, Z, 3), got {tuple(centers.shape)}")
  if eef_pos.ndim != 2 or eef_pos.shape[-1] != 3:
    raise ValueError(f"eef_pos: expected (B, 3), got {tuple(eef_pos.shape)}")
  b = eef_pos.shape[0]
  points = eef_pos[:, None, :]  # (B, 1, 3)
  valid = jnp.ones((b, 1), bool)
  if event_points is not None:
    event_points = jnp.asarray(event_points, jnp.float32)
    if event_points.ndim != 3 or event_points.shape[0] != b or event_points.shape[-1] != 3:
      raise ValueError(f"event_points: expected (B, K, 3) with B = {b}, got {tuple(event_points.shape)}")
    k = event_points.shape[1]
    if event_valid is None:
      event_valid = jnp.ones((b, k), bool)
    event_valid = jnp.asarray(event_valid)
    if tuple(event_valid.shape) != (b, k):
      raise ValueError(f"event_valid: expected (B, K) = {(b, k)}, got {tuple(event_valid.shape)}")
    points = jnp.concatenate([points, event_points], axis=1)
    valid = jnp.concatenate([valid, event_valid.astype(bool)], axis=1)
  elif event_valid is not None:
    raise ValueError("event_valid was given without event_points")

  diff = centers[None, :, :, :, None, :] - points[:, None, None, None, :, :]
  dist2 = jnp.sum(diff * diff, axis=-1)  # (B, X, Y, Z, 1 + K); fused into the min
  dist2 = jnp.where(valid[:, None, None, None, :], dist2, jnp.inf)
  return (jnp.min(dist2, axis=-1) <= radius * radius).astype(jnp.float32)


def aux_bce_loss(weights: jax.Array, mask: jax.Array) -> jax.Array:
  """Class-balanced BCE between the token weights and the proprioceptive mask.

  The paper (Sec. III-B) asks for a BCE that makes the weights high inside the mask and
  low elsewhere but gives no formula; this is our formulation. Each token's weights
  W[n, :] are a categorical distribution over voxels, so the probability that voxel v is
  picked by at least one of the N tokens (drawing one voxel per token, independently) is

    p_v = 1 - prod_n (1 - W[n, v]),

  a number in [0, 1] for any N (unlike sum_n W[n, v], which can exceed 1). Computed in
  log space: log(1 - p_v) = sum_n log1p(-W[n, v]) and log p_v = log(-expm1(log(1 - p_v))),
  with W clipped to <= 1 - 1e-6 and log(1 - p_v) to <= -1e-20 so neither log sees 0; the
  clipping uses a straight-through gradient, so saturated entries still get (finite)
  gradients. Per sample, the loss averages the mean BCE over the positive voxels
  (-log p_v weighted by m_v) and the mean over the negative voxels (-log(1 - p_v) weighted
  by 1 - m_v), so the few mask voxels count as much as the many others; a sample whose
  mask has no positive (or no negative) voxel uses only the class it has. The result is
  the mean over the batch.

  Args:
    weights: (B, N, X, Y, Z) token weights (softmax over voxels per token).
    mask: (B, X, Y, Z) target in [0, 1] (``proprio_mask``).

  Returns:
    Scalar float32 loss.
  """
  weights = jnp.asarray(weights).astype(jnp.float32)
  mask = jnp.asarray(mask).astype(jnp.float32)
  if weights.ndim != 5:
    raise ValueError(f"weights: expected (B, N, X, Y, Z), got {tuple(weights.shape)}")
  expected = (weights.shape[0],) + tuple(weights.shape[2:])
  if tuple(mask.shape) != expected:
    raise ValueError(f"mask: expected (B, X, Y, Z) = {expected}, got {tuple(mask.shape)}")

  def straight_through(x, clipped):
    return x + jax.lax.stop_gradient(clipped - x)

  w = straight_through(weights, jnp.clip(weights, 0.0, 1.0 - _W_MAX_GAP))
  log_not_picked = jnp.sum(jnp.log1p(-w), axis=1)  # log(1 - p_v), (B, X, Y, Z)
  safe = straight_through(log_not_picked, jnp.minimum(log_not_picked, -_LOG_NOT_MIN_GAP))
  log_picked = jnp.log(-jnp.expm1(safe))  # log p_v

  axes = (1, 2, 3)
  pos_count = jnp.sum(mask, axis=axes)
  neg_count = jnp.sum(1.0 - mask, axis=axes)
  pos_mean = -jnp.sum(mask * log_picked, axis=axes) / jnp.maximum(pos_count, 1e-12)
  neg_mean = -jnp.sum((1.0 - mask) * log_not_picked, axis=axes) / jnp.maximum(neg_count, 1e-12)
  has_pos = (pos_count > 0).astype(jnp.float32)
  has_neg = (neg_count > 0).astype(jnp.float32)
  per_sample = (has_pos * pos_mean + has_neg * neg_mean) / jnp.maximum(has_pos + has_neg, 1.0)
  return jnp.mean(per_sample)
