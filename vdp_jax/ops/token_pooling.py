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
reference and fallback. Not done yet: the auxiliary class-balanced BCE on p_v = 1 - prod_n (1 - w[n, v])
(``SpatialTokenLearner.aux_bce_loss``) is not fused into these kernels, so a caller that needs it still
materialises the weights; the kernels have run only in interpret mode on CPU, and GPU timing is not
measured yet. The Triton backend needs power-of-two block shapes, so on GPU ``block_n`` must be a power
of two dividing N (N = 200 needs padding the tokens to 256 or using block_n = 8).
"""

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

__all__ = ["softmax_pool", "softmax_pool_reference"]


def softmax_pool_reference(logits, features):
  """XLA reference: float32 softmax over V, then the pooling einsum (as the token learner does)."""
  weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
  return jnp.einsum(
    "bnv,bvc->bnc", weights, features.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST
  )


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
  if block_n <= 0 or n % block_n:
    raise ValueError(
      f"block_n ({block_n}) must be positive and divide N ({n}) of logits {tuple(logits.shape)}"
    )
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


def _bwd_kernel(logits_ref, feat_ref, g_ref, lse_ref, delta_ref, dlogits_ref, dfeat_ref, *, block_n):
  # Refs: logits (N, block_v), features (block_v, C), g (N, C), lse (N,), delta (N,),
  # d_logits (N, block_v), d_features (block_v, C). Each program owns one V block, so d_features
  # needs no cross-program reduction; the loop over token blocks bounds the live (block_n, block_v) tile.
  num_n_blocks = logits_ref.shape[0] // block_n
  f = feat_ref[...].astype(jnp.float32)

  def body(j, dfeat):
    start = pl.multiple_of(j * block_n, block_n)
    rows = pl.ds(start, block_n)
    x = logits_ref[rows, :].astype(jnp.float32)
    w = jnp.exp(x - lse_ref[rows][:, None])
    g = g_ref[rows, :].astype(jnp.float32)
    gf = _dot(g, f.T)  # (block_n, block_v)
    dlogits_ref[rows, :] = (w * (gf - delta_ref[rows][:, None])).astype(dlogits_ref.dtype)
    return dfeat + _dot(w.T, g)

  dfeat = jax.lax.fori_loop(0, num_n_blocks, body, jnp.zeros(dfeat_ref.shape, jnp.float32))
  dfeat_ref[...] = dfeat.astype(dfeat_ref.dtype)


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


def _pallas_backward(logits, features, g, lse, delta, block_n, block_v, interpret):
  b, n, v = logits.shape
  c = features.shape[-1]
  return pl.pallas_call(
    functools.partial(_bwd_kernel, block_n=block_n),
    grid=(b, v // block_v),
    in_specs=[
      pl.BlockSpec((None, n, block_v), lambda i, k: (i, 0, k)),
      pl.BlockSpec((None, block_v, c), lambda i, k: (i, k, 0)),
      pl.BlockSpec((None, n, c), lambda i, k: (i, 0, 0)),
      pl.BlockSpec((None, n), lambda i, k: (i, 0)),
      pl.BlockSpec((None, n), lambda i, k: (i, 0)),
    ],
    out_specs=[
      pl.BlockSpec((None, n, block_v), lambda i, k: (i, 0, k)),
      pl.BlockSpec((None, block_v, c), lambda i, k: (i, k, 0)),
    ],
    out_shape=[
      jax.ShapeDtypeStruct(logits.shape, logits.dtype),
      jax.ShapeDtypeStruct(features.shape, features.dtype),
    ],
    interpret=interpret,
  )(logits, features, g, lse, delta)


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


def softmax_pool(logits, features, *, impl="pallas", block_n=None, block_v=512, interpret=None):
  """pooled (B, N, C) float32 = sum_v softmax_v(logits)[b, n, v] * features[b, v, :].

  Args:
    logits: (B, N, V), float32 or bfloat16; the softmax runs in float32 either way.
    features: (B, V, C).
    impl: "pallas" (streamed online softmax, custom VJP) or "xla" (``softmax_pool_reference``).
    block_n: tokens per program (default: all N); must divide N.
    block_v: voxels per step of the streamed loop; must divide V (512 divides the paper's 64,000).
    interpret: run the Pallas kernels in interpret mode; default: on when the backend is CPU.
  """
  if impl not in ("xla", "pallas"):
    raise ValueError(f"impl must be 'xla' or 'pallas', got {impl!r}")
  _check_shapes(logits, features)
  if impl == "xla":
    return softmax_pool_reference(logits, features)
  block_n = logits.shape[1] if block_n is None else block_n
  _check_shapes(logits, features, block_n, block_v)
  if interpret is None:
    interpret = jax.default_backend() == "cpu"
  return _softmax_pool_pallas(logits, features, int(block_n), int(block_v), bool(interpret))
