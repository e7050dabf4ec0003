"""python -m vdp_maniskill_client.demos --env_id=PlaceSphere-v1 --num=150 --out=DIR [--seed=0]

Scripted demonstrations of one ManiSkill3 task, ready for ``python -m vdp_jax.convert maniskill``:

  1. generate: ManiSkill's own Panda motion-planning solution of the task
     (``mani_skill.examples.motionplanning.panda``; for PokeCube-v1, which has none,
     ``vdp_maniskill_client.poke_cube``) runs from reset seeds --seed, --seed + 1, ... under
     ``pd_joint_pos`` until --num demonstrations succeed (or --max_attempts); a solution that
     ends before its task's success flag is up (ManiSkill's solutions stop at the last command,
     e.g. Place Sphere's release, while the object still moves) holds its last action for up to
     --settle_steps steps until it is; ManiSkill's ``RecordEpisode`` keeps the successful ones
     in DIR/raw/trajectory.{h5,json};
  2. replay: ``mani_skill.trajectory.replay_trajectory`` re-runs them from the same seeds under
     ``pd_ee_delta_pose`` with ``rgb`` observations (the task's cameras, 128 x 128) and keeps those
     whose replay succeeds, in DIR/<env_id>.rgb.pd_ee_delta_pose.<backend>.{h5,json};
  3. DIR/demos.json counts them: attempts, planner failures (no plan, or a plan that did not
     succeed), demonstrations generated, conversions that failed (dropped), demonstrations kept,
     the planner's success rate and the kept episodes' lengths and seeds.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import time

from vdp_maniskill_client import envs, tasks

REPLAY_CONTROL_MODE = envs.CONTROL_MODE


class LastAction:
  """Wraps an env (a gymnasium wrapper's step / reset / unwrapped) and remembers the last action."""

  def __init__(self, env):
    self.env = env
    self.last = None

  def __getattr__(self, name):
    return getattr(self.env, name)

  def step(self, action):
    import numpy as np  # pylint: disable=import-outside-toplevel

    self.last = np.array(action, copy=True)
    return self.env.step(action)

  def reset(self, *args, **kwargs):
    self.last = None
    return self.env.reset(*args, **kwargs)


def solver(env_id: str):
  """The motion-planning solution of a task: ManiSkill's own, or this package's for PokeCube-v1."""
  if env_id == "PokeCube-v1":
    from vdp_maniskill_client import poke_cube  # pylint: disable=import-outside-toplevel

    return poke_cube.solve
  from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS  # pylint: disable=import-outside-toplevel

  if env_id not in MP_SOLUTIONS:
    raise KeyError(f"{env_id}: no motion-planning solution (ManiSkill has {sorted(MP_SOLUTIONS)}, plus PokeCube-v1)")
  return MP_SOLUTIONS[env_id]


def generate(env_id: str, num: int, out_dir: str, seed: int, max_attempts: int, settle_steps: int = 20) -> dict:
  """Step 1: successful pd_joint_pos demonstrations in out_dir/trajectory.{h5,json}."""
  from mani_skill.utils.wrappers.record import RecordEpisode  # pylint: disable=import-outside-toplevel

  solve = solver(env_id)
  env = envs.make(env_id, obs_mode="none", control_mode="pd_joint_pos", render_mode="rgb_array")
  env = RecordEpisode(
    env,
    output_dir=out_dir,
    trajectory_name="trajectory",
    save_video=False,
    source_type="motionplanning",
    source_desc="vdp_maniskill_client.demos: ManiSkill's Panda motion-planning solutions (PokeCube-v1: vdp_maniskill_client.poke_cube)",
    record_reward=False,
    save_on_reset=False,
  )
  env = LastAction(env)
  kept, attempts, no_plan, unsuccessful, settled, lengths, seeds = 0, 0, 0, 0, 0, [], []
  t0 = time.monotonic()
  episode_seed = seed
  while kept < num and attempts < max_attempts:
    attempts += 1
    try:
      result = solve(env, seed=episode_seed, debug=False, vis=False)
    except Exception as e:  # ManiSkill's solutions raise on unreachable grasps; counted, as run.py does
      print(f"{env_id} seed {episode_seed}: the planner raised {type(e).__name__}: {e}", file=sys.stderr)
      result = -1
    success = result != -1 and bool(result[-1]["success"].item())
    held = 0
    while result != -1 and not success and held < settle_steps and env.last is not None:
      result = env.step(env.last)
      held += 1
      success = bool(result[-1]["success"].item())
    settled += success and held > 0
    if success:
      kept += 1
      lengths.append(int(result[-1]["elapsed_steps"].item()))
      seeds.append(episode_seed)
      env.flush_trajectory()
    else:
      no_plan += result == -1
      unsuccessful += result != -1
      env.flush_trajectory(save=False)
    print(
      f"[generate {env_id}] seed {episode_seed}: {'success' if success else 'failure'} "
      f"({kept}/{num} kept, {attempts} attempts, {time.monotonic() - t0:.0f}s)",
      flush=True,
    )
    episode_seed += 1
  env.close()
  return {
    "attempts": attempts,
    "planner_no_plan": int(no_plan),
    "planner_unsuccessful": int(unsuccessful),
    "settle_steps": settle_steps,
    "succeeded_after_holding": int(settled),
    "generated": kept,
    "planner_success_rate": kept / attempts if attempts else float("nan"),
    "generated_lengths": lengths,
    "generated_seeds": seeds,
    "generate_seconds": time.monotonic() - t0,
  }


def replay(raw_h5: str, out_dir: str, env_id: str, num_procs: int) -> tuple[str, dict]:
  """Step 2: the raw demonstrations replayed under pd_ee_delta_pose with rgb observations; only the
  replays that succeed are written. Returns (the .h5 path under out_dir, counts)."""
  sim_backend, _ = envs.backends()
  t0 = time.monotonic()
  cmd = [
    sys.executable,
    "-m",
    "mani_skill.trajectory.replay_trajectory",
    f"--traj-path={raw_h5}",
    f"--target-control-mode={REPLAY_CONTROL_MODE}",
    "--obs-mode=rgb",
    f"--sim-backend={sim_backend}",
    "--save-traj",
    f"--num-envs={num_procs}",
  ]
  proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
  if proc.returncode != 0:
    raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
  pattern = os.path.join(os.path.dirname(raw_h5), f"trajectory.rgb.{REPLAY_CONTROL_MODE}.*.h5")
  made = sorted(glob.glob(pattern))
  if len(made) != 1:
    raise RuntimeError(f"replay wrote {made or 'nothing'} (expected one file {pattern}):\n{proc.stdout[-2000:]}")
  backend = made[0].split(".")[-2]
  h5 = os.path.join(out_dir, f"{env_id}.rgb.{REPLAY_CONTROL_MODE}.{backend}.h5")
  shutil.move(made[0], h5)
  shutil.move(os.path.splitext(made[0])[0] + ".json", os.path.splitext(h5)[0] + ".json")
  with open(os.path.splitext(h5)[0] + ".json", encoding="utf-8") as f:
    episodes = json.load(f)["episodes"]
  return h5, {
    "converted": len(episodes),
    "converted_lengths": [int(e["elapsed_steps"]) for e in episodes],
    "converted_seeds": [int(e["episode_seed"]) for e in episodes],
    "replay_seconds": time.monotonic() - t0,
  }


def parse(argv):
  p = argparse.ArgumentParser(prog="python -m vdp_maniskill_client.demos", description=__doc__.split("\n\n")[0])
  p.add_argument("--env_id", required=True, help="one of " + ", ".join(tasks.TASKS))
  p.add_argument("--num", type=int, required=True, help="successful demonstrations to generate")
  p.add_argument("--out", required=True, help="directory (made; must not hold demonstrations already)")
  p.add_argument("--seed", type=int, default=0, help="reset seed of the first attempt")
  p.add_argument("--max_attempts", type=int, default=None, help="default: 3 * num + 10")
  p.add_argument("--num_procs", type=int, default=1, help="processes of the replay")
  p.add_argument("--settle_steps", type=int, default=20, help="most steps a finished plan holds its last action")
  args = p.parse_args(argv)
  if args.env_id not in tasks.TASKS:
    p.error(f"--env_id={args.env_id}: not one of {', '.join(tasks.TASKS)}")
  if args.num < 1:
    p.error(f"--num must be >= 1, got {args.num}")
  return args


def main(argv=None) -> int:
  args = parse(argv)
  out = os.path.abspath(args.out)
  if glob.glob(os.path.join(out, "*.h5")) or os.path.exists(os.path.join(out, "raw")):
    print(f"--out={out}: holds demonstrations already; give an empty or new directory", file=sys.stderr)
    return 2
  raw = os.path.join(out, "raw")
  os.makedirs(raw)
  counts = {"env_id": args.env_id, "instruction": tasks.task(args.env_id).instruction, "requested": args.num}
  counts.update(
    generate(args.env_id, args.num, raw, args.seed, args.max_attempts or 3 * args.num + 10, args.settle_steps)
  )
  if counts["generated"] == 0:
    print(f"{args.env_id}: no successful demonstration in {counts['attempts']} attempts", file=sys.stderr)
    return 1
  h5, replayed = replay(os.path.join(raw, "trajectory.h5"), out, args.env_id, args.num_procs)
  counts.update(replayed)
  counts["conversion_failed_dropped"] = counts["generated"] - counts["converted"]
  counts["trajectory"] = h5
  counts["task_max_steps"] = envs.max_steps(args.env_id)
  tmp = os.path.join(out, "demos.json.tmp")
  with open(tmp, "w", encoding="utf-8") as f:
    json.dump(counts, f, indent=1)
  os.replace(tmp, os.path.join(out, "demos.json"))
  print(
    f"{args.env_id}: {counts['generated']} demonstrations in {counts['attempts']} attempts "
    f"(planner success {counts['planner_success_rate']:.3f}), {counts['converted']} replayed to "
    f"{REPLAY_CONTROL_MODE} + rgb, {counts['conversion_failed_dropped']} dropped; {h5}",
    flush=True,
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
