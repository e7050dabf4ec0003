r"""Start a multi-process run: several processes on this machine, or one task of a cluster job.

    # 2 processes x 2 CPU devices on this machine (what the tests run):
    python launch/multihost.py --processes=2 --devices_per_process=2 -- \
        python -m vdp_jax.train --config=configs/libero.py:spatial --workdir=runs/spatial
    # one task of a SLURM job or of a TPU VM slice (launch/slurm.sbatch, launch/tpu_vm.sh):
    python launch/multihost.py --task -- python -m vdp_jax.train --config=... --workdir=...

Every process runs the command with `--config.distributed=True` (added when absent), so it
joins the run through `vdp_jax.distributed.initialize`: with `--processes=N` this launcher
starts N copies and tells each its place in `VDP_COORDINATOR_ADDRESS` (127.0.0.1 and a free
port), `VDP_NUM_PROCESSES` and `VDP_PROCESS_ID`; with `--task` it becomes the command
(`exec`), and the scheduler's environment (SLURM, TPU VM metadata) says where it belongs.

Local runs are supervised the way `srun --kill-on-bad-exit` supervises a job: each output line
is prefixed with its process (`[p1] ...`); when a process fails (non-zero status or a signal)
the launcher names it and waits `--grace_s` for the others, which abort on their own once the
coordination service misses the dead one's heartbeats (`config.distributed_heartbeat_s`), then
stops any still running; it exits with the status of the first failure. SIGTERM / SIGINT to the
launcher go to every process, which saves a checkpoint and exits (vdp_jax.checkpoint.PreemptionGuard).

`--emulate=slurm` sets SLURM's variables (SLURM_JOB_ID, SLURM_PROCID, SLURM_NTASKS, ...) instead
of the VDP_* ones, so a test can run `launch/slurm.sbatch` with this launcher standing in for
`srun` and the processes find each other through JAX's own SLURM detection; `--as_is` runs the
command unchanged (a scheduler's wrapper script that adds the flag itself).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

DISTRIBUTED_FLAG = "--config.distributed=True"


def task_command(command: Sequence[str]) -> list[str]:
  """`command` with --config.distributed=True appended unless it already holds it."""
  command = list(command)
  if not command:
    raise ValueError("no command given after --")
  return command if DISTRIBUTED_FLAG in command else command + [DISTRIBUTED_FLAG]


def free_port() -> int:
  with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
    s.bind(("127.0.0.1", 0))
    return int(s.getsockname()[1])


def process_env(
  base: dict[str, str], index: int, count: int, port: int, devices_per_process: int, emulate: str
) -> dict[str, str]:
  """The environment of local process `index` of `count` (coordinator 127.0.0.1:`port`)."""
  env = dict(base)
  if emulate == "slurm":
    env.update(
      SLURM_JOB_ID=str(port),
      SLURM_STEP_NODELIST="127.0.0.1",
      SLURM_STEP_NUM_NODES="1",
      SLURM_NTASKS=str(count),
      SLURM_PROCID=str(index),
      SLURM_LOCALID=str(index),
      JAX_COORDINATOR_PORT=str(port),
    )
  else:
    env.update(
      VDP_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", VDP_NUM_PROCESSES=str(count), VDP_PROCESS_ID=str(index)
    )
  if devices_per_process:
    # XLA:CPU's device count is fixed when the process starts; other backends ignore the flag.
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices_per_process}"])
    if emulate == "slurm":  # JAX gives a SLURM task only device SLURM_LOCALID unless told otherwise
      env["JAX_LOCAL_DEVICE_IDS"] = ",".join(str(d) for d in range(devices_per_process))
  return env


def describe_exit(code: int) -> str:
  if code < 0:
    try:
      return f"was killed by {signal.Signals(-code).name}"
    except ValueError:
      return f"was killed by signal {-code}"
  return f"exited with status {code}"


def _pump(index: int, stream, out) -> None:
  for line in iter(stream.readline, ""):
    out.write(f"[p{index}] {line}")
    out.flush()
  stream.close()


def run_local(
  command: Sequence[str],
  processes: int,
  devices_per_process: int = 0,
  emulate: str = "none",
  grace_s: float = 60.0,
  port: int | None = None,
) -> int:
  """Runs `processes` copies of `command` as one run and supervises them; returns the exit status."""
  port = port or free_port()
  print(
    f"multihost: {processes} processes, coordinator 127.0.0.1:{port}"
    + (f", {devices_per_process} devices each" if devices_per_process else ""),
    flush=True,
  )
  children: list[subprocess.Popen] = []
  pumps = []
  for index in range(processes):
    child = subprocess.Popen(
      list(command),
      env=process_env(dict(os.environ), index, processes, port, devices_per_process, emulate),
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
      bufsize=1,
    )
    children.append(child)
    print(f"multihost: process {index}: pid {child.pid}", flush=True)
    pump = threading.Thread(target=_pump, args=(index, child.stdout, sys.stdout), daemon=True)
    pump.start()
    pumps.append(pump)

  def forward(signum, frame):  # pylint: disable=unused-argument
    for child in children:
      if child.poll() is None:
        child.send_signal(signum)

  previous = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
  first_failure: tuple[int, int] | None = None  # (process, status)
  failed_at = 0.0
  stopped_by_launcher: set[int] = set()
  try:
    while any(child.poll() is None for child in children):
      for index, child in enumerate(children):
        code = child.poll()
        if code not in (None, 0) and first_failure is None:
          first_failure = (index, code)
          failed_at = time.monotonic()
          running = [i for i, c in enumerate(children) if c.poll() is None]
          print(
            f"multihost: process {index} (pid {child.pid}) {describe_exit(code)}; waiting up to "
            f"{grace_s:.0f} s for processes {running} to stop",
            flush=True,
          )
      if first_failure is not None and time.monotonic() - failed_at > grace_s:
        for index, child in enumerate(children):
          if child.poll() is None:
            stopped_by_launcher.add(index)
            child.terminate()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(c.poll() is None for c in children):
          time.sleep(0.1)
        for child in children:
          if child.poll() is None:
            child.kill()
      time.sleep(0.1)
  finally:
    for s, handler in previous.items():
      signal.signal(s, handler)
    for pump in pumps:
      pump.join(timeout=5)
  for index, child in enumerate(children):
    how = " (stopped by the launcher)" if index in stopped_by_launcher else ""
    print(f"multihost: process {index} (pid {child.pid}) {describe_exit(child.returncode)}{how}", flush=True)
  if first_failure is None:
    return 0
  index, code = first_failure
  print(
    f"multihost: the run failed: process {index} {describe_exit(code)} first", file=sys.stderr, flush=True
  )
  return 128 - code if code < 0 else code


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(description=__doc__.split("\n", maxsplit=1)[0])
  where = parser.add_mutually_exclusive_group(required=True)
  where.add_argument("--processes", type=int, help="start this many processes on this machine")
  where.add_argument("--task", action="store_true", help="be one task of a cluster job (exec the command)")
  parser.add_argument("--devices_per_process", type=int, default=0, help="XLA:CPU devices per process")
  parser.add_argument("--emulate", choices=("none", "slurm"), default="none", help="which variables to set")
  parser.add_argument("--grace_s", type=float, default=60.0, help="wait after a failure before stopping")
  parser.add_argument("--port", type=int, default=None, help="coordinator port (default: a free one)")
  parser.add_argument("--as_is", action="store_true", help="run the command without adding the flag")
  parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ...")
  return parser


def main(argv: Sequence[str] | None = None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  command = args.command[1:] if args.command[:1] == ["--"] else args.command
  try:
    command = list(command) if args.as_is and command else task_command(command)
  except ValueError as err:
    parser.error(str(err))
  if args.task:
    sys.stdout.flush()
    os.execvp(command[0], command)
  if args.processes < 1:
    parser.error(f"--processes must be >= 1, got {args.processes}")
  return run_local(command, args.processes, args.devices_per_process, args.emulate, args.grace_s, args.port)


if __name__ == "__main__":
  sys.exit(main())
