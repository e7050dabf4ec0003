"""Spatial token generation and its auxiliary proprioceptive supervision (paper Sec. III-B).

``SpatialTokenLearner`` compresses the volume F3d (X, Y, Z, C) into N spatial tokens, as in
TokenLearner (Ryoo et al. 2021) but in 3D and goal-aware: the text token is broadcast to
every voxel and concatenated (F^g_3d, 2C channels), 3D convolutions map it to N logit maps,
a softmax over the X*Y*Z voxels turns each map into weights W_n (a categorical
distribution over voxels), and token n = sum_v W_n[v] F3d[v] (N x C), then an MLP projects
the tokens to the decoder width.

The auxiliary supervision (last paragraph of Sec. III-B) comes from proprioception only:
the data pipeline finds where the gripper opens/closes in an episode
(``vdp_jax.data.transforms.gripper_change_points``, host side, once per episode) and pads them
to a fixed K, ``proprio_mask`` marks the
voxels within a radius of the end effector and of those points, and ``aux_bce_loss`` is a
class-balanced BCE between the mask and the probability that some token selects a voxel.
The paper says only "a binary cross-entropy loss encourages high weights in these regions
and low weights elsewhere"; the exact formulation below is ours (see ``aux_bce_loss``).

Ablations of Table IV reuse these parts (vdp_jax/presets.py ``ablation``): (b) the same
learner over the views' 2D feature maps (``conv_rank=2``) with the mask projected into the
views (``proprio_mask_image``); (c, d, e) ``VoxelTokenSelector`` (random voxels, a coarse
average-pooled grid, the voxels richest in ground-truth depth points); (h)
``ConvVolumeToken`` (strided 3D convolutions to one token). Every token source ends in the
same token MLP (``project_tokens``).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax import geometry
from vdp_jax.ops import token_pooling

Dtype = Any

POOLING_IMPLS = ("xla", "pallas")
# Formulations of the learner's 3D convolutions (``StackedConv3D``); same parameters, same values.
CONV3D_IMPLS = ("xla", "stacked2d")
# log(1 - p) is clipped to <= -_LOG_NOT_MIN_GAP inside log(-expm1(.)) so that a voxel with
# all weights exactly 0 gives log p = log(1e-20) ~ -46 instead of -inf.
_LOG_NOT_MIN_GAP = 1e-20


def project_tokens(pooled: jax.Array, out_dim: int, dtype: Dtype, param_dtype: Dtype) -> jax.Array:
  """The token MLP ``Dense(out_dim) -> GELU -> Dense(out_dim)`` (submodules 'mlp_in', 'mlp_out').

  Shared by every token source (learned, selected, pooled, convolved) so that the ablations
  differ only in how the C-dim features are chosen. Call it inside a compact ``__call__``:
  the Dense layers become submodules of the calling module.

  Args:
    pooled: (B, M, C) token features.
    out_dim: output width (the decoder width).

  Returns:
    (B, M, out_dim) in ``dtype``.
  """
  tokens = nn.Dense(out_dim, dtype=dtype, param_dtype=param_dtype, name="mlp_in")(pooled.astype(dtype))
  return nn.Dense(out_dim, dtype=dtype, param_dtype=param_dtype, name="mlp_out")(nn.gelu(tokens))


class StackedConv3D(nn.Module):
  """A stride-1, SAME-padded 3D convolution computed as one 2D convolution; ``nn.Conv``'s parameters.

  out[b, x, y, z] = sum_{i, j, l} in_pad[b, x + i, y + j, z + l] @ kernel[i, j, l] + bias, which is
  a 2D convolution over (Y, Z) of the input with its k X-neighbours stacked on the channel axis
  (k * Cin channels), on the B * X slices as a batch. XLA:CPU runs 2D convolutions through its
  fast kernels and 3D ones through a generic loop, so on a CPU this form of the token learner's
  convolutions takes about a quarter of the time for the same values (BENCHMARKS.md, "Quickstart
  train step"); it holds a k-times-wider copy of the input, so GPUs keep the native 3D op.

  The parameters are those of ``nn.Conv(features, (k, k, k))`` under the same name ('kernel'
  (k, k, k, Cin, Cout) with LeCun-normal init, 'bias' (Cout,) zeros), so a checkpoint serves
  either formulation.

  Attributes:
    features: Cout.
    kernel_size: k, the cubic kernel size.
    dtype: compute dtype (inputs, kernel and bias are cast to it, as ``nn.Conv`` does).
    param_dtype: parameter dtype.
  """

  features: int
  kernel_size: int
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """(B, X, Y, Z, Cin) -> (B, X, Y, Z, Cout)."""
    if x.ndim != 5:
      raise ValueError(f"StackedConv3D: expected (B, X, Y, Z, C), got {tuple(x.shape)}")
    k = self.kernel_size
    b, gx, gy, gz, cin = x.shape
    kernel = self.param(
      "kernel", nn.initializers.lecun_normal(), (k, k, k, cin, self.features), self.param_dtype
    )
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), self.param_dtype)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    # SAME padding of XLA: k - 1 in total, the smaller half before.
    before = (k - 1) // 2
    padded = jnp.pad(x, ((0, 0), (before, k - 1 - before), (0, 0), (0, 0), (0, 0)))
    stacked = jnp.concatenate([padded[:, i : i + gx] for i in range(k)], axis=-1)  # (B, X, Y, Z, k Cin)
    # kernel[i, j, l, c] -> kernel2d[j, l, i * Cin + c], the stacking order above.
    kernel2d = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(k, k, k * cin, self.features)
    out = jax.lax.conv_general_dilated(
      stacked.reshape(b * gx, gy, gz, k * cin),
      kernel2d,
      window_strides=(1, 1),
      padding="SAME",
      dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )  # (B X, Y, Z, Cout)
    return out.reshape(b, gx, gy, gz, self.features) + bias


class SpatialTokenLearner(nn.Module):
  """Goal-aware volume -> N spatial tokens and their voxel weights (Sec. III-B).

  The same module serves the image-representation ablation (Table IV b): with
  ``conv_rank = 2`` the input is the stack of 2D feature maps (B, V, h, w, C) of all views,
  the convolutions are 2D (each view convolved on its own, views act as a batch axis), and
  the softmax runs over all V * h * w pixels, so a token may gather evidence from any view,
  as a volume token gathers from any voxel. In general the input is (B, *S, C); the last
  ``conv_rank`` axes of S are convolved and every axis of S is part of the softmax. GroupNorm
  statistics cover all of S (every view of a sample), the 2D counterpart of normalising over
  the whole volume.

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
    logit_kernel: cubic kernel size of the last convolution (the N logits); None: ``kernel``.
      The paper gives no kernel sizes. At N = 200 and 64,000 voxels a 3^3 logit head is 44 of
      the model's 74.5 forward GFLOP per sample (BENCHMARKS.md); 1 needs 27x fewer FLOPs.
    norm_groups: GroupNorm groups; must divide ``hidden``.
    conv_rank: spatial rank of the convolutions: 3 for the volume (B, X, Y, Z, C), 2 for
      the views' feature maps (B, V, h, w, C) of the image-representation ablation.
    pooling: "xla" (the softmax weights are materialised and returned) or "pallas" (the
      streamed kernels of ``vdp_jax.ops.token_pooling``: no (B, N, V) float32 weights exist, and
      only the per-voxel ``log_not_picked`` the auxiliary BCE needs is returned). Same values.
    coverage: with "pallas", also compute ``log_not_picked`` (needed only by the auxiliary loss).
    conv3d: formulation of the 3D convolutions (conv_rank 3): "xla" (``nn.Conv``) or "stacked2d"
      (``StackedConv3D``, about 4x faster on CPUs). Same parameters, same values.
    dtype: compute dtype of the convolutions and MLP; the softmax and the weighted sum
      over voxels are float32.
    param_dtype: parameter dtype.
  """

  num_tokens: int
  out_dim: int
  hidden: int = 64
  num_conv_layers: int = 2
  kernel: int = 3
  logit_kernel: int | None = None
  norm_groups: int = 8
  conv_rank: int = 3
  pooling: str = "xla"
  coverage: bool = True
  conv3d: str = "xla"
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, f3d: jax.Array, text: jax.Array) -> tuple[jax.Array, Any, Any]:
    """Computes spatial tokens.

    Args:
      f3d: (B, X, Y, Z, C) volumetric features (conv_rank 3), or more generally (B, *S, C)
        with the last conv_rank axes of S convolved, e.g. (B, V, h, w, C) image features
        of V views for conv_rank 2.
      text: (B, C_text) text embedding; projected to C by a Dense layer if C_text != C.

    Returns:
      tokens: (B, N, out_dim) spatial tokens after the MLP (``dtype``). The pooled tokens
        before the MLP, (B, N, C) float32, are sown as intermediates/'pooled_tokens'.
      weights: (B, N, X, Y, Z) float32 (generally (B, N, *S)), each token's softmax over the
        voxels (pixels of all views) (sums to 1); None with pooling "pallas".
      log_not_picked: None with pooling "xla" (``aux_bce_loss`` takes the weights); with "pallas"
        and ``coverage``, (B, X, Y, Z) float32 (generally (B, *S)) log(1 - p_v) of ``aux_bce_loss``.
    """
    f3d = jnp.asarray(f3d)
    text = jnp.asarray(text)
    if self.conv_rank < 1:
      raise ValueError(f"conv_rank must be >= 1, got {self.conv_rank}")
    if self.conv_rank == 3 and f3d.ndim != 5:
      raise ValueError(f"f3d: expected (B, X, Y, Z, C), got {tuple(f3d.shape)}")
    if f3d.ndim < 2 + self.conv_rank:
      raise ValueError(
        f"f3d: expected (B, *S, C) with at least conv_rank = {self.conv_rank} spatial axes "
        f"(e.g. (B, V, h, w, C) for 2), got {tuple(f3d.shape)}"
      )
    b, spatial, channels = f3d.shape[0], tuple(f3d.shape[1:-1]), f3d.shape[-1]
    if text.ndim != 2 or text.shape[0] != b:
      raise ValueError(f"text: expected (B, C_text) with B = {b}, got {tuple(text.shape)}")
    if self.num_conv_layers < 1:
      raise ValueError(f"num_conv_layers must be >= 1, got {self.num_conv_layers}")
    if self.pooling not in POOLING_IMPLS:
      raise ValueError(f"pooling: expected one of {POOLING_IMPLS}, got {self.pooling!r}")
    if self.conv3d not in CONV3D_IMPLS:
      raise ValueError(f"conv3d: expected one of {CONV3D_IMPLS}, got {self.conv3d!r}")
    if self.num_conv_layers > 1 and self.hidden % self.norm_groups:
      raise ValueError(f"hidden ({self.hidden}) must be divisible by norm_groups ({self.norm_groups})")
    num_voxels = math.prod(spatial)

    if text.shape[-1] != channels:
      text = nn.Dense(channels, dtype=self.dtype, param_dtype=self.param_dtype, name="text_proj")(text)
    text_b = text.astype(self.dtype).reshape((b,) + (1,) * len(spatial) + (channels,))
    text_volume = jnp.broadcast_to(text_b, f3d.shape)
    x = jnp.concatenate([f3d.astype(self.dtype), text_volume], axis=-1)  # F^g_3d (2C)

    # flax's Conv treats every axis before the last conv_rank spatial ones as a batch axis.
    def conv(feats, name, kernel=self.kernel):
      if self.conv_rank == 3 and self.conv3d == "stacked2d":
        return StackedConv3D(feats, kernel, dtype=self.dtype, param_dtype=self.param_dtype, name=name)
      return nn.Conv(
        feats, (kernel,) * self.conv_rank, padding="SAME", dtype=self.dtype, param_dtype=self.param_dtype, name=name
      )

    for layer in range(self.num_conv_layers - 1):
      x = conv(self.hidden, f"conv_{layer}")(x)
      x = nn.GroupNorm(
        num_groups=self.norm_groups, dtype=self.dtype, param_dtype=self.param_dtype, name=f"norm_{layer}"
      )(x)
      x = nn.gelu(x)
    logit_kernel = self.kernel if self.logit_kernel is None else self.logit_kernel
    logits = conv(self.num_tokens, f"conv_{self.num_conv_layers - 1}", logit_kernel)(x)  # (B, *S, N)

    # Softmax over voxels in float32: at 64,000 voxels a weight is ~1.6e-5 on average,
    # below bf16's resolution near the typical max. Token-major (B, N, V): on GPUs XLA runs
    # the 3D convolution in cuDNN's channel-major layout, so this view of its output is free,
    # the softmax reduces over the contiguous axis, and the returned weights need no
    # transpose (a voxel-major (B, V, N) softmax needs ~15 GB of transposes per paper-size step;
    # BENCHMARKS.md, "Where the train step's bytes go").
    logits = jnp.transpose(logits.reshape(b, num_voxels, self.num_tokens), (0, 2, 1))
    voxel_features = f3d.reshape(b, num_voxels, channels)
    weights = log_not = None
    if self.pooling == "xla":
      weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)  # (B, N, V)
      pooled = jnp.einsum(
        "bnv,bvc->bnc", weights, voxel_features.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST
      )
      weights = weights.reshape((b, self.num_tokens) + spatial)
    elif self.coverage:
      pooled, log_not = token_pooling.softmax_pool_coverage(logits, voxel_features)  # (B, N, C), (B, V)
      log_not = log_not.reshape((b,) + spatial)
    else:
      pooled = token_pooling.softmax_pool(logits, voxel_features)  # (B, N, C)
    self.sow("intermediates", "pooled_tokens", pooled)
    tokens = project_tokens(pooled, self.out_dim, self.dtype, self.param_dtype)
    return tokens, weights, log_not


# ------------------------------------------------------- token-selection ablations


def random_voxel_indices(num_voxels: int, num_tokens: int, seed: int) -> np.ndarray:
  """N distinct voxel indices drawn uniformly without replacement (Table IV c), sorted.

  The paper says only "randomly samples N tokens from the volume"; a set fixed per model (not
  redrawn every step) gives each token slot one meaning for the decoder, as a learned token has,
  so the ablation isolates *where* the tokens come from. Drawn once on the host from numpy's
  PCG64 ``default_rng(seed)``, the set is a constant of the configuration (seed in
  ``config.ablation.random_seed``) that training, evaluation and a restored checkpoint share,
  not a parameter; sorting puts the tokens in the grid's raster order.

  Args:
    num_voxels: X * Y * Z.
    num_tokens: N <= num_voxels.
    seed: integer seed.

  Returns:
    (N,) int32 flat indices into the (X, Y, Z) grid (C order).
  """
  if not 1 <= num_tokens <= num_voxels:
    raise ValueError(f"num_tokens: expected 1 <= N <= {num_voxels} voxels, got {num_tokens}")
  chosen = np.random.default_rng(seed).choice(num_voxels, size=num_tokens, replace=False)
  return np.sort(chosen).astype(np.int32)


def check_coarse_grid(grid_shape: Sequence[int], coarse_grid: Sequence[int]) -> tuple[int, int, int]:
  """(X/cx, Y/cy, Z/cz) block size; ValueError unless every coarse axis divides its grid axis."""
  grid, coarse = tuple(int(n) for n in grid_shape), tuple(int(n) for n in coarse_grid)
  if len(coarse) != 3 or any(n < 1 for n in coarse) or any(g % n for g, n in zip(grid, coarse)):
    raise ValueError(
      f"coarse_grid: expected three positive integers dividing grid_shape {grid} (e.g. 10 for 40), "
      f"got {tuple(coarse_grid)}"
    )
  return tuple(g // n for g, n in zip(grid, coarse))


def coarse_pool(f3d: jax.Array, coarse_grid: Sequence[int]) -> jax.Array:
  """Average-pools the volume onto a coarser grid (Table IV d, "All" at 10^3).

  out[b, i, j, k] = mean of f3d[b, i*sx:(i+1)*sx, j*sy:(j+1)*sy, k*sz:(k+1)*sz] with
  (sx, sy, sz) = grid / coarse_grid, so coarse voxel (i, j, k) is exactly the union of the
  fine voxels it covers (Eq. 1 with s' = s * (sx, sy, sz)).

  Args:
    f3d: (B, X, Y, Z, C).
    coarse_grid: (cx, cy, cz), each dividing its axis.

  Returns:
    (B, cx, cy, cz, C) float32.
  """
  if f3d.ndim != 5:
    raise ValueError(f"f3d: expected (B, X, Y, Z, C), got {tuple(f3d.shape)}")
  b, gx, gy, gz, c = f3d.shape
  sx, sy, sz = check_coarse_grid((gx, gy, gz), coarse_grid)
  cx, cy, cz = gx // sx, gy // sy, gz // sz
  blocks = f3d.astype(jnp.float32).reshape(b, cx, sx, cy, sy, cz, sz, c)
  return jnp.mean(blocks, axis=(2, 4, 6))


def top_count_indices(counts: jax.Array, num_tokens: int) -> jax.Array:
  """Flat indices of the N voxels with the most points (Table IV e), most points first.

  ``lax.top_k`` breaks ties by the lower index, so with fewer than N occupied voxels the
  rest of the selection is the first empty voxels in raster order (a deterministic filler).

  Args:
    counts: (B, X, Y, Z) points per voxel (``volume.voxel_point_counts``).
    num_tokens: N <= X * Y * Z.

  Returns:
    (B, N) int32 flat indices (C order).
  """
  if counts.ndim != 4:
    raise ValueError(f"counts: expected (B, X, Y, Z), got {tuple(counts.shape)}")
  flat = counts.reshape(counts.shape[0], -1)
  if not 1 <= num_tokens <= flat.shape[1]:
    raise ValueError(f"num_tokens: expected 1 <= N <= {flat.shape[1]} voxels, got {num_tokens}")
  _, indices = jax.lax.top_k(jax.lax.stop_gradient(flat.astype(jnp.float32)), num_tokens)
  return indices.astype(jnp.int32)


def gather_voxels(f3d: jax.Array, indices: jax.Array) -> jax.Array:
  """Voxel features at flat indices: (B, X, Y, Z, C), (B, M) or (M,) int -> (B, M, C)."""
  b, c = f3d.shape[0], f3d.shape[-1]
  flat = f3d.reshape(b, -1, c)
  indices = jnp.broadcast_to(jnp.asarray(indices, jnp.int32), (b,) + jnp.shape(indices)[-1:])
  return jnp.take_along_axis(flat, indices[..., None], axis=1)


class VoxelTokenSelector(nn.Module):
  """Spatial tokens from a fixed rule instead of learned weights (Table IV c, d, e).

    "random": the features of N voxels drawn once from ``seed`` (``random_voxel_indices``);
    "coarse": every voxel of the volume average-pooled to ``coarse_grid`` (``coarse_pool``),
              prod(coarse_grid) tokens (1000 at 10^3);
    "depth":  the features of the N voxels holding the most ground-truth depth points
              (``top_count_indices`` on counts from ``volume.voxel_point_counts``).

  The chosen C-dim features go through the same token MLP as the learned tokens
  (``project_tokens``). There are no token weights, so no auxiliary BCE applies (the rule is
  not trained). Each voxel feature already carries its place in the grid (the volume's learned
  per-voxel queries and positional encoding, ``VolumeEncoder``), so no extra position is added.

  Attributes:
    mode: "random" | "coarse" | "depth".
    num_tokens: N for "random" and "depth".
    out_dim: token width (decoder width).
    coarse_grid: (cx, cy, cz) for "coarse".
    seed: seed of the random voxel set for "random".
  """

  mode: str
  num_tokens: int
  out_dim: int
  coarse_grid: tuple[int, int, int] = (10, 10, 10)
  seed: int = 0
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, f3d: jax.Array, counts: jax.Array | None = None) -> jax.Array:
    """Selects and projects voxel tokens.

    Args:
      f3d: (B, X, Y, Z, C) volumetric features.
      counts: (B, X, Y, Z) points per voxel; required for mode "depth", unused otherwise.

    Returns:
      (B, M, out_dim) tokens, M = N ("random", "depth") or prod(coarse_grid) ("coarse").
      The features before the MLP, (B, M, C) float32, are sown as
      intermediates/'pooled_tokens' and, for "random" / "depth", the flat voxel indices
      (B, M) as intermediates/'voxel_indices'.
    """
    f3d = jnp.asarray(f3d)
    if f3d.ndim != 5:
      raise ValueError(f"f3d: expected (B, X, Y, Z, C), got {tuple(f3d.shape)}")
    b, gx, gy, gz, c = f3d.shape
    if self.mode == "coarse":
      pooled = coarse_pool(f3d, self.coarse_grid).reshape(b, -1, c)
    elif self.mode in ("random", "depth"):
      if self.mode == "random":
        indices = jnp.broadcast_to(
          jnp.asarray(random_voxel_indices(gx * gy * gz, self.num_tokens, self.seed)), (b, self.num_tokens)
        )
      else:
        if counts is None or tuple(counts.shape) != (b, gx, gy, gz):
          raise ValueError(
            f"counts: mode 'depth' needs (B, X, Y, Z) = {(b, gx, gy, gz)} point counts, got "
            f"{None if counts is None else tuple(counts.shape)}"
          )
        indices = top_count_indices(counts, self.num_tokens)
      self.sow("intermediates", "voxel_indices", indices)
      pooled = gather_voxels(f3d.astype(jnp.float32), indices)
    else:
      raise ValueError(f"mode: expected 'random', 'coarse' or 'depth', got {self.mode!r}")
    self.sow("intermediates", "pooled_tokens", pooled)
    return project_tokens(pooled, self.out_dim, self.dtype, self.param_dtype)


def conv_token_layers(grid_shape: Sequence[int]) -> int:
  """Strided convolutions of ``ConvVolumeToken``: ceil(log2(max axis)) - 2, at least 1.

  Each stride-2 SAME convolution halves the grid (rounding up), so the largest axis ends with 3
  or 4 cells before the global pool: 40 -> 20 -> 10 -> 5 -> 3 (4 layers) at paper size, 6 -> 3
  (1 layer) for the tiny grid.
  """
  return max(1, math.ceil(math.log2(max(int(n) for n in grid_shape))) - 2)


class ConvVolumeToken(nn.Module):
  """3D convolutions compress the volume into one token (Table IV h, "Conv").

  ``num_layers`` (default ``conv_token_layers``) stride-2 3x3x3 convolutions, each followed by
  GroupNorm and GELU, with channels doubling from 2C and capped at ``out_dim``; then a global
  average pool over the remaining cells and the token MLP (``project_tokens``). The paper says
  only "a sequence of convolution layers"; strided convolutions with a final global pool are
  the standard 3D-CNN encoder, and doubling the width while each layer divides the cell count
  by 8 keeps the later layers cheap and ends at the decoder width.
  The input is F3d alone, as the paper words it ("process the volumetric features"); text and
  proprioception join the single conditioning token in the policy (``VolumeDPEncoder``).

  Attributes:
    out_dim: token width (decoder width).
    num_layers: strided convolutions; None: ``conv_token_layers`` of the grid.
    kernel: cubic kernel size.
    norm_groups: GroupNorm groups (reduced to a divisor of the channels where needed).
  """

  out_dim: int
  num_layers: int | None = None
  kernel: int = 3
  norm_groups: int = 8
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, f3d: jax.Array) -> jax.Array:
    """(B, X, Y, Z, C) volumetric features -> (B, 1, out_dim) one token (``dtype``)."""
    f3d = jnp.asarray(f3d)
    if f3d.ndim != 5:
      raise ValueError(f"f3d: expected (B, X, Y, Z, C), got {tuple(f3d.shape)}")
    channels = f3d.shape[-1]
    num_layers = self.num_layers if self.num_layers is not None else conv_token_layers(f3d.shape[1:4])
    if num_layers < 1:
      raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    x = f3d.astype(self.dtype)
    for layer in range(num_layers):
      width = min(channels * 2 ** (layer + 1), max(self.out_dim, channels))
      x = nn.Conv(
        width,
        (self.kernel,) * 3,
        strides=2,
        padding="SAME",
        dtype=self.dtype,
        param_dtype=self.param_dtype,
        name=f"conv_{layer}",
      )(x)
      x = nn.GroupNorm(
        num_groups=math.gcd(self.norm_groups, width),
        dtype=self.dtype,
        param_dtype=self.param_dtype,
        name=f"norm_{layer}",
      )(x)
      x = nn.gelu(x)
    pooled = jnp.mean(x.astype(jnp.float32), axis=(1, 2, 3))[:, None]  # (B, 1, width)
    self.sow("intermediates", "pooled_tokens", pooled)
    return project_tokens(pooled, self.out_dim, self.dtype, self.param_dtype)


# --------------------------------------------------------------------- auxiliary mask


def tool_point(states: jax.Array, offset) -> jax.Array:
  """World position of a point fixed in the end-effector frame: eef + R(axis-angle) @ offset.

  For a tool held rigidly (the peg of Poke Cube, the hook of Hook Cube) the tool's working end
  is such a point, so it is known from proprioception and the tool's geometry alone. Rodrigues'
  formula R v = v cos t + (k x v) sin t + k (k . v)(1 - cos t), axis k, angle t = |axis-angle|.

  Args:
    states: (B, 8) eef position (3), axis-angle (3), gripper qpos (2).
    offset: (3,) metres in the end-effector frame.

  Returns:
    (B, 3) float32.
  """
  states = jnp.asarray(states, jnp.float32)
  if states.ndim != 2 or states.shape[-1] != 8:
    raise ValueError(
      f"states: expected (B, 8) = eef pos, axis-angle, gripper qpos, got {tuple(states.shape)}"
    )
  offset = jnp.asarray(offset, jnp.float32)
  if offset.shape != (3,):
    raise ValueError(f"tool offset: expected (x, y, z) metres in the end-effector frame, got {offset.shape}")
  aa = states[:, 3:6]
  angle = jnp.linalg.norm(aa, axis=-1, keepdims=True)  # (B, 1)
  axis = aa / jnp.where(angle > 1e-12, angle, 1.0)  # any unit axis is right at angle 0
  v = jnp.broadcast_to(offset, aa.shape)
  cos, sin = jnp.cos(angle), jnp.sin(angle)
  rotated = v * cos + jnp.cross(axis, v) * sin + axis * jnp.sum(axis * v, -1, keepdims=True) * (1 - cos)
  return states[:, :3] + rotated


def with_tool_point(
  states: jax.Array, offset, event_points: jax.Array | None, event_valid: jax.Array | None
) -> tuple[jax.Array, jax.Array]:
  """(event_points, event_valid) with ``tool_point(states, offset)`` appended as one more valid
  point (B, K + 1, 3) / (B, K + 1), so the mask also marks the tool's working end."""
  tool = tool_point(states, offset)[:, None, :]  # (B, 1, 3)
  ones = jnp.ones(tool.shape[:2], bool)
  if event_points is None:
    return tool, ones
  event_points = jnp.asarray(event_points, jnp.float32)
  if event_valid is None:
    event_valid = jnp.ones(event_points.shape[:2], bool)
  return jnp.concatenate([event_points, tool], 1), jnp.concatenate([jnp.asarray(event_valid, bool), ones], 1)


def _mask_points(eef_pos, event_points, event_valid) -> tuple[jax.Array, jax.Array]:
  """[eef, events] points (B, 1 + K, 3) float32 and their validity (B, 1 + K) bool, checked."""
  eef_pos = jnp.asarray(eef_pos, jnp.float32)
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
  return points, valid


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
  if centers.ndim != 4 or centers.shape[-1] != 3:
    raise ValueError(f"voxel_centers: expected (X, Y, Z, 3), got {tuple(centers.shape)}")
  points, valid = _mask_points(eef_pos, event_points, event_valid)

  diff = centers[None, :, :, :, None, :] - points[:, None, None, None, :, :]
  dist2 = jnp.sum(diff * diff, axis=-1)  # (B, X, Y, Z, 1 + K); fused into the min
  dist2 = jnp.where(valid[:, None, None, None, :], dist2, jnp.inf)
  return (jnp.min(dist2, axis=-1) <= radius * radius).astype(jnp.float32)


def proprio_mask_image(
  eef_pos: jax.Array,
  event_points: jax.Array | None,
  event_valid: jax.Array | None,
  intrinsics: jax.Array,
  extrinsics: jax.Array,
  feature_hw: Sequence[int],
  radius: float,
  near: float = 1e-3,
) -> jax.Array:
  """The proprioceptive mask seen by each view: the image-representation ablation's target.

  For Table IV (b) the token weights live on the views' feature maps, so the mask of
  ``proprio_mask`` is carried over by projecting its points (Eq. 2): a feature pixel of view v
  is positive if it contains the projection of a valid point in front of the camera, or if its
  centre lies inside the ellipse of semi-axes (fx r / z, fy r / z) around that projection, the
  image of the ball of radius r at depth z (exact for a ball on the optical axis). Keeping the
  supervision (rather than switching it off) keeps (b) different from (a) only in the
  representation, as the paper states ("keeping the rest of the pipeline unchanged").
  Occlusion is ignored, as the 3D mask ignores it.

  Args:
    eef_pos: (B, 3) current end-effector positions.
    event_points: (B, K, 3) gripper-change positions, or None.
    event_valid: (B, K) bool, or None (see ``proprio_mask``).
    intrinsics: (B, V, 3, 3) K of the feature maps (``geometry.resize_intrinsics`` of the
      image K to feature_hw).
    extrinsics: (B, V, 4, 4) world -> camera.
    feature_hw: static (h, w) of the feature maps.
    radius: metres.
    near: points need camera z > near.

  Returns:
    (B, V, h, w) float32 mask in {0, 1}.
  """
  points, valid = _mask_points(eef_pos, event_points, event_valid)
  b = points.shape[0]
  intrinsics = jnp.asarray(intrinsics, jnp.float32)
  extrinsics = jnp.asarray(extrinsics, jnp.float32)
  if intrinsics.ndim != 4 or intrinsics.shape[0] != b or intrinsics.shape[-2:] != (3, 3):
    raise ValueError(f"intrinsics: expected (B, V, 3, 3) with B = {b}, got {tuple(intrinsics.shape)}")
  if tuple(extrinsics.shape) != tuple(intrinsics.shape[:2]) + (4, 4):
    raise ValueError(
      f"extrinsics: expected (B, V, 4, 4) = {tuple(intrinsics.shape[:2]) + (4, 4)}, got {tuple(extrinsics.shape)}"
    )
  fh, fw = (int(n) for n in feature_hw)
  uv, depth, _ = geometry.project(
    points[:, None], intrinsics[:, :, None], extrinsics[:, :, None], (fh, fw)
  )  # (B, V, P, 2), (B, V, P)
  usable = valid[:, None, :] & (depth > near)  # (B, V, P)
  z = jnp.maximum(depth, near)
  semi_u = intrinsics[..., 0, 0][..., None] * radius / z  # (B, V, P) pixels
  semi_v = intrinsics[..., 1, 1][..., None] * radius / z
  cols = jnp.arange(fw, dtype=jnp.float32)
  rows = jnp.arange(fh, dtype=jnp.float32)
  u = uv[..., 0][..., None, None]  # (B, V, P, 1, 1)
  v = uv[..., 1][..., None, None]
  du = (cols + 0.5)[None, :] - u  # (B, V, P, 1, w)
  dv = (rows + 0.5)[:, None] - v  # (B, V, P, h, 1)
  in_ellipse = (du / semi_u[..., None, None]) ** 2 + (dv / semi_v[..., None, None]) ** 2 <= 1.0
  contains = (jnp.floor(u) == cols[None, :]) & (jnp.floor(v) == rows[:, None])
  hit = (in_ellipse | contains) & usable[..., None, None]  # (B, V, P, h, w)
  return jnp.any(hit, axis=2).astype(jnp.float32)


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
    weights: (B, N, X, Y, Z) token weights (softmax over voxels per token); for the image
      representation (B, N, V, h, w), a softmax over the pixels of all views.
    mask: (B, X, Y, Z) target in [0, 1] (``proprio_mask``); (B, V, h, w) for images
      (``proprio_mask_image``).

  Returns:
    Scalar float32 loss.
  """
  weights = jnp.asarray(weights)
  if weights.ndim != 5:
    raise ValueError(f"weights: expected (B, N, X, Y, Z), got {tuple(weights.shape)}")
  return aux_bce_from_log_not_picked(token_pooling.log_not_picked(weights), mask)


def aux_bce_from_log_not_picked(log_not_picked: jax.Array, mask: jax.Array) -> jax.Array:
  """``aux_bce_loss`` from log(1 - p_v) (B, X, Y, Z) (``token_pooling.log_not_picked`` of the
  weights, or the streamed kernel's output) and the mask (B, X, Y, Z); scalar float32."""
  log_not_picked = jnp.asarray(log_not_picked).astype(jnp.float32)
  mask = jnp.asarray(mask).astype(jnp.float32)
  if log_not_picked.ndim != 4:
    raise ValueError(f"log_not_picked: expected (B, X, Y, Z), got {tuple(log_not_picked.shape)}")
  if tuple(mask.shape) != tuple(log_not_picked.shape):
    raise ValueError(f"mask: expected (B, X, Y, Z) = {tuple(log_not_picked.shape)}, got {tuple(mask.shape)}")

  def straight_through(x, clipped):
    return x + jax.lax.stop_gradient(clipped - x)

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
