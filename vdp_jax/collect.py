"""Collect scripted-expert demonstrations in the MJX tasks and write them as RLDS.

The demonstrations are the training data of the policy (Sec. IV's imitation setting): batched
expert rollouts in one jitted ``lax.scan``, only successful episodes kept, each cut at its first
success, no-op steps (zero motion and unchanged gripper) removed, then written with
``vdp_jax.data.rlds.write_episodes`` in the schema of ``vdp_jax.data.schema`` with per-step
camera matrices and the task's instruction text.

    python -m vdp_jax.collect --task=poke_cube --episodes=50 --dst=/tmp/poke_cube_demos \
        --image_size=96 --batch_size=16

``--depth`` also writes ``observation/depth_<cam>`` per step for the GT-depth ablation (Table IV e):
float32 (H, W) camera z in metres as the renderer computes it (0 = no hit), pixel-aligned with
``image_<cam>`` under ``intrinsics_<cam>``, stored losslessly as a tensor (images are JPEG).
"""

from __future__ import annotations

import os
import time
import types
from typing import Any, Callable, Iterator

import jax
import numpy as np
from absl import flags

from vdp_jax import cli

with cli.quiet_missing_warp():  # the first import of mujoco.mjx: see quiet_missing_warp
  from vdp_jax import envs

PROG = "vdp_jax.collect"

NOOP_EPS = 1e-4


def make_rollout(env: envs.TabletopEnv, compiler_options: dict | None = None) -> Callable:
  """Jitted batched expert rollout (``compiler_options`` go to ``jax.jit``).

  keys (B, 2) -> (obs per key (T, B, ...) seen before each action, actions (T, B, 7),
  success (T, B) after each action, nan (T, B), the initial batched State, subgoals (T, B, K)
  after each action: the env's ``subgoal_names`` stages).
  """

  def rollout(keys):
    state = jax.vmap(env.reset)(keys)

    def body(s, _):
      action = jax.vmap(env.expert_policy)(s)
      nxt = jax.vmap(env.step)(s, action)
      return nxt, (s.obs, action, nxt.info["success"], nxt.info["nan"], nxt.info["subgoals"])

    # The observation after the final action is never paired with an action: dropped.
    _, (obs, actions, success, nan, subgoals) = jax.lax.scan(body, state, None, length=env.episode_length)
    return obs, actions, success, nan, state, subgoals

  return jax.jit(rollout, compiler_options=compiler_options)


def episode_from_rollout(
  env: envs.TabletopEnv, obs: dict[str, np.ndarray], actions: np.ndarray, success: np.ndarray, file_path: str
) -> dict[str, Any] | None:
  """One RLDS episode dict from one env's rollout arrays, or None if it never succeeded.

  Args:
    obs: per key (T, ...) observations, ``obs[k][t]`` seen before ``actions[t]``.
    actions: (T, 7).
    success: (T,) success after each action.
  """
  if not success.any():
    return None
  last = int(np.argmax(success))  # the action at `last` completes the task
  keep = np.arange(last + 1)
  moving = np.abs(actions[keep, :6]).max(axis=-1) > NOOP_EPS
  grip_change = np.abs(np.diff(actions[keep, 6], prepend=np.nan)) > NOOP_EPS
  keep = keep[moving | grip_change | (keep == last)]
  num = len(keep)
  step_obs = {k: np.asarray(v[keep]) for k, v in obs.items()}
  step_obs["state"] = step_obs["state"].astype(np.float32)
  flags_last = np.zeros(num, bool)
  flags_last[-1] = True
  reward = np.zeros(num, np.float32)
  reward[-1] = 1.0
  return {
    "steps": {
      "observation": step_obs,
      "action": actions[keep].astype(np.float32),
      "language_instruction": env.instruction,
      "reward": reward,
      "discount": np.ones(num, np.float32),
      "is_first": np.arange(num) == 0,
      "is_last": flags_last,
      "is_terminal": flags_last.copy(),
    },
    "episode_metadata": {
      "file_path": file_path,
      "success": True,
      "volume_bounds": np.asarray(env.volume_bounds, np.float32),
    },
  }


def batch_keys(seed: int, batch: int, batch_size: int) -> jax.Array:
  """Reset keys of collection batch ``batch``: fold_in(PRNGKey(seed), batch) split B ways."""
  return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), batch), batch_size)


def collect(
  env: envs.TabletopEnv,
  num_episodes: int,
  batch_size: int = 16,
  seed: int = 0,
  max_batches: int | None = None,
  log: Callable[[str], None] | None = None,
  rollout: Callable | None = None,
) -> Iterator[dict[str, Any]]:
  """Yields ``num_episodes`` successful expert episodes (raises if the expert keeps failing).

  Collections with the same seed and batch size are identical (``batch_keys``). ``rollout``
  is a compiled ``make_rollout(env)`` to reuse (default: compile one).
  """
  if not env.config.render:
    raise ValueError("collect: the env must render images (EnvConfig.render=True)")
  rollout = rollout or make_rollout(env)
  max_batches = max_batches or 3 * (num_episodes // batch_size + 1)
  produced = attempted = 0
  if log:
    log(f"{env.name}: rolling out the expert {batch_size} episodes at a time; batch 0 compiles first")
  for b in range(max_batches):
    t0 = time.time()
    obs, actions, success, nan, _, _ = jax.device_get(rollout(batch_keys(seed, b, batch_size)))
    if np.asarray(nan).any():
      bad = np.nonzero(np.asarray(nan).any(axis=0))[0]
      raise FloatingPointError(f"collect: non-finite physics in {env.name} batch {b}, envs {bad}")
    for i in range(batch_size):
      attempted += 1
      ep = episode_from_rollout(
        env,
        {k: v[:, i] for k, v in obs.items()},
        actions[:, i],
        success[:, i],
        f"{env.name}/seed{seed}/batch{b}/env{i}",
      )
      if ep is None:
        continue
      produced += 1
      yield ep
      if produced == num_episodes:
        if log:
          log(f"{env.name}: {produced} successful of {attempted} attempted")
        return
    if log:
      compiled = " with compiling the batched rollout" if b == 0 else ""
      log(f"batch {b}: {produced}/{num_episodes} episodes ({time.time() - t0:.1f}s{compiled})")
  raise RuntimeError(
    f"collect: only {produced} of {attempted} expert episodes of {env.name} succeeded; wanted {num_episodes}"
  )


def collect_arguments(args: types.SimpleNamespace) -> dict[str, Any]:
  """What decides a collection's episodes, stored in its metadata.json (``--reuse`` compares it):
  the flags that change them and the package version (whose tasks and experts recorded them)."""
  import vdp_jax  # pylint: disable=import-outside-toplevel

  keys = ("task", "episodes", "image_size", "batch_size", "seed", "depth", "wrist_camera")
  return {**{k: getattr(args, k) for k in keys}, "vdp_jax_version": vdp_jax.__version__}


def stored_collect_arguments(dst: str) -> dict[str, Any] | None:
  """The collect_arguments of the dataset in ``dst``; None when its metadata.json lacks them or
  cannot be read."""
  import json  # pylint: disable=import-outside-toplevel

  try:
    with open(os.path.join(dst, "metadata.json"), encoding="utf-8") as f:
      stored = json.load(f).get("collect_arguments")
  except (OSError, ValueError, AttributeError):
    return None
  return stored if isinstance(stored, dict) else None


def _format(arguments: dict[str, Any]) -> str:
  return ", ".join(f"{k}={v}" for k, v in arguments.items())


def define_flags(flag_values: flags.FlagValues) -> flags.FlagValues:
  """Defines the command line's flags on ``flag_values`` (see ``vdp_jax.cli``)."""
  fv = dict(flag_values=flag_values)
  flags.DEFINE_enum("task", "poke_cube", envs.TASKS, "the task whose expert is recorded", **fv)
  flags.DEFINE_integer("episodes", 50, "successful episodes to write", **fv)
  flags.DEFINE_string("dst", None, "dataset directory to create", required=True, **fv)
  flags.DEFINE_string("dataset_name", None, "TFDS name (default: <task>_expert)", **fv)
  flags.DEFINE_integer("image_size", 96, "square image side (pixels)", **fv)
  flags.DEFINE_integer("batch_size", 16, "episodes rolled out at once", **fv)
  flags.DEFINE_integer("seed", 0, "seed of the resets (same seed and batch size: same episodes)", **fv)
  flags.DEFINE_boolean("depth", False, "also store depth_<cam>", **fv)
  flags.DEFINE_enum(
    "wrist_camera", "default", ("default", "on", "off"), "wrist camera (default: the task's)", **fv
  )
  flags.DEFINE_boolean("overwrite", False, "replace an existing dst", **fv)
  flags.DEFINE_boolean(
    "reuse",
    False,
    "keep an existing dst collected with the same arguments (its metadata.json's collect_arguments) "
    "and exit; one collected otherwise is an error unless --overwrite",
    **fv,
  )
  return flag_values


def main(argv: list[str] | None = None) -> dict[str, Any]:
  """The command in-process: ``argv`` without the program name (default ``sys.argv[1:]``), parsed
  into a fresh flag set, so it can run repeatedly in one process; returns ``run``'s result."""
  return run(cli.parse(define_flags, argv, prog=PROG, doc=__doc__))


def run(args: types.SimpleNamespace) -> dict[str, Any]:
  """Collects and writes as the parsed flags ``args`` say; {"summary": the writer's summary,
  "seconds"}."""
  if args.episodes < 1:
    cli.usage_error(PROG, f"--episodes must be >= 1, got {args.episodes}")
  wanted = collect_arguments(args)
  if os.path.exists(args.dst) and args.reuse:
    stored = stored_collect_arguments(args.dst)
    if stored == wanted:
      print(
        f"{args.dst}: reusing the demonstrations collected there with the same arguments ({_format(wanted)})"
      )
      return {"summary": None, "seconds": 0.0, "reused": True}
    differ = (
      "no collect_arguments in its metadata.json"
      if stored is None
      else ", ".join(
        f"{k} {stored.get(k)!r} there, {wanted[k]!r} now" for k in wanted if stored.get(k) != wanted[k]
      )
    )
    if not args.overwrite:
      cli.usage_error(
        PROG, f"--dst {args.dst} was collected otherwise ({differ}); pass --overwrite to replace it"
      )
    print(f"{args.dst}: collected otherwise ({differ}); collecting again")
  elif os.path.exists(args.dst) and not args.overwrite:
    # Before the env compiles: the writer would refuse only after the first batch of rollouts.
    cli.usage_error(PROG, f"--dst {args.dst} exists; pass --overwrite to replace it")
  from vdp_jax.data import rlds  # the data writer (TFDS / array_record) only when writing

  wrist = {"default": None, "on": True, "off": False}[args.wrist_camera]
  env = envs.make(
    args.task, image_hw=(args.image_size, args.image_size), depth=args.depth, wrist_camera=wrist
  )
  t0 = time.time()
  summary = rlds.write_episodes(
    collect(env, args.episodes, args.batch_size, args.seed, log=print),
    args.dst,
    args.dataset_name or f"{args.task}_expert",
    overwrite=args.overwrite,
    description=f"Scripted-expert demonstrations of vdp_jax.envs {args.task}: {env.instruction}",
    extra_info={
      "task": args.task,
      "image_size": args.image_size,
      "seed": args.seed,
      "collect_arguments": wanted,
    },
    log_fn=print,
  )
  print(f"wrote {args.episodes} episodes to {args.dst} in {time.time() - t0:.1f}s: {summary}")
  return {"summary": summary, "seconds": time.time() - t0, "reused": False}


if __name__ == "__main__":
  cli.run_app(define_flags, run, prog=PROG, doc=__doc__)
