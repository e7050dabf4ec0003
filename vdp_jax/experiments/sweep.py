"""Grid sweeps of config overrides: the grid, learning-rate scaling, train commands, local runs,
SLURM job arrays, and the summary of finished runs.

Each axis is `field=[v1, v2, ...]`; several axes make the cartesian product, one training
workdir per point. `scaled_lr` rescales optim.lr with the batch size (linear or square root).
Workdirs are epath paths, so a sweep can live on an object store (gs://bucket/sweep).
The command line is launch/sweep.py.
"""

from __future__ import annotations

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
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from vdp_jax.experiments import runner
from vdp_jax.paths import PathLike, as_path, is_uri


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
  """['field=value', ...] -> {field: value}: a Python literal, else the bare string."""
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
  """The learning rate for `batch`: lr * B / B0 (linear), lr * sqrt(B / B0) (sqrt), or lr (none)."""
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


def config_defaults(config: str) -> tuple[float, int]:
  """(optim.lr, batch_size) of a `file.py:variant` config."""
  path, _, arg = config.partition(":")
  c = runner.load_config_module(path).get_config(arg or None)
  return float(c.optim.lr), int(c.batch_size)


def build_runs(
  config: str,
  workdir: PathLike,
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
    run_dir = os.fspath(as_path(workdir) / name)
    argv = [sys.executable, "-m", "vdp_jax.train", f"--config={config}", f"--workdir={run_dir}"]
    argv += [f"--config.{k}={format_value(v)}" for k, v in overrides.items()] + list(extra)
    runs.append({"name": name, "workdir": run_dir, "overrides": overrides, "argv": argv})
  return runs


def _print_now(text: str) -> None:
  print(text, flush=True)  # before the child's minutes of silence


def run_local(runs: list[dict[str, Any]], log: Callable[[str], None] = _print_now) -> int:
  """Trains every run after the other from the repository root (output in its train.log); sets
  each run's "seconds" and "status"; returns the number of failed runs."""
  failed = 0
  for index, run in enumerate(runs):
    log(f"[{index + 1}/{len(runs)}] {run['name']}: {shlex.join(run['argv'][1:])}")
    t0 = time.time()
    run_dir = as_path(run["workdir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    train_log = run_dir / "train.log"
    if is_uri(run_dir):  # an object store takes whole files, not a stream: written at the end
      proc = subprocess.run(
        run["argv"], cwd=runner.REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, check=False
      )
      before = train_log.read_bytes() if train_log.exists() else b""
      train_log.write_bytes(before + proc.stdout)
    else:
      with train_log.open("a", encoding="utf-8") as out:
        proc = subprocess.run(
          run["argv"], cwd=runner.REPO_ROOT, stdout=out, stderr=subprocess.STDOUT, check=False
        )
    run["seconds"] = round(time.time() - t0, 1)
    run["status"] = "done" if proc.returncode == 0 else f"failed (rc {proc.returncode}; see train.log)"
    failed += proc.returncode != 0
  return failed


def last_metrics(run_dir: PathLike) -> dict[str, float]:
  """The last value of every metric in <run_dir>/metrics.jsonl (empty if none)."""
  path = as_path(run_dir) / "metrics.jsonl"
  out: dict[str, float] = {}
  if not path.exists():
    return out
  for line in path.read_text(encoding="utf-8").splitlines():
    line = line.strip()
    if line:
      try:
        out.update(json.loads(line))
      except json.JSONDecodeError:
        continue  # a line cut by a killed run
  return out


def summary_rows(workdir: PathLike, runs: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
  """One row per run directory under `workdir` (or per given run): name, status, metrics.

  `workdir` is any path epath reads: a str, a pathlib / epath path, a gs:// URI."""
  if runs is None:
    runs = [
      {"name": d.name, "workdir": d}
      for d in sorted(as_path(workdir).iterdir(), key=lambda p: p.name)
      if d.is_dir()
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


# ----------------------------------------------------------------------------- SLURM job arrays
# Each array task is one grid point, trained by the multi-process launcher's task mode, so a
# point may span several GPUs or nodes (the #SBATCH resources are per array task).
SBATCH_DEFAULTS = {
  "job-name": "vdp_sweep",
  "nodes": "1",
  "ntasks-per-node": "8",
  "gpus-per-task": "1",
  "cpus-per-task": "12",
  "mem": "0",
  "time": "48:00:00",
  "signal": "TERM@300",
  "requeue": None,
}


def slurm_array_script(
  runs: Sequence[Mapping[str, Any]],
  workdir: PathLike,
  sbatch: Mapping[str, str | None] | None = None,
  python: str = "python",
  max_parallel: int | None = None,
) -> str:
  """A bash script for `sbatch`: a job array whose task i trains runs[i].

  Args:
    runs: from `build_runs` (their argv[0], this machine's python, becomes `python`, the
      cluster's, found on the PATH of the job).
    workdir: the sweep's directory; the array's SLURM logs go to <workdir>/slurm-<job>_<task>.out.
    sbatch: #SBATCH options over SBATCH_DEFAULTS (value None: a flag without a value).
    python: the cluster's interpreter.
    max_parallel: at most this many array tasks at once (`--array=0-N%K`).
  """
  if not runs:
    raise ValueError("slurm_array_script: no runs")
  options = {**SBATCH_DEFAULTS, **dict(sbatch or {})}
  last = len(runs) - 1
  options["array"] = f"0-{last}" + (f"%{max_parallel}" if max_parallel else "")
  options.setdefault("output", os.fspath(as_path(workdir) / "slurm-%A_%a.out"))
  header = [f"#SBATCH --{k}" + ("" if v is None else f"={v}") for k, v in options.items()]
  commands = [shlex.join([python, *run["argv"][1:]]) for run in runs]
  names = [run["name"] for run in runs]
  lines = [
    "#!/usr/bin/env bash",
    f"# {len(runs)} runs of a vdp_jax sweep, one per array task: sbatch this file.",
    *header,
    "set -euo pipefail",
    f"cd {shlex.quote(runner.REPO_ROOT)}",
    "if [ -f .venv/bin/activate ]; then source .venv/bin/activate; fi",
    "RUNS=(",
    *[f"  {shlex.quote(c)}  # {i}: {n}" for i, (c, n) in enumerate(zip(commands, names))],
    ")",
    'task="${SLURM_ARRAY_TASK_ID:?not a SLURM array task}"',
    f'if [ "$task" -gt {last} ]; then echo "array task $task: the sweep has {len(runs)} runs" >&2; exit 2; fi',
    'eval "set -- ${RUNS[$task]}"',
    'echo "sweep task $task: $*"',
    'srun --kill-on-bad-exit=1 python launch/multihost.py --task -- "$@"',
    "",
  ]
  return "\n".join(lines)
