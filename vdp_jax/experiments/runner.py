"""Child processes of the experiments: a runner of argv that logs to a file, and SIGTERM forwarding.

A scheduler's time limit (SIGTERM) reaches the experiment's process; `forward_signal` passes it
on to the running child (vdp_jax.train then saves a checkpoint and exits) and marks the loop as
stopped, so `raise_if_stopped` ends it with `Interrupted` instead of recording a failure, and
the same command resumes later. One experiment runs per process, so the state is module-wide.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shlex
import signal
import subprocess
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

from vdp_jax.paths import as_path

# The repository root (vdp_jax is installed in editable mode): children run from here, so the
# relative config paths of their commands (configs/mjx.py) resolve.
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# A runner runs `argv`, appending its output to the log file at the second argument, and returns
# the exit status.
Runner = Callable[[list[str], str], int]


class Interrupted(Exception):
  """SIGTERM reached the experiment: the running child was stopped; nothing is marked failed."""


# The running child and the signal received, shared with the handler.
_ACTIVE: dict[str, Any] = {"child": None, "signal": None}


def load_config_module(path: str) -> ModuleType:
  """The config file at `path` (absolute, or relative to the repository root) as a module, loaded
  the way config_flags loads `--config=FILE.py:VARIANT`; its `get_config(variant)` builds a config."""
  full = path if os.path.isabs(path) else os.path.join(REPO_ROOT, path)
  spec = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(full))[0], full)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def subprocess_runner(jax_cache: str = "") -> Runner:
  """A runner of `argv` from the repository root that appends its output to `log_path` and returns
  the exit status. With `jax_cache` (unless JAX_COMPILATION_CACHE_DIR is set already) the children
  share XLA's persistent compilation cache: seeds and tasks with the same shapes compile once."""
  env = dict(os.environ)
  if jax_cache and "JAX_COMPILATION_CACHE_DIR" not in env:
    env["JAX_COMPILATION_CACHE_DIR"] = jax_cache

  def run(argv: list[str], log_path: str) -> int:
    # The child's output streams into a local log file (an object store takes whole files only).
    log_file = as_path(log_path)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with log_file.open("a", encoding="utf-8") as log:
      log.write(f"$ {shlex.join(argv)}\n")
      log.flush()
      proc = subprocess.Popen(argv, cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
      _ACTIVE["child"] = proc
      try:
        return proc.wait()
      finally:
        _ACTIVE["child"] = None

  return run


def forward_signal(signum, frame) -> None:  # pylint: disable=unused-argument
  """SIGTERM handler: passes the signal on to the running child and marks the loop as stopped."""
  _ACTIVE["signal"] = signum
  child = _ACTIVE["child"]
  if child is not None and child.poll() is None:
    child.send_signal(signum)


def stop_signal() -> int | None:
  """The signal that stopped the loop, or None while it runs."""
  return _ACTIVE["signal"]


def clear_stop() -> None:
  """Forgets a received signal, so that the next loop in this process runs."""
  _ACTIVE["signal"] = None


def raise_if_stopped() -> None:
  if _ACTIVE["signal"] is not None:
    raise Interrupted(f"stopped by signal {_ACTIVE['signal']}")


@contextlib.contextmanager
def forwarding_sigterm() -> Iterator[None]:
  """SIGTERM goes to `forward_signal` inside the block (a signal received earlier is forgotten);
  the previous handler is restored after it."""
  clear_stop()
  previous = signal.signal(signal.SIGTERM, forward_signal)
  try:
    yield
  finally:
    signal.signal(signal.SIGTERM, previous)
