"""Grid sweeps of config overrides: the grid, learning-rate scaling, train commands, local runs.

Each axis is `field=[v1, v2, ...]`; several axes make the cartesian product, one training
workdir per point. `scaled_lr` rescales optim.lr with the batch size (linear or square root).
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
from collections.abc import Callable, Sequence
from typing import Any

from vdp_jax.experiments import runner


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


def _print_now(text: str) -> None:
  print(text, flush=True)  # before the child's minutes of silence


def run_local(runs: list[dict[str, Any]], log: Callable[[str], None] = _print_now) -> int:
  """Trains every run after the other from the repository root (output in its train.log); sets
  each run's "seconds" and "status"; returns the number of failed runs."""
  failed = 0
  for index, run in enumerate(runs):
    log(f"[{index + 1}/{len(runs)}] {run['name']}: {shlex.join(run['argv'][1:])}")
    t0 = time.time()
    os.makedirs(run["workdir"], exist_ok=True)
    with open(os.path.join(run["workdir"], "train.log"), "a", encoding="utf-8") as out:
      proc = subprocess.run(
        run["argv"], cwd=runner.REPO_ROOT, stdout=out, stderr=subprocess.STDOUT, check=False
      )
    run["seconds"] = round(time.time() - t0, 1)
    run["status"] = "done" if proc.returncode == 0 else f"failed (rc {proc.returncode}; see train.log)"
    failed += proc.returncode != 0
  return failed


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
