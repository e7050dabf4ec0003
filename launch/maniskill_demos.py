r"""ManiSkill3 demonstrations -> RLDS for some of the paper's tasks, in one command.

    python launch/maniskill_demos.py --env_ids=PokeCube-v1,PlaceSphere-v1 --num=150 --workdir=data

Per task (vdp_jax.experiments.maniskill.demos): makes (or reuses) the ManiSkill environment
(clients/maniskill/install.sh), generates --num motion-planning demonstrations and replays them
to rgb + pd_ee_delta_pose (failed conversions dropped and counted) in
<workdir>/maniskill_demos/<env_id>/, and converts them to <workdir>/rlds/<task>, the dataset path
of configs/maniskill.py's variant (poke_cube, place_sphere, hook_cube, stack_pyramid,
insert_peg). A task whose dataset exists is skipped; a task whose demonstrations exist is only
converted.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from configs import maniskill as maniskill_configs  # noqa: E402  pylint: disable=wrong-import-position
from vdp_jax.experiments import maniskill  # noqa: E402  pylint: disable=wrong-import-position

VARIANT = {spec["env_id"]: task for task, spec in maniskill_configs.TASKS.items()}


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    description=__doc__.split("\n")[0], epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--env_ids", required=True, help="comma list of " + ", ".join(VARIANT))
  parser.add_argument("--num", type=int, default=150, help="demonstrations per task (the paper's ~150)")
  parser.add_argument("--workdir", default="data")
  parser.add_argument("--seed", type=int, default=0, help="reset seed of each task's first attempt")
  parser.add_argument("--num_procs", type=int, default=1, help="replay processes")
  args = parser.parse_args(argv)
  env_ids = [e.strip() for e in args.env_ids.split(",") if e.strip()]
  unknown = [e for e in env_ids if e not in VARIANT]
  if unknown:
    parser.error(f"--env_ids: unknown {unknown}; known: {', '.join(VARIANT)}")
  workdir = os.path.abspath(args.workdir)
  python = None
  for env_id in env_ids:
    dst = os.path.join(workdir, "rlds", VARIANT[env_id])
    if os.path.exists(dst):
      print(f"{env_id}: {dst} exists; skipped", flush=True)
      continue
    python = python or maniskill.client_python()
    maniskill.demos(env_id, args.num, os.path.join(workdir, "maniskill_demos", env_id), dst, args.seed,
                    args.num_procs, python=python)
  return 0


if __name__ == "__main__":
  sys.exit(main())
