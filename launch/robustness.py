r"""Trained runs x perturbations: closed-loop success under distribution shift (paper Table III).

The form of the paper's LIBERO-Plus table (Table III, Sec. IV-B) on the MJX tasks:

    python launch/robustness.py --workdir=runs/compare --tasks=place_sphere --seeds=0,1 \
        --methods=dit_block_policy,dp_small,vdp_12
    python launch/robustness.py ... --level='tilt10=camera_rot=0.17' --level='dark=light_scale=0.6'
    python launch/robustness.py --workdir=runs/compare --tasks=place_sphere --seeds=0,1 \
        --methods=dit_block_policy,dp_small,vdp_12 --summary_only

The runs are launch/compare.py's: `<workdir>/runs/<method>/<task>/seed<k>/` with its
compare_point.json and the checkpoint at its total_steps. Every run is evaluated once per level
(python -m vdp_jax.evaluate --perturb=SPEC) on the reset seeds of its nominal evaluation
(1000 + k, the same for every method), so each perturbed episode starts from the layout of the
nominal episode with the same index and the two can be paired. The nominal level reuses the
run's eval_final report when it has the same number of episodes (CPU evaluation is
deterministic given checkpoint and seed).

--level NAME=SPEC (repeatable) replaces the default suite; SPEC is field=value,... of
vdp_jax.envs.Perturbation. The default suite follows LIBERO-Plus's dimensions that a fixed-scene
MJX task can vary (background textures it cannot):

    camera        camera_rot=0.087,camera_pos=0.02   5 degrees per axis (the paper's real-robot
                                                     view test) and 2 cm, every camera; the
                                                     policy is told the moved cameras' poses
    camera_stale  the same, stale_calibration=true   ... and is told the old poses
    robot_init    robot_init=0.03                    3 cm more initial TCP noise per axis
    light         light_dir=0.5,light_scale=0.5      key light tilted up to 0.5 rad, intensity x(0.5-1.5)
    table         table_color=0.3                    table colour, each channel +-0.3
    noise         image_noise=0.05                   Gaussian pixel noise, std 0.05 (of 1)
    layout        layout_noise=0.03                  every object shifted up to 3 cm per axis
    language      paraphrase=true                    the policy is told one of the task's four
                                                     rewrites of its instruction (episode i:
                                                     rewrite i mod 4), the scene unchanged

Outputs (restartable: a re-run skips every finished evaluation, and refuses one whose report was
made with another perturbation or episode count, naming it):
    runs/<method>/<task>/seed<k>/robustness/<level>/<task>_<method>.json (+ .gif: a few rollouts)
    <summary_name>.md    per task: success (%) per method and level, mean ± std over seeds, and
                         the mean over the perturbed levels; then, per method, the episodes each
                         level loses and gains against nominal with the exact sign-test p;
                         by perturbation size (below) and, per language level, by rewrite
    <summary_name>.json  every record, the tables' numbers, the levels
    <summary_name>.png   grouped bars per task (levels x methods), one dot per seed
    <summary_name>_dose.png    per level, successes kept against the size of the episode's draw
                         (the same in .md: episodes split into --dose_bins equal-count bins,
                         default terciles, of e.g. the front camera's rotation each reset drew,
                         vdp_jax.evaluate's `perturbation_draws`)
    <summary_name>_instructions.png  per language level, successes kept under each rewrite against
                         its cosine to the trained-with instruction embedding
    <summary_name>_levels.png  the first rollout frame of each level (a GIF's first frame), to
                         see what each perturbation does to the images

SIGTERM stops the running evaluation and the loop; the same command resumes.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from vdp_jax.eval import report
from vdp_jax.experiments import compare, robustness
from vdp_jax.experiments import runner as runners


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__
  )
  parser.add_argument("--workdir", required=True, help="launch/compare.py's workdir")
  parser.add_argument("--methods", required=True, help="comma list of run names (compare.py's methods)")
  parser.add_argument("--tasks", required=True, help="comma list of MJX tasks")
  parser.add_argument("--seeds", required=True, help="comma list of training seeds")
  parser.add_argument(
    "--level", action="append", default=[], help="NAME=SPEC (repeatable; default: the suite)"
  )
  parser.add_argument("--episodes", type=int, default=None, help="per evaluation (default: the run's own)")
  parser.add_argument("--summary_name", default="robustness", help="<workdir>/<name>.md/.json/.png")
  parser.add_argument("--summary_only", action="store_true", help="the table and plot of what is finished")
  parser.add_argument(
    "--dose_bins", type=int, default=3, help="equal-count bins of each level's per-episode draw (default 3)"
  )
  parser.add_argument("--jax_cache", default=None, help="XLA compilation cache (default <workdir>/jax_cache)")
  return parser


def main(argv: Sequence[str] | None = None, runner: runners.Runner | None = None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  try:
    methods = robustness.parse_names(args.methods)
    tasks = compare.parse_tasks(args.tasks)
    seeds = compare.parse_seeds(args.seeds)
    levels = robustness.parse_levels(args.level)
    if args.dose_bins < 2:
      raise ValueError(f"--dose_bins must be >= 2 (small against large draws), got {args.dose_bins}")
    if args.episodes is not None and args.episodes < 1:
      raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    # Absolute: the evaluations run from the repository root, wherever this was called from.
    args.workdir = os.path.abspath(args.workdir)
    points = robustness.build_points(args.workdir, methods, tasks, seeds, levels, args.episodes)
    # A report made with other settings fails here, before anything runs.
    finished = [robustness.read_point(p) for p in points]
  except (ValueError, FileNotFoundError) as err:
    parser.error(str(err))

  def write(records, plot=True):
    return report.write_robustness_outputs(
      args.workdir, records, methods, tasks, levels, args.summary_name, plot=plot, dose_bins=args.dose_bins
    )

  if args.summary_only:
    records = finished
  else:
    jax_cache = os.path.join(args.workdir, "jax_cache") if args.jax_cache is None else args.jax_cache
    try:
      with runners.forwarding_sigterm():
        records = robustness.run_points(points, runner or runners.subprocess_runner(jax_cache), finished)
    except runners.Interrupted as stop:
      print(f"{stop}; run the same command to resume", file=sys.stderr)
      write([robustness.read_point(p) for p in points], plot=False)
      return 143
  print(write(records))
  failed = [r for r in records if r["status"] == "failed"]
  for r in failed:
    print(
      f"FAILED {r['method']} / {r['task']} / seed {r['seed']} / {r['level']}: {r['reason']}", file=sys.stderr
    )
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
