"""Joining a multi-process run: `jax.distributed.initialize` from whatever launched this process.

Every process of a run calls `initialize` before it touches a device (`vdp_jax.train` does with
`--config.distributed=True`). Where the coordinator, the process count and this process's id
come from, in order:

1. `VDP_COORDINATOR_ADDRESS`, `VDP_NUM_PROCESSES`, `VDP_PROCESS_ID`: set by `launch/multihost.py`
   for processes it starts itself (several on one machine, or one per host of a hand-made cluster);
2. the scheduler, detected by JAX itself: SLURM (`SLURM_JOB_ID`, `SLURM_PROCID`, ...; the
   coordinator is the job's first node, the port follows the job id or `JAX_COORDINATOR_PORT`),
   Cloud TPU VM metadata, Open MPI, Kubernetes.

Collectives between processes run over the accelerator's own fabric (NCCL, TPU ICI / DCN); for the
CPU backend they run over gloo (TCP), which is what lets one machine test a multi-process run.
Every process sends heartbeats to the coordination service; one that stops for
`heartbeat_timeout_s` (killed, its host gone) is declared dead and every other process aborts with
an error naming its task id, so a lost process never leaves the others blocked in a collective.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping

import jax

log = logging.getLogger("vdp_jax.distributed")

COORDINATOR_ENV = "VDP_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "VDP_NUM_PROCESSES"
PROCESS_ID_ENV = "VDP_PROCESS_ID"


def explicit_cluster(environ: Mapping[str, str] | None = None) -> dict[str, object]:
  """initialize's keyword arguments from the VDP_* variables; {} when none is set.

  Raises:
    ValueError: naming the variable, when only some are set or a number is not one.
  """
  environ = os.environ if environ is None else environ
  names = (COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV)
  present = [n for n in names if environ.get(n)]
  if not present:
    return {}
  missing = [n for n in names if n not in present]
  if missing:
    raise ValueError(f"{', '.join(present)} set but not {', '.join(missing)}: set all three, or none")
  try:
    count, index = int(environ[NUM_PROCESSES_ENV]), int(environ[PROCESS_ID_ENV])
  except ValueError as err:
    raise ValueError(f"{NUM_PROCESSES_ENV} and {PROCESS_ID_ENV} must be integers: {err}") from None
  if not 0 <= index < count:
    raise ValueError(f"{PROCESS_ID_ENV}={index} is not in [0, {NUM_PROCESSES_ENV}={count})")
  return {"coordinator_address": environ[COORDINATOR_ENV], "num_processes": count, "process_id": index}


def initialize(heartbeat_timeout_s: int = 100, initialization_timeout_s: int = 300) -> None:
  """Joins this process to its run (see the module docstring for where the cluster comes from).

  Args:
    heartbeat_timeout_s: silence after which a process counts as dead and the others abort.
    initialization_timeout_s: how long to wait for every process to reach the coordinator.
  """
  # Gloo is XLA:CPU's cross-process collective library; set explicitly so that a CPU run of
  # several processes does not depend on the default of the installed jax.
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  kwargs = explicit_cluster()
  jax.distributed.initialize(
    **kwargs,
    initialization_timeout=int(initialization_timeout_s),
    heartbeat_timeout_seconds=int(heartbeat_timeout_s),
    # A process leaving on an error waits this long at exit for the others to leave too; no
    # longer than it takes them to notice that it has gone.
    shutdown_timeout_seconds=int(heartbeat_timeout_s),
  )
  if jax.process_count() > 1 and jax.default_backend() == "cpu":
    # An XLA:CPU executable read back from the persistent compilation cache in a run of several
    # processes blocks in its first cross-process collective (jax 0.12.1; also where the process
    # reads the entry it wrote itself), so CPU runs of several processes compile afresh.
    jax.config.update("jax_enable_compilation_cache", False)
  log.info(
    "process %d of %d (%s), %d local of %d devices",
    jax.process_index(),
    jax.process_count(),
    "launch/multihost.py" if kwargs else "scheduler-detected",
    jax.local_device_count(),
    jax.device_count(),
  )
