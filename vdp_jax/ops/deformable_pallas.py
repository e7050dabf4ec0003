"""Multi-view deformable sampling (paper Eq. 3) as Pallas kernels: samples never leave the chip.

Computes exactly what ``sampling.deformable_sample_fused`` computes,

  out[b, n, h] = sum_{v, p} view_weights[b, v, n] * attention_weights[b, n, h, p]
                   * bilinear(maps[b, v, h], reference_uv[b, v, n] + offsets[b, n, h, p]),

with ``bilinear`` in the project's pixel-centre convention (pixel (i, j) centred at (j + 0.5, i + 0.5),
zeros outside the map; ``sampling`` module docstring). The four corners of a sample at
x = u - 0.5, y = v - 0.5 are (floor(y) + a, floor(x) + c), a, c in {0, 1}, with weights
w = (a dy + (1 - a)(1 - dy)) (c dx + (1 - c)(1 - dx)), dx = x - floor(x), dy = y - floor(y);
a corner outside the map gets weight 0 and a clamped (in-range) address.

Forward kernel (grid (B, N / block_q, heads)): each program loads its block_q queries' reference
points, offsets and weights, computes the 4 corner addresses and weights of every (view, point) in
registers, gathers the corner rows (Ch channels each) from the flat (B V heads H W, Ch) table of
maps in HBM with computed indices, and accumulates sum_k coeff_k corner_k in registers; it writes
only (block_q, Ch) of the (B, N, heads, Ch) output.

Backward kernel (custom VJP; grid (B, N / block_q), a loop over heads inside so that the sums over
heads of the reference-point and view-weight gradients stay in registers), with g = d out[b, n, h]
and dot_k = <g, corner_k>:
  d maps[corner_k]      += sw w_k g               (sw = view_weight * attention_weight)
  d attention[b, n, h, p] = sum_v view_weight[v] sum_k w_k dot_k
  d view[b, v, n]        = sum_{h, p} attention[h, p] sum_k w_k dot_k
  d uv                   = sw sum_k dot_k (d w_k / du, d w_k / dv);   d offsets = sum_v d uv,
  d reference_uv[b, v, n] = sum_{h, p} d uv.
The maps gradient is a scatter-add done with float atomics (``triton.atomic_add``) into a zeroed
float32 (B V heads H W, Ch) buffer: the corner rows of all samples, 4.2 G float adds at paper
size, go to 16.8 MB of maps, which stay in the H100's 50 MB L2, so the adds are L2 atomics and the
only HBM traffic is the map gradient written once. The sort-free alternative without atomics (each
program owns a map and sums every sample that lands in it) must either scan all N queries per map
or sort the samples by pixel; atomics are how the reference CUDA kernel of Deformable DETR
(``ms_deform_attn_col2im_bilinear``) does it too. Atomic adds make the maps gradient's summation
order run-dependent (float32 rounding only). The other gradients are written once each.

Bytes (paper shape: B = 64, V = 2 views, N = 40^3 = 64,000 queries, heads = 4, P = 4 points,
Ch = 8 channels per head, 32 x 32 maps; float32). What a kernel must move through HBM:
  forward:  maps 16.8 MB + reference points 65.5 + view weights 32.8 + offsets 524 + attention
            weights 262 (the per-query inputs, 884 MB) + output (B, N, heads, Ch) 524 MB
            = 1.43 GB, 0.43 ms at the H100's 3.35 TB/s;
  backward: the same inputs and the cotangent (1.43 GB read) + the gradients of every input
            (maps 16.8 MB, zeroed first, + 884 MB) = 2.34 GB, 0.70 ms;
  training step (fwd + bwd): 3.77 GB, 1.13 ms.
The corner reads (4 x 131 M samples x 32 B = 16.8 GB per pass) and the atomic adds hit the L2,
not HBM, as long as the maps fit it (64 x 64 maps are 67 MB: then part of them spills). The fused XLA
path (``deformable_sample_fused``) instead materialises sample-sized tensors between its kernels:
on the H100's compiled train step they are 64.6 GB of traffic per step (corner indices, weights and
masks (512, 64000, 4, 4) of 2.1 GB each, samples and their cotangents; BENCHMARKS.md, "Where the
train step's bytes go"), 19.3 ms at 3.35 TB/s, 17x this floor; measured at the attention level on an
H200, the fused op's forward + backward took 40.8 ms (BENCHMARKS.md).

Backend and what is verified. On GPU the kernels lower through Pallas's Triton backend, because
they need per-lane gathers from and float atomic adds into HBM at computed addresses, which Triton
expresses directly (a pointer tensor per load and per ``atomic_add``) and Mosaic GPU in jax 0.12
does not (its copies are TMA slices). jax 0.12 marks the Pallas Triton backend deprecated: it
still works and raises a DeprecationWarning when a kernel is lowered. Triton needs power-of-two tensor sizes, so on GPU
block_q and Ch must be powers of two (checked; the paper's Ch = 8 and block_q = 128 are); V, P and
heads are loop counts and may be anything; N is padded to a multiple of block_q with zero-weight
queries (64,000 = 500 x 128 needs none). Verified: the values and all gradients in interpret mode
on CPU against a float64 numpy reference, ``check_grads`` and the XLA ``deformable_sample_fused``
(tests/test_deformable_pallas.py), and that both kernels lower to Triton IR for an H100
(``jax.jit(...).lower(lowering_platforms=("cuda",))`` under an abstract H100 device). Not
verified: Triton's compilation to PTX and any run on a GPU: no timing, no GPU numerics. Known
performance questions for that run: Pallas lowers ``atomic_add`` with acq_rel ordering (relaxed
would do here, the API does not offer it), and block_q / NUM_WARPS are untuned. Under a jit whose
inputs are batch-sharded over several GPUs, XLA cannot partition the Triton custom call and gathers
its operands onto every device (correct, not efficient); ``shard_map`` over the batch axis around
the call would keep it per device, which is not done here.

Interpret mode runs the grid sequentially and turns an atomic add into read, add, write of the
indexed elements, which keeps only one of several adds to the same address within one call; the
backward kernel therefore adds the rows one at a time there (``vector_atomics`` off), and with
block_q = 1 (one row per call, so no duplicates) the GPU's vectorised form runs in interpret mode
too, which is how the tests check it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from vdp_jax.ops import sampling

__all__ = ["deformable_sample_pallas"]

# Queries per program: 128 x Ch = 8 float32 is one 4 KB tile per gathered corner, 8 values per
# thread at 4 warps. Interpret mode (CPU) has no registers to fill; fewer, larger blocks run faster.
DEFAULT_BLOCK_Q = 128
DEFAULT_BLOCK_Q_INTERPRET = 64
NUM_WARPS = 4


def _bilinear_corners(u, v, height, width):
  """The 4 corners of samples at pixel coordinates (u, v), each (BQ,) arrays.

  Returns [(flat index (BQ,) int32 into an (H * W) map, weight, d weight / du, d weight / dv)] in
  corner order (y0, x0), (y0, x1), (y1, x0), (y1, x1) (as ``sampling``). Out-of-range corners have
  weight and slopes 0 and a clamped index.
  """
  x = u - 0.5
  y = v - 0.5
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  dx = x - x0
  dy = y - y0
  zero = jnp.zeros_like(x)
  corners = []
  for ky, kx in ((0, 0), (0, 1), (1, 0), (1, 1)):
    xk = x0 + kx
    yk = y0 + ky
    inside = (xk >= 0) & (xk <= width - 1) & (yk >= 0) & (yk <= height - 1)
    # Clamped in float before the integer cast: casting e.g. 1e12 to int32 is undefined.
    col = jnp.minimum(jnp.maximum(xk, 0.0), width - 1.0).astype(jnp.int32)
    row = jnp.minimum(jnp.maximum(yk, 0.0), height - 1.0).astype(jnp.int32)
    wx = dx if kx else 1.0 - dx
    wy = dy if ky else 1.0 - dy
    slope_u = wy if kx else -wy
    slope_v = wx if ky else -wx
    corners.append(
      (
        row * width + col,
        jnp.where(inside, wx * wy, zero),
        jnp.where(inside, slope_u, zero),
        jnp.where(inside, slope_v, zero),
      )
    )
  return corners


def _loop(count, body, carry, unroll):
  """carry = body(i, carry) for i < count: a Python loop (unrolled, static i) or a ``fori_loop``."""
  if unroll:
    for i in range(count):
      carry = body(i, carry)
    return carry
  return jax.lax.fori_loop(0, count, body, carry)


def _forward_kernel(maps_ref, ref_ref, off_ref, aw_ref, vw_ref, out_ref, *, shape, block_q, unroll):
  # Refs (all whole arrays in HBM): maps (B V heads H W, Ch), reference_uv (B, V, N, 2), offsets
  # (B, N, heads, P, 2), attention (B, N, heads, P), view (B, V, N), out (B, N, heads, Ch).
  views, heads, points, height, width, channels = shape
  b, h = pl.program_id(0), pl.program_id(2)
  qs = pl.ds(pl.multiple_of(pl.program_id(1) * block_q, block_q), block_q)
  chans = pl.ds(0, channels)
  refs = [(ref_ref[b, v, qs, 0], ref_ref[b, v, qs, 1], vw_ref[b, v, qs]) for v in range(views)]

  def point(p, acc):
    ou, ov, aw = off_ref[b, qs, h, p, 0], off_ref[b, qs, h, p, 1], aw_ref[b, qs, h, p]
    for v, (ru, rv, vw) in enumerate(refs):
      base = ((b * views + v) * heads + h) * (height * width)
      sw = aw * vw
      for index, weight, _, _ in _bilinear_corners(ru + ou, rv + ov, height, width):
        corner = maps_ref[base + index, chans]  # gather: (block_q, Ch)
        acc = acc + corner * (sw * weight)[:, None]
    return acc

  acc = _loop(points, point, jnp.zeros((block_q, channels), out_ref.dtype), unroll)
  out_ref[b, qs, h, chans] = acc


def _scatter_add_rows(ref, rows, values, vector_atomics):
  """ref[rows[i], :] += values[i, :] for every i, with float atomics (duplicate rows allowed)."""
  if vector_atomics:
    # Index arrays for both axes (not rows and a slice): the form interpret mode can discharge too.
    cols = jax.lax.broadcasted_iota(jnp.int32, values.shape, 1)
    pl_triton.atomic_add(ref, (rows[:, None], cols), values)
    return
  # The row and the column start share a dtype (int32, also under x64), as dynamic_slice needs.
  chans = pl.ds(jnp.zeros((), rows.dtype), values.shape[-1])

  def one(i, carry):
    pl_triton.atomic_add(ref, (rows[i], chans), values[i])
    return carry

  jax.lax.fori_loop(0, rows.shape[0], one, 0)


def _backward_kernel(
  maps_ref,
  ref_ref,
  off_ref,
  aw_ref,
  vw_ref,
  g_ref,
  _gmaps_zeros_ref,
  gmaps_ref,
  gref_ref,
  goff_ref,
  gaw_ref,
  gvw_ref,
  *,
  shape,
  block_q,
  unroll,
  vector_atomics,
):
  # Refs as in the forward kernel, plus the cotangent g (B, N, heads, Ch) and the gradients, each
  # shaped like its input; the maps gradient (B V heads H W, Ch) aliases a zeroed input buffer.
  views, heads, points, height, width, channels = shape
  b = pl.program_id(0)
  qs = pl.ds(pl.multiple_of(pl.program_id(1) * block_q, block_q), block_q)
  chans = pl.ds(0, channels)
  zero = jnp.zeros((block_q,), gaw_ref.dtype)
  refs = [(ref_ref[b, v, qs, 0], ref_ref[b, v, qs, 1], vw_ref[b, v, qs]) for v in range(views)]

  def head(h, carry):
    g = g_ref[b, qs, h, chans]  # (block_q, Ch)

    def point(p, carry):
      # The views are the inner loop: the point's gradients sum over them in registers, and the
      # per-view sums over points and heads ride in the carry.
      grad_ru, grad_rv, grad_vw = (list(c) for c in carry)
      ou, ov, aw = off_ref[b, qs, h, p, 0], off_ref[b, qs, h, p, 1], aw_ref[b, qs, h, p]
      grad_ou, grad_ov, grad_aw = zero, zero, zero
      for v, (ru, rv, vw) in enumerate(refs):
        base = ((b * views + v) * heads + h) * (height * width)
        sw = aw * vw
        dot_w, dot_u, dot_v = zero, zero, zero
        for index, weight, slope_u, slope_v in _bilinear_corners(ru + ou, rv + ov, height, width):
          corner = maps_ref[base + index, chans]  # gather: (block_q, Ch)
          dot = jnp.sum(corner * g, axis=1)  # <g, corner_k>
          dot_w = dot_w + weight * dot
          dot_u = dot_u + slope_u * dot
          dot_v = dot_v + slope_v * dot
          _scatter_add_rows(gmaps_ref, base + index, (sw * weight)[:, None] * g, vector_atomics)
        grad_aw = grad_aw + vw * dot_w
        grad_vw[v] = grad_vw[v] + aw * dot_w
        du, dv = sw * dot_u, sw * dot_v
        grad_ou, grad_ov = grad_ou + du, grad_ov + dv
        grad_ru[v], grad_rv[v] = grad_ru[v] + du, grad_rv[v] + dv
      goff_ref[b, qs, h, p, 0] = grad_ou
      goff_ref[b, qs, h, p, 1] = grad_ov
      gaw_ref[b, qs, h, p] = grad_aw
      return tuple(grad_ru), tuple(grad_rv), tuple(grad_vw)

    return _loop(points, point, carry, unroll)

  init = ((zero,) * views,) * 3
  grad_ru, grad_rv, grad_vw = jax.lax.fori_loop(0, heads, head, init)
  for v in range(views):
    gref_ref[b, v, qs, 0] = grad_ru[v]
    gref_ref[b, v, qs, 1] = grad_rv[v]
    gvw_ref[b, v, qs] = grad_vw[v]


def _any_specs(count):
  return [pl.BlockSpec(memory_space=pl.ANY) for _ in range(count)]


def _compiler_params(interpret):
  return None if interpret else pl_triton.CompilerParams(num_warps=NUM_WARPS, num_stages=1)


def _pallas_forward(maps, reference_uv, offsets, attention_weights, view_weights, block_q, interpret):
  b, v, heads, height, width, channels = maps.shape
  n, points = offsets.shape[1], offsets.shape[3]
  table = maps.reshape(b * v * heads * height * width, channels)
  kernel = functools.partial(
    _forward_kernel,
    shape=(v, heads, points, height, width, channels),
    block_q=block_q,
    unroll=not interpret,
  )
  return pl.pallas_call(
    kernel,
    grid=(b, n // block_q, heads),
    in_specs=_any_specs(5),
    out_specs=pl.BlockSpec(memory_space=pl.ANY),
    out_shape=jax.ShapeDtypeStruct((b, n, heads, channels), maps.dtype),
    interpret=interpret,
    compiler_params=_compiler_params(interpret),
    name="deformable_sample_fwd",
  )(table, reference_uv, offsets, attention_weights, view_weights)


def _pallas_backward(maps, reference_uv, offsets, attention_weights, view_weights, g, block_q, interpret):
  b, v, heads, height, width, channels = maps.shape
  n, points = offsets.shape[1], offsets.shape[3]
  table = maps.reshape(b * v * heads * height * width, channels)
  kernel = functools.partial(
    _backward_kernel,
    shape=(v, heads, points, height, width, channels),
    block_q=block_q,
    unroll=not interpret,
    vector_atomics=not interpret or block_q == 1,
  )
  like = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
  grad_table, grad_ref, grad_off, grad_aw, grad_vw = pl.pallas_call(
    kernel,
    grid=(b, n // block_q),
    in_specs=_any_specs(7),
    out_specs=_any_specs(5),
    out_shape=[like(table), like(reference_uv), like(offsets), like(attention_weights), like(view_weights)],
    input_output_aliases={6: 0},
    interpret=interpret,
    compiler_params=_compiler_params(interpret),
    name="deformable_sample_bwd",
  )(table, reference_uv, offsets, attention_weights, view_weights, g, jnp.zeros_like(table))
  return grad_table.reshape(maps.shape), grad_ref, grad_off, grad_aw, grad_vw


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _deformable_pallas(maps, reference_uv, offsets, attention_weights, view_weights, block_q, interpret):
  return _pallas_forward(maps, reference_uv, offsets, attention_weights, view_weights, block_q, interpret)


def _deformable_pallas_fwd(maps, reference_uv, offsets, attention_weights, view_weights, block_q, interpret):
  out = _pallas_forward(maps, reference_uv, offsets, attention_weights, view_weights, block_q, interpret)
  # Residuals are the inputs (as the fused XLA op): nothing sample-sized is kept.
  return out, (maps, reference_uv, offsets, attention_weights, view_weights)


def _deformable_pallas_bwd(block_q, interpret, residuals, g):
  maps = residuals[0]
  return _pallas_backward(*residuals, g.astype(maps.dtype), block_q, interpret)


_deformable_pallas.defvjp(_deformable_pallas_fwd, _deformable_pallas_bwd)


def _is_power_of_two(x: int) -> bool:
  return x > 0 and x & (x - 1) == 0


def deformable_sample_pallas(
  maps: jax.Array,
  reference_uv: jax.Array,
  offsets: jax.Array,
  attention_weights: jax.Array,
  view_weights: jax.Array,
  *,
  block_q: int | None = None,
  interpret: bool | None = None,
) -> jax.Array:
  """``sampling.deformable_sample_fused`` (same arguments, values and dtype) as Pallas kernels.

    out[b, n, h] = sum_{v, p} view_weights[b, v, n] * attention_weights[b, n, h, p]
                     * bilinear(maps[b, v, h], reference_uv[b, v, n] + offsets[b, n, h, p])

  Forward and backward are the kernels of the module docstring (custom VJP, residuals are the
  inputs; reverse mode only). All math is float32 (float64 under x64 with float64 inputs).

  Args:
    maps: (B, V, heads, H, W, Ch) value maps, one per batch element, view and head.
    reference_uv: (B, V, N, 2) reference points in map pixels (pixel-centre convention).
    offsets: (B, N, heads, P, 2) sampling offsets in map pixels (shared by the views).
    attention_weights: (B, N, heads, P) weights of the points.
    view_weights: (B, V, N) weights of the views.
    block_q: queries per program (default 128 on GPU, 64 in interpret mode); a power of two on
      GPU. N is padded to a multiple of it with zero-weight queries.
    interpret: run the kernels in Pallas interpret mode; default: on when the backend is CPU.

  Returns:
    (B, N, heads, Ch) float32 (or wider).
  """
  name = "deformable_sample_pallas"
  maps, reference_uv, offsets, attention_weights, view_weights = sampling.check_deformable_inputs(
    name, maps, reference_uv, offsets, attention_weights, view_weights
  )
  if interpret is None:
    interpret = jax.default_backend() == "cpu"
  interpret = bool(interpret)
  channels = maps.shape[-1]
  n = reference_uv.shape[2]
  if block_q is None:
    default = DEFAULT_BLOCK_Q_INTERPRET if interpret else DEFAULT_BLOCK_Q
    # No more than the next power of two above N: a tiny N is not padded to a whole default block.
    block_q = min(default, 1 << max(n - 1, 0).bit_length())
  if not isinstance(block_q, int) or block_q < 1:
    raise ValueError(f"{name}: block_q must be a positive integer; got {block_q!r}")
  if not interpret:
    for what, size in (("block_q", block_q), ("Ch (maps.shape[-1])", channels)):
      if not _is_power_of_two(size):
        raise ValueError(
          f"{name}: {what} must be a power of two for the GPU (Triton) kernels; got {size} "
          f"(maps {tuple(maps.shape)})"
        )
  padded = -(-n // block_q) * block_q
  if padded != n:
    # Zero view and attention weights: padded queries add nothing to the output or to any gradient.
    pad = padded - n
    reference_uv = jnp.pad(reference_uv, ((0, 0), (0, 0), (0, pad), (0, 0)))
    offsets = jnp.pad(offsets, ((0, 0), (0, pad), (0, 0), (0, 0), (0, 0)))
    attention_weights = jnp.pad(attention_weights, ((0, 0), (0, pad), (0, 0), (0, 0)))
    view_weights = jnp.pad(view_weights, ((0, 0), (0, 0), (0, pad)))
  out = _deformable_pallas(maps, reference_uv, offsets, attention_weights, view_weights, block_q, interpret)
  return out[:, :n] if padded != n else out
