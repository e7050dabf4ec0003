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

Alternative (not the default; bench/sampling.py times it beside this one):
``bilinear_sample_batched_stacked`` gathers one contiguous 4C row per sample, addressed by
one index instead of a (..., 4) index array, from a corner-stacked (B, H + 1, W + 1, 4C)
copy of the map (it pays the padding the default avoids, 4x the map per call: tens of MB at
paper size against GBs of samples), with a custom VJP whose feature gradient is one float32
scatter-add of those rows.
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


def _check_batched(features, uv, name: str):
  """features (B, H, W, C) and uv (B, ..., 2) as arrays; ValueError naming ``name`` otherwise."""
  features = jnp.asarray(features)
  uv = jnp.asarray(uv)
  _check_features(features, 4, name, "(B, H, W, C)")
  if uv.ndim < 2 or uv.shape[-1] != 2 or uv.shape[0] != features.shape[0]:
    raise ValueError(
      f"{name}: uv must have shape (B, ..., 2) with B = "
      f"{features.shape[0]} (from features {features.shape}); got shape {uv.shape}"
    )
  return features, uv


def bilinear_sample_batched(features: jax.Array, uv: jax.Array) -> jax.Array:
  """``bilinear_sample`` for a batch of maps, each with its own sample points.

  Args:
    features: (B, H, W, C) floating feature maps.
    uv: (B, ..., 2) sample points for map b in ``uv[b]`` (same convention as
      ``bilinear_sample``).

  Returns:
    (B, ..., C) sampled features.
  """
  features, uv = _check_batched(features, uv, "bilinear_sample_batched")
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


# --------------------------------------------------------------------------- corner-stacked variant
#
# Not the default (volume.py uses ``bilinear_sample_batched``): an alternative formulation that
# bench/sampling.py times beside it; the default stays until a GPU timing favours another
# (BENCHMARKS.md).


def corner_stacked_table(features: jax.Array) -> jax.Array:
  """Packs the four bilinear corners of every cell into one contiguous row.

  The map is zero-padded by one pixel on every side, P[i + 1, j + 1] = F[i, j], and cell
  (i, j), i in [0, H], j in [0, W], holds [P[i, j], P[i, j + 1], P[i + 1, j], P[i + 1, j + 1]]:
  the corners (y0, x0), (y0, x1), (y1, x0), (y1, x1) of every sample whose top-left corner
  is feature pixel (i - 1, j - 1). The padding is what lets samples in the outer half pixel
  (top-left corner at row or column -1) find their cell.

  Args:
    features: (B, H, W, C) feature maps.

  Returns:
    (B, H + 1, W + 1, 4 * C) table, corner-major in the last axis, features' dtype.
  """
  padded = jnp.pad(features, ((0, 0), (1, 1), (1, 1), (0, 0)))
  return jnp.concatenate(
    [padded[:, :-1, :-1], padded[:, :-1, 1:], padded[:, 1:, :-1], padded[:, 1:, 1:]], axis=-1
  )


def _unstack_corner_gradient(grad_table: jax.Array, channels: int) -> jax.Array:
  """Transpose of ``corner_stacked_table``: (B, H + 1, W + 1, 4C) -> (B, H, W, C).

  Feature pixel (a, b) is slot 0 of cell (a + 1, b + 1), slot 1 of (a + 1, b), slot 2 of
  (a, b + 1) and slot 3 of (a, b); the padding's gradient is dropped.
  """
  g = grad_table.reshape(grad_table.shape[:-1] + (4, channels))
  return g[:, 1:, 1:, 0] + g[:, 1:, :-1, 1] + g[:, :-1, 1:, 2] + g[:, :-1, :-1, 3]


def _cells_and_weights(uv: jax.Array, height: int, width: int):
  """Cell index (B, ...) into the stacked (H + 1) x (W + 1) grid, weights, their uv slopes.

  uv is already float (at least float32). Returns
    cell: int32 (B, ...), row-major index of the sample's cell, in [0, (H + 1) (W + 1)).
    weights: (B, ..., 4) bilinear weights, 0 for corners outside the map (same values as
      ``_corner_indices_and_weights``).
    slopes: ((B, ..., 4), (B, ..., 4)) d weights / du and d weights / dv (zero where masked),
      for the custom backward pass.
  """
  x = uv[..., 0] - 0.5
  y = uv[..., 1] - 0.5
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  dx = x - x0
  dy = y - y0
  # Masks on the float floors, before any integer cast, so huge uv stay well defined.
  x0_in = (x0 >= 0) & (x0 < width)
  x1_in = (x0 >= -1) & (x0 < width - 1)
  y0_in = (y0 >= 0) & (y0 < height)
  y1_in = (y0 >= -1) & (y0 < height - 1)
  inside = jnp.stack([y0_in & x0_in, y0_in & x1_in, y1_in & x0_in, y1_in & x1_in], axis=-1)
  one = jnp.ones((), uv.dtype)
  wx = jnp.stack([one - dx, dx, one - dx, dx], axis=-1)
  wy = jnp.stack([one - dy, one - dy, dy, dy], axis=-1)
  zero = jnp.zeros((), uv.dtype)
  weights = jnp.where(inside, wx * wy, zero)
  sign_x = jnp.asarray([-1, 1, -1, 1], uv.dtype)
  sign_y = jnp.asarray([-1, -1, 1, 1], uv.dtype)
  slopes = (jnp.where(inside, wy * sign_x, zero), jnp.where(inside, wx * sign_y, zero))
  # A sample with any corner inside has its top-left corner in [-1, H - 1] x [-1, W - 1];
  # clamping the others there keeps their (fully masked) cell in range.
  cell_x = (jnp.clip(x0, -1, width - 1) + 1).astype(jnp.int32)
  cell_y = (jnp.clip(y0, -1, height - 1) + 1).astype(jnp.int32)
  return cell_y * (width + 1) + cell_x, weights, slopes


def _stacked_rows(table: jax.Array, cell: jax.Array) -> jax.Array:
  """Gathers one 4C row per sample: table (B, H + 1, W + 1, 4C), cell (B, ...) -> (B, ..., 4, C)."""
  batch, cells_y, cells_x, width4 = table.shape
  offsets = (jnp.arange(batch, dtype=jnp.int32) * (cells_y * cells_x)).reshape(
    (batch,) + (1,) * (cell.ndim - 1)
  )
  rows = table.reshape(batch * cells_y * cells_x, width4).at[cell + offsets].get(mode="promise_in_bounds")
  return rows.reshape(rows.shape[:-1] + (4, width4 // 4))


def _stacked_forward(features: jax.Array, uv: jax.Array) -> jax.Array:
  height, width = features.shape[1:3]
  cell, weights, _ = _cells_and_weights(uv, height, width)
  corners = _stacked_rows(corner_stacked_table(features), cell)
  return _combine(corners, weights, features.dtype)


@jax.custom_vjp
def _stacked_sample_custom_vjp(features: jax.Array, uv: jax.Array) -> jax.Array:
  return _stacked_forward(features, uv)


def _stacked_sample_fwd(features, uv):
  # Residuals are the inputs only (the map is tiny, uv is kept anyway): the (..., 4, C)
  # corners are gathered again in the backward pass instead of being stored.
  return _stacked_forward(features, uv), (features, uv)


def _stacked_sample_bwd(residuals, grad_out):
  features, uv = residuals
  batch, height, width, channels = features.shape
  acc_dtype = jnp.promote_types(features.dtype, uv.dtype)
  cell, weights, (slope_u, slope_v) = _cells_and_weights(uv, height, width)
  g = grad_out.astype(acc_dtype)
  # Feature gradient: ONE scatter-add of a contiguous 4C row per sample, always in (at
  # least) float32; a bfloat16 scatter-add is both inexact over thousands of samples per
  # pixel and about 10x slower on an H100 (BENCHMARKS.md, "Volume encoder memory").
  rows = (weights.astype(acc_dtype)[..., :, None] * g[..., None, :]).reshape(cell.shape + (4 * channels,))
  cells = (height + 1) * (width + 1)
  offsets = (jnp.arange(batch, dtype=jnp.int32) * cells).reshape((batch,) + (1,) * (cell.ndim - 1))
  grad_table = (
    jnp.zeros((batch * cells, 4 * channels), acc_dtype).at[cell + offsets].add(rows, mode="promise_in_bounds")
  )
  grad_features = _unstack_corner_gradient(
    grad_table.reshape(batch, height + 1, width + 1, 4 * channels), channels
  )
  # uv gradient: dL/dw_k = <g, corner_k>, then through the bilinear weights.
  corners = _stacked_rows(corner_stacked_table(features), cell).astype(acc_dtype)
  grad_weights = jnp.sum(corners * g[..., None, :], axis=-1)  # (B, ..., 4)
  grad_uv = jnp.stack(
    [
      jnp.sum(grad_weights * slope_u.astype(acc_dtype), -1),
      jnp.sum(grad_weights * slope_v.astype(acc_dtype), -1),
    ],
    axis=-1,
  )
  return grad_features.astype(features.dtype), grad_uv.astype(uv.dtype)


_stacked_sample_custom_vjp.defvjp(_stacked_sample_fwd, _stacked_sample_bwd)


def bilinear_sample_batched_stacked(
  features: jax.Array, uv: jax.Array, custom_gradient: bool = True
) -> jax.Array:
  """``bilinear_sample_batched`` from a corner-stacked table: one 4C-wide gather per sample.

  Same values and convention as ``bilinear_sample_batched`` (zeros outside, pixel centres
  at +0.5). The map is first packed by ``corner_stacked_table`` into (B, H + 1, W + 1, 4C)
  (4x the map, still tiny: 71 MB for the 512 float32 head maps of the paper config), so
  each sample reads its four corners as ONE contiguous row (4C values, 128 bytes for
  C = 8 float32) addressed by one index, instead of four C-wide rows addressed by a
  (..., 4) index array.

  With ``custom_gradient=True`` (default) the backward pass is hand-written:
    * feature gradient: one scatter-add of the 4C-wide weighted cotangent rows into the
      stacked table, in float32 (float64 under x64) whatever the map dtype, then the
      transpose of the packing (four shifted slices of a (B, H + 1, W + 1, 4C) array).
      Each stacked cell receives only the samples whose top-left corner it is, so the
      atomic updates of neighbouring samples spread over 4x as many addresses.
    * uv gradient: the corners are gathered again and contracted with the cotangent;
      nothing sample-sized is kept from the forward pass (the residuals are the inputs).
  Only reverse mode is defined then (``jax.custom_vjp``); ``custom_gradient=False`` uses
  autodiff of the same forward (forward mode works, the scatter-add runs in the map's
  dtype and XLA decides what to keep).

  Args:
    features: (B, H, W, C) floating feature maps.
    uv: (B, ..., 2) sample points for map b in ``uv[b]`` (pixel-centre convention).
    custom_gradient: hand-written backward pass (True) or autodiff (False).

  Returns:
    (B, ..., C) sampled features, in the features' dtype.
  """
  features, uv = _check_batched(features, uv, "bilinear_sample_batched_stacked")
  batch, height, width, _ = features.shape
  if batch * (height + 1) * (width + 1) >= 2**31:
    raise ValueError(
      f"bilinear_sample_batched_stacked: B * (H + 1) * (W + 1) must be < 2**31 for int32 "
      f"indices; got features shape {features.shape}"
    )
  uv = uv.astype(jnp.promote_types(uv.dtype, jnp.float32))
  if custom_gradient:
    return _stacked_sample_custom_vjp(features, uv)
  return _stacked_forward(features, uv)


# --------------------------------------------------------------------------- fused deformable sampling
#
# The deformable attention (volume.py, Eq. 3) needs only the weighted SUM of its samples per
# query and head, never the samples themselves. Autodiff of "sample, then weight and reduce"
# keeps sample-sized intermediates (corner indices, weights, masks, samples and their
# cotangents: (B * V * heads, N, P, 4) arrays of 2.1 GB each at paper size, ~65 GB of traffic per
# training step; BENCHMARKS.md, "Where the train step's bytes go"). The function below states the
# whole reduction as one op with a hand-written VJP, laid out so that the reduced axes (views,
# points, corners) sit next to each other: XLA can then fuse index math, gather and reduction
# into one pass whose only large traffic is the (B, N, heads, ...) inputs and outputs, and the
# backward pass is one scatter-add (updates computed inside its fusion) plus one gather-reduce.


def _deformable_geometry(reference_uv, offsets, height, width):
  """Sample points in (B, N, heads, V, P, 2) layout and their stacked cells, weights, slopes."""
  ref = jnp.transpose(reference_uv, (0, 2, 1, 3))[:, :, None, :, None, :]  # (B, N, 1, V, 1, 2)
  uv = ref + offsets[:, :, :, None, :, :]  # (B, N, heads, V, P, 2)
  return _cells_and_weights(uv, height, width)


def _map_rows(maps: jax.Array, cell: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Flat row index into the stacked table of all B * V * heads maps, and the table."""
  b, v, heads, height, width, channels = maps.shape
  table = corner_stacked_table(maps.reshape(b * v * heads, height, width, channels))
  cells = (height + 1) * (width + 1)
  # map (b, v, h) is table block (b * V + v) * heads + h; cell is (B, N, heads, V, P).
  block = (
    jnp.arange(b, dtype=jnp.int32)[:, None, None] * v + jnp.arange(v, dtype=jnp.int32)[None, None, :]
  ) * heads
  block = block + jnp.arange(heads, dtype=jnp.int32)[None, :, None]  # (B, heads, V)
  index = cell + (block * cells)[:, None, :, :, None]
  return index, table.reshape(b * v * heads * cells, 4 * channels)


def _sample_weights(attention_weights, view_weights):
  """(B, N, heads, P) x (B, V, N) -> (B, N, heads, V, P) per-sample weight."""
  vw = jnp.transpose(view_weights, (0, 2, 1))[:, :, None, :, None]  # (B, N, 1, V, 1)
  return attention_weights[:, :, :, None, :] * vw


def _fused_forward(maps, reference_uv, offsets, attention_weights, view_weights):
  height, width, channels = maps.shape[3:]
  cell, weights, _ = _deformable_geometry(reference_uv, offsets, height, width)
  index, table = _map_rows(maps, cell)
  rows = table.at[index].get(mode="promise_in_bounds")  # (B, N, heads, V, P, 4C)
  rows = rows.reshape(rows.shape[:-1] + (4, channels))
  coeff = _sample_weights(attention_weights, view_weights)[..., None] * weights  # (B, N, heads, V, P, 4)
  return jnp.sum(rows * coeff[..., None], axis=(3, 4, 5))  # (B, N, heads, Ch)


@jax.custom_vjp
def _fused_custom_vjp(maps, reference_uv, offsets, attention_weights, view_weights):
  return _fused_forward(maps, reference_uv, offsets, attention_weights, view_weights)


def _fused_fwd(maps, reference_uv, offsets, attention_weights, view_weights):
  out = _fused_forward(maps, reference_uv, offsets, attention_weights, view_weights)
  return out, (maps, reference_uv, offsets, attention_weights, view_weights)


def _fused_bwd(residuals, grad_out):
  maps, reference_uv, offsets, attention_weights, view_weights = residuals
  b, v, heads, height, width, channels = maps.shape
  cell, weights, (slope_u, slope_v) = _deformable_geometry(reference_uv, offsets, height, width)
  index, table = _map_rows(maps, cell)
  sample_w = _sample_weights(attention_weights, view_weights)  # (B, N, heads, V, P)
  g = grad_out[:, :, :, None, None, None, :]  # (B, N, heads, 1, 1, 1, Ch)

  # Maps: one float32 scatter-add of the 4C-wide rows coeff_k * g in (B, N, heads, V, P)
  # order: consecutive updates are one query's points and views (different cells and maps),
  # not neighbouring queries, which share cells and would contend for the same atomics.
  coeff = sample_w[..., None] * weights  # (B, N, heads, V, P, 4)
  updates = (coeff[..., None] * g).reshape(index.shape + (4 * channels,))
  grad_table = jnp.zeros_like(table).at[index].add(updates, mode="promise_in_bounds")
  grad_maps = _unstack_corner_gradient(
    grad_table.reshape(b * v * heads, height + 1, width + 1, 4 * channels), channels
  ).reshape(maps.shape)

  # Everything else needs <g, corner_k> per sample: the corners are gathered again.
  rows = table.at[index].get(mode="promise_in_bounds").reshape(index.shape + (4, channels))
  dots = jnp.sum(rows * g, axis=-1)  # (B, N, heads, V, P, 4)
  sample_dot = jnp.sum(dots * weights, axis=-1)  # <g, sample>, (B, N, heads, V, P)
  grad_attention = jnp.sum(sample_dot * jnp.transpose(view_weights, (0, 2, 1))[:, :, None, :, None], axis=3)
  grad_view = jnp.transpose(jnp.sum(sample_dot * attention_weights[:, :, :, None, :], axis=(2, 4)), (0, 2, 1))
  grad_uv = sample_w[..., None] * jnp.stack(
    [jnp.sum(dots * slope_u, -1), jnp.sum(dots * slope_v, -1)], axis=-1
  )  # (B, N, heads, V, P, 2)
  grad_offsets = jnp.sum(grad_uv, axis=3)  # (B, N, heads, P, 2)
  grad_reference = jnp.transpose(jnp.sum(grad_uv, axis=(2, 4)), (0, 2, 1, 3))  # (B, V, N, 2)
  return grad_maps, grad_reference, grad_offsets, grad_attention, grad_view


_fused_custom_vjp.defvjp(_fused_fwd, _fused_bwd)


def check_deformable_inputs(name, maps, reference_uv, offsets, attention_weights, view_weights):
  """Shape checks of the deformable sampling ops (``deformable_sample_fused`` and its Pallas twin).

  Returns the five inputs as arrays of the compute dtype, ``promote_types(maps.dtype, float32)``;
  raises ValueError naming ``name``, the argument and the expected shape otherwise.
  """
  maps, reference_uv, offsets = jnp.asarray(maps), jnp.asarray(reference_uv), jnp.asarray(offsets)
  attention_weights, view_weights = jnp.asarray(attention_weights), jnp.asarray(view_weights)
  _check_features(maps, 6, name, "(B, V, heads, H, W, Ch)")
  b, v, heads, height, width, _ = maps.shape
  n = reference_uv.shape[2] if reference_uv.ndim == 4 else -1
  p = offsets.shape[3] if offsets.ndim == 5 else -1
  expected = {
    "reference_uv": (reference_uv, (b, v, n, 2)),
    "offsets": (offsets, (b, n, heads, p, 2)),
    "attention_weights": (attention_weights, (b, n, heads, p)),
    "view_weights": (view_weights, (b, v, n)),
  }
  for arg, (array, shape) in expected.items():
    if tuple(array.shape) != shape:
      raise ValueError(
        f"{name}: {arg} must have shape {shape} (from maps {tuple(maps.shape)}, "
        f"reference_uv {tuple(reference_uv.shape)}, offsets {tuple(offsets.shape)}); got {tuple(array.shape)}"
      )
  if b * v * heads * (height + 1) * (width + 1) >= 2**31:
    raise ValueError(
      f"{name}: B * V * heads * (H + 1) * (W + 1) must be < 2**31 for int32 "
      f"indices; got maps shape {maps.shape}"
    )
  dtype = jnp.promote_types(maps.dtype, jnp.float32)
  return tuple(x.astype(dtype) for x in (maps, reference_uv, offsets, attention_weights, view_weights))


def deformable_sample_fused(
  maps: jax.Array,
  reference_uv: jax.Array,
  offsets: jax.Array,
  attention_weights: jax.Array,
  view_weights: jax.Array,
) -> jax.Array:
  """The weighted sum over views and points of bilinear samples (Eq. 3), as ONE op.

    out[b, n, h] = sum_{v, p} view_weights[b, v, n] * attention_weights[b, n, h, p]
                     * bilinear(maps[b, v, h], reference_uv[b, v, n] + offsets[b, n, h, p])

  with ``bilinear`` = ``bilinear_sample`` (pixel-centre convention, zeros outside). The
  samples are never returned, so they need not exist: corners come from the corner-stacked
  table (``corner_stacked_table``, one 4 Ch-wide row per sample) and are reduced at once.
  Custom VJP (recomputes the geometry and re-gathers the corners; the residuals are the
  inputs): float32 scatter-add for the maps, gather-reduce for every other input. All math
  is float32 (at least; float64 under x64 with float64 inputs).

  Args:
    maps: (B, V, heads, H, W, Ch) value maps, one per batch element, view and head.
    reference_uv: (B, V, N, 2) reference points in map pixels.
    offsets: (B, N, heads, P, 2) sampling offsets in map pixels (shared by the views).
    attention_weights: (B, N, heads, P) weights of the points.
    view_weights: (B, V, N) weights of the views (e.g. valid / count).

  Returns:
    (B, N, heads, Ch) float32 (or wider).
  """
  maps, reference_uv, offsets, attention_weights, view_weights = check_deformable_inputs(
    "deformable_sample_fused", maps, reference_uv, offsets, attention_weights, view_weights
  )
  return _fused_custom_vjp(maps, reference_uv, offsets, attention_weights, view_weights)
