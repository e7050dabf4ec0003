r"""VolumeDP on the embedded MJX tabletop tasks (vdp_jax.envs), the project's default end to end.

The five task families mirror the paper's ManiSkill table (Sec. IV-A): demonstrations come from
the scripted experts (`python -m vdp_jax.collect`), and training evaluates the policy in batched
closed loop in the same MJX scenes (`config.eval`).

    python -m vdp_jax.collect --task=poke_cube --episodes=150 --dst=data/rlds/poke_cube --image_size=96
    python -m vdp_jax.train --config=configs/mjx.py:poke_cube --workdir=runs/mjx_poke_cube
    python -m vdp_jax.train --config=configs/mjx.py:poke_cube,quickstart --workdir=runs/quickstart

Variants: poke_cube, place_sphere, hook_cube, stack_pyramid, insert_peg; ',tiny' / ',runlocal'
as in the other configs, and ',quickstart' (a small model trained on CPU in minutes; see
launch/quickstart.sh).
"""

import ml_collections

from vdp_jax import presets, workspaces

# The MJX scenes share one table-top layout (vdp_jax.workspaces, TabletopEnv.volume_bounds).
BOUNDS = workspaces.MJX_TABLETOP
# Task -> cameras (the env's default: a wrist camera where the paper's ManiSkill task has one).
TASKS = {
  "poke_cube": ("front",),
  "place_sphere": ("front",),
  "hook_cube": ("front", "wrist"),
  "stack_pyramid": ("front", "wrist"),
  "insert_peg": ("front", "wrist"),
}


# Evaluation time limits of the quickstart, in control steps, where the task's own leaves a
# learner no slack: Poke Cube's scripted expert needs up to 58 of its 60 steps (37.5 on average
# over 200 demonstrations), and the small CPU policy pushes more slowly than the expert.
QUICKSTART_EPISODE_LENGTH = {"poke_cube": 150}


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Locked config for `arg` = '<task>[,tiny|,runlocal|,quickstart]'."""
  parts = [p.strip() for p in (arg or "").split(",") if p.strip()]
  quickstart = "quickstart" in parts
  task, flags = presets.parse_variant(",".join(p for p in parts if p != "quickstart"), set(TASKS))
  cameras = TASKS[task]
  c = presets.train_config("tiny" if ("tiny" in flags or quickstart) else "paper")
  c.name = f"mjx_{task}"
  c.model.num_cameras = len(cameras)
  c.model.volume.bounds = BOUNDS
  c.data.paths = (f"data/rlds/{task}",)
  c.data.cameras = cameras
  c.batch_size = 64
  c.total_steps = 30_000
  c.checkpoint.every = 2000
  c.eval.task = task
  c.eval.every = 5000
  c.eval.episodes = 32
  c.checkpoint.best_metric = f"eval/{task}/success_rate"
  c.checkpoint.best_mode = "max"
  if quickstart:
    presets.apply_cpu_recipe(c)
    # The quickstart trades voxels for steps: on two cores an 8^3 volume trains at ~140 ms per step
    # against ~220 ms at 12^3, and at equal CPU time it solves Poke Cube far more often (RESULTS.md,
    # "The embedded default": 8^3 x 8000 steps 61% over four seeds, 12^3 x 5000 steps 42% over two).
    c.model.volume.grid_shape = (8, 8, 8)
    c.total_steps = 8000
    # No periodic evaluation: each one compiles an MJX rollout (minutes on 2 cores), and the
    # quickstart evaluates the final policy on 64 episodes beside the baselines anyway.
    c.eval.every = 0
    c.checkpoint.keep_best = 0
    c.eval.episodes = 16
    c.eval.videos = 4
    c.eval.episode_length = QUICKSTART_EPISODE_LENGTH.get(task, 0)
  if "runlocal" in flags:
    presets.apply_runlocal(c)
  c.lock()
  return c
