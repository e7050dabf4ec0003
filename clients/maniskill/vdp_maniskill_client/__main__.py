"""python -m vdp_maniskill_client --env_id=PokeCube-v1 --host=127.0.0.1 --port=8000 [--episodes=64]
    [--num_envs=2] [--seed=10000] --out=DIR

Evaluates the policy of a running ``python -m vdp_jax.serve`` in a ManiSkill3 task: episode k
resets from seed --seed + k (the default 10000 keeps them apart from the demonstrations' seeds 0,
1, ...), runs for the task's own step limit (--max_steps overrides it) and succeeds at the first
step with ``info["success"]``. Writes <out>/<task>_<policy>.json (vdp_jax.evaluate's report:
success rate with a 95% Wilson interval, per-episode outcomes, seeds and stage flags) and
<out>/videos/*.gif: the first --videos successful and the first --videos failed episodes (every
episode is recorded, the rest deleted at the end). Exit status 2: bad arguments (one line says which).
"""

from __future__ import annotations

import argparse
import sys

from vdp_maniskill_client import tasks


def parse(argv):
  p = argparse.ArgumentParser(prog="python -m vdp_maniskill_client", description=__doc__.split("\n\n")[0])
  p.add_argument("--env_id", required=True, help="one of " + ", ".join(tasks.TASKS))
  p.add_argument("--host", default="127.0.0.1")
  p.add_argument("--port", type=int, default=8000)
  p.add_argument("--episodes", type=int, default=64)
  p.add_argument("--num_envs", type=int, default=1, help="env processes against the one server")
  p.add_argument("--seed", type=int, default=10000, help="reset seed of episode 0 (episode k: seed + k)")
  p.add_argument("--max_steps", type=int, default=None, help="default: the task's own step limit")
  p.add_argument("--render_size", type=int, default=None, help="camera H = W (default: the task's, 128)")
  p.add_argument(
    "--videos", type=int, default=2, help="videos kept of each outcome: the first N successes and the first N failures"
  )
  p.add_argument("--prompt", default=None, help="the instruction (default: the task's)")
  p.add_argument("--out", required=True)
  p.add_argument("--connect_timeout_s", type=float, default=120.0)
  args = p.parse_args(argv)
  if args.env_id not in tasks.TASKS and args.prompt is None:
    p.error(f"--env_id={args.env_id}: not one of {', '.join(tasks.TASKS)}; pass --prompt for another task")
  if args.videos < 0:
    p.error(f"--videos must be >= 0, got {args.videos}")
  if args.episodes < 1:
    p.error(f"--episodes must be >= 1, got {args.episodes}")
  return args


def main(argv=None) -> int:
  args = parse(argv)
  from vdp_maniskill_client import envs, rollout  # pylint: disable=import-outside-toplevel

  instruction = args.prompt or tasks.task(args.env_id).instruction
  settings = rollout.Settings(
    host=args.host,
    port=args.port,
    max_steps=args.max_steps or envs.max_steps(args.env_id),
    out=args.out,
    render_hw=(args.render_size, args.render_size) if args.render_size else None,
    connect_timeout_s=args.connect_timeout_s,
    videos_per_outcome=args.videos,
  )
  jobs = [
    rollout.Job(args.env_id, instruction, k, args.seed + k, args.videos > 0) for k in range(args.episodes)
  ]
  rollout.evaluate(args.env_id, jobs, settings, args.num_envs)
  return 0


if __name__ == "__main__":
  sys.exit(main())
