"""Checkpoints with orbax: async saves, keep the last n and the best, auto-resume, self-contained.

Layout of `<workdir>/checkpoints/<step>/`:
    state/        TrainState (step, params, opt_state, ema_params), sharded tensorstore arrays
    config/       the run's full config as JSON
    norm_stats/   the action / state min-max statistics the policy normalises with
so `load_policy(<workdir>/checkpoints)` rebuilds a serving policy from the directory
alone, without the dataset or the config file.

Crash safety: orbax writes each step into a temporary directory and renames it to `<step>` only
once every item is complete, so a process killed with SIGKILL at any moment leaves either the
finished step or a temporary directory that `latest_step` ignores and the next start removes
(`cleanup_tmp_directories`). SIGTERM (preemption, `scancel`) is turned into a flag that the
training loop checks after each step; it then saves synchronously and exits (`PreemptionGuard`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any

import jax
import ml_collections
import orbax.checkpoint as ocp
from etils import epath
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from vdp_jax.paths import as_path, is_uri

ITEMS = ("state", "config", "norm_stats")
log = logging.getLogger("vdp_jax.checkpoint")


def _best_metric_fn(name: str, mode: str):
  sign = 1.0 if mode == "max" else -1.0
  # BestN keeps the largest values; min-mode metrics are negated.
  return lambda metrics: sign * float(metrics[name])


class Checkpointer:
  """orbax CheckpointManager for one run's directory.

  Args:
    directory: `<workdir>/checkpoints`.
    every: save period in steps (`maybe_save` skips other steps).
    keep: most recent checkpoints kept.
    keep_best: best checkpoints kept in addition (by `best_metric`, mode `best_mode`); 0: none.
    best_metric: key of the metrics dict passed to `save`.
    best_mode: "min" or "max".
    async_save: write in a background thread while training goes on.
  """

  def __init__(
    self,
    directory: str | os.PathLike,
    every: int = 1000,
    keep: int = 3,
    keep_best: int = 1,
    best_metric: str = "train/loss",
    best_mode: str = "min",
    async_save: bool = True,
  ):
    if every < 1 or keep < 1 or keep_best < 0:
      raise ValueError(
        f"Checkpointer: need every >= 1, keep >= 1, keep_best >= 0; got {every}, {keep}, {keep_best}"
      )
    if best_mode not in ("min", "max"):
      raise ValueError(f"Checkpointer: best_mode must be 'min' or 'max'; got {best_mode!r}")
    self.directory: epath.Path = as_path(directory)  # local or an object store (gs://...)
    self.every = int(every)
    self.best_metric = best_metric
    policies = [pp.LatestN(n=keep)]
    if keep_best:
      # Checkpoints saved without that metric (e.g. before the first evaluation) are not
      # ranked and are governed by LatestN alone.
      policies.append(
        pp.BestN(
          get_metric_fn=_best_metric_fn(best_metric, best_mode),
          reverse=False,
          n=keep_best,
          keep_checkpoints_without_metrics=False,
        )
      )
    options = ocp.CheckpointManagerOptions(
      save_interval_steps=1,  # the period is applied in maybe_save, so forced saves are exact
      preservation_policy=pp.AnyPreservationPolicy(policies),
      enable_async_checkpointing=async_save,
      cleanup_tmp_directories=True,
      create=True,
    )
    self.manager = ocp.CheckpointManager(self.directory, item_names=ITEMS, options=options)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def save(
    self,
    step: int,
    state,
    config: ml_collections.ConfigDict,
    norm_stats: Mapping[str, Any] | None,
    metrics: Mapping[str, float] | None = None,
  ) -> bool:
    """Starts saving `state` at `step` (async unless disabled); False if that step exists."""
    if step in self.manager.all_steps():
      return False
    metrics = {k: float(v) for k, v in (metrics or {}).items()}
    if self.best_metric not in metrics:
      metrics = None
    return self.manager.save(
      step,
      args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        config=ocp.args.JsonSave(json.loads(config.to_json_best_effort())),
        norm_stats=ocp.args.JsonSave(dict(norm_stats or {})),
      ),
      metrics=metrics,
      force=True,
    )

  def maybe_save(self, step: int, *args, **kwargs) -> bool:
    """`save` when step is a multiple of `every`."""
    return self.save(step, *args, **kwargs) if step % self.every == 0 else False

  def restore(self, abstract_state, step: int | None = None):
    """(state, config dict, norm_stats) of `step` (default latest), arrays placed as
    `abstract_state`'s ShapeDtypeStructs say (shape, dtype, sharding)."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    out = self.manager.restore(
      step,
      args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        config=ocp.args.JsonRestore(),
        norm_stats=ocp.args.JsonRestore(),
      ),
    )
    return out["state"], out["config"], out["norm_stats"]

  def set_aside(self, step: int) -> epath.Path:
    """Moves the unrestorable checkpoint of `step` out of the directory orbax manages, into
    `<workdir>/corrupt_checkpoints/<step>` (kept for inspection), so that a new save of that step
    and retention no longer see it; returns where it went."""
    aside = self.directory.parent / "corrupt_checkpoints"
    target = aside / str(step)
    n = 1
    while target.exists():
      target = aside / f"{step}-{n}"
      n += 1
    aside.mkdir(parents=True, exist_ok=True)
    (self.directory / str(step)).rename(target)
    self.manager.reload()
    return target

  def wait(self) -> None:
    """Blocks until the async save in flight (if any) is committed."""
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def _step_and_manager_dir(directory: str | os.PathLike, step: int | None) -> tuple[epath.Path, int | None]:
  """(the directory of orbax steps, step): a path to one step's directory (``.../checkpoints/3000``)
  is accepted for its parent and that step."""
  path = as_path(directory)
  name = path.name
  if name.isdigit() and all((path / item).is_dir() for item in ("state", "config")):
    if step is not None and step != int(name):
      raise ValueError(f"{path} is the checkpoint of step {name}, but step={step} was asked for")
    return path.parent, int(name)
  return path, step


def _missing_checkpoint_error(directory: epath.Path) -> FileNotFoundError:
  """The error for a directory holding no finished checkpoint, saying what it holds instead."""
  if not directory.is_dir():
    return FileNotFoundError(f"checkpoint directory {directory} does not exist")
  entries = sorted(p.name for p in directory.iterdir())
  unfinished = [e for e in entries if "tmp" in e]
  if unfinished:
    return FileNotFoundError(
      f"no finished checkpoint in {directory}: only unfinished saves ({', '.join(unfinished)}), left by a "
      f"run stopped while saving; resume training to write a complete one"
    )
  return FileNotFoundError(
    f"no checkpoint in {directory} (expected step directories such as 1000/ with state/, config/ and "
    f"norm_stats/ inside, as <workdir>/checkpoints holds; found {entries[:5] or 'nothing'})"
  )


def _flatten(tree: Any, prefix: str) -> dict[str, Any]:
  if isinstance(tree, Mapping):
    out = {}
    for key, value in tree.items():
      out.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out
  return {prefix: tree}


def config_changes(
  saved: Mapping[str, Any], new: Mapping[str, Any], prefix: str = ""
) -> tuple[list[str], list[str]]:
  """(fields whose value differs, fields only one side has) between two config dicts, each as
  ``"model.decoder.width: 32 -> 64"``; tuples and lists compare equal (JSON keeps lists only)."""
  a = _flatten(json.loads(json.dumps(saved, default=str)), prefix)
  b = _flatten(json.loads(json.dumps(new, default=str)), prefix)
  changed = [f"{k}: {a[k]!r} -> {b[k]!r}" for k in sorted(a.keys() & b.keys()) if a[k] != b[k]]
  one_side = [f"{k}: {a[k]!r} -> (absent)" for k in sorted(a.keys() - b.keys())]
  one_side += [f"{k}: (absent) -> {b[k]!r}" for k in sorted(b.keys() - a.keys())]
  return changed, one_side


@contextlib.contextmanager
def _absl_warnings_off():
  """Raises the absl logger (orbax logs through it) to ERROR for the duration."""
  logger = logging.getLogger("absl")
  previous = logger.level
  logger.setLevel(logging.ERROR)
  try:
    yield
  finally:
    logger.setLevel(previous)


def read_config(
  directory: str | os.PathLike, step: int | None = None
) -> tuple[ml_collections.ConfigDict, dict, int]:
  """(config, norm_stats, step) stored with a checkpoint, without touching the arrays.

  Args:
    directory: `<workdir>/checkpoints` (or one step's directory inside it).
    step: which step (default: the latest finished one).

  Raises:
    FileNotFoundError: naming the directory, when it holds no finished checkpoint (or not `step`).
  """
  directory, step = _step_and_manager_dir(directory, step)
  if not directory.is_dir():
    raise _missing_checkpoint_error(directory)
  options = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False)
  with _absl_warnings_off():  # orbax warns that a read-only manager is read-only, on every open
    manager = ocp.CheckpointManager(directory, item_names=ITEMS, options=options)
  try:
    steps = list(manager.all_steps())
    step = manager.latest_step() if step is None else step
    if step is None:
      raise _missing_checkpoint_error(directory)
    if step not in steps:
      raise FileNotFoundError(f"no checkpoint of step {step} in {directory}; its steps are {sorted(steps)}")
    out = manager.restore(
      step, args=ocp.args.Composite(config=ocp.args.JsonRestore(), norm_stats=ocp.args.JsonRestore())
    )
  finally:
    manager.close()
  return ml_collections.ConfigDict(out["config"]), dict(out["norm_stats"] or {}), int(step)


def load_policy(directory: str | os.PathLike, step: int | None = None, use_ema: bool = True):
  """A serving policy from a checkpoint directory alone: (policy, params, config).

  Restores the parameters only (the EMA copy by default; the raw ones where a checkpoint holds
  no EMA copy or ``use_ema`` is False), with the config and normalisation statistics saved beside
  them: no optimiser state is built or read. The policy follows the saved ``config.model.method``.

  Args:
    directory: `<workdir>/checkpoints` (or one step's directory inside it).
    step: which step (default: the latest finished one).
    use_ema: return the EMA parameters (what evaluation uses) instead of the raw ones.

  Raises:
    FileNotFoundError: the directory holds no finished checkpoint (message says what it holds).
  """
  from vdp_jax.models import make_policy  # pylint: disable=import-outside-toplevel

  config, norm_stats, step = read_config(directory, step)
  directory, _ = _step_and_manager_dir(directory, step)
  policy = make_policy(config.model, norm_stats=norm_stats or None)
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  abstract = jax.tree.map(
    lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device), jax.eval_shape(policy.init, jax.random.key(0))
  )
  state_dir = directory / str(step) / "state"
  with ocp.PyTreeCheckpointer() as reader:
    saved = set(reader.metadata(state_dir).item_metadata.tree)
    name = "ema_params" if use_ema and "ema_params" in saved else "params"
    restored = reader.restore(
      state_dir,
      args=ocp.args.PyTreeRestore(
        item={name: abstract},
        restore_args={name: ocp.checkpoint_utils.construct_restore_args(abstract)},
        partial_restore=True,
      ),
    )
  return policy, restored[name], config


def export_policy(directory: str | os.PathLike, out: str | os.PathLike, step: int | None = None) -> epath.Path:
  """Writes the serving part of a checkpoint to `out`: the EMA parameters (the raw ones where it
  holds no EMA copy), the config and the normalisation statistics, as a checkpoint of the same
  layout (`<out>/<step>`), without the raw parameters and the optimiser state, which with AdamW
  are three quarters of the bytes. ``load_policy(out)`` and ``read_config(out)`` read it as they
  read the original; training cannot resume from it.

  Use: train where the accelerators are, evaluate where the simulator is (launch/compare.py
  ``--stage=train --export_to``).

  Returns the directory of the exported step.
  """
  _, norm_stats, step = read_config(directory, step)
  _, params, config = load_policy(directory, step)
  writer = Checkpointer(out, every=1, keep=1, keep_best=0, async_save=False)
  try:
    writer.save(step, {"ema_params": params}, config, norm_stats)
  finally:
    writer.close()
  return as_path(out) / str(step)


class PreemptionGuard:
  """Turns SIGTERM and SIGINT (Ctrl-C) into a flag the training loop polls; a second one exits at once.

  The first signal only sets `requested`: saving from inside a signal handler could interrupt orbax
  or a jitted computation halfway, so the loop finishes its step, saves and returns. A second signal
  ends the process on the spot (status 128 + signal number, one line on stderr, no traceback): orbax
  commits a checkpoint by renaming a finished temporary directory, so the save in flight is lost but
  the last finished checkpoint stays intact, as after SIGKILL.

  Python runs signal handlers in the main thread between bytecodes, which can be minutes late while
  it waits in XLA (compiling, or blocked on a step). So the signals are watched through
  `signal.set_wakeup_fd`, which the interpreter's C-level handler writes to the moment a signal
  arrives, by a thread that counts them. Handlers and the wakeup fd are restored on exit; outside
  the main thread the guard does nothing (signals can only be handled there).
  """

  def __init__(self, signals=(signal.SIGTERM, signal.SIGINT)):
    self.signals = tuple(int(s) for s in signals)
    self._event = threading.Event()
    self._previous: dict[int, Any] = {}
    self._previous_fd: int | None = None
    self._pair: tuple[socket.socket, socket.socket] | None = None
    self._thread: threading.Thread | None = None
    self.received: int | None = None

  @property
  def requested(self) -> bool:
    return self._event.is_set()

  @property
  def name(self) -> str:
    """The name of the signal received (``SIGINT``), or "" before any."""
    return signal.Signals(self.received).name if self.received is not None else ""

  def _handle(self, signum, frame):  # pylint: disable=unused-argument
    # The watcher thread does the work; this Python-level handler only has to exist, since the
    # interpreter writes to the wakeup fd for signals that have one.
    pass

  def _received(self, signum: int) -> None:
    if self._event.is_set():
      name = signal.Signals(signum).name
      os.write(
        2,
        f"vdp_jax: second {name}: exiting now without saving; the next run resumes from the last finished "
        f"checkpoint\n".encode(),
      )
      os._exit(128 + signum)  # pylint: disable=protected-access
    self.received = signum
    self._event.set()
    log.warning(
      "received %s: saving a checkpoint after this step, then exiting (%s again exits at once, "
      "without saving)",
      signal.Signals(signum).name,
      "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name,
    )

  def _watch(self, reader: socket.socket) -> None:
    while True:
      try:
        data = reader.recv(64)
      except OSError:
        return
      if not data:  # the write end was closed by __exit__
        return
      for signum in data:
        if signum in self.signals:
          self._received(signum)

  def __enter__(self):
    if threading.current_thread() is not threading.main_thread():
      return self
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    self._pair = (reader, writer)
    self._previous_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    self._thread = threading.Thread(target=self._watch, args=(reader,), name="PreemptionGuard", daemon=True)
    self._thread.start()
    for s in self.signals:
      self._previous[s] = signal.signal(s, self._handle)
    return self

  def __exit__(self, *exc):
    for s, handler in self._previous.items():
      signal.signal(s, handler)
    self._previous.clear()
    if self._pair is not None:
      signal.set_wakeup_fd(self._previous_fd if self._previous_fd is not None else -1)
      reader, writer = self._pair
      writer.close()
      self._thread.join(timeout=5)
      reader.close()
      self._pair = None
    return False


# ----------------------------------------------------------------------------- workdir lock
class ResumeError(RuntimeError):
  """A workdir this run cannot continue as asked (locked by another run, a checkpoint of a different
  model, no restorable checkpoint); the message says what to do. The command line exits 2."""


class WorkdirLock:
  """One trainer per workdir: an exclusive `flock` on `<workdir>/.lock`, which names its holder.

  The file holds the holder's pid, host, start time and command line, so a second trainer can say
  who is using the workdir. The kernel releases the lock when its holder dies, however it dies, so a
  `.lock` left by a killed run is taken over (with a warning naming the dead holder) rather than
  blocking the workdir. On file systems without `flock` the holder's pid is checked instead, which
  only works for a holder on this host.
  """

  def __init__(self, workdir: str | os.PathLike):
    # flock needs a local (or network-mounted) file: an object store has no locks, so there
    # the lock is skipped with a warning (acquire).
    self.workdir = as_path(workdir)
    self.path = os.fspath(self.workdir / ".lock")
    self._fd: int | None = None

  @staticmethod
  def _describe(holder: Mapping[str, Any]) -> str:
    return (
      f"pid {holder.get('pid')} on host {holder.get('host')} (started {holder.get('started')}, "
      f"command: {holder.get('command')})"
    )

  def _read(self, fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 65536).decode("utf-8", "replace")
    try:
      holder = json.loads(text)
    except ValueError:
      return {}
    return holder if isinstance(holder, dict) else {}

  def _locked_error(self, holder: Mapping[str, Any]) -> ResumeError:
    workdir = self.workdir
    who = self._describe(holder) if holder else "another process"
    return ResumeError(
      f"workdir {workdir} is in use by {who}: two trainers in one workdir would interleave metrics and "
      f"delete each other's checkpoints. Wait for that run to finish, stop it (kill -TERM "
      f"{holder.get('pid', 'PID')}; it saves and exits), or pass another --workdir. If that process no "
      f"longer exists, delete {self.path}"
    )

  def acquire(self) -> "WorkdirLock":
    import fcntl  # pylint: disable=import-outside-toplevel

    if is_uri(self.workdir):
      log.warning(
        "workdir %s is an object store, which has no file locks: start one trainer there only", self.workdir
      )
      return self

    while True:
      fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
      try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except BlockingIOError:
        holder = self._read(fd)
        os.close(fd)
        raise self._locked_error(holder) from None
      except OSError as err:  # no flock on this file system: judge by the holder's pid
        holder = self._read(fd)
        if holder and holder.get("pid") != os.getpid() and _holder_alive(holder):
          os.close(fd)
          raise self._locked_error(holder) from None
        log.warning(
          "%s: file locks are not supported here (%s); only runs on this host are detected", self.path, err
        )
      # The file may have been deleted (released) between open and flock: then the lock held is on
      # a file no other trainer can see, so try again on the current one.
      try:
        same = os.path.samestat(os.fstat(fd), os.stat(self.path))
      except FileNotFoundError:
        same = False
      if same:
        break
      os.close(fd)
    previous = self._read(fd)
    if previous and previous.get("pid") != os.getpid():
      log.warning(
        "took over the stale lock %s of %s: that run ended without releasing it (killed or crashed)",
        self.path,
        self._describe(previous),
      )
    mine = {
      "pid": os.getpid(),
      "host": socket.gethostname(),
      "started": time.strftime("%Y-%m-%d %H:%M:%S %z"),
      "command": " ".join(sys.argv),
    }
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, json.dumps(mine).encode())
    os.fsync(fd)
    self._fd = fd
    return self

  def release(self) -> None:
    if self._fd is None:
      return
    try:
      os.unlink(self.path)  # while still holding it, so no one locks the file being removed
    except FileNotFoundError:
      pass
    os.close(self._fd)
    self._fd = None

  def __enter__(self):
    return self.acquire()

  def __exit__(self, *exc):
    self.release()
    return False


def _holder_alive(holder: Mapping[str, Any]) -> bool:
  if holder.get("host") != socket.gethostname():
    return True  # cannot be checked from here
  try:
    os.kill(int(holder["pid"]), 0)
  except ProcessLookupError:
    return False
  except (PermissionError, KeyError, TypeError, ValueError):
    return True
  return True


# ----------------------------------------------------------------------------- fine-tuning
class InitFromError(ValueError):
  """config.init_from names a checkpoint whose parameters do not fit this model; the message
  names the parameter, both shapes and the config fields that differ."""


# The model fields whose change is expected to change parameter shapes or the parameter tree:
# parameters they reshape or add are initialised afresh (and listed), all others must fit.
REINIT_FIELDS = ("model.num_cameras", "model.action_dim", "model.method")


def parse_init_from(spec: str) -> tuple[epath.Path, int | None]:
  """'DIR' or 'DIR@STEP' -> (checkpoints directory, step or None for the latest). DIR is a
  checkpoints directory, one step's directory or a workdir holding checkpoints/."""
  where, sep, step = str(spec).rpartition("@")
  if not sep or not step.isdigit():
    where, step = str(spec), ""
  path = as_path(where)
  if (path / "checkpoints").is_dir():
    path = path / "checkpoints"
  return path, int(step) if step else None


def _flat(tree: Any) -> dict[str, Any]:
  return {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def merge_init_params(
  source: Any, target: Any, source_config: Mapping[str, Any], config: Mapping[str, Any]
) -> tuple[Any, list[str], list[str]]:
  """`target` (this run's fresh parameters) with every leaf that `source` has at the same path and
  shape replaced by the source's value; returns (merged, loaded paths, re-initialised lines).

  A leaf the source lacks, or one whose shape differs while one of REINIT_FIELDS changed, keeps
  its fresh value and is listed as "path (source shape -> new shape)".

  Raises:
    InitFromError: a shape differs although none of REINIT_FIELDS changed.
  """
  src, new = _flat(source), _flat(target)
  changed, _ = config_changes(source_config, config)
  expected = [c for c in changed if c.split(":")[0] in REINIT_FIELDS]
  loaded, fresh = [], []
  merged = {}
  for path, value in new.items():
    old = src.get(path)
    if old is not None and tuple(old.shape) == tuple(value.shape):
      merged[path] = old
      loaded.append(path)
      continue
    if old is not None and not expected:
      model_changes = [c for c in changed if c.startswith("model.")]
      raise InitFromError(
        f"config.init_from: parameter {path} has shape {tuple(old.shape)} in the checkpoint but "
        f"{tuple(value.shape)} in this model; model fields that differ (checkpoint -> now): "
        f"{'; '.join(model_changes) or 'none'}. Only a change of "
        f"{', '.join(f.removeprefix('model.') for f in REINIT_FIELDS)} re-initialises parameters"
      )
    merged[path] = value
    fresh.append(f"{path} ({'absent' if old is None else tuple(old.shape)} -> {tuple(value.shape)})")
  leaves = [merged[jax.tree_util.keystr(k)] for k, _ in jax.tree_util.tree_flatten_with_path(target)[0]]
  return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(target), leaves), loaded, fresh
