r"""Train VolumeDP: `python -m vdp_jax.train --config=configs/libero.py:spatial --workdir=runs/spatial`.

    --config=FILE.py:VARIANT   a config file's get_config(VARIANT) (configs/*.py), locked
    --config.FIELD=VALUE       override one field (a typo or a wrong type fails at once)
    --workdir=DIR              checkpoints, TensorBoard events, metrics.jsonl, eval artifacts;
                               a run restarted with the same workdir resumes where it stopped
    --stop_at_step=N           stop (and checkpoint) at step N < total_steps, e.g. for a job
                               scheduler's time slot; the schedule still spans total_steps

`train(config, workdir)` reads top to bottom like big_vision's train.py: mesh, input, model,
optimiser, sharded state, update step, checkpoint / resume, evaluator, loop. Outputs:
    <workdir>/config.json              the resolved config
    <workdir>/checkpoints/<step>/      orbax (see vdp_jax.checkpoint; serves on its own)
    <workdir>/tb/                      TensorBoard scalars (tensorboardX, no TensorFlow needed)
    <workdir>/metrics.jsonl            the same scalars, one JSON object per log step
    <workdir>/eval/step_<k>/           rollout GIFs, token-weight pictures, reports
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

from vdp_jax import checkpoint as checkpoint_lib
from vdp_jax import geometry, trainer
from vdp_jax import sharding as sharding_lib
from vdp_jax.data import loader as loader_lib
from vdp_jax.data import rlds, transforms
from vdp_jax.eval.training_eval import MJXEvaluator

log = logging.getLogger("vdp_jax.train")


# ----------------------------------------------------------------------------- config checks
def validate_config(config: ml_collections.ConfigDict) -> None:
  """Semantic checks before any work; ValueError naming the config field."""

  def need(ok: bool, field: str, message: str):
    if not ok:
      raise ValueError(f"config.{field}: {message}")

  m = config.model
  need(len(m.image_hw) == 2, "model.image_hw", f"expected (H, W), got {tuple(m.image_hw)}")
  need(
    len(m.volume.grid_shape) == 3,
    "model.volume.grid_shape",
    f"expected (X, Y, Z), got {tuple(m.volume.grid_shape)}",
  )
  try:
    geometry.check_bounds(np.asarray(m.volume.bounds, np.float64))
  except ValueError as err:
    need(False, "model.volume.bounds", str(err))
  paths = tuple(p for p in config.data.paths if p)
  need(bool(paths), "data.paths", "no RLDS dataset directories; pass --config.data.paths=\"('DIR',)\"")
  for p in paths:
    need(os.path.isdir(p), "data.paths", f"{p!r} is not a directory")
  if config.data.get("check_bounds", True):
    try:
      rlds.check_dataset_bounds(paths, m.volume.bounds)
    except FileNotFoundError as err:
      need(False, "data.paths", str(err))
    except ValueError as err:
      need(False, "model.volume.bounds", f"{err}; --config.data.check_bounds=False trains with them anyway")
  need(
    len(config.data.weights) in (0, len(paths)),
    "data.weights",
    f"{len(config.data.weights)} weights for {len(paths)} paths (give one per path, or none)",
  )
  cameras = tuple(c for c in config.data.cameras if c)
  need(
    len(cameras) == config.model.num_cameras,
    "data.cameras",
    f"{cameras} names {len(cameras)} cameras but model.num_cameras is {config.model.num_cameras}",
  )
  need(config.batch_size >= 1, "batch_size", f"must be >= 1, got {config.batch_size}")
  need(config.total_steps >= 1, "total_steps", f"must be >= 1, got {config.total_steps}")
  devices = jax.device_count()
  need(
    config.batch_size % devices == 0,
    "batch_size",
    f"{config.batch_size} is not divisible by the {devices} devices of the data axis",
  )
  need(
    config.checkpoint.best_mode in ("min", "max"),
    "checkpoint.best_mode",
    f"must be 'min' or 'max', got {config.checkpoint.best_mode!r}",
  )
  need(config.checkpoint.every >= 1, "checkpoint.every", f"must be >= 1, got {config.checkpoint.every}")
  need(config.log_every >= 1, "log_every", f"must be >= 1, got {config.log_every}")
  need(
    config.data.augment in ("none", "shift", "crop"),
    "data.augment",
    f"must be 'none', 'shift' or 'crop', got {config.data.augment!r}",
  )
  need(
    config.transfer_guard in ("allow", "log", "disallow"),
    "transfer_guard",
    f"must be 'allow', 'log' or 'disallow', got {config.transfer_guard!r}",
  )
  if config.eval.every:
    need(bool(config.eval.task), "eval.task", "eval.every > 0 needs an MJX task name")


def check_bounds_cover(config: ml_collections.ConfigDict, norm_stats: Mapping[str, Any]) -> list[str]:
  """Warnings for end-effector ranges (state[:3] min / max of the data) outside the volume bounds."""
  lo, hi = (np.asarray(b, np.float64) for b in config.model.volume.bounds)
  smin = np.asarray(norm_stats["state"]["min"][:3])
  smax = np.asarray(norm_stats["state"]["max"][:3])
  out = []
  for axis, name in enumerate("xyz"):
    if smin[axis] < lo[axis] or smax[axis] > hi[axis]:
      out.append(
        f"end effector {name} in [{smin[axis]:.3f}, {smax[axis]:.3f}] leaves model.volume.bounds "
        f"[{lo[axis]:.3f}, {hi[axis]:.3f}]: voxels do not cover the whole workspace of the data"
      )
  return out


# ----------------------------------------------------------------------------- input
def make_loader(config: ml_collections.ConfigDict, mesh, start_batch: int = 0) -> loader_lib.Loader:
  d = config.data
  sample = transforms.SampleConfig(
    cameras=tuple(c for c in d.cameras if c),
    obs_horizon=config.model.obs_horizon,
    action_horizon=config.model.action_horizon,
    max_aux_points=d.max_aux_points,
    frames=transforms.FrameConfig(
      image_hw=tuple(config.model.image_hw), augment=d.augment, shift_pad=d.shift_pad, crop_scale=d.crop_scale
    ),
    depth=config.model.ablation.token_selection == "depth",  # GT-depth ablation (Table IV e)
  )
  loader_config = loader_lib.LoaderConfig(
    batch_size=config.batch_size,
    sample=sample,
    seed=config.seed,
    num_workers=d.num_workers,
    worker_type=d.worker_type,
    prefetch_batches=d.prefetch_batches,
    shuffle_window_episodes=d.shuffle_window_episodes,
    augment=d.augment != "none",
  )
  paths = [p for p in d.paths if p]
  return loader_lib.Loader(
    paths,
    loader_config,
    weights=list(d.weights) or None,
    mesh=mesh,
    data_axis=sharding_lib.DATA_AXIS,
    start_batch=start_batch,
  )


# ----------------------------------------------------------------------------- logging
class MetricWriter:
  """Scalars to TensorBoard (tensorboardX, if installed) and to metrics.jsonl; process 0 only."""

  def __init__(self, workdir: str, enabled: bool = True):
    self.enabled = enabled
    self.tb = None
    self.jsonl = None
    if not enabled:
      return
    # Open for the whole run (closed in close()), flushed after every write.
    self.jsonl = open(os.path.join(workdir, "metrics.jsonl"), "a", encoding="utf-8")  # noqa: SIM115
    try:
      from tensorboardX import SummaryWriter  # pylint: disable=import-outside-toplevel

      self.tb = SummaryWriter(os.path.join(workdir, "tb"))
    except ImportError:
      log.warning(
        "tensorboardX is not installed (pip install 'tensorboardX>=2.6'): metrics go to metrics.jsonl only"
      )

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    values = {k: float(v) for k, v in values.items()}
    self.jsonl.write(json.dumps({"step": int(step), **values}) + "\n")
    self.jsonl.flush()
    if self.tb is not None:
      for key, value in values.items():
        self.tb.add_scalar(key, value, step)
      self.tb.flush()

  def image(self, step: int, tag: str, image: np.ndarray) -> None:
    if self.enabled and self.tb is not None:
      self.tb.add_image(tag, np.asarray(image), step, dataformats="HWC")

  def close(self) -> None:
    if self.jsonl is not None:
      self.jsonl.close()
    if self.tb is not None:
      self.tb.close()


def _progress(config, total: int, initial: int):
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel

  return tqdm(
    total=total,
    initial=initial,
    disable=not (config.progress and jax.process_index() == 0),
    dynamic_ncols=True,
    desc="train",
    unit="step",
  )


# ----------------------------------------------------------------------------- train
def train(
  config: ml_collections.ConfigDict, workdir: str, stop_at_step: int | None = None, evaluator: Any = None
) -> dict[str, Any]:
  """Trains (or resumes) a run; returns {"step", "metrics" (last logged), "stopped" reason}.

  Args:
    config: a train config (vdp_jax/presets.py `train_config` fields).
    workdir: run directory; an existing checkpoint there is resumed.
    stop_at_step: stop early at this step (checkpointed); None: config.total_steps.
    evaluator: optional object with `run(step, params) -> dict of scalars` (default: an MJX
      evaluator when config.eval.every > 0).

  Raises:
    trainer.NonFiniteLossError: a step had a NaN / inf loss or gradient.
  """
  validate_config(config)
  os.makedirs(workdir, exist_ok=True)
  is_main = jax.process_index() == 0
  total = int(config.total_steps)
  stop = min(total, int(stop_at_step)) if stop_at_step is not None else total

  # Mesh: every device of every host along one `data` axis.
  mesh = sharding_lib.make_mesh()

  # Checkpoint first: a resumed run takes its normalisation statistics from the checkpoint,
  # so a dataset edited in between cannot silently change what the network's inputs mean.
  ckpt = checkpoint_lib.Checkpointer(
    os.path.join(workdir, "checkpoints"),
    every=config.checkpoint.every,
    keep=config.checkpoint.keep,
    keep_best=config.checkpoint.keep_best,
    best_metric=config.checkpoint.best_metric,
    best_mode=config.checkpoint.best_mode,
    async_save=config.checkpoint.async_save,
  )
  resume_step = ckpt.latest_step()

  # Input.
  loader = make_loader(config, mesh)
  if resume_step is None:
    norm_stats = loader.norm_stats(config.data.norm_stats_cache or None)
  else:
    _, norm_stats, _ = checkpoint_lib.read_config(ckpt.directory, resume_step)
  for warning in check_bounds_cover(config, norm_stats):
    log.warning(warning)

  # Model and optimiser.
  from vdp_jax.models import make_policy  # pylint: disable=import-outside-toplevel

  policy = make_policy(config.model, norm_stats=norm_stats)  # config.model.method
  tx, schedule = trainer.make_optimizer(config)

  # State: born sharded, or restored onto the same shardings.
  rng = jax.random.key(config.seed)
  init_rng, train_rng = jax.random.split(rng)
  if resume_step is None:
    state, shardings = trainer.init_train_state(policy, tx, mesh, init_rng, config)
  else:
    abstract, shardings = trainer.abstract_train_state(policy, tx, mesh, config)
    state, _, _ = ckpt.restore(abstract, resume_step)
    log.info("resumed from %s at step %d", ckpt.directory, resume_step)
  start = int(jax.device_get(state.step))
  train_rng = jax.device_put(train_rng, sharding_lib.replicated(mesh))
  step_fn = trainer.make_train_step(policy, tx, schedule, config, shardings, mesh)

  if is_main:
    with open(os.path.join(workdir, "config.json"), "w", encoding="utf-8") as f:
      f.write(config.to_json_best_effort(indent=2))
  writer = MetricWriter(workdir, enabled=is_main)
  if evaluator is None and config.eval.every:
    evaluator = MJXEvaluator(config, policy, workdir, writer)

  result = {"step": start, "metrics": {}, "stopped": "done"}
  if start >= stop:
    ckpt.close()
    writer.close()
    result["stopped"] = "already at stop step"
    return result

  loader.start_batch = start  # one batch per step: batch number == step
  batches: Iterator = iter(loader)
  bar = _progress(config, stop, start)
  window: list[dict[str, float]] = []
  t_window = time.perf_counter()
  last_logged: dict[str, float] = {}

  def finish(prev) -> None:
    """Host side of a dispatched step: fetch its metrics, stop on NaN, log every log_every."""
    nonlocal t_window, last_logged
    prev_step, prev_batch, prev_metrics = prev
    host = {k: float(v) for k, v in jax.device_get(prev_metrics).items()}
    dump = os.path.join(workdir, f"nonfinite_batch_step{prev_step}_p{jax.process_index()}.npz")
    trainer.check_finite(host, prev_step, prev_batch, batch_number=prev_step, dump_path=dump)
    done = prev_step + 1
    window.append(host)
    bar.set_postfix(loss=f"{host['loss']:.4f}", refresh=False)
    if done % config.log_every == 0 or done == stop:
      elapsed = time.perf_counter() - t_window
      mean = {f"train/{k}": float(np.mean([w[k] for w in window])) for k in window[0] if k != "finite"}
      mean["train/lr"] = window[-1]["lr"]
      mean["perf/step_time_s"] = elapsed / len(window)
      mean["perf/samples_per_s"] = config.batch_size * len(window) / elapsed
      writer.scalars(done, mean)
      last_logged = {**last_logged, **mean}
      window.clear()
      t_window = time.perf_counter()

  pending = None  # (step, batch, metrics on device) of the last dispatched step
  step = start
  with checkpoint_lib.PreemptionGuard() as guard, jax.transfer_guard(config.transfer_guard):
    try:
      while step < stop:
        batch = next(batches)
        if step == start:
          with jax.transfer_guard("allow"):
            policy.check_obs({k: trainer.local_rows(batch[k]) for k in policy.obs_keys})
        state, metrics = step_fn(state, batch, train_rng)
        # The previous step's metrics are read while this one runs, so the device never waits.
        with jax.transfer_guard("allow"):
          if pending is not None:
            finish(pending)
          pending = (step, batch, metrics)
          step += 1
          bar.update(1)
          eval_due = (
            evaluator is not None and config.eval.every and (step % config.eval.every == 0 or step == stop)
          )
          save_due = step % config.checkpoint.every == 0 and step < stop
          if step % config.log_every == 0 or eval_due or save_due:
            finish(pending)  # logs, evals and saves see every step up to this one
            pending = None
          if eval_due:
            eval_metrics = evaluator.run(step, state.ema_params)
            writer.scalars(step, eval_metrics)
            last_logged = {**last_logged, **eval_metrics}
          if save_due:
            ckpt.save(step, state, config, norm_stats, metrics=last_logged)
        if guard.requested:
          result["stopped"] = f"signal {guard.received}"
          break
      if pending is not None:
        with jax.transfer_guard("allow"):
          finish(pending)
    finally:
      bar.close()
      batches.close()
  # Always leave a checkpoint at the last step (end of run, stop_at_step, or SIGTERM).
  with jax.transfer_guard("allow"):
    ckpt.save(step, state, config, norm_stats, metrics=last_logged)
  ckpt.close()
  writer.close()
  result.update(step=step, metrics=last_logged)
  log.info("stopped at step %d (%s)", step, result["stopped"])
  return result


# ----------------------------------------------------------------------------- CLI
def _define_flags(flag_values=None):
  """Defines the command line's flags on ``flag_values`` (default absl's FLAGS)."""
  from absl import flags  # pylint: disable=import-outside-toplevel
  from ml_collections import config_flags  # pylint: disable=import-outside-toplevel

  flag_values = flags.FLAGS if flag_values is None else flag_values
  config_flags.DEFINE_config_file(
    "config",
    None,
    "Config file and variant, e.g. configs/libero.py:spatial",
    flag_values=flag_values,
    lock_config=True,
  )
  flags.DEFINE_string(
    "workdir",
    None,
    "Run directory (checkpoints, logs); resumed if it holds a checkpoint",
    flag_values=flag_values,
  )
  flags.DEFINE_integer(
    "stop_at_step",
    None,
    "Stop (and checkpoint) at this step; default config.total_steps",
    flag_values=flag_values,
  )
  flags.mark_flags_as_required(["config", "workdir"], flag_values=flag_values)
  return flag_values


def parse_flags_or_exit(argv: list[str]) -> list[str]:
  """Parses the command line into absl's FLAGS; a bad `--config.*` override exits (status 2)
  naming the key, before anything is loaded or created, and ``--help`` lists the flags. Returns
  the remaining (positional) arguments."""
  from absl import flags  # pylint: disable=import-outside-toplevel

  from vdp_jax import cli  # pylint: disable=import-outside-toplevel

  rest = cli.parse_or_exit(
    flags.FLAGS, argv, prog="vdp_jax.train", doc=__doc__, define=_define_flags, config_flags=("config",)
  )
  return [argv[0], *rest]


def main(argv) -> None:
  import sys  # pylint: disable=import-outside-toplevel

  from absl import flags  # pylint: disable=import-outside-toplevel

  from vdp_jax import cli  # pylint: disable=import-outside-toplevel

  del argv
  flags_ = flags.FLAGS
  config = flags_.config
  if config.distributed:
    # Before anything touches a device: coordinator and process id come from SLURM, the TPU VM
    # metadata or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID.
    jax.distributed.initialize()
  try:
    validate_config(config)
  except ValueError as err:
    cli.fail("vdp_jax.train", str(err), 2, error=err)
  from absl import logging as absl_logging  # pylint: disable=import-outside-toplevel

  # Our progress and warnings at INFO; orbax's per-save INFO chatter would bury the progress bar.
  absl_logging.set_verbosity(absl_logging.WARNING)
  logging.getLogger("vdp_jax").setLevel(logging.INFO)
  if config.eval.every:  # the MJX evaluator's first import of mujoco.mjx, without its missing-Warp notice
    with cli.quiet_missing_warp():
      from vdp_jax import envs  # noqa: F401  # pylint: disable=import-outside-toplevel,unused-import
  advice = "then rerun the same command: it resumes from the last finished checkpoint"
  with cli.exit_on_disk_full("vdp_jax.train", where=os.path.abspath(flags_.workdir), advice=advice):
    result = train(config, flags_.workdir, stop_at_step=flags_.stop_at_step)
  if jax.process_index() == 0:
    print(json.dumps({"step": result["step"], "stopped": result["stopped"], **result["metrics"]}))


if __name__ == "__main__":
  import sys

  from absl import app  # pylint: disable=import-outside-toplevel

  _define_flags()
  remaining = parse_flags_or_exit(sys.argv)
  app.run(main, flags_parser=lambda _: remaining)  # parsed once: a second parse would reload the config
