r"""Grid sweeps of config overrides: one workdir per run, local or cluster, and a summary table.

    python launch/sweep.py --config=configs/libero.py:spatial --workdir=runs/bs_sweep \
        --sweep='batch_size=[64,256,1024,4096]' --scale_lr=sqrt
    python launch/sweep.py ... --mode=print --launcher='sbatch launch/slurm.sbatch'   # cluster
    python launch/sweep.py --workdir=runs/bs_sweep --summary_only                        # table again

Each --sweep is `field=[v1, v2, ...]` (a Python literal list); several --sweep flags make the
cartesian product. --scale_lr rescales optim.lr with the batch size relative to the config's
own batch size (linear: lr * B / B0; sqrt: lr * sqrt(B / B0), the usual rule for Adam), unless
optim.lr is itself swept. --set adds fixed overrides to every run. Runs go one after another
on this machine (`--mode=local`, a failed run is recorded and the sweep goes on; a finished
run is skipped on a re-run since its workdir resumes at total_steps), or their commands are
printed for a cluster (`--mode=print`). The table lists every run's last logged metrics
(metrics.jsonl) and is also written as <workdir>/summary.json and summary.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from collections.abc import Sequence

from vdp_jax.eval import report
from vdp_jax.experiments import sweep


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--config", help="config file and variant, as for vdp_jax.train")
  parser.add_argument("--workdir", required=True, help="parent of the runs' workdirs")
  parser.add_argument("--sweep", action="append", default=[], help="field=[v1, v2, ...] (repeatable)")
  parser.add_argument("--set", action="append", default=[], help="field=value for every run (repeatable)")
  parser.add_argument("--scale_lr", choices=("none", "linear", "sqrt"), default="none")
  parser.add_argument("--base_lr", type=float, default=None, help="default: the config's optim.lr")
  parser.add_argument("--base_batch", type=int, default=None, help="default: the config's batch_size")
  parser.add_argument("--mode", choices=("local", "print"), default="local")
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

  os.makedirs(args.workdir, exist_ok=True)
  failed = sweep.run_local(runs)
  rows = sweep.summary_rows(args.workdir, runs)
  table = report.sweep_table(rows, columns)
  print(table)
  with open(os.path.join(args.workdir, "summary.md"), "w", encoding="utf-8") as f:
    f.write(table + "\n")
  with open(os.path.join(args.workdir, "summary.json"), "w", encoding="utf-8") as f:
    json.dump([{**r, "overrides": run["overrides"]} for r, run in zip(rows, runs)], f, indent=1, default=str)
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
