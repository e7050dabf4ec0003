r"""Methods x MJX tasks x seeds: collect, train, evaluate, and the paper's Table II.

    python launch/compare.py --workdir=runs/compare --variant=quickstart --steps=2000 \
        --methods=volumedp,diffusion_policy,dit_block_policy --seeds=0,1,2
    python launch/compare.py ... --methods='volumedp,no_aux=model.tokens.aux_weight=0.0'
    python launch/compare.py ... --mode=print --launcher='sbatch launch/slurm.sbatch'  # cluster
    python launch/compare.py --workdir=runs/compare --summary_only                  # table again
    python launch/compare.py ... --tasks=hook_cube --summary_name=compare_hook_cube  # its own table
    python launch/compare.py --backend=maniskill --workdir=runs/compare_ms --tasks=poke_cube,place_sphere \
        --variant=runlocal --episodes=150 --eval_max_steps=200 --eval_num_envs=2  # in ManiSkill3 itself

--backend=maniskill runs the paper's ManiSkill3 tasks themselves with configs/maniskill.py:
demonstrations by ManiSkill's motion planners (python -m vdp_jax.experiments.maniskill demos, at
the tasks' 128 x 128 cameras; training resizes them), evaluation of each final checkpoint through
vdp_jax.serve and the ManiSkill client (python -m vdp_jax.experiments.maniskill evaluate) with
the task's own step limit, or --eval_max_steps (the motion-planning demonstrations are longer than
the 50-step limits of Poke Cube and Place Sphere), in --eval_num_envs env processes. Its table,
plot and paired statistics are made as for MJX; give it a workdir of its own.

--methods is a comma list of items; each item is either
    METHOD                       one of bc, diffusion_policy, dit_block_policy, volumedp
                                 (sets config.model.method)
    NAME=OVERRIDE[;OVERRIDE...]  a named variant: NAME (letters, digits, _ and -, starting with a
                                 letter, not a method's name) names its row and run directories;
                                 each OVERRIDE is FIELD=VALUE (a config field path, `config.`
                                 optional; VALUE a Python literal, else a bare string) or a bare
                                 METHOD, the variant's base (default volumedp). E.g.
                                 no_aux=model.tokens.aux_weight=0.0
                                 img=model.ablation.representation=image
                                 dp_small=diffusion_policy;model.unet.down_dims=(64,128,256)
Commas inside brackets or quotes do not split items (the tuple above is one value); quote the
whole list in a shell, where `;` ends a command. Overrides
apply in this order, later ones winning: seed and data path (set here), --steps, --set, the
method's own. `seed` and `data.paths` are set by this script and may not be overridden; the
method is chosen only through --methods. Every override is checked against the config before
anything runs, so a misspelt field fails at once, naming the method.

Layout of --workdir (everything restartable: a re-run skips what is finished, resumes
unfinished training from its last checkpoint, and retries failures):
    data/<task>_<H>px_<episodes>ep/        demonstrations (python -m vdp_jax.collect, seed 0),
                                           one per task and image size, shared by all runs
    runs/<method>/<task>/seed<k>/          the training workdir (checkpoints/, metrics.jsonl,
                                           train.log), plus
        eval_final/<task>_<method>.json    the final checkpoint's evaluation report
                                           (python -m vdp_jax.evaluate; reset seed 1000 + k, the
                                           same for every method)
        compare_point.json                 what was asked of this run (checked on re-runs)
        compare_result.json                status, failure reason, seconds per stage
    compare.md, compare.json               the table and every run, rewritten after each run, so
                                           nothing finished is lost in a crash
    compare.png                            the bar plot, drawn at the end (and by --summary_only)
    compare_stages.png                     the intermediate stages per task (where reports have them)
                                           (--summary_name=NAME writes NAME.md/.json/.png instead,
                                           so calls for different tasks or seeds sharing a workdir
                                           keep their own tables)
    jax_cache/                             XLA's compilation cache shared by the runs (--jax_cache)

A run is finished when its report exists; its training is finished when the checkpoint at
total_steps exists. Table cells: success rate in %, mean ± sample std (ddof=1) over the seeds
that finished (no std with one seed); failed and pending seeds are counted in the cell, e.g.
`62.5 ± 4.4 (1/3 failed)` or `– (3/3 failed)`. Average: the mean of the task means (as in the
paper), only when every task has one. The best mean of a column is bold (ties too; nothing when
all are equal). A report with non-finite physics episodes (excluded from its rate by
vdp_jax.evaluate) is marked †. Every method of a seed is evaluated on the same resets, so below
the stage tables each method is paired with the first one episode by episode: episodes that only
one of them wins, and the exact sign-test p of those (vdp_jax.eval.stats.paired_comparisons).

Training where the accelerators are, evaluation where the simulator is: --stage=train trains
every run and stops, and --export_to=DIR copies each trained run as a serving checkpoint (EMA
weights, config, statistics: a quarter of a full checkpoint) to DIR under its workdir-relative
path. Copy DIR's contents into the evaluating machine's --workdir; the same command there, without
--stage, finds the final checkpoints and only evaluates (launch/gpu/train_for_eval.sh).

--shard=k/n runs every n-th run from the k-th, so n processes (one per GPU, e.g.
CUDA_VISIBLE_DEVICES=k) share one workdir; each one's outputs cover all runs finished so far,
and a --summary_only call after all of them have finished writes the final table.

SIGTERM (a scheduler's time limit, `timeout`) is passed on to the running child (vdp_jax.train
saves a checkpoint and exits) and stops the loop without marking anything failed; the same
command then resumes.

--mode=print writes a shell script instead: the collect commands, the train commands (with the
--launcher prefix) and the evaluate commands, in that order, then the --summary_only call.
--mode=count prints the number of runs in the plan (the n of --shard=k/n for one run per process).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence

from vdp_jax.eval import report
from vdp_jax.experiments import compare
from vdp_jax.experiments import runner as runners
from vdp_jax.experiments.compare import DEFAULT_METHODS, TASKS


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__
  )
  parser.add_argument("--workdir", required=True, help="datasets, run directories and the outputs")
  parser.add_argument("--methods", default=None, help=f"comma list (see below; default {DEFAULT_METHODS})")
  parser.add_argument(
    "--tasks", default=None, help=f"comma list of MJX tasks (default all: {','.join(TASKS)})"
  )
  parser.add_argument("--seeds", default=None, help="comma list of training seeds (default 0,1,2)")
  parser.add_argument("--variant", default="", help="config variant flag: '' | tiny | quickstart | runlocal")
  parser.add_argument(
    "--steps", type=int, default=None, help="total_steps of every run (default: the config's)"
  )
  parser.add_argument("--episodes", type=int, default=100, help="demonstrations collected per task")
  parser.add_argument(
    "--image_size", type=int, default=None, help="optional check: must equal the configs' model.image_hw"
  )
  parser.add_argument("--eval_episodes", type=int, default=64, help="evaluation episodes per run")
  parser.add_argument(
    "--backend", choices=compare.BACKENDS, default="mjx", help="mjx (the MJX tasks) or maniskill (ManiSkill3)"
  )
  parser.add_argument(
    "--eval_max_steps", type=int, default=None, help="maniskill: episode step limit (default: the task's)"
  )
  parser.add_argument("--eval_num_envs", type=int, default=1, help="maniskill: env processes per evaluation")
  parser.add_argument("--collect_batch_size", type=int, default=16, help="parallel envs of vdp_jax.collect")
  parser.add_argument("--set", action="append", default=[], help="FIELD=VALUE for every run (repeatable)")
  parser.add_argument(
    "--jax_cache",
    default=None,
    help="XLA compilation cache of the runs (default <workdir>/jax_cache; '' off)",
  )
  parser.add_argument(
    "--shard", default="0/1", help="k/n: run every n-th run from the k-th (n processes, e.g. one per GPU)"
  )
  parser.add_argument(
    "--stage",
    choices=compare.STAGES,
    default="all",
    help="all: train and evaluate; train: train only (e.g. on a GPU host without the simulator)",
  )
  parser.add_argument(
    "--export_to",
    default=None,
    help="with --stage=train: copy each trained run here as a serving checkpoint (EMA weights, config, "
    "statistics) under its workdir-relative path; copied into another machine's --workdir, the same "
    "command without --stage evaluates it there",
  )
  parser.add_argument("--mode", choices=("local", "print", "count"), default="local")
  parser.add_argument("--launcher", default="", help="prefix of printed train commands (--mode=print)")
  parser.add_argument(
    "--summary_only", action="store_true", help="rebuild table, plot and JSON from --workdir"
  )
  parser.add_argument(
    "--summary_name",
    default="compare",
    help="base name of the table, JSON and plot under --workdir (default compare: compare.md/.json/.png)",
  )
  return parser


def main(argv: Sequence[str] | None = None, runner: runners.Runner | None = None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  name = args.summary_name
  try:
    compare.check_summary_name(name)
    if args.summary_only:
      print(
        compare.write_summary(
          args.workdir,
          name,
          compare.parse_methods(args.methods) if args.methods else None,
          compare.parse_tasks(args.tasks) if args.tasks else None,
          compare.parse_seeds(args.seeds) if args.seeds else None,
          backend=args.backend,
        )
      )
      return 0
    methods = compare.parse_methods(args.methods or DEFAULT_METHODS)
    shard = compare.parse_shard(args.shard)
    tasks = compare.parse_tasks(args.tasks) if args.tasks else list(TASKS)
    seeds = compare.parse_seeds(args.seeds or "0,1,2")
    workdir = args.workdir if args.mode != "local" else os.path.abspath(args.workdir)
    plan = compare.build_plan(
      methods,
      tasks,
      seeds,
      workdir,
      variant=args.variant,
      sets=compare.parse_fixed_sets(args.set),
      steps=args.steps,
      episodes=args.episodes,
      image_size=args.image_size,
      eval_episodes=args.eval_episodes,
      collect_batch_size=args.collect_batch_size,
      backend=args.backend,
      eval_max_steps=args.eval_max_steps,
      eval_num_envs=args.eval_num_envs,
    )
    if args.mode == "print":
      summary_argv = [] if name == "compare" else [f"--summary_name={name}"]
      print(compare.print_script(plan, args.launcher, summary_argv))
      return 0
    if args.mode == "count":
      print(len(plan.points))
      return 0
    t0 = time.time()
    cache = os.path.join(workdir, "jax_cache") if args.jax_cache is None else args.jax_cache
    with runners.forwarding_sigterm():
      records = compare.run_local(
        plan,
        runner or runners.subprocess_runner(cache),
        shard=shard,
        summary_name=name,
        stage=args.stage,
        export_to=os.path.abspath(args.export_to) if args.export_to else None,
      )
  except ValueError as err:
    parser.error(str(err))
  except runners.Interrupted as stop:
    report.write_compare_outputs(
      plan.workdir, compare.plan_records(plan), plan.methods, plan.tasks, plan.seeds, plan.settings, name=name
    )
    print(f"launch/compare.py: {stop}; the same command resumes ({plan.workdir})", file=sys.stderr)
    return 128 + int(runners.stop_signal())
  with open(os.path.join(plan.workdir, f"{name}.md"), encoding="utf-8") as f:
    print(f.read())
  if args.stage == "train":
    points = compare.shard_points(plan, shard)
    untrained = [p for p in points if not os.path.isdir(compare.final_checkpoint(p)) and not os.path.exists(p["report"])]
    print(
      f"{len(points) - len(untrained)}/{len(points)} runs of this call trained in {time.time() - t0:.0f}s"
      f"{f', exported to {args.export_to}' if args.export_to else ''}; outputs in {plan.workdir}"
    )
    for p in untrained:
      print(f"  {p['method']}/{p['task']}/seed{p['seed']}: not trained (see {p['run_dir']}/train.log)")
    return 1 if untrained else 0
  mine = {p["run_dir"] for p in compare.shard_points(plan, shard)}
  failed = [r for r in records if r["status"] != "done" and r["run_dir"] in mine]
  print(
    f"{len(mine) - len(failed)}/{len(mine)} runs of this call done in {time.time() - t0:.0f}s "
    f"({sum(r['status'] == 'done' for r in records)}/{len(records)} of the plan); outputs in {plan.workdir}"
  )
  for r in failed:
    print(f"  {r['method']}/{r['task']}/seed{r['seed']}: {r['status']} {r['reason']}")
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
