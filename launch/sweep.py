r"""Grid sweeps of config overrides: one workdir per run, local or cluster, and a summary table.

    python launch/sweep.py --config=configs/libero.py:spatial --workdir=runs/bs_sweep \
        --sweep='batch_size=[64,256,1024,4096]' --scale_lr=sqrt
    python launch/sweep.py ... --mode=print --launcher='sbatch launch/slurm.sbatch'   # cluster
    python launch/sweep.py ... --mode=slurm --sbatch=nodes=2 --max_parallel=4           # job array
    python launch/sweep.py --workdir=runs/bs_sweep --summary_only                        # table again

Each --sweep is `field=[v1, v2, ...]` (a Python literal list); several --sweep flags make the
cartesian product. --scale_lr rescales optim.lr with the batch size relative to the config's
own batch size (linear: lr * B / B0; sqrt: lr * sqrt(B / B0), the usual rule for Adam), unless
optim.lr is itself swept. --set adds fixed overrides to every run. Runs go one after another
on this machine (`--mode=local`, a failed run is recorded and the sweep goes on; a finished
run is skipped on a re-run since its workdir resumes at total_steps), or their commands are
printed for a cluster (`--mode=print`), or written as one SLURM job array whose task i
trains point i (`--mode=slurm`: <workdir>/sweep.sbatch, then `sbatch` it; each task may span
several GPUs or nodes through launch/multihost.py --task, as launch/slurm.sbatch does). The
table lists every run's last logged metrics (metrics.jsonl) and is also written as
<workdir>/summary.json and summary.md; the workdir may be any path epath reads (gs://...).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence

from vdp_jax.eval import report
from vdp_jax.experiments import sweep
from vdp_jax.paths import as_path


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--config", help="config file and variant, as for vdp_jax.train")
  parser.add_argument("--workdir", required=True, help="parent of the runs' workdirs")
  parser.add_argument("--sweep", action="append", default=[], help="field=[v1, v2, ...] (repeatable)")
  parser.add_argument("--set", action="append", default=[], help="field=value for every run (repeatable)")
  parser.add_argument("--scale_lr", choices=("none", "linear", "sqrt"), default="none")
  parser.add_argument("--base_lr", type=float, default=None, help="default: the config's optim.lr")
  parser.add_argument("--base_batch", type=int, default=None, help="default: the config's batch_size")
  parser.add_argument("--mode", choices=("local", "print", "slurm"), default="local")
  parser.add_argument(
    "--sbatch", action="append", default=[], help="KEY=VALUE #SBATCH option of --mode=slurm (repeatable)"
  )
  parser.add_argument("--max_parallel", type=int, default=None, help="--mode=slurm: array tasks at once")
  parser.add_argument(
    "--launcher", default="", help="prefix of printed commands, e.g. 'sbatch launch/slurm.sbatch'"
  )
  parser.add_argument("--summary_only", action="store_true", help="only print the table of existing runs")
  parser.add_argument("--columns", default=None, help="comma-separated metric columns of the table")
  return parser


def main(argv: Sequence[str] | None = None) -> int:
  parser = build_parser()
  args, extra = parser.parse_known_args(argv)
  columns = args.columns.split(",") if args.columns else None

  if args.summary_only:
    print(report.sweep_table(sweep.summary_rows(args.workdir), columns))
    return 0
  if not args.config:
    parser.error("--config is required unless --summary_only")
  try:
    axes, sets = sweep.parse_sweep(args.sweep), sweep.parse_sets(args.set)
  except ValueError as err:
    parser.error(str(err))
  base_lr, base_batch = args.base_lr, args.base_batch
  if args.scale_lr != "none" and (base_lr is None or base_batch is None):
    lr, batch = sweep.config_defaults(args.config)
    base_lr = lr if base_lr is None else base_lr
    base_batch = batch if base_batch is None else base_batch
  runs = sweep.build_runs(args.config, args.workdir, axes, sets, args.scale_lr, base_lr, base_batch, extra)

  if args.mode == "print":
    prefix = shlex.split(args.launcher)
    for run in runs:
      # Cluster jobs run the module from the repository root, with the cluster's own python.
      print(shlex.join(prefix + ["python"] + run["argv"][1:]))
    return 0

  workdir = as_path(args.workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  if args.mode == "slurm":
    options = dict(o.split("=", 1) if "=" in o else (o, None) for o in args.sbatch)
    script = workdir / "sweep.sbatch"
    script.write_text(sweep.slurm_array_script(runs, workdir, options, max_parallel=args.max_parallel))
    print(f"{len(runs)} runs as a SLURM job array: sbatch {script}")
    return 0
  failed = sweep.run_local(runs)
  rows = sweep.summary_rows(workdir, runs)
  table = report.sweep_table(rows, columns)
  print(table)
  (workdir / "summary.md").write_text(table + "\n", encoding="utf-8")
  records = [{**r, "overrides": run["overrides"]} for r, run in zip(rows, runs)]
  (workdir / "summary.json").write_text(json.dumps(records, indent=1, default=str), encoding="utf-8")
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
