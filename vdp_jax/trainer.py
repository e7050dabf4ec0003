"""Train state, optimiser, EMA and the jitted data-parallel update step.

    tx, schedule = make_optimizer(config)             # AdamW, warmup + cosine, global-norm clip
    state, shardings = init_train_state(policy, tx, mesh, rng, config)   # born sharded
    step = make_train_step(policy, tx, schedule, config, shardings, mesh)
    state, metrics = step(state, batch, rng)          # state donated; rng = fold_in(rng, step)

The update is a pure function of (state, batch, rng) under `jax.jit` over a device mesh:
the batch is split over the `data` axis, and since the loss is the mean over the *global*
batch, its gradient is already the average of the per-device gradients (XLA inserts the
all-reduce that `pmap` + `lax.pmean` used to spell out). A step whose loss or gradient is not
finite leaves the state unchanged and reports `finite = False`, so the host can stop with the
offending batch (`NonFiniteLossError`) instead of training on garbage. With `config.grad_accum`
= k the step sums the gradients of k micro-batches in a `lax.scan` (`accumulated_loss_and_grads`)
before its one update; `config.optim.lr_scaling` ties the peak rate to the batch (`peak_lr`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from vdp_jax import sharding as sharding_lib


@flax.struct.dataclass
class TrainState:
  """Everything a resumed run needs besides the data position (which is `step`).

  Attributes:
    step: int32 scalar, number of updates applied.
    params: model parameters (float32 master weights, whatever the compute dtype).
    opt_state: optax state of `make_optimizer`'s transformation.
    ema_params: exponential moving average of `params`, used for evaluation and serving.
  """

  step: jax.Array
  params: Any
  opt_state: Any
  ema_params: Any


class NonFiniteLossError(FloatingPointError):
  """The loss or gradient norm was NaN / inf; the message names the step and the batch."""


LR_SCALINGS = ("none", "linear", "sqrt")


def peak_lr(config: ml_collections.ConfigDict) -> float:
  """optim.lr scaled with batch_size relative to optim.lr_reference_batch (optim.lr_scaling)."""
  o = config.optim
  rule = o.get("lr_scaling", "none")
  if rule not in LR_SCALINGS:
    raise ValueError(f"config.optim.lr_scaling: must be one of {LR_SCALINGS}, got {rule!r}")
  ratio = float(config.batch_size) / float(o.get("lr_reference_batch", config.batch_size))
  return float(o.lr) * {"none": 1.0, "linear": ratio, "sqrt": float(np.sqrt(ratio))}[rule]


def make_schedule(config: ml_collections.ConfigDict) -> optax.Schedule:
  """Linear warmup from 0 to the peak rate (`peak_lr`) over optim.warmup_steps, then cosine to
  peak * end_lr_ratio."""
  o = config.optim
  peak = peak_lr(config)
  warmup = int(min(o.warmup_steps, max(config.total_steps - 1, 0)))
  return optax.warmup_cosine_decay_schedule(
    init_value=0.0,
    peak_value=peak,
    warmup_steps=warmup,
    decay_steps=max(int(config.total_steps), warmup + 1),
    end_value=peak * o.end_lr_ratio,
  )


def _decay_mask(params):
  # Weight decay on matrices and kernels only: decaying biases and norm scales hurts and is
  # the usual exclusion (Loshchilov & Hutter; Diffusion Policy's transformer setup).
  return jax.tree.map(lambda p: p.ndim >= 2, params)


def make_optimizer(config: ml_collections.ConfigDict) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """(AdamW with global-norm clipping, its learning-rate schedule) from config.optim."""
  o = config.optim
  schedule = make_schedule(config)
  parts = []
  if o.grad_clip > 0:
    parts.append(optax.clip_by_global_norm(o.grad_clip))
  parts.append(
    optax.adamw(schedule, b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay, mask=_decay_mask)
  )
  return optax.chain(*parts), schedule


def ema_decay(step: jax.Array, power: float, max_decay: float) -> jax.Array:
  """EMA decay for the update after `step` previous updates: min(max_decay, 1 - (1 + step)^-power).

  0 for the first update (the average starts at the trained parameters, not at the random
  init), then rising towards max_decay; diffusers' EMAModel warmup, as in Diffusion Policy.
  """
  step = jnp.asarray(step, jnp.float32)
  return jnp.clip(1.0 - (1.0 + step) ** (-power), 0.0, max_decay)


def init_train_state(
  policy, tx: optax.GradientTransformation, mesh, rng: jax.Array, config: ml_collections.ConfigDict
) -> tuple[TrainState, Any]:
  """A fresh TrainState created already sharded (`sharding.create_sharded`); (state, shardings)."""

  def init(rng):
    params = policy.init(rng)
    return TrainState(
      step=jnp.zeros((), jnp.int32),
      params=params,
      opt_state=tx.init(params),
      ema_params=jax.tree.map(jnp.copy, params),
    )

  return sharding_lib.create_sharded(
    init, mesh, rng, fsdp=config.sharding.fsdp, min_size=config.sharding.fsdp_min_size
  )


def abstract_train_state(policy, tx, mesh, config) -> tuple[TrainState, Any]:
  """(ShapeDtypeStructs with shardings, shardings) of `init_train_state`, computing nothing."""

  def init(rng):
    params = policy.init(rng)
    return TrainState(jnp.zeros((), jnp.int32), params, tx.init(params), params)

  abstract = jax.eval_shape(init, jax.random.key(0))
  shardings = sharding_lib.tree_shardings(
    abstract, mesh, fsdp=config.sharding.fsdp, min_size=config.sharding.fsdp_min_size
  )
  return jax.tree.map(
    lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
  ), shardings


def loss_and_grads(policy, params, batch: Mapping[str, jax.Array], rng: jax.Array):
  """((loss, metrics), grads) of `policy.compute_loss` (mean over the global batch)."""
  return jax.value_and_grad(policy.compute_loss, has_aux=True)(params, batch, rng)


def _micro_batches(batch: Mapping[str, jax.Array], k: int, mesh) -> dict[str, jax.Array]:
  """(B, ...) -> (k, B / k, ...): micro-batch i holds rows i, i + k, i + 2k, ..., so every device
  keeps its own rows and contributes equally to each micro-batch (no data moves)."""
  out = {}
  for key, x in batch.items():
    if x.shape[0] % k:
      raise ValueError(f"grad_accum {k} does not divide batch[{key!r}]'s {x.shape[0]} rows")
    y = jnp.swapaxes(x.reshape((x.shape[0] // k, k) + x.shape[1:]), 0, 1)
    if mesh is not None:
      spec = jax.sharding.PartitionSpec(None, sharding_lib.DATA_AXIS, *([None] * (x.ndim - 1)))
      y = jax.lax.with_sharding_constraint(y, jax.sharding.NamedSharding(mesh, spec))
    out[key] = y
  return out


def accumulated_loss_and_grads(
  policy, params, batch: Mapping[str, jax.Array], rng: jax.Array, k: int, mesh=None
):
  """`loss_and_grads` of the whole batch, computed over k micro-batches in a `lax.scan`.

  Memory holds one micro-batch's activations. The objective's masked mean (sum over valid
  action steps / their count) is re-weighted by each micro-batch's share of the valid steps, and
  the auxiliary terms (means over samples) by 1 / k, so loss and gradient are the whole batch's
  up to float rounding. The diffusion noise and steps of micro-batch i are drawn from
  `fold_in(rng, i)`: a different draw than one big batch's, from the same distribution.
  """
  if k == 1:
    return loss_and_grads(policy, params, batch, rng)
  from vdp_jax.data import schema  # pylint: disable=import-outside-toplevel

  micro = _micro_batches(batch, k, mesh)
  mask = micro.get(schema.ACTION_PAD_MASK)
  if mask is None:
    shares = jnp.full((k,), 1.0 / k, jnp.float32)
  else:
    counts = jnp.sum(mask.reshape(k, -1).astype(jnp.float32), axis=1)  # (k,) valid steps each
    shares = counts / jnp.maximum(jnp.sum(counts), 1.0)
  objective_name = "bc_loss" if policy.method.objective == "regression" else "diffusion_loss"

  def one(params, micro_batch, key, share):
    loss, metrics = policy.compute_loss(params, micro_batch, key)
    objective = metrics[objective_name]
    return share * objective + (loss - objective) / k, metrics

  grad_fn = jax.value_and_grad(one, has_aux=True)

  def body(carry, xs):
    loss_sum, grad_sum, metric_sum = carry
    i, micro_batch, share = xs
    (loss, metrics), grads = grad_fn(params, micro_batch, jax.random.fold_in(rng, i), share)
    weights = {name: share if name == objective_name else 1.0 / k for name in metrics}
    metric_sum = {name: metric_sum[name] + weights[name] * metrics[name] for name in metrics}
    return (loss_sum + loss, jax.tree.map(jnp.add, grad_sum, grads), metric_sum), None

  first = jax.tree.map(lambda x: x[0], micro)
  _, metric_shapes = jax.eval_shape(policy.compute_loss, params, first, rng)
  init = (
    jnp.zeros((), jnp.float32),
    jax.tree.map(jnp.zeros_like, params),
    {name: jnp.zeros(m.shape, jnp.float32) for name, m in metric_shapes.items()},
  )
  (loss, grads, metrics), _ = jax.lax.scan(body, init, (jnp.arange(k), micro, shares))
  return (loss, metrics), grads


# What every update step reports besides its loss terms (the policy's compute_loss metrics).
STEP_METRICS = ("loss", "grad_norm", "param_norm", "lr", "ema_decay")


def make_train_step(
  policy,
  tx: optax.GradientTransformation,
  schedule: optax.Schedule,
  config: ml_collections.ConfigDict,
  state_shardings: Any,
  mesh,
) -> Callable:
  """Jitted `(state, batch, base_rng) -> (state, metrics)`; `state` is donated.

  metrics (replicated float32 scalars): loss, diffusion_loss, aux_loss, aux_mask_fraction,
  grad_norm (before clipping), param_norm, lr (of this update), ema_decay, finite (1 / 0).
  """
  power, max_decay = float(config.ema.power), float(config.ema.max_decay)
  accum = int(config.get("grad_accum", 1))

  def step_fn(state: TrainState, batch, base_rng):
    rng = jax.random.fold_in(base_rng, state.step)  # a fresh key per step, same after resume
    (loss, aux), grads = accumulated_loss_and_grads(policy, state.params, batch, rng, accum, mesh)
    grad_norm = optax.tree.norm(grads)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    decay = ema_decay(state.step, power, max_decay)
    ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
    new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    # A non-finite step must not poison the state: keep the old one, let the host raise.
    new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), new_state, state)
    metrics = {
      "loss": loss,
      **aux,
      "grad_norm": grad_norm,
      "param_norm": optax.tree.norm(state.params),
      "lr": schedule(state.step),
      "ema_decay": decay,
      "finite": finite.astype(jnp.float32),
    }
    return new_state, jax.tree.map(lambda m: jnp.asarray(m, jnp.float32), metrics)

  replicated = sharding_lib.replicated(mesh)
  return jax.jit(step_fn, out_shardings=(state_shardings, replicated), donate_argnums=(0,))


def local_rows(x) -> np.ndarray:
  """This process's rows of a batch-sharded jax.Array (or a numpy array) as numpy."""
  if isinstance(x, np.ndarray) or not hasattr(x, "addressable_shards"):
    return np.asarray(x)
  if x.is_fully_addressable:
    return np.asarray(x)
  shards = {}
  for shard in x.addressable_shards:
    start = (shard.index[0].start or 0) if shard.index else 0
    shards.setdefault(start, np.asarray(shard.data))
  return np.concatenate([shards[k] for k in sorted(shards)])


def describe_batch(batch: Mapping[str, Any]) -> str:
  """One line per key: shape, dtype, min / max / mean and the count of non-finite entries."""
  lines = []
  for key in sorted(batch):
    value = local_rows(batch[key])
    if value.dtype.kind in "fc":
      bad = int(np.size(value) - np.isfinite(value).sum())
      finite = value[np.isfinite(value)]
      stats = (
        f"min {finite.min():.4g} max {finite.max():.4g} mean {finite.mean():.4g}"
        if finite.size
        else "no finite values"
      )
      lines.append(f"  {key}: {value.shape} {value.dtype} {stats}, non-finite {bad}")
    else:
      lines.append(f"  {key}: {value.shape} {value.dtype} min {value.min()} max {value.max()}")
  return "\n".join(lines)


def check_finite(
  metrics: Mapping[str, float],
  step: int,
  batch: Mapping[str, Any],
  batch_number: int,
  dump_path: str | os.PathLike | None = None,
) -> None:
  """Raises NonFiniteLossError if `metrics` (host values of one step) say the step was not finite.

  Args:
    metrics: host metrics of the step (with `finite`, `loss`, `grad_norm`).
    step: the update number whose loss was evaluated.
    batch: the batch of that step (device or numpy arrays).
    batch_number: the loader's batch number (its position in the data stream).
    dump_path: where to save this host's rows of the batch as .npz for inspection.
  """
  if metrics["finite"] >= 0.5:
    return
  where = ""
  if dump_path:
    from vdp_jax.paths import as_path  # pylint: disable=import-outside-toplevel

    with as_path(dump_path).open("wb") as f:
      np.savez(f, **{k: local_rows(v) for k, v in batch.items()})
    where = f"; this host's rows saved to {dump_path}"
  raise NonFiniteLossError(
    f"non-finite training step {step}: loss {metrics['loss']}, grad_norm {metrics['grad_norm']}, "
    f"diffusion_loss {metrics.get('diffusion_loss')}, aux_loss {metrics.get('aux_loss')} on "
    f"batch number {batch_number}{where}. That update was skipped and training stops here, "
    f"without a checkpoint after the last good one. "
    f"Batch:\n{describe_batch(batch)}"
  )
