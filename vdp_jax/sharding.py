"""Device mesh and shardings for data-parallel (optionally FSDP) training (docs/design.md, "Compute").

One mesh over every device of every host with a single `data` axis. The batch is split along
its leading axis over `data`; parameters and optimiser state are replicated (plain data
parallelism: the gradient of the global mean loss is the average of the per-device gradients,
and XLA inserts the all-reduce), or, with FSDP, each large array is split along one of its
dimensions over the same axis (ZeRO-3 style; XLA all-gathers it for the forward pass and
reduce-scatters its gradient). The same code runs on one CPU, eight GPUs, or many hosts
(`jax.distributed`), which is what `pmap` did.

Parameters are created already sharded: `jax.eval_shape` gives the shapes without computing
anything, the shardings are derived from them, and `jit(init, out_shardings=...)` materialises
each shard on its own device, so no host ever holds a full replicated copy it then scatters.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def make_mesh(devices: Any = None, axis: str = DATA_AXIS) -> Mesh:
  """A 1-D mesh named `axis` over `devices` (default: all devices of all processes)."""
  devices = jax.devices() if devices is None else list(devices)
  if not devices:
    raise ValueError("make_mesh: no devices")
  return Mesh(np.asarray(devices), (axis,))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh, ndim: int = 1, axis: str = DATA_AXIS) -> NamedSharding:
  """Leading (batch) dimension split over `axis`, the other `ndim - 1` dimensions whole."""
  return NamedSharding(mesh, PartitionSpec(axis, *([None] * (ndim - 1))))


def fsdp_spec(shape: tuple[int, ...], num_shards: int, min_size: int, axis: str = DATA_AXIS) -> PartitionSpec:
  """PartitionSpec splitting the largest dimension divisible by `num_shards` (big_vision's
  'fsdp' rule); arrays below `min_size` elements or with no divisible dimension stay replicated
  (sharding tiny biases costs more in communication than it saves in memory)."""
  if num_shards == 1 or int(np.prod(shape, dtype=np.int64)) < min_size:
    return PartitionSpec()
  for dim in np.argsort(shape)[::-1]:
    if shape[dim] % num_shards == 0:
      spec = [None] * len(shape)
      spec[dim] = axis
      return PartitionSpec(*spec)
  return PartitionSpec()


def tree_shardings(
  abstract_tree: Any, mesh: Mesh, fsdp: bool = False, min_size: int = 2**14, axis: str = DATA_AXIS
) -> Any:
  """NamedSharding per leaf of an abstract pytree (from `jax.eval_shape`): replicated, or FSDP."""
  num_shards = mesh.shape[axis]

  def one(leaf):
    shape = tuple(getattr(leaf, "shape", ()))
    spec = fsdp_spec(shape, num_shards, min_size, axis) if fsdp else PartitionSpec()
    return NamedSharding(mesh, spec)

  return jax.tree.map(one, abstract_tree)


def create_sharded(
  init_fn: Callable[..., Any], mesh: Mesh, *args, fsdp: bool = False, min_size: int = 2**14
) -> tuple[Any, Any]:
  """Runs `init_fn(*args)` so each output leaf is born with its sharding.

  Args:
    init_fn: pure function of device arrays (e.g. rng -> TrainState).
    mesh: the device mesh.
    *args: its inputs (replicated).
    fsdp / min_size: see `tree_shardings`.

  Returns:
    (outputs, their shardings pytree).
  """
  abstract = jax.eval_shape(init_fn, *args)
  shardings = tree_shardings(abstract, mesh, fsdp=fsdp, min_size=min_size)
  outputs = jax.jit(init_fn, out_shardings=shardings)(*args)
  return outputs, shardings


def shard_batch(
  local_batch: Mapping[str, np.ndarray],
  mesh: Mesh,
  global_batch_size: int | None = None,
  axis: str = DATA_AXIS,
) -> dict[str, jax.Array]:
  """This host's rows (numpy) -> global jax.Arrays split over `axis` (multi-host safe).

  Args:
    local_batch: arrays with a leading dimension of B / process_count rows.
    mesh: the device mesh.
    global_batch_size: B (default: local rows * process count).
    axis: mesh axis of the batch.
  """
  out = {}
  for key, value in local_batch.items():
    value = np.asarray(value)
    rows = global_batch_size or value.shape[0] * jax.process_count()
    if rows % mesh.shape[axis]:
      raise ValueError(
        f"shard_batch: batch[{key!r}] has a global batch of {rows} rows, not divisible by the "
        f"{mesh.shape[axis]} devices of mesh axis {axis!r}; choose batch_size as a multiple"
      )
    out[key] = jax.make_array_from_process_local_data(
      batch_sharding(mesh, value.ndim, axis), value, (rows,) + value.shape[1:]
    )
  return out
