"""The per-method interface under the model-neutral policy core (vdp_jax.models.policy).

A method is an observation encoder and an action head, plus what the core needs to know about
them (which keys they read, which objective trains them, which config blocks they use):

    encoder  nn.Module: (obs, state) -> (conditioning, Aux)
    head     nn.Module: condition(conditioning) -> context   (once per observation)
                        __call__(x, t, context) -> (B, Ha, A)   (once per diffusion step)

The policy core owns everything shared: normalisation, the noise schedule, the diffusion (or
regression) loss, the sampling loop and the action chunk. Methods register by name:

    @register_method
    class MyMethod(Method):
      name = "my_method"
      ...

and `make_policy(config)` picks ``config.method``. Encoder and head are two root Flax modules
whose parameters live side by side in one flat dict (their top-level names must differ), so a
method's parameter tree is the same whatever the split between the two.
"""

from __future__ import annotations

import abc

from typing import Any, ClassVar, Mapping

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from vdp_jax.data import schema
from vdp_jax.models import decoder as decoder_lib

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
OBJECTIVES = ("diffusion", "regression")


def compute_dtype(config: ml_collections.ConfigDict):
  """The compute dtype named by ``config.dtype``; ValueError naming the options."""
  if config.dtype not in DTYPES:
    raise ValueError(f"config.dtype: unknown value {config.dtype!r}; expected one of {sorted(DTYPES)}")
  return DTYPES[config.dtype]


@flax.struct.dataclass
class Aux:
  """What an encoder reports beside its conditioning.

  token_weights: the spatial-token weights, (B, N, X, Y, Z) over voxels or (B, N, V, h', w')
    over the views' feature cells; None for an encoder without learned weights, or one whose
    kernels never materialise them. They feed the auxiliary loss (VolumeDP paper, Sec. III-B) and
    the picture of its Fig. 4.
  token_log_not_picked: log(1 - p_v), (B, X, Y, Z) or (B, V, h', w'), the only function of the
    weights the auxiliary loss reads (``tokens.aux_bce_loss``), from an encoder that streams the
    weights instead of returning them; None otherwise.
  """

  token_weights: Any = None
  token_log_not_picked: Any = None


class Method(abc.ABC):
  """Base of every method: the parts the policy core composes (module docstring).

  Class attributes:
    name: the ``config.method`` value that selects it.
    objective: "diffusion" (the head predicts the noise, Eq. 4) or "regression" (the head is run
      once at ``regression_timestep`` on a zero action input and predicts the normalised chunk).
    state_frames: "current" (the encoder sees the state of the last frame, (B, 8)) or "all"
      (every frame's state, (B, T, 8)).
    config_blocks: the sub-blocks of the model config this method reads; each must exist.
    has_token_weights: whether the encoder's Aux carries learned token weights.
  """

  name: ClassVar[str] = ""
  objective: ClassVar[str] = "diffusion"
  state_frames: ClassVar[str] = "current"
  config_blocks: ClassVar[tuple[str, ...]] = ()
  regression_timestep: ClassVar[int] = 0

  def __init__(self, config: ml_collections.ConfigDict):
    self.config = config
    for block in self.config_blocks:
      if block not in config:
        raise ValueError(
          f"config.{block}: missing; method {self.name!r} reads the blocks {self.config_blocks}"
        )
    compute_dtype(config)

  @property
  def obs_keys(self) -> tuple[str, ...]:
    """The observation keys the encoder reads (schema names)."""
    return schema.POLICY_OBS_KEYS

  @property
  def has_token_weights(self) -> bool:
    return False

  @property
  def token_voxel_centers(self):
    """(X, Y, Z, 3) world centres of the voxels the token weights spread over, or None."""
    return None

  @abc.abstractmethod
  def encoder(self) -> nn.Module:
    """The observation encoder: ``(obs, state) -> (conditioning, Aux)``."""

  def weights_encoder(self) -> nn.Module:
    """An encoder with the same parameters whose Aux carries ``token_weights`` (for pictures)."""
    return self.encoder()

  @abc.abstractmethod
  def head(self) -> nn.Module:
    """The action head: ``condition(conditioning)`` once per observation, ``(x, t, context)`` per step."""

  def aux_loss(self, batch: Mapping[str, jax.Array], aux: Aux) -> tuple[jax.Array | None, dict]:
    """(weighted auxiliary loss or None, its metrics); None where the method has none."""
    del batch, aux
    return None, {}


METHODS: dict[str, type[Method]] = {}


def register_method(cls: type[Method]) -> type[Method]:
  """Class decorator: makes ``cls`` buildable as ``config.method = cls.name``."""
  if not cls.name:
    raise ValueError(f"{cls.__name__}: a registered method needs a name")
  if cls.name in METHODS and METHODS[cls.name] is not cls:
    raise ValueError(f"method {cls.name!r} is registered twice ({METHODS[cls.name].__name__}, {cls.__name__})")
  if cls.objective not in OBJECTIVES:
    raise ValueError(f"{cls.__name__}.objective: {cls.objective!r}; expected one of {OBJECTIVES}")
  METHODS[cls.name] = cls
  return cls


class DiTHead(nn.Module):
  """The DiT-Block decoder as an action head (VolumeDP paper, Sec. III-C): its transformer
  encoder pools the conditioning tokens once per observation (``condition``: (B, M, D) ->
  (depth, B, D)); its adaLN-Zero blocks denoise at every step ((B, Ha, A), (B,), (depth, B, D)
  -> (B, Ha, A))."""

  width: int
  depth: int
  num_heads: int
  mlp_ratio: int
  dtype: Any = jnp.float32

  def setup(self):
    self.decoder = decoder_lib.DiTBlockDecoder(
      width=self.width, depth=self.depth, num_heads=self.num_heads, mlp_ratio=self.mlp_ratio, dtype=self.dtype
    )

  def condition(self, tokens: jax.Array) -> jax.Array:
    return self.decoder.encode(tokens)

  def __call__(self, actions: jax.Array, timesteps: jax.Array, context: jax.Array) -> jax.Array:
    return self.decoder.denoise(actions, timesteps, context)


def dit_head(config: ml_collections.ConfigDict) -> DiTHead:
  """The DiT-Block head of ``config.decoder``."""
  d = config.decoder
  return DiTHead(d.width, d.depth, d.num_heads, d.mlp_ratio, dtype=compute_dtype(config))
