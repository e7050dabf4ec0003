"""Softmax pooling of voxel features into tokens without materialising the token weights.

The token learner (``vdp_jax.models.tokens.SpatialTokenLearner``) turns logits (B, N, V), token-major,
into weights ``w = softmax_v(logits)`` in float32 and pools the voxel features (B, V, C) into N tokens:

  pooled[b, n, :] = sum_v w[b, n, v] * features[b, v, :],   w[b, n, v] = exp(l[b, n, v] - lse[b, n]),
  lse[b, n] = log sum_v exp(l[b, n, v]).

This is attention with queries = tokens, keys = voxels, values = features and the logits given, so the
flash-attention schedule applies: ``impl="pallas"`` walks V in blocks of ``block_v`` with a running max,
running sum and running weighted accumulator per (b, token block), and writes only pooled (B, N, C) and
lse (B, N). At paper size (B = 64, N = 200, V = 40^3 = 64,000, C = 32) the float32 (B, N, V) weights are
3.3 GB per materialisation; the XLA reference writes them in the forward pass and reads / writes them
again in the backward pass.

Backward (``jax.custom_vjp``, also a Pallas kernel): with g = d_pooled and delta[n] = g[n, :] . pooled[n, :],

  d_logits[n, v] = w[n, v] * (g[n, :] . f[v, :] - delta[n]),   d_features[v, :] = sum_n w[n, v] g[n, :],

where w is recomputed block by block from the logits and the saved lse, so the backward also never
holds (B, N, V) float32 weights; it writes d_logits (B, N, V) in the logits' dtype, which any VJP
with respect to the logits has to.

``impl="xla"`` is ``softmax_pool_reference``, exactly what the token learner computes, and stays the
reference and fallback.

Coverage (``softmax_pool_coverage``). The auxiliary BCE of the token learner
(``vdp_jax.models.tokens.aux_bce_loss``, Sec. III-B) reads the weights only through the per-voxel

  log_not_picked[b, v] = sum_n log1p(-min(w[b, n, v], 1 - W_MAX_GAP)) = log(1 - p_v),

the log-probability that no token picks voxel v (straight-through clip: the gradient is that of
log1p(-w) evaluated at the clipped w). ``softmax_pool_coverage`` returns it beside the pooled tokens,
so the loss needs only (B, V) floats. Pallas forward: the pooling kernel above (pooled, lse), then a
voxel-major kernel (grid (B, V / block_v), loop over token blocks) that recomputes w from the logits
and lse and sums log1p(-w) over the tokens. Backward, with h[v] = d_log_not_picked[v] and
u[n, v] = dL/dw[n, v] = g[n, :] . f[v, :] - h[v] / (1 - w_c[n, v]):

  d_logits[n, v] = w[n, v] * (u[n, v] - delta[n]),   delta[n] = sum_v w u = g[n] . pooled[n] - s[n],
  s[n] = sum_v w[n, v] h[v] / (1 - w_c[n, v]),       d_features[v, :] = sum_n w[n, v] g[n, :],

s from a token-major streamed kernel, then the voxel-major backward kernel above with the extra
h-term. The logits are read twice forward and twice backward and d_logits written once: 5 passes of
(B, N, V) in the logits' dtype (8.2 GB in bf16 at paper size) against the XLA path's float32 weights
written and re-read in both passes (BENCHMARKS.md, "Where the train step's bytes go").

Tiles. The Triton backend needs power-of-two tiles and dot dimensions >= 16, so every program works
on ``block_n`` = 16 tokens x ``block_v`` voxels (512 at V = 64,000), and N is padded with zero logits
up to a multiple of 16 (208 at N = 200; the padding rows are sliced off, and left out of the
coverage sum). The forward pooling kernel reads each sample's features once per token tile (13 times
at paper size); consecutive programs share the sample, so most of those reads can come from L2.

Verified: every kernel against float64 numpy and ``check_grads`` in interpret mode on CPU, and that
every kernel, forward and backward, lowers to Triton IR for an H100 (an abstract device; no GPU
needed) (tests/test_token_pooling.py). Not verified: Triton's compilation to PTX and any GPU run
(no timing, no GPU numerics); ``tokens.pooling = "xla"`` is the fallback. jax 0.12 marks the Pallas
Triton backend deprecated (it still lowers, with a warning).
"""

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

__all__ = [
  "W_MAX_GAP",
  "default_blocks",
  "log_not_picked",
  "softmax_pool",
  "softmax_pool_coverage",
  "softmax_pool_coverage_reference",
  "softmax_pool_reference",
]

# Weights are clipped to 1 - W_MAX_GAP inside log1p(-w) so that a token putting all its mass on one
# voxel gives a finite log(1 - p); float32 resolves 1 - 1e-6 (ulp ~6e-8).
W_MAX_GAP = 1e-6


def softmax_pool_reference(logits, features):
  """XLA reference: float32 softmax over V, then the pooling einsum (as the token learner does)."""
  weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
  return jnp.einsum(
    "bnv,bvc->bnc", weights, features.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST
  )


def _straight_through(x, clipped):
  return x + jax.lax.stop_gradient(clipped - x)


def log_not_picked(weights, axis=1):
  """log(1 - p_v) = sum_n log1p(-min(w[n, v], 1 - W_MAX_GAP)) over the token axis, float32.

  The clip is straight-through (the gradient is d log1p(-w) / dw at the clipped w), so a saturated
  weight still gets a finite gradient. ``weights``: (B, N, *S) token weights; returns (B, *S).
  """
  w = jnp.asarray(weights).astype(jnp.float32)
  w = _straight_through(w, jnp.clip(w, 0.0, 1.0 - W_MAX_GAP))
  return jnp.sum(jnp.log1p(-w), axis=axis)


def softmax_pool_coverage_reference(logits, features):
  """XLA reference of ``softmax_pool_coverage``: (pooled (B, N, C), log_not_picked (B, V)) float32."""
  weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
  pooled = jnp.einsum(
    "bnv,bvc->bnc", weights, features.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST
  )
  return pooled, log_not_picked(weights)


def _largest_power_of_two_divisor(n, cap):
  block = 1
  while block * 2 <= cap and n % (block * 2) == 0:
    block *= 2
  return block


# Token tile: the Triton backend needs power-of-two tiles, and its matrix units need every dot
# dimension >= 16; N is padded up to a multiple of it (200 -> 208 at paper size, 4% more logits).
TOKEN_TILE = 16


def default_blocks(num_tokens, num_voxels):
  """(block_n, block_v): ``TOKEN_TILE`` tokens (N is padded up to a multiple) and the largest power
  of two up to 512 dividing V (512 at V = 64,000; a 16 x 512 float32 tile is 32 KB)."""
  del num_tokens
  return TOKEN_TILE, _largest_power_of_two_divisor(num_voxels, 512)


def _pad_tokens(logits, block_n):
  """Logits padded with zero rows to a multiple of block_n tokens (sliced off by the callers)."""
  n = logits.shape[1]
  pad = -n % block_n
  return logits if pad == 0 else jnp.pad(logits, ((0, 0), (0, pad), (0, 0)))


def _check_shapes(logits, features, block_n=None, block_v=None):
  if logits.ndim != 3:
    raise ValueError(f"logits: expected (B, N, V), got shape {tuple(logits.shape)}")
  if features.ndim != 3:
    raise ValueError(f"features: expected (B, V, C), got shape {tuple(features.shape)}")
  b, n, v = logits.shape
  if features.shape[:2] != (b, v):
    raise ValueError(
      f"features: expected (B, V, C) = ({b}, {v}, C) to match logits {tuple(logits.shape)}, "
      f"got {tuple(features.shape)}"
    )
  if block_n is None:
    return
  if block_n <= 0:
    raise ValueError(f"block_n ({block_n}) must be positive (N = {n} is padded up to a multiple)")
  if block_v <= 0 or v % block_v:
    raise ValueError(
      f"block_v ({block_v}) must be positive and divide V ({v}) of logits {tuple(logits.shape)}"
    )


def _dot(a, b):
  return jnp.dot(a, b, preferred_element_type=jnp.float32)


def _fwd_kernel(logits_ref, feat_ref, pooled_ref, lse_ref, *, block_v):
  # Refs: logits (block_n, V), features (V, C), pooled (block_n, C), lse (block_n,).
  block_n, channels = pooled_ref.shape
  num_v_blocks = logits_ref.shape[-1] // block_v

  def body(i, carry):
    m, l, acc = carry
    start = pl.multiple_of(i * block_v, block_v)
    x = logits_ref[:, pl.ds(start, block_v)].astype(jnp.float32)
    f = feat_ref[pl.ds(start, block_v), :].astype(jnp.float32)
    m_new = jnp.maximum(m, jnp.max(x, axis=-1))
    # Rescale what has been summed so far to the new running max (online softmax).
    alpha = jnp.exp(m - m_new)
    p = jnp.exp(x - m_new[:, None])
    return m_new, l * alpha + jnp.sum(p, axis=-1), acc * alpha[:, None] + _dot(p, f)

  init = (
    jnp.full((block_n,), -jnp.inf, jnp.float32),
    jnp.zeros((block_n,), jnp.float32),
    jnp.zeros((block_n, channels), jnp.float32),
  )
  m, l, acc = jax.lax.fori_loop(0, num_v_blocks, body, init)
  pooled_ref[...] = acc / l[:, None]
  lse_ref[...] = m + jnp.log(l)


def _bwd_kernel(logits_ref, feat_ref, g_ref, lse_ref, delta_ref, *refs, block_n, with_coverage):
  # Refs: logits (N, block_v), features (block_v, C), g (N, C), lse (N,), delta (N,), [h (block_v,)],
  # d_logits (N, block_v), d_features (block_v, C). Each program owns one V block, so d_features
  # needs no cross-program reduction; the loop over token blocks bounds the live (block_n, block_v) tile.
  if with_coverage:
    h_ref, dlogits_ref, dfeat_ref = refs
  else:
    dlogits_ref, dfeat_ref = refs
  num_n_blocks = logits_ref.shape[0] // block_n
  f = feat_ref[...].astype(jnp.float32)

  def body(j, dfeat):
    start = pl.multiple_of(j * block_n, block_n)
    rows = pl.ds(start, block_n)
    x = logits_ref[rows, :].astype(jnp.float32)
    w = jnp.exp(x - lse_ref[rows][:, None])
    g = g_ref[rows, :].astype(jnp.float32)
    u = _dot(g, f.T)  # dL/dw through the pooling, (block_n, block_v)
    if with_coverage:  # ... and through log_not_picked (straight-through clip)
      u = u - h_ref[...][None, :] / (1.0 - jnp.minimum(w, 1.0 - W_MAX_GAP))
    dlogits_ref[rows, :] = (w * (u - delta_ref[rows][:, None])).astype(dlogits_ref.dtype)
    return dfeat + _dot(w.T, g)

  dfeat = jax.lax.fori_loop(0, num_n_blocks, body, jnp.zeros(dfeat_ref.shape, jnp.float32))
  dfeat_ref[...] = dfeat.astype(dfeat_ref.dtype)


def _coverage_kernel(logits_ref, lse_ref, out_ref, *, block_n, num_tokens):
  # Refs: logits (N_pad, block_v), lse (N_pad,), log_not_picked (block_v,): one V block, all tokens;
  # the padding rows (index >= num_tokens) are left out of the sum.
  num_n_blocks = logits_ref.shape[0] // block_n

  def body(j, acc):
    start = pl.multiple_of(j * block_n, block_n)
    rows = pl.ds(start, block_n)
    w = jnp.exp(logits_ref[rows, :].astype(jnp.float32) - lse_ref[rows][:, None])
    real = (start + jax.lax.broadcasted_iota(jnp.int32, (block_n, 1), 0)) < num_tokens
    return acc + jnp.sum(jnp.where(real, jnp.log1p(-jnp.minimum(w, 1.0 - W_MAX_GAP)), 0.0), axis=0)

  out_ref[...] = jax.lax.fori_loop(0, num_n_blocks, body, jnp.zeros(out_ref.shape, jnp.float32))


def _coverage_rows_kernel(logits_ref, lse_ref, h_ref, s_ref, *, block_v):
  # Refs: logits (block_n, V), lse (block_n,), h (V,), s (block_n,): s[n] = sum_v w h / (1 - w_c).
  num_v_blocks = logits_ref.shape[-1] // block_v
  lse = lse_ref[...]

  def body(i, acc):
    cols = pl.ds(pl.multiple_of(i * block_v, block_v), block_v)
    w = jnp.exp(logits_ref[:, cols].astype(jnp.float32) - lse[:, None])
    return acc + jnp.sum(w * h_ref[cols][None, :] / (1.0 - jnp.minimum(w, 1.0 - W_MAX_GAP)), axis=-1)

  s_ref[...] = jax.lax.fori_loop(0, num_v_blocks, body, jnp.zeros(s_ref.shape, jnp.float32))


def _pallas_forward(logits, features, block_n, block_v, interpret):
  b, n, v = logits.shape
  c = features.shape[-1]
  return pl.pallas_call(
    functools.partial(_fwd_kernel, block_v=block_v),
    grid=(b, n // block_n),
    in_specs=[
      pl.BlockSpec((None, block_n, v), lambda i, j: (i, j, 0)),
      pl.BlockSpec((None, v, c), lambda i, j: (i, 0, 0)),
    ],
    out_specs=[
      pl.BlockSpec((None, block_n, c), lambda i, j: (i, j, 0)),
      pl.BlockSpec((None, block_n), lambda i, j: (i, j)),
    ],
    out_shape=[jax.ShapeDtypeStruct((b, n, c), jnp.float32), jax.ShapeDtypeStruct((b, n), jnp.float32)],
    interpret=interpret,
  )(logits, features)


def _pallas_backward(logits, features, g, lse, delta, block_n, block_v, interpret, h=None):
  b, n, v = logits.shape
  c = features.shape[-1]
  in_specs = [
    pl.BlockSpec((None, n, block_v), lambda i, k: (i, 0, k)),
    pl.BlockSpec((None, block_v, c), lambda i, k: (i, k, 0)),
    pl.BlockSpec((None, n, c), lambda i, k: (i, 0, 0)),
    pl.BlockSpec((None, n), lambda i, k: (i, 0)),
    pl.BlockSpec((None, n), lambda i, k: (i, 0)),
  ]
  inputs = [logits, features, g, lse, delta]
  if h is not None:
    in_specs.append(pl.BlockSpec((None, block_v), lambda i, k: (i, k)))
    inputs.append(h)
  return pl.pallas_call(
    functools.partial(_bwd_kernel, block_n=block_n, with_coverage=h is not None),
    grid=(b, v // block_v),
    in_specs=in_specs,
    out_specs=[
      pl.BlockSpec((None, n, block_v), lambda i, k: (i, 0, k)),
      pl.BlockSpec((None, block_v, c), lambda i, k: (i, k, 0)),
    ],
    out_shape=[
      jax.ShapeDtypeStruct(logits.shape, logits.dtype),
      jax.ShapeDtypeStruct(features.shape, features.dtype),
    ],
    interpret=interpret,
  )(*inputs)


def _pallas_coverage(logits, lse, block_n, block_v, interpret, num_tokens):
  b, n, v = logits.shape
  return pl.pallas_call(
    functools.partial(_coverage_kernel, block_n=block_n, num_tokens=num_tokens),
    grid=(b, v // block_v),
    in_specs=[
      pl.BlockSpec((None, n, block_v), lambda i, k: (i, 0, k)),
      pl.BlockSpec((None, n), lambda i, k: (i, 0)),
    ],
    out_specs=pl.BlockSpec((None, block_v), lambda i, k: (i, k)),
    out_shape=jax.ShapeDtypeStruct((b, v), jnp.float32),
    interpret=interpret,
  )(logits, lse)


def _pallas_coverage_rows(logits, lse, h, block_n, block_v, interpret):
  b, n, v = logits.shape
  return pl.pallas_call(
    functools.partial(_coverage_rows_kernel, block_v=block_v),
    grid=(b, n // block_n),
    in_specs=[
      pl.BlockSpec((None, block_n, v), lambda i, j: (i, j, 0)),
      pl.BlockSpec((None, block_n), lambda i, j: (i, j)),
      pl.BlockSpec((None, v), lambda i, j: (i, 0)),
    ],
    out_specs=pl.BlockSpec((None, block_n), lambda i, j: (i, j)),
    out_shape=jax.ShapeDtypeStruct((b, n), jnp.float32),
    interpret=interpret,
  )(logits, lse, h)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _softmax_pool_pallas(logits, features, block_n, block_v, interpret):
  pooled, _ = _pallas_forward(logits, features, block_n, block_v, interpret)
  return pooled


def _softmax_pool_pallas_fwd(logits, features, block_n, block_v, interpret):
  pooled, lse = _pallas_forward(logits, features, block_n, block_v, interpret)
  return pooled, (logits, features, pooled, lse)


def _softmax_pool_pallas_bwd(block_n, block_v, interpret, residuals, g):
  logits, features, pooled, lse = residuals
  g = g.astype(jnp.float32)
  delta = jnp.sum(g * pooled, axis=-1)  # (B, N): the softmax Jacobian's rank-one term
  return tuple(_pallas_backward(logits, features, g, lse, delta, block_n, block_v, interpret))


_softmax_pool_pallas.defvjp(_softmax_pool_pallas_fwd, _softmax_pool_pallas_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _softmax_pool_coverage_pallas(logits, features, block_n, block_v, interpret, num_tokens):
  return _softmax_pool_coverage_pallas_fwd(logits, features, block_n, block_v, interpret, num_tokens)[0]


def _softmax_pool_coverage_pallas_fwd(logits, features, block_n, block_v, interpret, num_tokens):
  # Logits padded to N_pad tokens; the padding rows' pooled values and gradients are sliced off by
  # the caller, so only the coverage sum has to leave them out.
  pooled, lse = _pallas_forward(logits, features, block_n, block_v, interpret)
  coverage = _pallas_coverage(logits, lse, block_n, block_v, interpret, num_tokens)
  return (pooled, coverage), (logits, features, pooled, lse)


def _softmax_pool_coverage_pallas_bwd(block_n, block_v, interpret, num_tokens, residuals, cotangents):
  logits, features, pooled, lse = residuals
  g, h = (x.astype(jnp.float32) for x in cotangents)
  s = _pallas_coverage_rows(logits, lse, h, block_n, block_v, interpret)
  delta = jnp.sum(g * pooled, axis=-1) - s  # (B, N): sum_v w[n, v] dL/dw[n, v]
  return tuple(_pallas_backward(logits, features, g, lse, delta, block_n, block_v, interpret, h=h))


_softmax_pool_coverage_pallas.defvjp(_softmax_pool_coverage_pallas_fwd, _softmax_pool_coverage_pallas_bwd)


def _pallas_setup(impl, logits, features, block_n, block_v, interpret):
  """Validates the arguments of the public ops; for impl "pallas" returns (block_n, block_v,
  interpret) with the defaults filled in, for "xla" None."""
  if impl not in ("xla", "pallas"):
    raise ValueError(f"impl must be 'xla' or 'pallas', got {impl!r}")
  _check_shapes(logits, features)
  if impl == "xla":
    return None
  default_n, default_v = default_blocks(logits.shape[1], logits.shape[2])
  block_n = default_n if block_n is None else int(block_n)
  block_v = default_v if block_v is None else int(block_v)
  _check_shapes(logits, features, block_n, block_v)
  return block_n, block_v, bool(jax.default_backend() == "cpu" if interpret is None else interpret)


def softmax_pool(logits, features, *, impl="pallas", block_n=None, block_v=None, interpret=None):
  """pooled (B, N, C) float32 = sum_v softmax_v(logits)[b, n, v] * features[b, v, :].

  Args:
    logits: (B, N, V), float32 or bfloat16; the softmax runs in float32 either way.
    features: (B, V, C).
    impl: "pallas" (streamed online softmax, custom VJP) or "xla" (``softmax_pool_reference``).
    block_n: tokens per program (default ``TOKEN_TILE``); N is padded up to a multiple of it.
    block_v: voxels per step of the streamed loops; must divide V (default ``default_blocks``).
    interpret: run the Pallas kernels in interpret mode; default: on when the backend is CPU.
  """
  setup = _pallas_setup(impl, logits, features, block_n, block_v, interpret)
  if setup is None:
    return softmax_pool_reference(logits, features)
  block_n = setup[0]
  return _softmax_pool_pallas(_pad_tokens(logits, block_n), features, *setup)[:, : logits.shape[1]]


def softmax_pool_coverage(logits, features, *, impl="pallas", block_n=None, block_v=None, interpret=None):
  """(pooled (B, N, C), log_not_picked (B, V)), both float32, from logits (B, N, V).

  pooled = ``softmax_pool(logits, features)``; log_not_picked = ``log_not_picked(softmax_v(logits))``,
  what the auxiliary BCE needs (module docstring). With ``impl="pallas"`` no (B, N, V) float32 weights
  exist in either pass.

  Args:
    logits: (B, N, V), float32 or bfloat16; d_logits comes back in the same dtype.
    features: (B, V, C).
    impl: "pallas" or "xla" (``softmax_pool_coverage_reference``).
    block_n, block_v: as for ``softmax_pool``.
    interpret: run the Pallas kernels in interpret mode; default: on when the backend is CPU.
  """
  setup = _pallas_setup(impl, logits, features, block_n, block_v, interpret)
  if setup is None:
    return softmax_pool_coverage_reference(logits, features)
  n = logits.shape[1]
  pooled, coverage = _softmax_pool_coverage_pallas(_pad_tokens(logits, setup[0]), features, *setup, n)
  return pooled[:, :n], coverage
