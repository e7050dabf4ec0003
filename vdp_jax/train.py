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

import contextlib
import json
import logging
import os
import signal
import time
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

from vdp_jax import checkpoint as checkpoint_lib
from vdp_jax import geometry, presets, trainer
from vdp_jax import sharding as sharding_lib
from vdp_jax.data import loader as loader_lib
from vdp_jax.data import rlds, schema, transforms
from vdp_jax.eval.training_eval import MJXEvaluator
from vdp_jax.models import volume as volume_lib
from vdp_jax.paths import PathLike, as_path, is_uri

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
  sampler = m.volume.get("sampler", "gather")
  need(
    sampler in volume_lib.SAMPLERS,
    "model.volume.sampler",
    f"must be one of {', '.join(map(repr, volume_lib.SAMPLERS))}, got {sampler!r}",
  )
  paths = tuple(p for p in config.data.paths if p)
  need(bool(paths), "data.paths", "no RLDS dataset directories; pass --config.data.paths=\"('DIR',)\"")
  for p in paths:
    need(as_path(p).is_dir(), "data.paths", f"{p!r} is not a directory")
  if config.data.get("check_bounds", True):
    try:
      rlds.check_dataset_bounds(paths, m.volume.bounds)
    except (FileNotFoundError, rlds.DatasetError, schema.SchemaError) as err:  # not a readable dataset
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
  if config.get("init_from"):
    source, _ = checkpoint_lib.parse_init_from(config.init_from)
    need(source.is_dir(), "init_from", f"{config.init_from!r}: no checkpoint directory {source}")
  need(config.batch_size >= 1, "batch_size", f"must be >= 1, got {config.batch_size}")
  need(config.total_steps >= 1, "total_steps", f"must be >= 1, got {config.total_steps}")
  devices = jax.device_count()
  need(
    config.batch_size % devices == 0,
    "batch_size",
    f"{config.batch_size} is not divisible by the {devices} devices of the data axis",
  )
  accum = config.get("grad_accum", 1)
  need(accum >= 1, "grad_accum", f"must be >= 1, got {accum}")
  need(
    config.batch_size % (devices * accum) == 0,
    "grad_accum",
    f"batch_size {config.batch_size} is not divisible by {devices} devices x {accum} micro-batches "
    f"(each device's rows are split into grad_accum equal parts)",
  )
  need(
    config.optim.get("lr_scaling", "none") in trainer.LR_SCALINGS,
    "optim.lr_scaling",
    f"must be one of {trainer.LR_SCALINGS}, got {config.optim.get('lr_scaling')!r}",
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
  best = config.checkpoint.best_metric
  if config.checkpoint.keep_best and best not in logged_metrics(config):
    if not config.eval.every and config.eval.task and best in _eval_metrics(config.eval.task):
      # Evaluation switched off for this run (a comparison evaluates afterwards): not a typo.
      log.warning("checkpoint.best_metric %r: eval.every is 0, so no best checkpoint is kept", best)
    else:
      need(
        False,
        "checkpoint.best_metric",
        f"{best!r} is not a metric this run logs, so no best checkpoint would be kept; one of "
        f"{', '.join(logged_metrics(config))}"
        f"{'' if config.eval.every else ', or eval/<eval.task>/success_rate etc. with eval.every > 0'} "
        f"(or checkpoint.keep_best=0)",
      )


def logged_metrics(config: ml_collections.ConfigDict) -> list[str]:
  """The scalars a run of `config` logs (metrics.jsonl keys), for checking checkpoint.best_metric.

  The loss terms follow the method: its objective's loss (diffusion_loss or bc_loss) and, for a
  method with an auxiliary loss, aux_loss and aux_mask_fraction (absent where the config switches
  that loss off; the loop warns when best_metric never appears)."""
  from vdp_jax.models.methods import METHODS, Method  # pylint: disable=import-outside-toplevel

  names = [f"train/{k}" for k in trainer.STEP_METRICS]
  method = METHODS.get(config.model.get("method", "volumedp"))
  if method is not None:
    names.append("train/bc_loss" if method.objective == "regression" else "train/diffusion_loss")
    if method.aux_loss is not Method.aux_loss:
      names += ["train/aux_loss", "train/aux_mask_fraction"]
  names += ["perf/step_time_s", "perf/samples_per_s"]
  if config.eval.every and config.eval.task:
    names += _eval_metrics(config.eval.task)
  return names


def _eval_metrics(task: str) -> list[str]:
  return [f"eval/{task}/{k}" for k in ("success_rate", "mean_length", "seconds")]  # MJXEvaluator.run's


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
  from vdp_jax.models import make_policy  # pylint: disable=import-outside-toplevel

  d = config.data
  sample = transforms.SampleConfig(
    cameras=tuple(c for c in d.cameras if c),
    obs_horizon=config.model.obs_horizon,
    action_horizon=config.model.action_horizon,
    max_aux_points=d.max_aux_points,
    frames=transforms.FrameConfig(
      image_hw=tuple(config.model.image_hw), augment=d.augment, shift_pad=d.shift_pad, crop_scale=d.crop_scale
    ),
    # The method says whether it reads ground-truth depth (VolumeDP's Table IV e token source).
    depth=schema.DEPTH in make_policy(config.model).obs_keys,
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
  """Scalars to TensorBoard (tensorboardX, if installed) and to metrics.jsonl; process 0 only.

  A local metrics.jsonl is appended to and flushed per write; an object store has no appends, so
  there the file is rewritten whole (a few hundred kB over a long run) at each write.

  A resumed run (`resume_step`, 0 for a fresh start) first drops the rows of steps after it:
  those were logged by a run that stopped (SIGKILL, a crash) before checkpointing them, and are
  logged again as the steps are retrained, so every step appears once. TensorBoard is told the
  same through `purge_step`.
  """

  def __init__(self, workdir: PathLike, enabled: bool = True, resume_step: int = 0):
    self.enabled = enabled
    self.tb = None
    self.jsonl = None
    self._rows: list[str] | None = None  # an object store's whole file, rewritten per write
    if not enabled:
      return
    workdir = as_path(workdir)
    self.path = workdir / "metrics.jsonl"
    _drop_rows_after(self.path, resume_step)
    if is_uri(self.path):
      self._rows = self.path.read_text(encoding="utf-8").splitlines(True) if self.path.exists() else []
    else:
      # Open for the whole run (closed in close()), flushed after every write.
      self.jsonl = self.path.open("a", encoding="utf-8")
    try:
      from tensorboardX import SummaryWriter  # pylint: disable=import-outside-toplevel

      purge = resume_step + 1 if resume_step else None
      self.tb = SummaryWriter(os.fspath(workdir / "tb"), purge_step=purge)
    except ImportError:
      log.warning(
        "tensorboardX is not installed (pip install 'tensorboardX>=2.6'): metrics go to metrics.jsonl only"
      )

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    values = {k: float(v) for k, v in values.items()}
    line = json.dumps({"step": int(step), **values}) + "\n"
    if self._rows is not None:
      self._rows.append(line)
      self.path.write_text("".join(self._rows), encoding="utf-8")
    else:
      self.jsonl.write(line)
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


def _drop_rows_after(path: PathLike, step: int) -> None:
  """Rewrites the metrics file `path` without its rows of steps > `step` (and without a last line cut
  off by a kill); the new file replaces the old one in one rename."""
  path = as_path(path)
  if not path.exists():
    return
  lines = path.read_text(encoding="utf-8").splitlines(True)
  kept = []
  for line in lines:
    try:
      row = json.loads(line)
    except ValueError:
      continue
    if isinstance(row, dict) and int(row.get("step", 0)) <= step:
      kept.append(line if line.endswith("\n") else line + "\n")
  if kept == lines:
    return
  tmp = path.parent / (path.name + ".tmp")
  tmp.write_text("".join(kept), encoding="utf-8")
  tmp.replace(path)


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


# ----------------------------------------------------------------------------- resume
def _short(err: BaseException) -> str:
  text = " ".join(str(err).split())
  return f"{type(err).__name__}: {text[:300]}{'...' if len(text) > 300 else ''}"


def check_same_model(saved: ml_collections.ConfigDict, config: ml_collections.ConfigDict, where: str) -> None:
  """Raises ResumeError naming the config.model fields that differ from the run's saved config.

  Fields only one side has (a model option added to the code since the run started) are warned
  about, not refused: the restore then tells whether the parameters still fit. A changed
  implementation choice (presets.IMPLEMENTATION_FIELDS: the sampler, remat, the pooling kernels)
  computes the same model, and is logged, not refused."""
  changed, one_side = checkpoint_lib.config_changes(
    saved.to_dict().get("model", {}), json.loads(config.model.to_json_best_effort()), "model"
  )
  switched = [c for c in changed if c.split(":", 1)[0] in presets.IMPLEMENTATION_FIELDS]
  changed = [c for c in changed if c not in switched]
  for line in switched:
    log.info("resuming with another implementation of the same model (saved -> now): %s", line)
  if changed:
    raise checkpoint_lib.ResumeError(
      f"the run in {where} was trained with a different model; config fields (saved -> now): "
      f"{'; '.join(changed)}. Resume with the run's own model config (saved in that checkpoint's config/) "
      f"or start a new run in another --workdir"
    )
  for line in one_side:
    log.warning("config field only in the saved run or only in this config (saved -> now): %s", line)


def restore_latest_good(ckpt, abstract, steps: list[int], config, bad: dict[int, str]) -> Any:
  """(state, step) of the newest of `steps` that restores. Newer steps that fail are moved aside
  (Checkpointer.set_aside) with one warning each, once an older one restored: a failure of every
  step is more likely a mismatch with this config than damage, so then nothing is moved and
  ResumeError lists each step's error and the config fields that differ from the newest's."""
  for step in steps:
    if step in bad:
      continue
    try:
      state, _, _ = ckpt.restore(abstract, step)
    except Exception as err:  # pylint: disable=broad-except  # any damage: try the previous checkpoint
      bad[step] = _short(err)
      continue
    for bad_step in sorted(b for b in bad if b > step):
      target = ckpt.set_aside(bad_step)
      log.warning(
        "checkpoint step %d cannot be restored (%s): moved to %s; resuming from step %d instead",
        bad_step,
        bad[bad_step],
        target,
        step,
      )
    return state, step
  errors = "; ".join(f"step {k}: {v}" for k, v in sorted(bad.items(), reverse=True))
  hint = ""
  try:
    saved, _, _ = checkpoint_lib.read_config(ckpt.directory, max(steps))
    now = json.loads(config.to_json_best_effort())
    changed, one_side = checkpoint_lib.config_changes(saved.to_dict(), now)
    if changed or one_side:
      fields = "; ".join((changed + one_side)[:12])
      hint = f". Config fields that differ from the run's (saved -> now): {fields}"
  except Exception:  # pylint: disable=broad-except  # the hint is optional
    pass
  raise checkpoint_lib.ResumeError(
    f"no checkpoint in {ckpt.directory} can be restored ({errors}){hint}. Resume with the run's own config, "
    f"or move {ckpt.directory} away to start the run afresh"
  )


# ----------------------------------------------------------------------------- fine-tuning
def init_from_checkpoint(config: ml_collections.ConfigDict, state, shardings):
  """`state` with the EMA parameters of the checkpoint config.init_from ('DIR[@STEP]') as both its
  parameters and their EMA; the optimiser state stays fresh (a new run), and the normalisation
  statistics stay this run's own (computed from its data before). The EMA weights are the ones
  the source run evaluates and serves with. Parameters the checkpoint lacks, or whose shape
  changed with the camera count, action dimension or method, keep their fresh initialisation and
  are listed; any other shape change raises checkpoint.InitFromError."""
  directory, step = checkpoint_lib.parse_init_from(config.init_from)
  _, source, source_config = checkpoint_lib.load_policy(directory, step, use_ema=True)
  _, _, step = checkpoint_lib.read_config(directory, step)
  now = json.loads(config.to_json_best_effort())
  merged, loaded, fresh = checkpoint_lib.merge_init_params(
    jax.device_get(source), state.params, source_config.to_dict(), now
  )
  unused = len(jax.tree.leaves(source)) - len(loaded)

  def place(tree, fresh_tree):
    def one(value, fresh_value, sharding):
      if value is fresh_value:
        return fresh_value
      host = np.asarray(value)
      return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(one, tree, fresh_tree, shardings.params)

  ema_merged, _, _ = checkpoint_lib.merge_init_params(
    jax.device_get(source), state.ema_params, source_config.to_dict(), now
  )
  log.warning(
    "init_from %s step %d (EMA weights): %d of %d parameter arrays loaded, %d re-initialised%s%s",
    directory,
    step,
    len(loaded),
    len(jax.tree.leaves(state.params)),
    len(fresh),
    "".join(f"\n  re-initialised: {line}" for line in fresh),
    f"\n  {unused} arrays of the checkpoint are not used by this model" if unused else "",
  )
  return state.replace(params=place(merged, state.params), ema_params=place(ema_merged, state.ema_params))


# ----------------------------------------------------------------------------- train
# How long a process waits for the slowest one to compile the train step (a large model on a
# busy host takes minutes; a process that dies meanwhile is caught by the heartbeat instead).
COMPILE_BARRIER_TIMEOUT_S = 3600


def _compile_everywhere(step_fn, state, batch, rng):
  """`step_fn` compiled for these arguments, returned once every process has compiled it.

  A process joining a collective gets about 30 s to find its peers (gloo's context set-up, and
  NCCL's is similar), while compile times differ between processes (each compiles, or reads
  the compilation cache, on its own). The barrier runs on the coordination service, not on a
  collective, so it has a timeout of its own."""
  compiled = step_fn.lower(state, batch, rng).compile()
  if jax.process_count() > 1:
    import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel

    ocp.multihost.sync_global_processes("vdp_train_step_compiled", timeout=COMPILE_BARRIER_TIMEOUT_S)
  return compiled


def train(
  config: ml_collections.ConfigDict, workdir: PathLike, stop_at_step: int | None = None, evaluator: Any = None
) -> dict[str, Any]:
  """Trains (or resumes) a run; returns {"step", "metrics" (of the last step), "stopped" reason}.

  SIGTERM or SIGINT (Ctrl-C) stop it after the current step with a checkpoint of that step
  (stopped: "signal N"); a second one exits the process at once (checkpoint.PreemptionGuard).

  Args:
    config: a train config (vdp_jax/presets.py `train_config` fields).
    workdir: run directory (a str, os.PathLike or epath.Path; local or an object store such as
      gs://bucket/run); an existing checkpoint there is resumed (the newest that restores).
    stop_at_step: stop early at this step (checkpointed); None: config.total_steps.
    evaluator: optional object with `run(step, params) -> dict of scalars` (default: an MJX
      evaluator when config.eval.every > 0).

  Raises:
    trainer.NonFiniteLossError: a step had a NaN / inf loss or gradient.
    checkpoint.ResumeError: another run holds the workdir, its checkpoint is of a different model,
      or none of its checkpoints restores.
  """
  validate_config(config)
  workdir = as_path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  is_main = jax.process_index() == 0
  total = int(config.total_steps)
  stop = min(total, int(stop_at_step)) if stop_at_step is not None else total

  # From here on Ctrl-C or SIGTERM ask the loop to stop (before the loop too: then it saves nothing
  # new), instead of raising through orbax's threads; the workdir lock comes before anything is
  # written or cleaned up there.
  with checkpoint_lib.PreemptionGuard() as guard, (
    checkpoint_lib.WorkdirLock(workdir) if is_main else contextlib.nullcontext()
  ):
    return _train(config, workdir, stop, evaluator, guard)


def _train(config, workdir, stop: int, evaluator, guard) -> dict[str, Any]:
  is_main = jax.process_index() == 0

  # Mesh: every device of every host along one `data` axis.
  mesh = sharding_lib.make_mesh()

  # Checkpoint first: a resumed run takes its normalisation statistics from the checkpoint,
  # so a dataset edited in between cannot silently change what the network's inputs mean.
  ckpt = checkpoint_lib.Checkpointer(
    workdir / "checkpoints",
    every=config.checkpoint.every,
    keep=config.checkpoint.keep,
    keep_best=config.checkpoint.keep_best,
    best_metric=config.checkpoint.best_metric,
    best_mode=config.checkpoint.best_mode,
    async_save=config.checkpoint.async_save,
  )
  writer = None
  try:
    steps = sorted(ckpt.all_steps(), reverse=True)
    bad: dict[int, str] = {}  # step -> why it cannot be restored
    saved = None
    for s in steps:
      try:
        saved_config, norm_stats, _ = checkpoint_lib.read_config(ckpt.directory, s)
      except Exception as err:  # pylint: disable=broad-except  # a damaged config/ item: try older
        bad[s] = _short(err)
        continue
      saved = s
      check_same_model(saved_config, config, os.fspath(ckpt.directory / str(s)))
      break
    if steps and saved is None:
      restore_latest_good(ckpt, None, steps, config, bad)  # raises, listing the errors

    # Input.
    loader = make_loader(config, mesh)
    lo, hi = loader.local_rows
    log.info(
      "input: process %d of %d loads rows [%d, %d) of each global batch of %d",
      jax.process_index(),
      jax.process_count(),
      lo,
      hi,
      config.batch_size,
    )
    if saved is None:
      norm_stats = loader.norm_stats(config.data.norm_stats_cache or None)
    for warning in check_bounds_cover(config, norm_stats):
      log.warning(warning)

    # Model and optimiser.
    from vdp_jax.models import make_policy  # pylint: disable=import-outside-toplevel

    policy = make_policy(config.model, norm_stats=norm_stats)  # config.model.method
    tx, schedule = trainer.make_optimizer(config)

    # State: born sharded, or restored onto the same shardings.
    # Keys are made by a jitted function with a replicated output: a multi-process mesh has
    # devices this process cannot address, so a host-made key could not be placed on it.
    init_rng, train_rng = jax.jit(
      lambda: tuple(jax.random.split(jax.random.key(config.seed))),
      out_shardings=(sharding_lib.replicated(mesh),) * 2,
    )()
    if saved is None:
      state, shardings = trainer.init_train_state(policy, tx, mesh, init_rng, config)
      if config.get("init_from"):
        state = init_from_checkpoint(config, state, shardings)
    else:
      abstract, shardings = trainer.abstract_train_state(policy, tx, mesh, config)
      state, resume_step = restore_latest_good(ckpt, abstract, [s for s in steps if s <= saved], config, bad)
      log.info("resumed from %s at step %d", ckpt.directory, resume_step)
      if config.get("init_from"):
        log.info("init_from is not used: the run resumes from its own checkpoint")
    start = int(jax.device_get(state.step))
    step_fn = trainer.make_train_step(policy, tx, schedule, config, shardings, mesh)

    if is_main:
      (workdir / "config.json").write_text(config.to_json_best_effort(indent=2), encoding="utf-8")
    writer = MetricWriter(workdir, enabled=is_main, resume_step=start)
    if evaluator is None and config.eval.every:
      evaluator = MJXEvaluator(config, policy, workdir, writer)

    result = {"step": start, "metrics": {}, "stopped": "done"}
    if start >= stop:
      result["stopped"] = "already at stop step"
      return result

    loader.start_batch = start  # one batch per step: batch number == step
    batches: Iterator = iter(loader)
    bar = _progress(config, stop, start)
    window: list[dict[str, float]] = []
    t_window = time.perf_counter()
    last_logged: dict[str, float] = {}
    checked_best = False

    def finish(prev, force: bool = False) -> None:
      """Host side of a dispatched step: fetch its metrics, stop on NaN, log every log_every (and at
      `force`, the step a signal stopped at, so the final metrics are of that step)."""
      nonlocal t_window, last_logged, checked_best
      if prev is not None:
        prev_step, prev_batch, prev_metrics = prev
        host = {k: float(v) for k, v in jax.device_get(prev_metrics).items()}
        dump = workdir / f"nonfinite_batch_step{prev_step}_p{jax.process_index()}.npz"
        trainer.check_finite(host, prev_step, prev_batch, batch_number=prev_step, dump_path=dump)
        window.append(host)
        bar.set_postfix(loss=f"{host['loss']:.4f}", refresh=False)
        done = prev_step + 1
      else:
        done = step
      if window and (done % config.log_every == 0 or done == stop or force):
        elapsed = time.perf_counter() - t_window
        mean = {f"train/{k}": float(np.mean([w[k] for w in window])) for k in window[0] if k != "finite"}
        mean["train/lr"] = window[-1]["lr"]
        mean["perf/step_time_s"] = elapsed / len(window)
        mean["perf/samples_per_s"] = config.batch_size * len(window) / elapsed
        writer.scalars(done, mean)
        last_logged = {**last_logged, **mean}
        window.clear()
        t_window = time.perf_counter()
        best = config.checkpoint.best_metric
        unranked = config.checkpoint.keep_best and not best.startswith("eval/") and best not in mean
        if unranked and not checked_best:
          log.warning(
            "checkpoint.best_metric %r is not among this run's metrics (%s): no best checkpoint is kept",
            best,
            ", ".join(sorted(mean)),
          )
        checked_best = True

    pending = None  # (step, batch, metrics on device) of the last dispatched step
    step = start
    try:
      with jax.transfer_guard(config.transfer_guard):
        while step < stop and not guard.requested:
          batch = next(batches)
          if step == start:
            with jax.transfer_guard("allow"):
              policy.check_obs({k: trainer.local_rows(batch[k]) for k in policy.obs_keys})
              bar.set_description("compile", refresh=True)
              step_fn = _compile_everywhere(step_fn, state, batch, train_rng)
          state, metrics = step_fn(state, batch, train_rng)
          if step == start:
            bar.set_description("train", refresh=False)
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
              bar.set_description("eval", refresh=True)
              log.info(
                "%sevaluation at step %d (%d episodes of %s)...",
                "final " if step == stop else "",
                step,
                config.eval.episodes,
                config.eval.task or "the evaluator",
              )
              eval_metrics = evaluator.run(step, state.ema_params)
              bar.set_description("train", refresh=False)
              writer.scalars(step, eval_metrics)
              last_logged = {**last_logged, **eval_metrics}
            if save_due:
              ckpt.save(step, state, config, norm_stats, metrics=last_logged)
        if guard.requested:
          result["stopped"] = f"signal {guard.received}"
        with jax.transfer_guard("allow"):
          finish(pending, force=True)  # the last step's metrics, logged even off the log period
    finally:
      bar.close()
      batches.close()
    # Always leave a checkpoint at the last step (end of run, stop_at_step, or a signal).
    if step > start:
      with jax.transfer_guard("allow"):
        ckpt.save(step, state, config, norm_stats, metrics=last_logged)
    where = ckpt.directory / str(step)
    log.info(
      "stopped at step %d of %d (%s): %s%s",
      step,
      stop,
      guard.name or result["stopped"],
      f"checkpoint {where}" if step > start else "nothing new to save",
      "; run the same command to continue" if step < stop else "",
    )
    result.update(step=step, metrics=last_logged)
    return result
  finally:
    ckpt.close()  # waits for the save in flight, also when the loop raised
    if writer is not None:
      writer.close()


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
    # Before anything touches a device: coordinator and process id come from launch/multihost.py
    # (VDP_* variables), SLURM or the TPU VM metadata.
    from vdp_jax import distributed  # pylint: disable=import-outside-toplevel

    try:
      distributed.initialize(heartbeat_timeout_s=config.distributed_heartbeat_s)
    except ValueError as err:
      cli.fail("vdp_jax.train", str(err), 2, error=err)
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
  where = os.fspath(as_path(flags_.workdir))
  with (
    cli.exit_on_disk_full("vdp_jax.train", where=where, advice=advice),
    cli.compilation_cache("vdp_jax.train"),
  ):
    try:
      result = train(config, flags_.workdir, stop_at_step=flags_.stop_at_step)
    except checkpoint_lib.ResumeError as err:
      cli.fail("vdp_jax.train", str(err), 2, err)
  if jax.process_index() == 0:
    print(json.dumps({"step": result["step"], "stopped": result["stopped"], **result["metrics"]}))
  if result["stopped"] == f"signal {int(signal.SIGINT)}":
    sys.exit(130)  # interrupted (after saving), as shells expect: `train && evaluate` stops there


if __name__ == "__main__":
  import sys

  from absl import app  # pylint: disable=import-outside-toplevel

  _define_flags()
  remaining = parse_flags_or_exit(sys.argv)
  app.run(main, flags_parser=lambda _: remaining)  # parsed once: a second parse would reload the config
