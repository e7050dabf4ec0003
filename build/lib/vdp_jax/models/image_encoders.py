"""2D image encoders of the baselines (paper Sec. IV, "Baseline"): Diffusion Policy's ResNet-18 +
spatial softmax, and DiT-Block Policy's ResNet-18 feature-map tokens.

Both reuse VolumeDP's ResNet-18 GroupNorm trunk (``backbone.ResNet18GN``) at the standard
full stride 32 (``output_stride=32``: layer4 is kept, global average pool and fc dropped), whose
1x1 output convolution (with bias) serves as each method's projection:

* ``SpatialSoftmaxEncoder`` (Diffusion Policy, Chi et al. 2023, via robomimic's ``VisualCore``
  with ``ResNet18Conv`` + ``SpatialSoftmax(num_kp=32)`` + ``Linear(64)``): the 1x1 conv is
  robomimic's keypoint conv ``SpatialSoftmax.nets`` (512 -> K maps), ``spatial_softmax`` turns
  each map into its expected (x, y), and a linear layer maps the 2K numbers to the feature.
* ``ImageTokenEncoder`` (DiT-Block Policy, Dasari et al. 2024, ``ResNet(avg_pool=False)`` of
  data4robotics/models/resnet.py with ``token_dim``): the 1x1 conv is the token projection
  ``Linear(512 -> D)`` of the agent's ``post_proc`` applied to each feature-map cell.

Differences from the references, all small: GroupNorm groups are ``C // 16`` (Diffusion
Policy's ``replace_bn_with_gn``; DiT-Block Policy's ``resnet_gn_nopool`` uses 16 groups), the
weights are trained from scratch as the paper's baselines do with our data (DiT-Block Policy
starts from ImageNet weights, which are not available offline), and ``ImageTokenEncoder`` adds a
learned position embedding per (frame, cell), zero-initialised so that at init it is the
reference, whose only positional signal is the encoder's sinusoidal embedding on queries and
keys (decoder.py); the learned one also reaches the values.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax.models import backbone as backbone_lib


def _trunk(encoder: nn.Module, out_channels: int) -> backbone_lib.ResNet18GN:
  """The ResNet-18 GN trunk of ``encoder`` (its output_stride, width and dtypes), whose 1x1 output
  conv maps to ``out_channels``."""
  return backbone_lib.ResNet18GN(
    out_channels=out_channels,
    output_stride=encoder.output_stride,
    width=encoder.width,
    dtype=encoder.dtype,
    param_dtype=encoder.param_dtype,
    name="backbone",
  )


def keypoint_grid(height: int, width: int) -> np.ndarray:
  """Coordinates [H * W, 2] = (x, y) of each feature cell, row-major, x = linspace(-1, 1, W)
  along the width and y = linspace(-1, 1, H) along the height (robomimic's ``pos_x, pos_y``:
  the first and last cell centres sit at -1 and +1)."""
  pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, width), np.linspace(-1.0, 1.0, height))
  return np.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=-1).astype(np.float32)


def spatial_softmax(features: jax.Array, temperature: float = 1.0) -> jax.Array:
  """Expected (x, y) of each channel's softmax over the image (Finn et al. 2016, "Deep Spatial
  Autoencoders"; robomimic's ``SpatialSoftmax.forward`` without the keypoint conv):

      p_k(i, j) = softmax_{i, j}(features[i, j, k] / temperature)
      keypoint_k = sum_{i, j} p_k(i, j) * (x_j, y_i)       with (x, y) from ``keypoint_grid``

  Args:
    features: [..., H, W, K] channel-last maps (one keypoint per channel).
    temperature: softmax temperature (robomimic's default 1, not learned).

  Returns:
    keypoints [..., K, 2] = (x, y) in [-1, 1], float32.
  """
  if features.ndim < 3:
    raise ValueError(f"features must have shape [..., H, W, K], got {tuple(features.shape)}")
  if temperature <= 0:
    raise ValueError(f"temperature must be > 0, got {temperature}")
  height, width, channels = features.shape[-3:]
  logits = features.astype(jnp.float32).reshape(features.shape[:-3] + (height * width, channels))
  # Softmax in float32: bf16 logits would make the expectation coarse.
  attention = jax.nn.softmax(logits / temperature, axis=-2)  # (..., H * W, K)
  return jnp.einsum("...nk,nd->...kd", attention, jnp.asarray(keypoint_grid(height, width)))


class SpatialSoftmaxEncoder(nn.Module):
  """Diffusion Policy's per-camera image encoder: ResNet-18 GN (stride 32) -> 1x1 conv to K
  keypoint maps -> spatial softmax -> Linear(2K -> feature_dim) (module docstring).

  Attributes:
    num_keypoints: K (32 in Diffusion Policy's robomimic encoder).
    feature_dim: output width (64).
    output_stride: trunk stride (32 = the full ResNet-18; smaller only for tiny test images,
      where a 1x1 map would make every keypoint constant).
    width: ResNet stem width (64 = ResNet-18).
  """

  num_keypoints: int = 32
  feature_dim: int = 64
  output_stride: int = 32
  width: int = 64
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, images: jax.Array) -> jax.Array:
    """images[..., H, W, 3] uint8 (or float in [0, 1]) -> features[..., feature_dim]."""
    maps = _trunk(self, self.num_keypoints)(images)  # (..., h, w, K)
    keypoints = spatial_softmax(maps)  # (..., K, 2)
    flat = keypoints.reshape(keypoints.shape[:-2] + (2 * self.num_keypoints,)).astype(self.dtype)
    return nn.Dense(self.feature_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="proj")(flat)


class ImageTokenEncoder(nn.Module):
  """DiT-Block Policy's per-camera tokenizer: ResNet-18 GN (stride 32) feature map, each cell
  projected to a D-token, plus a learned (frame, cell) position embedding (module docstring).

  Attributes:
    token_dim: D, the decoder width the tokens must arrive at.
    output_stride: trunk stride (32 = the full ResNet-18).
    width: ResNet stem width (64 = ResNet-18).
  """

  token_dim: int
  output_stride: int = 32
  width: int = 64
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, images: jax.Array) -> jax.Array:
    """images[B, T, H, W, 3] uint8 (or float in [0, 1]) -> tokens[B, T * h * w, token_dim],
    frame-major then row-major cells (h, w = H / output_stride, W / output_stride)."""
    if images.ndim != 5:
      raise ValueError(f"images must have shape (B, T, H, W, 3), got {tuple(images.shape)}")
    feats = _trunk(self, self.token_dim)(images)  # (B, T, h, w, D)
    b, t, h, w, d = feats.shape
    positions = self.param("positions", nn.initializers.zeros, (t, h * w, d), self.param_dtype)
    return (feats.reshape(b, t, h * w, d) + positions.astype(feats.dtype)).reshape(b, t * h * w, d)
