"""Gather-based bilinear sampling of channel-last feature maps (paper Sec. III-A).

This is the hot kernel of the volume-image deformable cross-attention (Eq. 3): every voxel
query samples every view at a few offset points around its projection (Eq. 2), so the
number of samples is X * Y * Z * views * heads * points (tens of millions per batch).

Convention (project-wide, same as ``vdp_jax.geometry.project``): a sample point (u, v) is
in pixels of the feature map, pixel (row i, col j) has its centre at (j + 0.5, i + 0.5),
and the map covers [0, W) x [0, H). Outside, the map is zero: values match
``torch.nn.functional.grid_sample(align_corners=False, padding_mode='zeros')``. So a
sample at a pixel centre returns that pixel, one at u = 0 (the left image edge) returns
half of the first column, and one more than a pixel outside returns 0.

Implementation (after scenic's Deformable DETR ``bilinear_interpolate``): the map is
viewed as a flat (H * W, C) table (a free reshape), the four corner rows of every sample
are fetched by ONE gather with indices of shape (..., 4), out-of-range corners get zero
weight and a clamped (in-range) index, and the corners are combined with their bilinear
weights by a broadcast multiply and a sum over the 4 corners. Masking the weights was
chosen over padding the map by one pixel: padding copies the whole map on every call (and
its cotangent again in the backward pass), while the masks are a few elementwise ops on
(..., 4) arrays that XLA fuses into the gather's consumer. Gradients come from autodiff:
the backward of the gather wrt features is a scatter-add, the one wrt uv flows through the
bilinear weights.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _corner_indices_and_weights(uv: jax.Array, height: int, width: int):
  """Flat indices (..., 4) into an (H * W) table and bilinear weights (..., 4).

  Corner order: (y0, x0), (y0, x1), (y1, x0), (y1, x1). Weights are in the (at least
  float32) coordinate dtype; out-of-range corners have weight 0 and a clamped index.
  """
  coord_dtype = jnp.promote_types(uv.dtype, jnp.float32)
  uv = uv.astype(coord_dtype)
  # Continuous index: pixel centres sit at +0.5, so pixel j's centre maps to x = j.
  x = uv[..., 0] - 0.5
  y = uv[..., 1] - 0.5
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  # Fractions come from the unclamped floor so the weights (and d/duv) stay exact; they
  # are in [0, 1] for any finite uv, and far-away corners are masked, so no inf/NaN.
  dx = x - x0
  dy = y - y0
  # Clamp in float before the integer cast: casting e.g. 1e12 to int32 is undefined.
  # Bounds [-1, W] keep "just outside" distinguishable from inside for the mask.
  # Each corner is clamped on its own (x1 from the unclamped floor), else a sample two
  # pixels left of the map would have its x1 corner clamped onto column 0.
  x1 = jnp.clip(x0 + 1, -1, width)
  y1 = jnp.clip(y0 + 1, -1, height)
  x0 = jnp.clip(x0, -1, width)
  y0 = jnp.clip(y0, -1, height)
  xs = jnp.stack([x0, x1, x0, x1], axis=-1).astype(jnp.int32)
  ys = jnp.stack([y0, y0, y1, y1], axis=-1).astype(jnp.int32)
  wx = jnp.stack([1 - dx, dx, 1 - dx, dx], axis=-1)
  wy = jnp.stack([1 - dy, 1 - dy, dy, dy], axis=-1)
  inside = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
  weights = jnp.where(inside, wx * wy, jnp.zeros((), coord_dtype))
  flat = jnp.clip(ys, 0, height - 1) * width + jnp.clip(xs, 0, width - 1)
  return flat, weights


def _combine(corners: jax.Array, weights: jax.Array, out_dtype) -> jax.Array:
  """sum_k weights[..., k] * corners[..., k, :], accumulated in at least float32.

  A broadcast multiply + sum rather than einsum: an einsum contracting k = 4 lowers to a
  dot_general with a huge batch dim (a badly shaped batched matmul, at default precision
  possibly TF32 on GPUs), whereas the multiply-sum is elementwise work XLA fuses with the
  gather.
  """
  acc_dtype = jnp.promote_types(weights.dtype, corners.dtype)
  out = jnp.sum(corners.astype(acc_dtype) * weights[..., None].astype(acc_dtype), axis=-2)
  return out.astype(out_dtype)


def _check_features(features: jax.Array, ndim: int, name: str, expected: str) -> None:
  if features.ndim != ndim:
    raise ValueError(f"{name}: features must have shape {expected}; got shape {features.shape}")
  if not jnp.issubdtype(features.dtype, jnp.floating):
    raise ValueError(
      f"{name}: features must be floating point (e.g. float32 or bfloat16); got dtype {features.dtype}"
    )
  if features.shape[-3] < 1 or features.shape[-2] < 1:
    raise ValueError(f"{name}: features need H, W >= 1; got shape {features.shape}")


def bilinear_sample(features: jax.Array, uv: jax.Array) -> jax.Array:
  """Samples a channel-last feature map at pixel coordinates, bilinearly, zeros outside.

  Args:
    features: (H, W, C) floating feature map (float32 or bfloat16; the interpolation
      accumulates in float32 and the result has the features' dtype).
    uv: (..., 2) sample points (u along width, v along height) in pixels of ``features``,
      pixel-centre convention (see the module docstring). Any finite values are allowed.

  Returns:
    (..., C) sampled features.
  """
  features = jnp.asarray(features)
  uv = jnp.asarray(uv)
  _check_features(features, 3, "bilinear_sample", "(H, W, C)")
  if uv.ndim < 1 or uv.shape[-1] != 2:
    raise ValueError(f"bilinear_sample: uv must have shape (..., 2); got shape {uv.shape}")
  height, width, channels = features.shape
  flat, weights = _corner_indices_and_weights(uv, height, width)
  table = features.reshape(height * width, channels)
  # One gather for all four corners: (..., 4) indices -> (..., 4, C) rows.
  corners = table.at[flat].get(mode="promise_in_bounds")
  return _combine(corners, weights, features.dtype)


def bilinear_sample_batched(features: jax.Array, uv: jax.Array) -> jax.Array:
  """``bilinear_sample`` for a batch of maps, each with its own sample points.

  Args:
    features: (B, H, W, C) floating feature maps.
    uv: (B, ..., 2) sample points for map b in ``uv[b]`` (same convention as
      ``bilinear_sample``).

  Returns:
    (B, ..., C) sampled features.
  """
  features = jnp.asarray(features)
  uv = jnp.asarray(uv)
  _check_features(features, 4, "bilinear_sample_batched", "(B, H, W, C)")
  if uv.ndim < 2 or uv.shape[-1] != 2 or uv.shape[0] != features.shape[0]:
    raise ValueError(
      f"bilinear_sample_batched: uv must have shape (B, ..., 2) with B = "
      f"{features.shape[0]} (from features {features.shape}); got shape {uv.shape}"
    )
  batch, height, width, channels = features.shape
  flat, weights = _corner_indices_and_weights(uv, height, width)
  # Offsetting the indices by b * H * W into one (B * H * W, C) table keeps this a single
  # plain row gather (and a plain scatter-add in the backward pass), the same op as the
  # unbatched kernel, instead of relying on how vmap batches a gather.
  if batch * height * width >= 2**31:
    raise ValueError(
      f"bilinear_sample_batched: B * H * W must be < 2**31 for int32 "
      f"indices; got features shape {features.shape}"
    )
  offsets = (jnp.arange(batch, dtype=jnp.int32) * (height * width)).reshape((batch,) + (1,) * (flat.ndim - 1))
  table = features.reshape(batch * height * width, channels)
  corners = table.at[flat + offsets].get(mode="promise_in_bounds")
  return _combine(corners, weights, features.dtype)
