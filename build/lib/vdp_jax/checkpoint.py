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

import json
import logging
import os
import signal
import threading
from collections.abc import Mapping
from typing import Any

import jax
import ml_collections
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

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
    self.directory = os.path.abspath(os.fspath(directory))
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

  def wait(self) -> None:
    """Blocks until the async save in flight (if any) is committed."""
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def _step_and_manager_dir(directory: str | os.PathLike, step: int | None) -> tuple[str, int | None]:
  """(the directory of orbax steps, step): a path to one step's directory (``.../checkpoints/3000``)
  is accepted for its parent and that step."""
  path = os.path.abspath(os.fspath(directory))
  name = os.path.basename(path)
  if name.isdigit() and all(os.path.isdir(os.path.join(path, item)) for item in ("state", "config")):
    if step is not None and step != int(name):
      raise ValueError(f"{path} is the checkpoint of step {name}, but step={step} was asked for")
    return os.path.dirname(path), int(name)
  return path, step


def _missing_checkpoint_error(directory: str) -> FileNotFoundError:
  """The error for a directory holding no finished checkpoint, saying what it holds instead."""
  if not os.path.isdir(directory):
    return FileNotFoundError(f"checkpoint directory {directory} does not exist")
  entries = sorted(os.listdir(directory))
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
  if not os.path.isdir(directory):
    raise _missing_checkpoint_error(directory)
  manager = ocp.CheckpointManager(directory, item_names=ITEMS, options=ocp.CheckpointManagerOptions(read_only=True))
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
  state_dir = os.path.join(directory, str(step), "state")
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


class PreemptionGuard:
  """Turns SIGTERM (and SIGINT, optionally) into a flag the training loop polls.

  The handler only sets a flag: saving from inside a signal handler could interrupt orbax or a
  jitted computation halfway. `requested` is checked after each step; the loop then saves and
  returns. Previous handlers are restored on exit.
  """

  def __init__(self, signals=(signal.SIGTERM,)):
    self.signals = tuple(signals)
    self._event = threading.Event()
    self._previous: dict[int, Any] = {}
    self.received: int | None = None

  def _handle(self, signum, frame):  # pylint: disable=unused-argument
    self.received = signum
    self._event.set()
    log.warning("received signal %d: saving a checkpoint after this step, then exiting", signum)

  @property
  def requested(self) -> bool:
    return self._event.is_set()

  def __enter__(self):
    if threading.current_thread() is threading.main_thread():
      for s in self.signals:
        self._previous[s] = signal.signal(s, self._handle)
    return self

  def __exit__(self, *exc):
    for s, handler in self._previous.items():
      signal.signal(s, handler)
    return False
