"""Shared image backbone: ResNet-18 with GroupNorm, channel-last features (paper Sec. III-A,
"Image Encoding"; docs/design.md, "Model" item 1).

A single backbone encodes every image (all cameras and all T + 1 frames) into
F_2d in R^{h x w x C}, C = 32 in the paper. The trunk is torchvision's ResNet-18 (7x7/2 stem
conv, 3x3/2 max-pool, BasicBlock x [2, 2, 2, 2]) with every BatchNorm replaced by GroupNorm of
16 channels per group, as Diffusion Policy's ``replace_bn_with_gn`` does
(``num_groups = num_channels // 16``), trained from scratch (no pretrained weights).

Choices (documented here because callers depend on them):

* Output stride by truncation: stride 4 stops after layer1, 8 after layer2, 16 after layer3
  and 32 after layer4; later stages are not built at all. Truncation keeps the resolution
  the volume encoder samples from while costing less compute and far fewer parameters than
  dilated later stages (layer3/4 hold 95% of ResNet-18's weights).
* A 1x1 convolution (with bias, no norm) projects the last stage to ``out_channels``.
* Residual blocks end with a GroupNorm whose scale starts at 1 by default, as in Diffusion
  Policy (torchvision's ``zero_init_residual=False``); ``zero_init_residual=True`` zeros it
  so that each block starts as the identity.
* Convolutions are initialised like torchvision (Kaiming normal, fan_out, ReLU gain) and have
  no bias, GroupNorm epsilon is PyTorch's 1e-5, and padding matches torchvision (3 for the
  stem, 1 for 3x3 convs and the max-pool, whose padding never wins the max).
* Inputs are float RGB in [0, 1] or uint8 in [0, 255], normalised with the ImageNet
  mean / std inside the module. H and W must be multiples of the output stride so that the
  features are exactly at stride H / h (the volume encoder relies on it).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OUTPUT_STRIDES = (4, 8, 16, 32)
# Stages of ResNet-18 and the stride reached after each (the stem + max-pool give stride 4).
_STAGE_BLOCKS = (2, 2, 2, 2)
_STAGE_STRIDE_AFTER = (4, 8, 16, 32)

_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


class BasicBlock(nn.Module):
  """ResNet BasicBlock: relu(x' + GN(conv3x3(relu(GN(conv3x3(x)))))) with a 1x1/stride conv
  + GN shortcut x' when the shape changes (He et al. 2016, torchvision ``BasicBlock``)."""

  features: int
  strides: int = 1
  channels_per_group: int = 16
  zero_init_residual: bool = False
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  def _norm(self, name: str, zero_scale: bool = False) -> nn.GroupNorm:
    return nn.GroupNorm(
      num_groups=None,
      group_size=self.channels_per_group,
      epsilon=1e-5,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      scale_init=nn.initializers.zeros if zero_scale else nn.initializers.ones,
      name=name,
    )

  def _conv(self, features, kernel, strides, name) -> nn.Conv:
    pad = (kernel - 1) // 2
    return nn.Conv(
      features,
      (kernel, kernel),
      strides=(strides, strides),
      padding=((pad, pad), (pad, pad)),
      use_bias=False,
      kernel_init=_conv_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name=name,
    )

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """x[N, H, W, Cin] -> [N, H / strides, W / strides, features]."""
    residual = x
    y = self._conv(self.features, 3, self.strides, "conv1")(x)
    y = nn.relu(self._norm("norm1")(y))
    y = self._conv(self.features, 3, 1, "conv2")(y)
    y = self._norm("norm2", zero_scale=self.zero_init_residual)(y)
    if self.strides != 1 or x.shape[-1] != self.features:
      residual = self._conv(self.features, 1, self.strides, "downsample_conv")(x)
      residual = self._norm("downsample_norm")(residual)
    return nn.relu(y + residual)


class ResNet18GN(nn.Module):
  """ResNet-18 trunk with GroupNorm, truncated at ``output_stride``, then a 1x1 projection.

  Attributes:
    out_channels: C of the returned features (32 in the paper).
    output_stride: 4, 8, 16 or 32 (stages after the one reaching this stride are dropped).
    channels_per_group: GroupNorm group size (Diffusion Policy: 16, i.e. groups = C // 16).
    width: channels of the stem and layer1 (64 in ResNet-18; stage i has width * 2^i).
    zero_init_residual: start each block's last GroupNorm scale at 0 (default False).
  """

  out_channels: int = 32
  output_stride: int = 8
  channels_per_group: int = 16
  width: int = 64
  zero_init_residual: bool = False
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, images: jax.Array) -> jax.Array:
    """Encodes images with any leading dims.

    Args:
      images: [..., H, W, 3], float in [0, 1] or uint8; H and W multiples of
        ``output_stride``. Leading dims (batch, frames, cameras) share the weights.

    Returns:
      features [..., H / output_stride, W / output_stride, out_channels] in ``dtype``.
    """
    if self.output_stride not in OUTPUT_STRIDES:
      raise ValueError(f"output_stride must be one of {OUTPUT_STRIDES}, got {self.output_stride}")
    if self.width % self.channels_per_group:
      raise ValueError(
        f"width ({self.width}) must be a multiple of channels_per_group "
        f"({self.channels_per_group}) for GroupNorm"
      )
    if images.ndim < 3 or images.shape[-1] != 3:
      raise ValueError(f"images must have shape [..., H, W, 3], got {tuple(images.shape)}")
    height, width = images.shape[-3:-1]
    if height % self.output_stride or width % self.output_stride:
      raise ValueError(
        f"images H, W must be multiples of output_stride={self.output_stride}, "
        f"got (H, W) = ({height}, {width})"
      )
    leading = images.shape[:-3]
    x = images.reshape((-1, height, width, 3))
    if jnp.issubdtype(x.dtype, jnp.integer):
      x = x.astype(jnp.float32) / 255.0
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    x = ((x.astype(jnp.float32) - mean) / std).astype(self.dtype)

    x = nn.Conv(
      self.width,
      (7, 7),
      strides=(2, 2),
      padding=((3, 3), (3, 3)),
      use_bias=False,
      kernel_init=_conv_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="stem_conv",
    )(x)
    x = nn.GroupNorm(
      num_groups=None,
      group_size=self.channels_per_group,
      epsilon=1e-5,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="stem_norm",
    )(x)
    x = nn.relu(x)
    x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    for stage, (num_blocks, stride_after) in enumerate(zip(_STAGE_BLOCKS, _STAGE_STRIDE_AFTER)):
      if stride_after > self.output_stride:
        break
      for block in range(num_blocks):
        x = BasicBlock(
          features=self.width * 2**stage,
          strides=2 if (stage > 0 and block == 0) else 1,
          channels_per_group=self.channels_per_group,
          zero_init_residual=self.zero_init_residual,
          dtype=self.dtype,
          param_dtype=self.param_dtype,
          name=f"layer{stage + 1}_block{block}",
        )(x)

    x = nn.Conv(
      self.out_channels,
      (1, 1),
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="proj",
    )(x)
    return x.reshape(leading + x.shape[1:])
