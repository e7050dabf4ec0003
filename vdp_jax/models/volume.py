"""Volumetric representation: voxel queries lifted from images by deformable attention.

Paper Sec. III-A (Eq. 1-3). A fixed X x Y x Z grid of voxels spans the task's bounds r
(Eq. 1, centred: see ``vdp_jax.geometry.voxel_centers``). Every voxel owns a learned query
Q_v (C channels). Its centre is projected into every view (cameras x frames t, t-1) by
Eq. 2, giving a reference point P(v) and a validity mask (in front of the camera, inside
the image). Eq. 3, f(Q_v, F_2d) = DeformAttn(Q_v, P(v), F_2d), is implemented as the
single-scale deformable attention of Deformable DETR (Zhu et al. 2021) inside BEVFormer's
spatial cross-attention (Li et al. 2022):

  per head h and point p:  loc_{v,h,p} = P_view(v) + Delta_{h,p}(Q_v)      (feature pixels)
  per view:  a_view(v) = sum_{h,p} A_{h,p}(Q_v) * bilinear(Value_h, loc_{v,h,p})
  across views:  a(v) = W_out (sum_{views seeing v} a_view(v)) / max(#views seeing v, 1)

and a voxel seen by no view gets exactly zero from the cross-attention (the output
projection's bias is masked too). Offsets Delta and weights A are predicted from the
query (plus a positional encoding) and shared by all views, as in BEVFormer: a voxel
attends to the same pattern around its projection in each view, and the views are averaged.

Design choices (the paper leaves them open):
  * Heads and points: C = 32 in the paper; 4 heads of 8 channels x 4 points (16 samples
    per voxel per view) by default. Deformable DETR's 8 heads x 4 points at d = 256 gives
    32-channel heads; at C = 32 eight heads would be 4 channels each, and every extra head
    adds 2 * points offsets, points weights and a (heads * points)-wide gather index per
    voxel and view, which is where the memory goes at 64,000 voxels (see below).
  * Positional encoding: sinusoidal features of the voxel centre normalised to [0, 1]
    over the bounds (frequencies 2^k * pi, k < num_pos_freqs) followed by a 2-layer MLP,
    added to the query that predicts the offsets and weights in every layer (Deformable
    DETR's ``with_pos_embed``). A learned per-voxel embedding would duplicate the learned
    queries (both are free (X*Y*Z, C) tables); the sinusoidal one gives neighbouring voxels
    related codes from the start, so offsets/weights vary smoothly over space, and it does
    not depend on the grid size.
  * Norm placement: post-norm, x <- LN(x + CrossAttn(x + pos)); x <- LN(x + FFN(x)), as
    in Deformable DETR's and BEVFormer's encoder layers. No dropout (the paper does not
    mention any; the encoder stays deterministic under jit).
  * Offsets are in pixels of the feature map, initialised on Deformable DETR's ring
    (head h points along angle 2 pi h / heads, normalised so the larger component is 1,
    point p at distance scale p + 1), with a zero kernel; attention logits start at zero
    (uniform over points). Offsets, reference points and attention weights are always
    computed in float32: at bf16 a pixel coordinate of ~30 has a resolution of 0.125 px.

Memory (paper config: B = 64, V = 2 views, 40^3 = 64,000 voxels, C = 32, 4 heads x 4
points, 32 x 32 feature maps, float32). The largest intermediate is the gathered corner
rows inside ``bilinear_sample_batched``, (B * V * heads, N, points, 4 corners, C / heads)
= 64 * 2 * 4 * 64000 * 4 * 4 * 8 * 4 B = 16.8 GB where XLA materialises it (where the
gather fuses into the corner sum, the per-sample values (B, V, heads, N, points, C/heads)
= 4.2 GB remain), then the int32 corner indices and their weights (B * V * heads, N,
points, 4) = 2.1 GB each and the sampling locations (B, V, heads, N, points, 2) = 1.0 GB;
the backward pass needs the cotangent of the corners again. Everything else is small:
FFN hidden (B, N, 4C) 2.1 GB, residual stream (B, N, C) 0.5 GB, offsets + weights
(B, N, 3 * heads * points) 0.8 GB, the value map (B, V, h, w, C) 16.8 MB.

On a GPU XLA fuses the gather into its consumers, so the sample tensors never exist in full;
``attention_batch_chunk`` trades a little time for memory and ``remat=True`` pays off only with
num_layers > 1 (figures: BENCHMARKS.md, "Volume encoder memory"). The sampling itself always runs
on float32 value maps (see ``_deformable_attention_core``).

The GT-depth ablation of Table IV (e) uses the same grid: ``unproject_depth`` lifts depth
maps to world points and ``voxel_point_counts`` counts them per voxel.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import flax.linen as nn

import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax import geometry
from vdp_jax.ops import deformable_pallas, sampling

Dtype = Any


def sinusoidal_position_encoding(coords: jax.Array, num_freqs: int) -> jax.Array:
  """Fourier features of normalised coordinates.

  Args:
    coords: (..., D) coordinates, typically in [0, 1].
    num_freqs: number of frequencies 2^k * pi, k = 0 .. num_freqs - 1.

  Returns:
    (..., D * 2 * num_freqs): [sin(2^k pi x_d), cos(2^k pi x_d)] for every d and k,
    ordered (d, k, sin/cos).
  """
  coords = jnp.asarray(coords, jnp.float32)
  freqs = (2.0 ** jnp.arange(num_freqs, dtype=jnp.float32)) * jnp.pi  # (F,)
  angles = coords[..., :, None] * freqs  # (..., D, F)
  features = jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1)  # (..., D, F, 2)
  return features.reshape(coords.shape[:-1] + (-1,))


def ring_offset_init(num_heads: int, num_points: int):
  """Deformable DETR's sampling-offset bias: a ring of directions, one per head.

  Head h points along angle 2 pi h / heads (normalised so that max(|dx|, |dy|) = 1) and
  point p sits at (p + 1) times that vector, in feature pixels.

  Returns:
    A flax initializer for a bias of shape (heads * points * 2,), ordered (head, point, uv).
  """

  def init(key, shape, dtype=jnp.float32):
    del key
    thetas = np.arange(num_heads, dtype=np.float64) * (2.0 * math.pi / num_heads)
    directions = np.stack([np.cos(thetas), np.sin(thetas)], axis=-1)  # (heads, 2)
    directions = directions / np.abs(directions).max(axis=-1, keepdims=True)
    scales = np.arange(1, num_points + 1, dtype=np.float64)  # (points,)
    grid = directions[:, None, :] * scales[None, :, None]  # (heads, points, 2)
    if tuple(shape) != (grid.size,):
      raise ValueError(
        f"ring_offset_init: expected bias shape ({grid.size},) for "
        f"{num_heads} heads x {num_points} points x 2; got {tuple(shape)}"
      )
    return jnp.asarray(grid.reshape(-1), dtype)

  return init


# Sampler formulations of the deformable attention (config volume.sampler).
SAMPLERS = ("gather", "stacked", "fused", "pallas")


def multiview_deformable_attention(
  value: jax.Array,
  reference_uv: jax.Array,
  valid: jax.Array,
  offsets: jax.Array,
  attention_weights: jax.Array,
  batch_chunk: int | None = None,
  sampler: str = "gather",
) -> tuple[jax.Array, jax.Array]:
  """Deformable sampling around each query's reference point, averaged over valid views.

  out[b, n, h] = sum_{v: valid[b, v, n]} sum_p A[b, n, h, p]
                   * bilinear(value[b, v, :, :, h], reference_uv[b, v, n] + offsets[b, n, h, p])
                 / max(#{v: valid[b, v, n]}, 1)

  All heads, points and views are sampled by ONE gather (``bilinear_sample_batched`` over
  B * V * heads maps of C / heads channels), then weighted and reduced by a fused
  multiply-sum.

  With ``batch_chunk = k`` the batch is processed k samples at a time (``lax.map`` over
  chunks, each under ``jax.checkpoint``), so the per-sample intermediates (gathered
  corners, indices, samples) exist for k samples at once in the forward pass and are
  recomputed chunk by chunk in the backward pass: peak memory / (B / k) for about one
  extra forward of this function. The result is the same as unchunked.

  Args:
    value: (B, V, h, w, heads, Ch) value-projected feature maps, split into heads.
    reference_uv: (B, V, N, 2) reference points in feature pixels (pixel-centre convention).
    valid: (B, V, N) bool, whether view v sees query n.
    offsets: (B, N, heads, points, 2) sampling offsets in feature pixels (shared by views).
    attention_weights: (B, N, heads, points) weights (normally softmax over points).
    batch_chunk: samples per chunk, or None to process the whole batch at once.
    sampler: "gather" (``sampling.bilinear_sample_batched``: one gather of the 4 corner
      rows), "stacked" (``sampling.bilinear_sample_batched_stacked``: one 4 Ch-wide row of
      a corner-stacked table, float32 scatter-add in a hand-written backward) or "fused"
      (``sampling.deformable_sample_fused``: sampling and the sum over views and points as
      one op with a hand-written backward; no sample-sized tensor is returned) or "pallas"
      (``deformable_pallas.deformable_sample_pallas``: the same op as Pallas kernels that keep
      the samples on chip; interpret mode on CPU). Same values.

  Returns:
    out: (B, N, heads, Ch) view-averaged attention output (zero where no view is valid),
      float32 or the value dtype if wider.
    seen: (B, N) bool, whether any view is valid.
  """
  if value.ndim != 6:
    raise ValueError(f"value: expected (B, V, h, w, heads, Ch), got {value.shape}")
  b, v, fh, fw, heads, head_dim = value.shape
  if reference_uv.ndim != 4 or tuple(reference_uv.shape[:2]) != (b, v) or reference_uv.shape[-1] != 2:
    raise ValueError(
      f"reference_uv: expected (B, V, N, 2) with (B, V) = {(b, v)} from "
      f"value {tuple(value.shape)}, got {tuple(reference_uv.shape)}"
    )
  n = reference_uv.shape[2]
  if tuple(valid.shape) != (b, v, n):
    raise ValueError(f"valid: expected (B, V, N) = {(b, v, n)}, got {tuple(valid.shape)}")
  if offsets.ndim != 5 or tuple(offsets.shape[:3]) != (b, n, heads) or offsets.shape[-1] != 2:
    raise ValueError(
      f"offsets: expected (B, N, heads, points, 2) with (B, N, heads) = "
      f"{(b, n, heads)}, got {tuple(offsets.shape)}"
    )
  points = offsets.shape[3]
  if tuple(attention_weights.shape) != (b, n, heads, points):
    raise ValueError(
      f"attention_weights: expected (B, N, heads, points) = "
      f"{(b, n, heads, points)}, got {tuple(attention_weights.shape)}"
    )

  if batch_chunk is not None and batch_chunk < 1:
    raise ValueError(f"batch_chunk must be a positive integer or None, got {batch_chunk}")
  if sampler not in SAMPLERS:
    raise ValueError(f"sampler: expected one of {SAMPLERS}, got {sampler!r}")
  args = (value, reference_uv, valid, offsets, attention_weights)
  core = functools.partial(_deformable_attention_core, sampler=sampler)
  if batch_chunk is None or batch_chunk >= b:
    return core(*args)
  num_chunks = b // batch_chunk
  full = num_chunks * batch_chunk
  chunks = tuple(a[:full].reshape((num_chunks, batch_chunk) + a.shape[1:]) for a in args)
  # The loop already keeps XLA from merging the backward recomputation with the forward
  # pass, so checkpoint's CSE barrier is not needed (and costs fusion).
  out, seen = jax.lax.map(jax.checkpoint(lambda xs: core(*xs), prevent_cse=False), chunks)
  out = out.reshape((full,) + out.shape[2:])
  seen = seen.reshape((full,) + seen.shape[2:])
  if full < b:
    rest_out, rest_seen = core(*(a[full:] for a in args))
    out = jnp.concatenate([out, rest_out], axis=0)
    seen = jnp.concatenate([seen, rest_seen], axis=0)
  return out, seen


def _deformable_attention_core(value, reference_uv, valid, offsets, attention_weights, sampler="gather"):
  """``multiview_deformable_attention`` on one (chunk of the) batch, shapes checked."""
  b, v, fh, fw, heads, head_dim = value.shape
  n = reference_uv.shape[2]
  points = offsets.shape[3]
  valid_f = valid.astype(jnp.float32)
  count = jnp.sum(valid_f, axis=1)  # (B, N)
  # The view mask and the 1/count average as one weight per (view, query).
  view_weight = valid_f / jnp.maximum(count, 1.0)[:, None, :]  # (B, V, N)
  if sampler in ("fused", "pallas"):
    # Maps (B, V, heads, h, w, Ch) and one op for sampling + the sum over views and points.
    maps = jnp.transpose(value, (0, 1, 4, 2, 3, 5))
    op = (
      sampling.deformable_sample_fused if sampler == "fused" else deformable_pallas.deformable_sample_pallas
    )
    out = op(maps, reference_uv, offsets, attention_weights, view_weight)
    return out, count > 0
  # One map per (batch, view, head): a free reshape after moving heads before (h, w).
  # The value maps are tiny next to the samples, so the transpose and the float32 cast
  # cost nothing; sampling float32 maps keeps the backward scatter-add in float32, which is
  # exact enough over thousands of samples per pixel and, on GPUs, much faster than a bfloat16
  # one (BENCHMARKS.md, "Volume encoder memory").
  maps = jnp.transpose(value, (0, 1, 4, 2, 3, 5)).reshape(b * v * heads, fh, fw, head_dim)
  maps = maps.astype(jnp.promote_types(maps.dtype, jnp.float32))
  ref = reference_uv.astype(jnp.float32)[:, :, None, :, None, :]  # (B, V, 1, N, 1, 2)
  delta = jnp.transpose(offsets.astype(jnp.float32), (0, 2, 1, 3, 4))[:, None]
  locations = (ref + delta).reshape(b * v * heads, n, points, 2)  # built in this layout
  # Looked up at trace time (not bound at import) so bench/sampling.py can swap formulations.
  sample_fn = (
    sampling.bilinear_sample_batched if sampler == "gather" else sampling.bilinear_sample_batched_stacked
  )
  samples = sample_fn(maps, locations)  # (B*V*heads, N, P, Ch)
  samples = samples.reshape(b, v, heads, n, points, head_dim)

  # Fold the view weights into the point weights, so the whole reduction over (views,
  # points) is one multiply-sum over the samples.
  weights = (
    jnp.transpose(attention_weights.astype(jnp.float32), (0, 2, 1, 3))[:, None]
    * view_weight[:, :, None, :, None]
  )  # (B,V,heads,N,P)
  acc_dtype = jnp.promote_types(samples.dtype, jnp.float32)
  out = jnp.sum(samples.astype(acc_dtype) * weights[..., None], axis=(1, 4))  # (B,heads,N,Ch)
  return jnp.transpose(out, (0, 2, 1, 3)), count > 0


def project_reference_points(
  centers: np.ndarray,
  intrinsics: jax.Array,
  extrinsics: jax.Array,
  image_hw: Sequence[int],
  feature_hw: Sequence[int],
) -> tuple[jax.Array, jax.Array]:
  """Reference points of the voxel centres in every view, in feature pixels (Eq. 2).

  K is for the full (H, W) image; the feature map (h, w) has stride H / h, and with the
  pixel-centre convention (image top-left corner at 0) u_f = u * w / W, v_f = v * h / H
  exactly.

  Args:
    centers: (N, 3) world points.
    intrinsics: (B, V, 3, 3) K for images of size image_hw.
    extrinsics: (B, V, 4, 4) world -> camera.
    image_hw: static (H, W) of the images.
    feature_hw: static (h, w) of the feature maps.

  Returns:
    uv: (B, V, N, 2) float32 feature-pixel coordinates.
    valid: (B, V, N) bool (in front of the camera and inside the image).
  """
  height, width = image_hw
  fh, fw = feature_hw
  uv, _, valid = geometry.project(
    jnp.asarray(centers, jnp.float32),
    intrinsics.astype(jnp.float32)[:, :, None],
    extrinsics.astype(jnp.float32)[:, :, None],
    image_hw,
  )
  scale = jnp.asarray([fw / width, fh / height], jnp.float32)
  return uv * scale, valid


def unproject_depth(
  depth: jax.Array, intrinsics: jax.Array, extrinsics: jax.Array
) -> tuple[jax.Array, jax.Array]:
  """World points of every pixel of a depth map (inverse of Eq. 2; GT-depth ablation, Table IV e).

  Pixel (i, j) has centre (u, v) = (j + 0.5, i + 0.5) and camera-frame depth z (metres, the
  camera z as the renderer writes it, not the ray length). With K = [[fx, s, cx], [0, fy, cy],
  [0, 0, 1]] the camera point is y_c = (v - cy) z / fy, x_c = (u z - s y_c - cx z) / fx, z_c = z,
  and the world point p = R^T (p_c - t) for extrinsics [R | t] (world -> camera). Written as
  elementwise products (no matmul) so GPUs do not run it in TF32, as ``geometry.project``.

  Args:
    depth: (..., H, W) float depth maps; 0, negative or non-finite values mean "no hit".
    intrinsics: (..., 3, 3) K of the (H, W) image.
    extrinsics: (..., 4, 4) world -> camera (OpenCV axes).

  Returns:
    points: (..., H, W, 3) float32 world points (0 where invalid).
    valid: (..., H, W) bool, depth finite and > 0.
  """
  depth = jnp.asarray(depth)
  intrinsics = jnp.asarray(intrinsics, jnp.float32)
  extrinsics = jnp.asarray(extrinsics, jnp.float32)
  if depth.ndim < 2:
    raise ValueError(f"depth: expected (..., H, W), got {tuple(depth.shape)}")
  lead = depth.shape[:-2]
  if tuple(intrinsics.shape) != lead + (3, 3):
    raise ValueError(
      f"intrinsics: expected {lead + (3, 3)} for depth {tuple(depth.shape)}, got {tuple(intrinsics.shape)}"
    )
  if tuple(extrinsics.shape) != lead + (4, 4):
    raise ValueError(
      f"extrinsics: expected {lead + (4, 4)} for depth {tuple(depth.shape)}, got {tuple(extrinsics.shape)}"
    )
  height, width = depth.shape[-2:]
  depth = depth.astype(jnp.float32)
  valid = jnp.isfinite(depth) & (depth > 0)
  z = jnp.where(valid, depth, 0.0)
  u = jnp.arange(width, dtype=jnp.float32)[None, :] + 0.5  # (1, W)
  v = jnp.arange(height, dtype=jnp.float32)[:, None] + 0.5  # (H, 1)
  k = lambda r, c: intrinsics[..., r, c][..., None, None]
  y_c = (v - k(1, 2)) * z / k(1, 1)
  x_c = (u * z - k(0, 1) * y_c - k(0, 2) * z) / k(0, 0)
  cam = jnp.stack([x_c, y_c, z], axis=-1)  # (..., H, W, 3)
  rotation = extrinsics[..., None, None, :3, :3]
  translation = extrinsics[..., None, None, :3, 3]
  # p_j = sum_i R[i, j] (c_i - t_i): R^T without a matmul.
  points = jnp.sum(rotation * (cam - translation)[..., :, None], axis=-2)
  return jnp.where(valid[..., None], points, 0.0), valid


def voxel_point_counts(
  points: jax.Array,
  valid: jax.Array,
  bounds: Sequence[Sequence[float]],
  grid_shape: Sequence[int],
) -> jax.Array:
  """Number of valid points inside each voxel (the occupancy heuristic of Table IV e).

  A point belongs to voxel floor((p - min) / s) (``geometry.world_to_voxel_index``); points
  outside the bounds or not valid are not counted.

  Args:
    points: (B, P, 3) world points.
    valid: (B, P) bool.
    bounds: static ((xmin, ymin, zmin), (xmax, ymax, zmax)).
    grid_shape: static (X, Y, Z).

  Returns:
    (B, X, Y, Z) float32 counts (exact integers up to 2^24 points per voxel).
  """
  points = jnp.asarray(points)
  if points.ndim != 3 or points.shape[-1] != 3:
    raise ValueError(f"points: expected (B, P, 3), got {tuple(points.shape)}")
  if tuple(valid.shape) != tuple(points.shape[:2]):
    raise ValueError(f"valid: expected (B, P) = {tuple(points.shape[:2])}, got {tuple(valid.shape)}")
  grid = tuple(int(n) for n in grid_shape)
  index = jnp.floor(geometry.world_to_voxel_index(points, np.asarray(bounds, np.float64), grid))
  limits = jnp.asarray(grid, index.dtype)
  inside = valid & jnp.all((index >= 0) & (index < limits), axis=-1)
  index = jnp.where(inside[..., None], index, 0).astype(jnp.int32)
  flat = (index[..., 0] * grid[1] + index[..., 1]) * grid[2] + index[..., 2]  # (B, P)
  num_voxels = grid[0] * grid[1] * grid[2]
  counts = jax.vmap(lambda f, w: jnp.bincount(f, weights=w, length=num_voxels))(
    flat, inside.astype(jnp.float32)
  )
  return counts.reshape((points.shape[0],) + grid)


class DeformableCrossAttention(nn.Module):
  """Volume-image deformable cross-attention f(Q_v, F_2d) (Sec. III-A, Eq. 3).

  Value/output projections, offset and weight heads of Deformable DETR's MSDeformAttn
  (single feature level), with BEVFormer's average over the views that see the voxel.

  Attributes:
    channels: C, query and output width; value maps are projected to C.
    num_heads: attention heads; C must be divisible by it.
    num_points: sampling points per head (per view).
    batch_chunk: samples per chunk of the sampling (``multiview_deformable_attention``),
      None for the whole batch at once.
    sampler: sampler formulation, one of ``SAMPLERS`` (``multiview_deformable_attention``).
    dtype: compute dtype of the value/output projections (offsets/weights are float32).
    param_dtype: parameter dtype.
  """

  channels: int = 32
  num_heads: int = 4
  num_points: int = 4
  batch_chunk: int | None = None
  sampler: str = "gather"
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(
    self, query: jax.Array, features: jax.Array, reference_uv: jax.Array, valid: jax.Array
  ) -> jax.Array:
    """Cross-attends every voxel query to the views that see it.

    Args:
      query: (B, N, C) queries (content + positional encoding).
      features: (B, V, h, w, C_in) image feature maps, channel-last.
      reference_uv: (B, V, N, 2) reference points in feature pixels.
      valid: (B, V, N) bool, whether the reference point is valid in that view.

    Returns:
      (B, N, C) attention output, exactly 0 for queries no view sees.
    """
    if self.channels % self.num_heads:
      raise ValueError(f"channels ({self.channels}) must be divisible by num_heads ({self.num_heads})")
    b, n, _ = query.shape
    _, v, fh, fw, _ = features.shape
    heads, points = self.num_heads, self.num_points
    dense = lambda feats, name, **kw: nn.Dense(feats, name=name, param_dtype=self.param_dtype, **kw)

    value = dense(
      self.channels, "value_proj", dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform()
    )(features)
    value = value.reshape(b, v, fh, fw, heads, self.channels // heads)
    query32 = query.astype(jnp.float32)
    offsets = dense(
      heads * points * 2,
      "sampling_offsets",
      dtype=jnp.float32,
      kernel_init=nn.initializers.zeros,
      bias_init=ring_offset_init(heads, points),
    )(query32)
    offsets = offsets.reshape(b, n, heads, points, 2)
    logits = dense(heads * points, "attention_weights", dtype=jnp.float32, kernel_init=nn.initializers.zeros)(
      query32
    )
    weights = jax.nn.softmax(logits.reshape(b, n, heads, points), axis=-1)

    out, seen = multiview_deformable_attention(
      value, reference_uv, valid, offsets, weights, batch_chunk=self.batch_chunk, sampler=self.sampler
    )
    out = out.reshape(b, n, self.channels).astype(self.dtype)
    # Projecting the view average equals averaging per-view projections (linear) at 1/V
    # of the cost; masking afterwards keeps the bias off voxels no view sees.
    out = dense(self.channels, "output_proj", dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform())(
      out
    )
    return out * seen[..., None].astype(out.dtype)


class VolumeEncoderLayer(nn.Module):
  """One post-norm encoder layer: deformable cross-attention then FFN (Sec. III-A).

  x <- LN(x + CrossAttn(x + pos));  x <- LN(x + W2 GELU(W1 x)).
  """

  channels: int = 32
  num_heads: int = 4
  num_points: int = 4
  ffn_dim: int = 128
  batch_chunk: int | None = None
  sampler: str = "gather"
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(
    self, x: jax.Array, pos: jax.Array, features: jax.Array, reference_uv: jax.Array, valid: jax.Array
  ) -> jax.Array:
    """Updates the voxel queries.

    Args:
      x: (B, N, C) voxel queries.
      pos: (N, C) positional encoding of the voxel centres.
      features: (B, V, h, w, C_in) image feature maps.
      reference_uv: (B, V, N, 2) feature-pixel reference points.
      valid: (B, V, N) bool.

    Returns:
      (B, N, C) updated queries.
    """
    attn = DeformableCrossAttention(
      channels=self.channels,
      num_heads=self.num_heads,
      num_points=self.num_points,
      batch_chunk=self.batch_chunk,
      sampler=self.sampler,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="cross_attention",
    )(x + pos.astype(x.dtype), features, reference_uv, valid)
    norm = lambda name: nn.LayerNorm(dtype=self.dtype, param_dtype=self.param_dtype, name=name)
    x = norm("norm_attention")(x + attn)
    hidden = nn.Dense(self.ffn_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="ffn_in")(x)
    hidden = nn.Dense(self.channels, dtype=self.dtype, param_dtype=self.param_dtype, name="ffn_out")(
      nn.gelu(hidden)
    )
    return norm("norm_ffn")(x + hidden)


class VolumeEncoder(nn.Module):
  """Image features -> volumetric features F3d (Sec. III-A, Eq. 1-3).

  Learned voxel queries Q (X*Y*Z, C) plus a positional encoding of the voxel centres go
  through ``num_layers`` post-norm layers of deformable volume-image cross-attention and
  FFN; the output of layer l is the query of layer l + 1. See the module docstring for the
  attention, the defaults and the memory at paper size.

  Attributes:
    grid_shape: (X, Y, Z) voxels per axis (40^3 in the paper).
    bounds: ((xmin, ymin, zmin), (xmax, ymax, zmax)) volume bounds r, metres, world frame.
    channels: C, voxel feature width (32 in the paper).
    num_heads: deformable-attention heads (default 4, heads of C / 4 channels).
    num_points: sampling points per head and view (default 4, as Deformable DETR).
    num_layers: stacked encoder layers (default 1; the paper does not say).
    ffn_dim: FFN hidden width; None means 4 * channels.
    num_pos_freqs: frequencies of the sinusoidal positional encoding (default 6: the
      finest period is 1/32 of the bounds, about one voxel pair at 40 voxels).
    remat: recompute each layer in the backward pass (``nn.remat``) to save memory.
    attention_batch_chunk: sample the cross-attention this many batch elements at a
      time (``multiview_deformable_attention``), None for all at once. Bounds the
      largest intermediates (module docstring) by the chunk instead of the batch.
    sampler: formulation of the deformable sampling, one of ``SAMPLERS`` (same values;
      ``multiview_deformable_attention``).
    dtype: compute dtype (value/output projections, FFN, norms).
    param_dtype: parameter dtype.
  """

  grid_shape: tuple[int, int, int]
  bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
  channels: int = 32
  num_heads: int = 4
  num_points: int = 4
  num_layers: int = 1
  ffn_dim: int | None = None
  num_pos_freqs: int = 6
  remat: bool = False
  attention_batch_chunk: int | None = None
  sampler: str = "gather"
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(
    self, features: jax.Array, intrinsics: jax.Array, extrinsics: jax.Array, image_hw: Sequence[int]
  ) -> jax.Array:
    """Lifts multi-view image features into the voxel volume.

    Args:
      features: (B, V, h, w, C_in) channel-last feature maps, V = frames * cameras views,
        at stride H / h of the images.
      intrinsics: (B, V, 3, 3) K for the full (H, W) image of each view.
      extrinsics: (B, V, 4, 4) world -> camera (OpenCV axes) of each view.
      image_hw: static (H, W) of the images the intrinsics refer to.

    Returns:
      F3d: (B, X, Y, Z, C) volumetric features, in ``dtype``.
    """
    features = jnp.asarray(features)
    intrinsics = jnp.asarray(intrinsics)
    extrinsics = jnp.asarray(extrinsics)
    if features.ndim != 5:
      raise ValueError(f"features: expected (B, V, h, w, C), got {tuple(features.shape)}")
    b, v, fh, fw, _ = features.shape
    for name, array, tail in (("intrinsics", intrinsics, (3, 3)), ("extrinsics", extrinsics, (4, 4))):
      want = (b, v) + tail
      if tuple(array.shape) != want:
        raise ValueError(f"{name}: expected (B, V, {tail[0]}, {tail[1]}) = {want}, got {tuple(array.shape)}")
    try:
      height, width = (int(s) for s in image_hw)
    except (TypeError, ValueError):
      raise ValueError(f"image_hw: expected two positive integers (H, W), got {image_hw!r}") from None
    if height < 1 or width < 1:
      raise ValueError(f"image_hw: expected two positive integers (H, W), got {image_hw!r}")
    if self.channels % self.num_heads:
      raise ValueError(f"channels ({self.channels}) must be divisible by num_heads ({self.num_heads})")

    bounds = geometry.check_bounds(self.bounds)
    centers = geometry.voxel_centers(bounds, grid_shape=tuple(self.grid_shape))
    gx, gy, gz = centers.shape[:3]
    num_voxels = gx * gy * gz
    centers = centers.reshape(num_voxels, 3)
    normalized = (centers.astype(np.float64) - bounds[0]) / (bounds[1] - bounds[0])

    pos = sinusoidal_position_encoding(jnp.asarray(normalized, jnp.float32), self.num_pos_freqs)
    pos = nn.Dense(self.channels, dtype=self.dtype, param_dtype=self.param_dtype, name="pos_mlp_in")(pos)
    pos = nn.Dense(self.channels, dtype=self.dtype, param_dtype=self.param_dtype, name="pos_mlp_out")(
      nn.gelu(pos)
    )  # (N, C)

    queries = self.param(
      "voxel_queries", nn.initializers.normal(1.0), (num_voxels, self.channels), self.param_dtype
    )
    x = jnp.broadcast_to(queries.astype(self.dtype), (b, num_voxels, self.channels))

    reference_uv, valid = project_reference_points(centers, intrinsics, extrinsics, (height, width), (fh, fw))

    layer_cls = nn.remat(VolumeEncoderLayer) if self.remat else VolumeEncoderLayer
    ffn_dim = self.ffn_dim if self.ffn_dim is not None else 4 * self.channels
    for layer in range(self.num_layers):
      x = layer_cls(
        channels=self.channels,
        num_heads=self.num_heads,
        num_points=self.num_points,
        ffn_dim=ffn_dim,
        batch_chunk=self.attention_batch_chunk,
        sampler=self.sampler,
        dtype=self.dtype,
        param_dtype=self.param_dtype,
        name=f"layer_{layer}",
      )(x, pos, features, reference_uv, valid)
    return x.reshape(b, gx, gy, gz, self.channels)
