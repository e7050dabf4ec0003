"""Multi-token diffusion decoder with adaLN-Zero DiT blocks (paper Sec. III-C).

The noise predictor eps_theta(x^k, k, F_s, z, F_text) of Eq. 4, built as DiT-Block Policy
does ("The Ingredients for Robotic Diffusion Transformers", Dasari et al. 2024). Reference:
``data4robotics/models/diffusion.py`` of github.com/SudeepDasari/dit-policy, read from the
fork Raymond112514/dit-policy (commit 80b5ecc5) because the upstream copy of that file was not
available to us; that fork changes task conditioning, not the noise network (the fork
Iana-Zhura/dit-policy adds an edited cross-attention to ``_DiTDecoder``, not followed here).
Classes ``_SelfAttnEncoder``, ``_TransformerEncoder``, ``_DiTDecoder``, ``_ShiftScaleMod``,
``_ZeroScaleMod``, ``_FinalLayer``, ``_TimeNetwork`` and ``_DiTNoiseNet``. What that code does,
and what this module reproduces:

1. Observation encoder (``_SelfAttnEncoder`` x depth): post-norm transformer layers over the
   condition tokens (here N spatial + text + proprio), DETR style: fixed sinusoidal position
   embeddings are added to queries and keys only, never to values; GELU (tanh) MLP. The
   output of *every* layer is kept.
2. Conditioning of decoder block l: ``c_l = mean_over_tokens(encoder layer l output) +
   time_embedding(k)``. Encoder and decoder have the same depth and are zipped layer by layer.
   The conditioning is global (mean-pooled); there is no cross-attention.
3. Action tokens: ``MLP(A -> A -> D)(x^k) + learned position embedding`` (``dec_pos``,
   one D-vector per action step, Xavier-uniform on a (Ha, 1, D) tensor as in the reference).
4. Decoder block (``_DiTDecoder``), with SiLU applied to c first:
     h = LN(x) * W_s1 c + W_b1 c;  x = x + (W_g1 c) * SelfAttn(h)
     h = LN(x) * W_s2 c + W_b2 c;  x = x + (W_g2 c) * MLP(h)
   The scale multiplies directly (no ``1 + scale`` as in DiT); the scale/shift linears are
   Xavier-initialised with zero bias; the gate linears W_g are zero-initialised (weight and
   bias), so every block is exactly the identity at init -- DiT's adaLN-Zero.
5. Final layer (``_FinalLayer``): c = mean(last encoder layer) + time embedding,
   ``eps = Linear_A(x * scale(c) + shift(c))``. The reference constructs a LayerNorm
   ``norm_final`` but never applies it, and never calls ``_FinalLayer.reset_parameters``
   (so its weights keep PyTorch's default init instead of zeros); both are reproduced:
   no final norm, non-zero init, so eps_theta depends on x^k from the first step.
6. Time embedding (``_TimeNetwork``): frequencies ``exp(-i log(10000) / (half - 1))``,
   features ``[cos(k w), sin(k w)]`` of dimension 256, then Linear-SiLU-Linear to D (DiT's
   recipe, with ``half - 1`` in the exponent as in the reference).

Initialisation follows the reference: Xavier-uniform for every matrix inside encoder and
decoder layers (W_q, W_k, W_v with the bound of torch's packed (3D, D) in-projection),
PyTorch's default (uniform, fan_in, bound 1/sqrt(fan_in)) for the action
MLP, time MLP and final layer. Biases start at zero everywhere, a simplification: PyTorch draws
the biases of its default-initialised linears uniformly.

For sampling, ``DiTBlockDecoder.encode`` runs the observation encoder once and
``DiTBlockDecoder.denoise`` runs the per-step part, as the reference's ``forward_enc`` /
``forward_dec`` split does; ``__call__`` is the two in sequence. The building blocks
(``TimestepEmbedding``, ``ObservationEncoder``, ``AdaLNZeroBlock``, ``FinalLayer``) are public
so that ablations (the single-token decoder of Table IV g is the M = 1 case) reuse them.
"""

from __future__ import annotations

from typing import Any

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_xavier = nn.initializers.xavier_uniform()
# torch.nn.MultiheadAttention packs W_q, W_k, W_v into one (3D, D) matrix, so Xavier gives each
# the bound sqrt(6 / 4D); scale 0.5 reproduces that on a separate (D, D) kernel.
_xavier_packed_qkv = nn.initializers.variance_scaling(0.5, "fan_avg", "uniform")
# torch.nn.Linear's default weight init: kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in)).
_torch_linear_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _action_position_init(key, shape, dtype=jnp.float32):
  """Xavier-uniform of a (Ha, 1, D) tensor, as torch applies it to ``dec_pos``."""
  horizon, width = shape
  init = nn.initializers.variance_scaling(1.0, "fan_avg", "uniform", in_axis=1, out_axis=0)
  return init(key, (horizon, 1, width), dtype).reshape(shape)


def sinusoidal_positions(num_positions: int, width: int) -> np.ndarray:
  """Transformer position table [num_positions, width]: sin on even, cos on odd channels."""
  if width % 2:
    raise ValueError(f"width must be even for sinusoidal positions, got {width}")
  position = np.arange(num_positions, dtype=np.float64)[:, None]
  div_term = np.exp(np.arange(0, width, 2, dtype=np.float64) * -(np.log(10000.0) / width))
  table = np.zeros((num_positions, width), dtype=np.float64)
  table[:, 0::2] = np.sin(position * div_term)
  table[:, 1::2] = np.cos(position * div_term)
  return table.astype(np.float32)


def timestep_features(timesteps: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
  """Sinusoidal features of the diffusion step: timesteps[B] -> [B, dim] float32 =
  ``[cos(k w_i), sin(k w_i)]`` with ``w_i = exp(-i log(max_period) / (dim / 2 - 1))``, i < dim / 2
  (DiT-Block Policy's ``_TimeNetwork``; Diffusion Policy's ``SinusoidalPosEmb`` has the same
  frequencies with sin first)."""
  if timesteps.ndim != 1:
    raise ValueError(f"timesteps must have shape (B,), got {tuple(timesteps.shape)}")
  if dim % 2 or dim < 4:
    raise ValueError(f"the timestep feature dimension must be even and >= 4, got {dim}")
  half = dim // 2
  freqs = jnp.exp(-jnp.arange(half, dtype=jnp.float32) * np.log(max_period) / (half - 1))
  angles = timesteps.astype(jnp.float32)[:, None] * freqs[None]
  return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


class TimestepEmbedding(nn.Module):
  """Diffusion-step embedding: sinusoidal features of k, then Linear-SiLU-Linear (Sec. III-C;
  DiT's timestep embedder as in DiT-Block Policy's ``_TimeNetwork``)."""

  width: int
  frequency_dim: int = 256
  max_period: float = 10000.0
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, timesteps: jax.Array) -> jax.Array:
    """timesteps[B] int (or float) -> embedding[B, width]."""
    features = timestep_features(timesteps, self.frequency_dim, self.max_period)
    dense = lambda name: nn.Dense(  # noqa: E731
      self.width,
      kernel_init=_torch_linear_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name=name,
    )
    return dense("out_2")(nn.silu(dense("out_1")(features.astype(self.dtype))))


class MultiHeadAttention(nn.Module):
  """Scaled dot-product multi-head attention with separate query/key/value inputs
  (``torch.nn.MultiheadAttention`` semantics: dropout on the attention weights)."""

  num_heads: int
  dropout: float = 0.0
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, query, key, value, train: bool = False) -> jax.Array:
    """query[B, L, D], key[B, S, D], value[B, S, D] -> [B, L, D]."""
    width = query.shape[-1]
    if width % self.num_heads:
      raise ValueError(f"width {width} must be divisible by num_heads {self.num_heads}")
    head_dim = width // self.num_heads  # the packed projection's columns are (head, head_dim)

    def project(x, name):
      y = nn.Dense(
        width,
        kernel_init=_xavier_packed_qkv,
        dtype=self.dtype,
        param_dtype=self.param_dtype,
        name=name,
      )(x)
      return einops.rearrange(y, "b l (h d) -> b l h d", h=self.num_heads)

    q = project(query, "query") * (1.0 / float(np.sqrt(head_dim)))
    k = project(key, "key")
    v = project(value, "value")
    logits = jnp.einsum("blhd,bshd->bhls", q, k)
    # Softmax in float32 so that bf16 compute does not saturate the normaliser.
    weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(self.dtype)
    weights = nn.Dropout(self.dropout)(weights, deterministic=not train)
    out = einops.rearrange(jnp.einsum("bhls,bshd->blhd", weights, v), "b l h d -> b l (h d)")
    return nn.Dense(
      width,
      kernel_init=_xavier,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="out",
    )(out)


class _FeedForward(nn.Module):
  """Linear(D -> mlp_ratio D) - GELU(tanh) - dropout - Linear(-> D)."""

  mlp_ratio: int = 4
  dropout: float = 0.0
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    """x[..., D] -> [..., D]."""
    width = x.shape[-1]
    h = nn.Dense(
      self.mlp_ratio * width,
      kernel_init=_xavier,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="linear1",
    )(x)
    h = nn.Dropout(self.dropout)(nn.gelu(h, approximate=True), deterministic=not train)
    return nn.Dense(
      width,
      kernel_init=_xavier,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="linear2",
    )(h)


class EncoderLayer(nn.Module):
  """Post-norm transformer layer with position embeddings on queries and keys
  (DiT-Block Policy's ``_SelfAttnEncoder``, after DETR)."""

  num_heads: int = 8
  mlp_ratio: int = 4
  dropout: float = 0.0
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, tokens: jax.Array, positions: jax.Array, train: bool = False):
    """tokens[B, M, D], positions[M, D] -> [B, M, D]."""
    drop = lambda x: nn.Dropout(self.dropout)(x, deterministic=not train)  # noqa: E731
    norm = lambda name: nn.LayerNorm(  # noqa: E731
      epsilon=1e-5, dtype=self.dtype, param_dtype=self.param_dtype, name=name
    )
    query_key = tokens + positions.astype(tokens.dtype)
    attended = MultiHeadAttention(
      self.num_heads, self.dropout, self.dtype, self.param_dtype, name="self_attn"
    )(query_key, query_key, tokens, train)
    tokens = norm("norm1")(tokens + drop(attended))
    mlp_out = _FeedForward(self.mlp_ratio, self.dropout, self.dtype, self.param_dtype, name="mlp")(
      tokens, train
    )
    return norm("norm2")(tokens + drop(mlp_out))


class ObservationEncoder(nn.Module):
  """Stack of ``EncoderLayer`` over the condition tokens that returns every layer's output
  (DiT-Block Policy's ``_TransformerEncoder``); decoder block l is conditioned on layer l."""

  depth: int
  num_heads: int = 8
  mlp_ratio: int = 4
  dropout: float = 0.0
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, cond_tokens: jax.Array, train: bool = False) -> jax.Array:
    """cond_tokens[B, M, D] -> per-layer outputs [depth, B, M, D]."""
    if cond_tokens.ndim != 3:
      raise ValueError(f"cond_tokens must have shape (B, M, D), got {tuple(cond_tokens.shape)}")
    _, num_tokens, width = cond_tokens.shape
    positions = jnp.asarray(sinusoidal_positions(num_tokens, width))
    x, outputs = cond_tokens.astype(self.dtype), []
    for layer in range(self.depth):
      x = EncoderLayer(
        self.num_heads,
        self.mlp_ratio,
        self.dropout,
        self.dtype,
        self.param_dtype,
        name=f"layer{layer}",
      )(x, positions, train)
      outputs.append(x)
    return jnp.stack(outputs)


class AdaLNZeroBlock(nn.Module):
  """DiT block with adaLN-Zero conditioning on a global vector c (paper Sec. III-C;
  DiT-Block Policy's ``_DiTDecoder``):

      c' = SiLU(c)
      x  = x + gate_attn(c') * SelfAttn(LN(x) * scale_attn(c') + shift_attn(c'))
      x  = x + gate_mlp(c')  * MLP(LN(x) * scale_mlp(c') + shift_mlp(c'))

  The gates are zero-initialised linears, so the block is the identity at init.
  """

  num_heads: int = 8
  mlp_ratio: int = 4
  dropout: float = 0.0
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, cond: jax.Array, train: bool = False) -> jax.Array:
    """x[B, L, D] (action tokens), cond[B, D] -> [B, L, D]."""
    batch, _, width = x.shape
    if cond.shape != (batch, width):
      raise ValueError(f"cond must have shape (B, D) = ({batch}, {width}), got {tuple(cond.shape)}")
    drop = lambda h: nn.Dropout(self.dropout)(h, deterministic=not train)  # noqa: E731

    def modulation(name, zero):
      dense = nn.Dense(
        width,
        kernel_init=nn.initializers.zeros if zero else _xavier,
        bias_init=nn.initializers.zeros,
        dtype=self.dtype,
        param_dtype=self.param_dtype,
        name=name,
      )
      return dense(cond_act)[:, None, :]

    def norm(name):
      return nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, param_dtype=self.param_dtype, name=name)

    cond_act = nn.silu(cond.astype(self.dtype))
    h = norm("norm1")(x) * modulation("attn_scale", False) + modulation("attn_shift", False)
    h = MultiHeadAttention(self.num_heads, self.dropout, self.dtype, self.param_dtype, name="self_attn")(
      h, h, h, train
    )
    x = x + modulation("attn_gate", True) * drop(h)

    h = norm("norm2")(x) * modulation("mlp_scale", False) + modulation("mlp_shift", False)
    h = _FeedForward(self.mlp_ratio, self.dropout, self.dtype, self.param_dtype, name="mlp")(h, train)
    return x + modulation("mlp_gate", True) * drop(h)


class FinalLayer(nn.Module):
  """Output head: ``Linear_out(x * scale(SiLU(c)) + shift(SiLU(c)))`` (DiT-Block Policy's
  ``_FinalLayer``: no LayerNorm is applied, PyTorch-default init)."""

  out_dim: int
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
    """x[B, L, D], cond[B, D] -> [B, L, out_dim]."""
    width = x.shape[-1]
    shift_scale = nn.Dense(
      2 * width,
      kernel_init=_torch_linear_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="modulation",
    )(nn.silu(cond.astype(self.dtype)))
    shift, scale = jnp.split(shift_scale[:, None, :], 2, axis=-1)
    return nn.Dense(
      self.out_dim,
      kernel_init=_torch_linear_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="linear",
    )(x * scale + shift)


class ActionDenoiser(nn.Module):
  """Per-diffusion-step part of the decoder: action tokens through ``depth`` adaLN-Zero
  blocks conditioned on (pooled encoder layer l + time embedding), then ``FinalLayer``
  (DiT-Block Policy's ``_DiTNoiseNet.forward_dec``)."""

  width: int = 512
  depth: int = 6
  num_heads: int = 8
  mlp_ratio: int = 4
  dropout: float = 0.0
  time_frequency_dim: int = 256
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, noisy_actions, timesteps, pooled_cond, train: bool = False):
    """noisy_actions[B, Ha, A], timesteps[B] int, pooled_cond[depth, B, D]
    -> eps[B, Ha, A] (float32)."""
    batch, horizon, action_dim = noisy_actions.shape
    if pooled_cond.shape != (self.depth, batch, self.width):
      raise ValueError(
        f"pooled_cond must have shape (depth, B, D) = ({self.depth}, {batch}, "
        f"{self.width}), got {tuple(pooled_cond.shape)}"
      )
    time_emb = TimestepEmbedding(
      self.width,
      self.time_frequency_dim,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="time_embedding",
    )(timesteps)

    tokens = nn.Dense(
      action_dim,
      kernel_init=_torch_linear_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="action_proj_1",
    )(noisy_actions.astype(self.dtype))
    tokens = nn.Dense(
      self.width,
      kernel_init=_torch_linear_init,
      dtype=self.dtype,
      param_dtype=self.param_dtype,
      name="action_proj_2",
    )(nn.gelu(tokens, approximate=True))
    positions = self.param("action_positions", _action_position_init, (horizon, self.width), self.param_dtype)
    tokens = tokens + positions.astype(self.dtype)[None]
    self.sow("intermediates", "action_tokens", tokens)

    cond = pooled_cond.astype(self.dtype) + time_emb[None]
    for layer in range(self.depth):
      tokens = AdaLNZeroBlock(
        self.num_heads,
        self.mlp_ratio,
        self.dropout,
        self.dtype,
        self.param_dtype,
        name=f"block{layer}",
      )(tokens, cond[layer], train)
    eps = FinalLayer(action_dim, self.dtype, self.param_dtype, name="final")(tokens, cond[-1])
    return eps.astype(jnp.float32)


class DiTBlockDecoder(nn.Module):
  """The Multi-Token Decoder eps_theta(x^k, k, cond tokens) of Sec. III-C (Eq. 4), as in
  DiT-Block Policy: an observation encoder over the M condition tokens whose per-layer
  mean-pooled outputs, plus the time embedding, drive adaLN-Zero blocks on the action tokens.

  Attributes:
    width: D, the token width (condition tokens must arrive at this width).
    depth: number of encoder layers = number of decoder blocks.
    num_heads, mlp_ratio, dropout: transformer hyper-parameters (reference: 8, 4, 0.1).
    time_frequency_dim: size of the sinusoidal timestep features (reference: 256).
  """

  width: int = 512
  depth: int = 6
  num_heads: int = 8
  mlp_ratio: int = 4
  dropout: float = 0.0
  time_frequency_dim: int = 256
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32

  def setup(self):
    if self.width % self.num_heads or self.width % 2:
      raise ValueError(f"width ({self.width}) must be even and divisible by num_heads ({self.num_heads})")
    if self.depth < 1:
      raise ValueError(f"depth must be >= 1, got {self.depth}")
    self.encoder = ObservationEncoder(
      self.depth,
      self.num_heads,
      self.mlp_ratio,
      self.dropout,
      self.dtype,
      self.param_dtype,
    )
    self.denoiser = ActionDenoiser(
      self.width,
      self.depth,
      self.num_heads,
      self.mlp_ratio,
      self.dropout,
      self.time_frequency_dim,
      self.dtype,
      self.param_dtype,
    )

  def encode(self, cond_tokens: jax.Array, train: bool = False) -> jax.Array:
    """cond_tokens[B, M, D] -> pooled per-layer conditioning [depth, B, D].

    Independent of the diffusion step: compute it once per observation and reuse it
    across the sampling loop.
    """
    if cond_tokens.ndim != 3 or cond_tokens.shape[-1] != self.width:
      raise ValueError(f"cond_tokens must have shape (B, M, {self.width}), got {tuple(cond_tokens.shape)}")
    return jnp.mean(self.encoder(cond_tokens, train), axis=2)

  def denoise(self, noisy_actions, timesteps, pooled_cond, train: bool = False):
    """noisy_actions[B, Ha, A], timesteps[B] int, pooled_cond[depth, B, D] from ``encode``
    -> eps[B, Ha, A] float32."""
    if noisy_actions.ndim != 3:
      raise ValueError(f"noisy_actions must have shape (B, Ha, A), got {tuple(noisy_actions.shape)}")
    if timesteps.shape != noisy_actions.shape[:1]:
      raise ValueError(
        f"timesteps must have shape (B,) = ({noisy_actions.shape[0]},), got {tuple(timesteps.shape)}"
      )
    return self.denoiser(noisy_actions, timesteps, pooled_cond, train)

  def __call__(self, noisy_actions, timesteps, cond_tokens, train: bool = False):
    """Predicts the noise of Eq. 4.

    Args:
      noisy_actions: x^k [B, Ha, A].
      timesteps: k [B] int32 in [0, T).
      cond_tokens: [B, M, D] condition tokens at the decoder width (N spatial + text +
        proprio in VolumeDP; M = 1 for a single-token decoder).
      train: enables dropout (needs a 'dropout' rng).

    Returns:
      eps [B, Ha, A] float32.
    """
    if noisy_actions.ndim != 3:
      raise ValueError(f"noisy_actions must have shape (B, Ha, A), got {tuple(noisy_actions.shape)}")
    if cond_tokens.ndim != 3 or cond_tokens.shape[0] != noisy_actions.shape[0]:
      raise ValueError(
        f"cond_tokens must have shape (B={noisy_actions.shape[0]}, M, {self.width}), "
        f"got {tuple(cond_tokens.shape)}"
      )
    return self.denoise(noisy_actions, timesteps, self.encode(cond_tokens, train), train)
