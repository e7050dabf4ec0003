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
import ast
import itertools
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_COLUMNS = ("train/loss", "train/diffusion_loss", "perf/samples_per_s")


def parse_sweep(specs: Sequence[str]) -> list[tuple[str, list[Any]]]:
  """['batch_size=[64,256]', ...] -> [('batch_size', [64, 256]), ...]; errors name the spec."""
  axes = []
  for spec in specs:
    if "=" not in spec:
      raise ValueError(f"--sweep {spec!r}: expected field=[v1, v2, ...]")
    field, values = spec.split("=", 1)
    field = field.strip().removeprefix("config.")
    try:
      parsed = ast.literal_eval(values.strip())
    except (ValueError, SyntaxError) as err:
      raise ValueError(f"--sweep {spec!r}: values must be a Python literal list ({err})") from None
    if not isinstance(parsed, (list, tuple)) or not parsed:
      raise ValueError(f"--sweep {spec!r}: values must be a non-empty list")
    if not re.fullmatch(r"[A-Za-z_][\w.]*", field):
      raise ValueError(f"--sweep {spec!r}: {field!r} is not a config field path")
    axes.append((field, list(parsed)))
  return axes


def parse_sets(specs: Sequence[str]) -> dict[str, Any]:
  out = {}
  for spec in specs:
    if "=" not in spec:
      raise ValueError(f"--set {spec!r}: expected field=value")
    field, value = spec.split("=", 1)
    try:
      out[field.strip().removeprefix("config.")] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      out[field.strip().removeprefix("config.")] = value  # a bare string
  return out


def grid(axes: list[tuple[str, list[Any]]]) -> list[dict[str, Any]]:
  """Cartesian product of the axes, in order (the last axis varies fastest)."""
  if not axes:
    return [{}]
  fields = [f for f, _ in axes]
  return [dict(zip(fields, combo)) for combo in itertools.product(*[v for _, v in axes])]


def scaled_lr(base_lr: float, base_batch: int, batch: int, rule: str) -> float:
  if rule == "none":
    return base_lr
  ratio = batch / base_batch
  return base_lr * (ratio if rule == "linear" else math.sqrt(ratio))


def run_name(point: dict[str, Any]) -> str:
  """A filesystem-safe name of one grid point: 'batch_size=64,optim.lr=0.0003'."""
  if not point:
    return "base"
  text = ",".join(f"{k}={v}" for k, v in point.items())
  return re.sub(r"[^\w.=,+-]", "_", text)


def format_value(value: Any) -> str:
  """A --config.field=VALUE text: tuples/lists as Python literals, strings bare (config_flags
  keeps quotes of a str field, so repr would give the value "'ddim'")."""
  return repr(value) if isinstance(value, (tuple, list)) else str(value)


def build_runs(
  config: str,
  workdir: str,
  axes,
  sets: dict[str, Any],
  scale: str,
  base_lr: float | None,
  base_batch: int | None,
  extra: Sequence[str] = (),
) -> list[dict[str, Any]]:
  """[{name, workdir, overrides (field -> value), argv}] of every grid point."""
  runs = []
  for point in grid(axes):
    overrides = {**sets, **point}
    if scale != "none" and "batch_size" in point and "optim.lr" not in point:
      if base_lr is None or base_batch is None:
        raise ValueError(
          "--scale_lr needs the config's optim.lr and batch_size (or --base_lr / --base_batch)"
        )
      overrides["optim.lr"] = scaled_lr(base_lr, base_batch, int(point["batch_size"]), scale)
    name = run_name(point)
    run_dir = os.path.join(workdir, name)
    argv = [sys.executable, "-m", "vdp_jax.train", f"--config={config}", f"--workdir={run_dir}"]
    argv += [f"--config.{k}={format_value(v)}" for k, v in overrides.items()] + list(extra)
    runs.append({"name": name, "workdir": run_dir, "overrides": overrides, "argv": argv})
  return runs


def last_metrics(run_dir: str) -> dict[str, float]:
  """The last value of every metric in <run_dir>/metrics.jsonl (empty if none)."""
  path = os.path.join(run_dir, "metrics.jsonl")
  out: dict[str, float] = {}
  if not os.path.exists(path):
    return out
  with open(path, encoding="utf-8") as f:
    for line in f:
      line = line.strip()
      if line:
        try:
          out.update(json.loads(line))
        except json.JSONDecodeError:
          continue  # a line cut by a killed run
  return out


def summary_rows(workdir: str, runs: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
  """One row per run directory under `workdir` (or per given run): name, status, metrics."""
  if runs is None:
    runs = [
      {"name": d, "workdir": os.path.join(workdir, d)}
      for d in sorted(os.listdir(workdir))
      if os.path.isdir(os.path.join(workdir, d))
    ]
  rows = []
  for run in runs:
    metrics = last_metrics(run["workdir"])
    rows.append(
      {
        "name": run["name"],
        "status": run.get("status", "done" if metrics else "no metrics"),
        "seconds": run.get("seconds"),
        **metrics,
      }
    )
  return rows


def format_table(rows: list[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
  """Markdown table: run, status, step, then the chosen metric columns (default: loss, diffusion
  loss, samples/s and every eval/*success_rate present)."""
  if columns is None:
    evals = sorted({k for r in rows for k in r if k.startswith("eval/") and k.endswith("success_rate")})
    columns = [c for c in DEFAULT_COLUMNS if any(c in r for r in rows)] + evals
  header = ["run", "status", "step", *columns]
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  for r in rows:
    cells = [r["name"], r["status"], str(r.get("step", "-"))]
    for c in columns:
      v = r.get(c)
      cells.append("-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v))
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _config_defaults(config: str) -> tuple[float | None, int | None]:
  """(optim.lr, batch_size) of a `file.py:variant` config, loaded the way config_flags does."""
  import importlib.util  # pylint: disable=import-outside-toplevel

  path, _, arg = config.partition(":")
  sys.path.insert(0, ROOT)
  spec = importlib.util.spec_from_file_location("_sweep_config", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  c = module.get_config(arg or None)
  return float(c.optim.lr), int(c.batch_size)


def main(argv: Sequence[str] | None = None) -> int:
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
  args, extra = parser.parse_known_args(argv)
  columns = args.columns.split(",") if args.columns else None

  if args.summary_only:
    print(format_table(summary_rows(args.workdir), columns))
    return 0
  if not args.config:
    parser.error("--config is required unless --summary_only")
  try:
    axes, sets = parse_sweep(args.sweep), parse_sets(args.set)
  except ValueError as err:
    parser.error(str(err))
  base_lr, base_batch = args.base_lr, args.base_batch
  if args.scale_lr != "none" and (base_lr is None or base_batch is None):
    lr, batch = _config_defaults(args.config)
    base_lr = lr if base_lr is None else base_lr
    base_batch = batch if base_batch is None else base_batch
  runs = build_runs(args.config, args.workdir, axes, sets, args.scale_lr, base_lr, base_batch, extra)

  if args.mode == "print":
    prefix = shlex.split(args.launcher)
    for run in runs:
      # Cluster jobs run the module from the repository root, with the cluster's own python.
      print(shlex.join(prefix + ["python"] + run["argv"][1:]))
    return 0

  os.makedirs(args.workdir, exist_ok=True)
  failed = 0
  for index, run in enumerate(runs):
    print(f"[{index + 1}/{len(runs)}] {run['name']}: {shlex.join(run['argv'][1:])}", flush=True)
    t0 = time.time()
    os.makedirs(run["workdir"], exist_ok=True)
    with open(os.path.join(run["workdir"], "train.log"), "a", encoding="utf-8") as log:
      proc = subprocess.run(run["argv"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, check=False)
    run["seconds"] = round(time.time() - t0, 1)
    run["status"] = "done" if proc.returncode == 0 else f"failed (rc {proc.returncode}; see train.log)"
    failed += proc.returncode != 0
  rows = summary_rows(args.workdir, runs)
  table = format_table(rows, columns)
  print(table)
  with open(os.path.join(args.workdir, "summary.md"), "w", encoding="utf-8") as f:
    f.write(table + "\n")
  with open(os.path.join(args.workdir, "summary.json"), "w", encoding="utf-8") as f:
    json.dump([{**r, "overrides": run["overrides"]} for r, run in zip(rows, runs)], f, indent=1, default=str)
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
