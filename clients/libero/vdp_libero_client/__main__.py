"""python -m vdp_libero_client --host=127.0.0.1 --port=8000 (--suite=libero_spatial[,libero_object,...]
    | --robosuite_env=Lift) [--episodes=50] [--num_envs=4] --out=DIR

Writes <out>/<suite>.json (success rate with a 95% Wilson interval, per-episode outcomes, seeds
and init states, per-task rates), <out>/table.md (one row, a column per suite) and
<out>/videos/*.gif. Exit status 2: bad arguments or LIBERO missing (one line says what and how
to install it; nothing is written).
"""

from __future__ import annotations

import argparse
import os
import sys

from vdp_libero_client import libero_check, rollout


def parse(argv):
  p = argparse.ArgumentParser(prog="python -m vdp_libero_client", description=__doc__.split("\n\n")[0])
  p.add_argument("--host", default="127.0.0.1")
  p.add_argument("--port", type=int, default=8000)
  where = p.add_mutually_exclusive_group(required=True)
  where.add_argument("--suite", help="LIBERO suite(s), comma-separated: " + ",".join(libero_check.SUITES))
  where.add_argument("--robosuite_env", help="a robosuite 1.4 env with a Panda, e.g. Lift")
  p.add_argument("--episodes", type=int, default=None, help="per task (LIBERO: default 50, its init states)")
  p.add_argument("--tasks", default=None, help="LIBERO task ids, comma-separated (default: all)")
  p.add_argument("--num_envs", type=int, default=1, help="env processes against the one server")
  p.add_argument("--out", required=True)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--max_steps", type=int, default=None, help="default: the suite's (robosuite: 200)")
  p.add_argument("--settle_steps", type=int, default=10, help="no-op steps before an episode starts")
  p.add_argument("--render_size", type=int, default=128, help="rendered H = W (LIBERO's datasets: 128)")
  p.add_argument("--videos", type=int, default=1, help="episodes with a video, per task")
  p.add_argument("--prompt", default=None, help="robosuite mode: the instruction (default: per env)")
  p.add_argument("--connect_timeout_s", type=float, default=120.0)
  args = p.parse_args(argv)
  if args.episodes is not None and args.episodes < 1:
    p.error(f"--episodes must be >= 1, got {args.episodes}")
  return args


def main(argv=None) -> int:
  args = parse(argv)
  os.environ.setdefault("MUJOCO_GL", "egl")
  render_hw = (args.render_size, args.render_size)

  def settings_for(name):
    default = 200 if args.robosuite_env else rollout.SUITE_MAX_STEPS[name]
    return rollout.Settings(
      host=args.host,
      port=args.port,
      render_hw=render_hw,
      max_steps=args.max_steps or default,
      settle_steps=args.settle_steps,
      out=args.out,
      robosuite_env=args.robosuite_env,
      connect_timeout_s=args.connect_timeout_s,
    )

  if args.robosuite_env:
    prompt = args.prompt or rollout.ROBOSUITE_PROMPTS.get(args.robosuite_env)
    if not prompt:
      print(
        f"--prompt: robosuite env {args.robosuite_env!r} has no default instruction; pass --prompt",
        file=sys.stderr,
      )
      return 2
    episodes = args.episodes or 10
    names = [args.robosuite_env]

    def make_jobs(name):
      return [
        rollout.Job("robosuite", 0, name, prompt, k, args.seed + k, k < args.videos) for k in range(episodes)
      ]

  else:
    names = [s.strip() for s in args.suite.split(",") if s.strip()]
    why = libero_check.missing(names)
    if why:
      print(why, file=sys.stderr)
      return 2
    wanted = None if args.tasks is None else {int(t) for t in args.tasks.split(",")}

    def make_jobs(name):
      jobs = []
      for task in libero_check.tasks(name):
        if wanted is not None and task["task_id"] not in wanted:
          continue
        for k in range(args.episodes or task["num_init_states"]):
          jobs.append(
            rollout.Job(
              name, task["task_id"], task["name"], task["instruction"], k, args.seed + k, k < args.videos
            )
          )
      return jobs

  rollout.evaluate(names, make_jobs, settings_for, args.num_envs, args.out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
