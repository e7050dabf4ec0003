r"""Methods x MJX tasks x seeds: collect, train, evaluate, and the paper's Table II (issue 6).

    python launch/compare.py --workdir=runs/compare --variant=quickstart --steps=2000 \
        --methods=volumedp,diffusion_policy,dit_block_policy --seeds=0,1,2
    python launch/compare.py ... --methods='volumedp,no_aux=model.tokens.aux_weight=0.0'
    python launch/compare.py ... --mode=print --launcher='sbatch launch/slurm.sbatch'  # cluster
    python launch/compare.py --workdir=runs/compare --summary_only                  # table again
    python launch/compare.py ... --tasks=hook_cube --summary_name=compare_hook_cube  # its own table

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
one of them wins, and the exact sign-test p of those (`paired_comparisons`).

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
import difflib
import json
import math
import os
import re
import shlex
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _path in (ROOT, os.path.dirname(os.path.abspath(__file__))):
  if _path not in sys.path:
    sys.path.insert(0, _path)

import sweep

from configs import mjx as mjx_configs

CONFIG_FILE = "configs/mjx.py"
# Paper order of Table II: baselines first, the paper's method last.
METHODS = ("bc", "diffusion_policy", "dit_block_policy", "volumedp")
DISPLAY_NAMES = {
  "bc": "BC",
  "diffusion_policy": "Diffusion Policy",
  "dit_block_policy": "DiT-Block Policy",
  "volumedp": "VolumeDP",
}
DEFAULT_METHODS = "volumedp,diffusion_policy,dit_block_policy"
TASKS = tuple(mjx_configs.TASKS)
RESERVED_FIELDS = ("seed", "data.paths")  # set per run by this script
EVAL_SEED_OFFSET = 1000  # evaluation reset seed = 1000 + training seed (away from collect's seed 0)
COLLECT_SEED = 0
NAME_RE = re.compile(r"[A-Za-z][\w-]*")
FIELD_RE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
Runner = Callable[[list[str], str], int]


# ----------------------------------------------------------------------------- parsing
@dataclass(frozen=True)
class Method:
  """One row of the table: its name and the config overrides that define it."""

  name: str
  overrides: dict[str, Any] = field(default_factory=dict)

  @property
  def label(self) -> str:
    return DISPLAY_NAMES.get(self.name, self.name)


def split_top_level(text: str, sep: str, what: str) -> list[str]:
  """Splits `text` at `sep` outside brackets and quotes; stripped parts (empty ones kept)."""
  parts, current, depth, quote = [], [], 0, None
  for ch in text:
    if quote:
      quote = None if ch == quote else quote
    elif ch in "'\"":
      quote = ch
    elif ch in "([{":
      depth += 1
    elif ch in ")]}":
      depth -= 1
      if depth < 0:
        raise ValueError(f"{what} {text!r}: unbalanced {ch!r}")
    elif ch == sep and depth == 0:
      parts.append("".join(current).strip())
      current = []
      continue
    current.append(ch)
  if quote or depth:
    raise ValueError(f"{what} {text!r}: unclosed {'quote' if quote else 'bracket'}")
  parts.append("".join(current).strip())
  return parts


def _check_method_name(value: Any, context: str) -> None:
  if value not in METHODS:
    raise ValueError(f"{context}: unknown method {value!r}; expected one of {list(METHODS)}")


def parse_override(spec: str, context: str) -> tuple[str, Any]:
  """'FIELD=VALUE' -> (field, value) the way --set parses it; errors name `context` and the field."""
  if "=" not in spec:
    raise ValueError(f"{context}: override {spec!r} is not FIELD=VALUE or a method name")
  try:
    ((name, value),) = sweep.parse_sets([spec]).items()
  except ValueError as err:
    raise ValueError(f"{context}: {err}") from None
  if not FIELD_RE.fullmatch(name):
    raise ValueError(
      f"{context}: {name!r} in {spec!r} is not a config field path (e.g. model.tokens.aux_weight)"
    )
  if name in RESERVED_FIELDS:
    raise ValueError(f"{context}: {name} is set per run by launch/compare.py and cannot be overridden")
  if name == "model.method":
    _check_method_name(value, f"{context}: model.method")
  return name, value


def parse_methods(text: str) -> list[Method]:
  """The --methods list (module docstring) -> Methods, in order; ValueError naming the bad item."""
  if not text or not text.strip():
    raise ValueError(f"--methods: empty; expected a comma list such as {DEFAULT_METHODS}")
  methods: list[Method] = []
  for item in split_top_level(text, ",", "--methods"):
    if not item:
      raise ValueError(f"--methods {text!r}: an empty item (two commas in a row, or a trailing comma?)")
    if "=" not in item:
      _check_method_name(
        item,
        "--methods (or a named variant NAME=FIELD=VALUE[;FIELD=VALUE...], "
        "e.g. no_aux=model.tokens.aux_weight=0.0)",
      )
      methods.append(Method(item, {"model.method": item}))
      continue
    name, rest = (p.strip() for p in item.split("=", 1))
    context = f"--methods variant {name!r}"
    if not NAME_RE.fullmatch(name):
      raise ValueError(
        f"--methods item {item!r}: {name!r} is not a variant name (letters, digits, _ and -, starting with "
        f"a letter); a variant is NAME=FIELD=VALUE[;FIELD=VALUE...], e.g. no_aux=model.tokens.aux_weight=0.0"
      )
    if name in METHODS:
      raise ValueError(f"{context}: {name!r} is a method's name; give the variant another name")
    if not rest:
      raise ValueError(f"{context}: no overrides after {name + '='!r}")
    overrides: dict[str, Any] = {"model.method": "volumedp"}
    for spec in split_top_level(rest, ";", context):
      if not spec:
        raise ValueError(f"{context}: an empty override in {rest!r}")
      if "=" not in spec:
        _check_method_name(spec, f"{context}: base method")
        overrides["model.method"] = spec
        continue
      key, value = parse_override(spec, context)
      overrides[key] = value
    methods.append(Method(name, overrides))
  names = [m.name for m in methods]
  duplicates = sorted({n for n in names if names.count(n) > 1})
  if duplicates:
    raise ValueError(f"--methods {text!r}: names {duplicates} appear more than once")
  return methods


def parse_tasks(text: str) -> list[str]:
  tasks = [t.strip() for t in text.split(",") if t.strip()]
  if not tasks:
    raise ValueError(f"--tasks: empty; expected a comma list of {list(TASKS)}")
  for task in tasks:
    if task not in TASKS:
      raise ValueError(f"--tasks: unknown task {task!r}; expected some of {list(TASKS)}")
  if len(set(tasks)) != len(tasks):
    raise ValueError(f"--tasks {text!r}: a task appears more than once")
  return tasks


def parse_seeds(text: str) -> list[int]:
  try:
    seeds = [int(s) for s in text.split(",") if s.strip()]
  except ValueError:
    raise ValueError(f"--seeds {text!r}: expected a comma list of integers such as 0,1,2") from None
  if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
    raise ValueError(f"--seeds {text!r}: expected distinct non-negative integers such as 0,1,2")
  return seeds


def parse_shard(text: str) -> tuple[int, int]:
  match = re.fullmatch(r"(\d+)/(\d+)", text.strip())
  if not match or not int(match.group(1)) < int(match.group(2)):
    raise ValueError(f"--shard {text!r}: expected k/n with 0 <= k < n, e.g. 0/8")
  return int(match.group(1)), int(match.group(2))


def parse_fixed_sets(specs: Sequence[str]) -> dict[str, Any]:
  """--set FIELD=VALUE flags (sweep.parse_sets), minus the fields this script owns."""
  out = {}
  for spec in specs:
    key, value = parse_override(spec, "--set")
    if key == "model.method":
      raise ValueError("--set model.method: choose methods with --methods, not --set")
    out[key] = value
  return out


# ----------------------------------------------------------------------------- configs, plan
def config_arg(task: str, variant: str) -> str:
  return f"{CONFIG_FILE}:{task}" + (f",{variant}" if variant else "")


def resolve_config(task: str, variant: str, overrides: Mapping[str, Any], context: str):
  """configs/mjx.py get_config('<task>[,variant]') with `overrides` applied, as train would.

  Raises ValueError naming `context` and the field for an unknown field or a wrong type."""
  try:
    config = mjx_configs.get_config(f"{task},{variant}" if variant else task)
  except ValueError as err:
    raise ValueError(f"--variant {variant!r}: {err}") from None
  for key, value in overrides.items():
    *parents, leaf = key.split(".")
    node = config
    try:
      for part in parents:
        node = getattr(node, part)
      if not hasattr(node, "lock"):
        raise AttributeError(f"{'.'.join(parents)} is not a group of fields")
      if leaf not in node:
        close = difflib.get_close_matches(leaf, list(node.keys()), n=3)
        raise AttributeError(f"no field {leaf!r}" + (f"; did you mean {close}?" if close else ""))
      setattr(node, leaf, value)
    except (AttributeError, KeyError, TypeError, ValueError) as err:
      message = str(err).split("\n")[0]
      raise ValueError(
        f"{context}: cannot set config.{key}={value!r} in {config_arg(task, variant)}: {message}"
      ) from None
  return config


def config_flag(key: str, value: Any) -> str:
  """`--config.KEY=VALUE` as config_flags parses it: strings bare (config_flags keeps quotes of a
  str field literally), other values as Python literals."""
  return f"--config.{key}={value if isinstance(value, str) else sweep.format_value(value)}"


def dataset_dir(workdir: str, task: str, image_size: int, episodes: int) -> str:
  return os.path.join(workdir, "data", f"{task}_{image_size}px_{episodes}ep")


def run_dir(workdir: str, method: str, task: str, seed: int) -> str:
  return os.path.join(workdir, "runs", method, task, f"seed{seed}")


def report_path(directory: str, task: str, name: str) -> str:
  # vdp_jax.evaluate --name=<row name> names the report <task>_<name>.json.
  return os.path.join(directory, "eval_final", f"{task}_{name}.json")


@dataclass
class Plan:
  workdir: str
  methods: list[Method]
  tasks: list[str]
  seeds: list[int]
  settings: dict[str, Any]
  datasets: list[dict[str, Any]]  # {task, image_size, dst, argv}
  points: list[dict[str, Any]]  # {method, task, seed, run_dir, overrides, total_steps, ...argv}


def build_plan(
  methods: Sequence[Method],
  tasks: Sequence[str],
  seeds: Sequence[int],
  workdir: str,
  *,
  variant: str = "",
  sets: Mapping[str, Any] | None = None,
  steps: int | None = None,
  episodes: int = 100,
  image_size: int | None = None,
  eval_episodes: int = 64,
  collect_batch_size: int = 16,
  python: str = sys.executable,
) -> Plan:
  """Every dataset and (method, task, seed) run with its exact commands; checks every override."""
  sets = dict(sets or {})
  if steps is not None and "total_steps" in sets:
    raise ValueError("--steps and --set total_steps both given; use one")
  if steps is not None and steps < 1:
    raise ValueError(f"--steps must be >= 1, got {steps}")
  if episodes < 1 or eval_episodes < 1:
    raise ValueError(f"--episodes and --eval_episodes must be >= 1, got {episodes} and {eval_episodes}")
  datasets: dict[str, dict[str, Any]] = {}
  points = []
  for task in tasks:
    resolve_config(task, variant, {**({"total_steps": steps} if steps is not None else {}), **sets}, "--set")
    for method in methods:
      overrides = {**({"total_steps": steps} if steps is not None else {}), **sets, **method.overrides}
      config = resolve_config(task, variant, overrides, f"--methods {method.name!r}")
      h, w = tuple(config.model.image_hw)
      if h != w:
        raise ValueError(
          f"--methods {method.name!r}: model.image_hw {(h, w)} of {config_arg(task, variant)} is not square; "
          f"vdp_jax.collect renders square images"
        )
      if image_size is not None and image_size != h:
        raise ValueError(
          f"--image_size {image_size}: method {method.name!r} on {config_arg(task, variant)} uses "
          f"model.image_hw {(h, w)}; drop --image_size (it is read from the config) or pass "
          f"--set 'model.image_hw=({image_size}, {image_size})'"
        )
      dst = dataset_dir(workdir, task, h, episodes)
      if dst not in datasets:
        datasets[dst] = {
          "task": task,
          "image_size": h,
          "dst": dst,
          "argv": [
            python,
            "-m",
            "vdp_jax.collect",
            f"--task={task}",
            f"--episodes={episodes}",
            f"--dst={dst}",
            f"--image_size={h}",
            f"--batch_size={collect_batch_size}",
            f"--seed={COLLECT_SEED}",
          ],
        }
      for seed in seeds:
        directory = run_dir(workdir, method.name, task, seed)
        full = {"seed": seed, "data.paths": (dst,), **overrides}
        total = int(config.total_steps)
        points.append(
          {
            "method": method.name,
            "task": task,
            "seed": seed,
            "run_dir": directory,
            "data_dir": dst,
            "config": config_arg(task, variant),
            "overrides": full,
            "total_steps": total,
            "report": report_path(directory, task, method.name),
            "train_argv": [
              python,
              "-m",
              "vdp_jax.train",
              f"--config={config_arg(task, variant)}",
              f"--workdir={directory}",
              *(config_flag(k, v) for k, v in full.items()),
            ],
            "eval_argv": [
              python,
              "-m",
              "vdp_jax.evaluate",
              f"--checkpoint={os.path.join(directory, 'checkpoints')}",
              f"--step={total}",
              f"--episodes={eval_episodes}",
              f"--seed={EVAL_SEED_OFFSET + seed}",
              f"--name={method.name}",
              f"--out={os.path.dirname(report_path(directory, task, method.name))}",
            ],
          }
        )
  settings = {
    "variant": variant,
    "steps": steps,
    "episodes": episodes,
    "eval_episodes": eval_episodes,
    "sets": sets,
    "collect_seed": COLLECT_SEED,
    "eval_seed": f"{EVAL_SEED_OFFSET} + seed",
  }
  return Plan(workdir, list(methods), list(tasks), list(seeds), settings, list(datasets.values()), points)


# ----------------------------------------------------------------------------- run records
def _read_json(path: str) -> dict[str, Any] | None:
  try:
    with open(path, encoding="utf-8") as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError):
    return None


def _write_json(path: str, data: Any) -> None:
  """Written to a temporary file and renamed, so a crash leaves the old or the new file."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = f"{path}.tmp"
  with open(tmp, "w", encoding="utf-8") as f:
    json.dump(data, f, indent=1, default=str)
  os.replace(tmp, path)


def read_run(directory: str, method: str, task: str, seed: int) -> dict[str, Any]:
  """The record of one run from its directory: status done | failed | pending, and its numbers."""
  result = _read_json(os.path.join(directory, "compare_result.json")) or {}
  record = {
    "method": method,
    "task": task,
    "seed": seed,
    "run_dir": directory,
    "status": "pending",
    "reason": "",
    **{k: result[k] for k in ("train_seconds", "eval_seconds") if k in result},
  }
  path = report_path(directory, task, method)
  if os.path.exists(path):
    report = _read_json(path)
    if report is None:
      return {**record, "status": "failed", "reason": f"eval: unreadable report {path}"}
    rate = report.get("success_rate")
    if not isinstance(rate, (int, float)) or not math.isfinite(rate):
      return {**record, "status": "failed", "reason": f"eval: no valid episodes (success_rate {rate})"}
    record.update(
      status="done",
      success_rate=float(rate),
      success_ci95=report.get("success_ci95"),
      episodes=report.get("episodes"),
      mean_length=report.get("mean_length"),
      errors=list(report.get("errors", [])),
      subgoal_rates=dict(report.get("subgoal_rates", {})),
      # Per-episode outcomes and the reset seed: runs that share them played the same resets,
      # so they can be compared episode by episode (paired_comparisons).
      episode_success=[bool(x) for x in report.get("success", [])],
      episode_subgoals={
        stage: [bool(x) for x in reached] for stage, reached in (report.get("subgoals_reached") or {}).items()
      },
      eval_seed=report.get("seed"),
    )
    return record
  if result.get("status") == "failed":
    record.update(status="failed", reason=result.get("reason", ""), stage=result.get("stage"))
  return record


# ----------------------------------------------------------------------------- aggregation
def aggregate(records: Iterable[Mapping[str, Any]], methods: Sequence[str], tasks: Sequence[str]) -> dict:
  """Per (method, task): rates of finished seeds, mean, sample std, failed / pending seeds, and
  per intermediate stage the mean over finished seeds of the fraction of episodes that reached
  it ("subgoals", from the reports' subgoal_rates); per method: the average of the task means
  (None unless every task has one). Fractions, not %."""
  by_key: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
  for r in records:
    by_key.setdefault((r["method"], r["task"]), []).append(r)
  cells: dict[str, dict[str, dict[str, Any]]] = {}
  average: dict[str, float | None] = {}
  for method in methods:
    cells[method] = {}
    for task in tasks:
      runs = sorted(by_key.get((method, task), []), key=lambda r: r["seed"])
      done = [r for r in runs if r["status"] == "done"]
      rates = [float(r["success_rate"]) for r in done]
      stages: dict[str, list[float]] = {}
      for r in done:
        for stage, rate in (r.get("subgoal_rates") or {}).items():
          stages.setdefault(stage, []).append(float(rate))
      cells[method][task] = {
        "rates": rates,
        "seeds": [r["seed"] for r in done],
        "failed": [r["seed"] for r in runs if r["status"] == "failed"],
        "pending": [r["seed"] for r in runs if r["status"] == "pending"],
        "total": len(runs),
        "mean": statistics.fmean(rates) if rates else None,
        "std": statistics.stdev(rates) if len(rates) > 1 else None,
        "nonfinite_physics": any(r.get("errors") for r in done),
        "subgoals": {stage: statistics.fmean(v) for stage, v in stages.items()},
      }
    means = [cells[method][t]["mean"] for t in tasks]
    average[method] = statistics.fmean(means) if means and all(m is not None for m in means) else None
  return {"cells": cells, "average": average}


def task_label(task: str) -> str:
  return task.replace("_", " ").title()


def _best(values: Iterable[float | None]) -> float | None:
  """The highest displayed (rounded) percentage, if it beats another row's (else nothing is bold)."""
  shown = [round(100 * v, 1) for v in values if v is not None]
  return max(shown) if len(set(shown)) > 1 else None


def format_cell(cell: Mapping[str, Any], best: float | None) -> str:
  notes = [f"{len(cell[k])}/{cell['total']} {k}" for k in ("failed", "pending") if cell[k]]
  if cell["mean"] is None:
    text = "–"
  else:
    pct = round(100 * cell["mean"], 1)
    text = f"**{pct:.1f}**" if best is not None and pct == best else f"{pct:.1f}"
    if cell["nonfinite_physics"]:
      text += "†"
    if cell["std"] is not None:
      text += f" ± {100 * cell['std']:.1f}"
  return text + (f" ({', '.join(notes)})" if notes else "")


def sign_test_p(only_a: int, only_b: int) -> float:
  """Exact two-sided sign test (McNemar's exact test) on discordant pairs: under H0 each of the
  n = only_a + only_b discordant episodes goes either way with probability 1/2, so
  p = min(1, 2 P(Binomial(n, 1/2) <= min(only_a, only_b))); 1.0 when n = 0."""
  if only_a < 0 or only_b < 0:
    raise ValueError(f"sign test: counts must be >= 0, got {only_a}, {only_b}")
  n = only_a + only_b
  tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1))
  return min(1.0, 2 * tail / 2**n) if n else 1.0


def _pair_counts(reference: Sequence[bool], method: Sequence[bool], counts: list[int]) -> None:
  """Adds to `counts` = [only reference, only method, both, neither] one entry per episode."""
  for x, y in zip(reference, method):
    counts[(0 if x else 1) if x != y else (2 if x else 3)] += 1


def _count_fields(counts: Sequence[int]) -> dict[str, Any]:
  return {
    "only_reference": counts[0],
    "only_method": counts[1],
    "both": counts[2],
    "neither": counts[3],
    "p": sign_test_p(counts[0], counts[1]),
  }


def paired_comparisons(
  records: Iterable[Mapping[str, Any]], methods: Sequence[str], tasks: Sequence[str]
) -> list[dict[str, Any]]:
  """Each method against the first one (the reference), episode by episode, per task.

  Two finished runs of one task and seed are paired when their reports share the evaluation seed
  and the episode count (the same resets; compare.py gives every method of a seed the same one).
  Per (method, task), over the seeds where a pair exists: episodes won only by the reference, only
  by the method, both, neither, and the exact sign-test p of the discordant ones (pooling seeds is
  valid: under H0 every discordant episode is a fair coin). The same counts per intermediate stage
  ("stages": whether an episode ever reached it) where every paired seed's two reports have that
  stage per episode (``subgoals_reached``). Methods or tasks without a pair are left out."""
  if len(methods) < 2:
    return []
  runs = {
    (r["method"], r["task"], r["seed"]): r
    for r in records
    if r["status"] == "done" and r.get("episode_success")
  }
  reference, out = methods[0], []
  for task in tasks:
    for method in methods[1:]:
      counts, seeds = [0, 0, 0, 0], []
      stage_counts: dict[str, list[int]] | None = None  # stages every paired seed has, in order
      for seed in sorted(s for (m, t, s) in runs if m == method and t == task):
        run, ref = runs[(method, task, seed)], runs.get((reference, task, seed))
        if ref is None or ref.get("eval_seed") != run.get("eval_seed"):
          continue
        a, b = ref["episode_success"], run["episode_success"]
        if len(a) != len(b):
          continue
        seeds.append(seed)
        _pair_counts(a, b, counts)
        sa, sb = ref.get("episode_subgoals") or {}, run.get("episode_subgoals") or {}
        here = [st for st in sa if len(sa[st]) == len(a) and len(sb.get(st, ())) == len(a)]
        if stage_counts is None:
          stage_counts = {st: [0, 0, 0, 0] for st in here}
        stage_counts = {st: c for st, c in stage_counts.items() if st in here}
        for st, c in stage_counts.items():
          _pair_counts(sa[st], sb[st], c)
      if seeds:
        out.append(
          {
            "reference": reference,
            "method": method,
            "task": task,
            "seeds": seeds,
            **_count_fields(counts),
            "stages": {st: _count_fields(c) for st, c in (stage_counts or {}).items()},
          }
        )
  return out


def stage_funnel(
  records: Iterable[Mapping[str, Any]], methods: Sequence[str], tasks: Sequence[str]
) -> dict[str, dict[str, dict[str, Any]]]:
  """Per task and method, the task's stages in order (the envs' subgoal_names, then "success") as
  a funnel, pooled over the finished seeds whose reports have per-episode stages: "reached" (the
  episodes that ever reached each) and "went_on" / "of" (of the episodes that reached the
  previous stage, how many reached this one too; for the first stage, of all episodes). Says at
  which stage a method loses its episodes: a low first count with a normal went_on later is a
  reach problem, not a manipulation one. Tasks or methods without such reports are left out."""
  out: dict[str, dict[str, dict[str, Any]]] = {}
  for task in tasks:
    for method in methods:
      runs = [
        r
        for r in records
        if r["method"] == method and r["task"] == task and r["status"] == "done" and r.get("episode_subgoals")
      ]
      runs = [
        r for r in runs if all(len(v) == len(r["episode_success"]) for v in r["episode_subgoals"].values())
      ]
      if not runs:
        continue
      names = list(runs[0]["episode_subgoals"])
      runs = [r for r in runs if list(r["episode_subgoals"]) == names]  # same stages, same order
      columns = [[x for r in runs for x in r["episode_subgoals"][n]] for n in names]
      columns.append([x for r in runs for x in r["episode_success"]])
      episodes = len(columns[0])
      previous, reached, went_on, of = [True] * episodes, [], [], []
      for column in columns:
        reached.append(sum(column))
        went_on.append(sum(p and c for p, c in zip(previous, column)))
        of.append(sum(previous))
        previous = column
      out.setdefault(task, {})[method] = {
        "seeds": [r["seed"] for r in runs],
        "episodes": episodes,
        "stages": names + ["success"],
        "reached": reached,
        "went_on": went_on,
        "of": of,
      }
  return out


def format_funnel(
  funnel: Mapping[str, Mapping[str, Mapping[str, Any]]], methods: Sequence[Method]
) -> list[str]:
  """Markdown lines of the stage_funnel tables (nothing without per-episode stages)."""
  lines: list[str] = []
  for task, by_method in funnel.items():
    if not lines:
      lines += [
        "",
        "Stage by stage, over the seeds with per-episode stages: of the episodes that reached the previous "
        "stage (the first: of all episodes), how many reached this one too.",
      ]
    stages = next(iter(by_method.values()))["stages"]
    lines += ["", f"{task_label(task)}:", "", "| Method | seeds | " + " | ".join(stages) + " |"]
    lines.append("|---|---|" + "---:|" * len(stages))
    for m in methods:
      f = by_method.get(m.name)
      if f is None or f["stages"] != stages:
        continue
      cells = [f"{w}/{o} ({100 * w / o:.0f}%)" if o else f"{w}/0" for w, o in zip(f["went_on"], f["of"])]
      lines.append(f"| {m.label} | {', '.join(map(str, f['seeds']))} | " + " | ".join(cells) + " |")
  return lines


def format_paired(pairs: Sequence[Mapping[str, Any]], methods: Sequence[Method]) -> list[str]:
  """Markdown lines of the paired_comparisons table (nothing without pairs)."""
  if not pairs:
    return []
  label = {m.name: m.label for m in methods}
  lines = [
    "",
    f"Paired against {label[pairs[0]['reference']]} over the same evaluation resets: episodes that succeed "
    "only with the reference, only with the method, with both; p: exact two-sided sign test on the "
    "episodes where they differ.",
    "",
    "| Method | Task | seeds | only reference | only method | both | p |",
    "|---|---|---|---:|---:|---:|---:|",
  ]
  for pair in pairs:
    lines.append(
      f"| {label[pair['method']]} | {task_label(pair['task'])} | {', '.join(map(str, pair['seeds']))} | "
      f"{pair['only_reference']} | {pair['only_method']} | {pair['both']} | {pair['p']:.3g} |"
    )
  staged = [pair for pair in pairs if pair.get("stages")]
  if staged:
    lines += [
      "",
      "The same by intermediate stage (episodes that ever reached it):",
      "",
      "| Method | Task | stage | only reference | only method | both | p |",
      "|---|---|---|---:|---:|---:|---:|",
    ]
    for pair in staged:
      for stage, c in pair["stages"].items():
        lines.append(
          f"| {label[pair['method']]} | {task_label(pair['task'])} | {stage} | "
          f"{c['only_reference']} | {c['only_method']} | {c['both']} | {c['p']:.3g} |"
        )
  return lines


def format_markdown(
  summary: Mapping[str, Any],
  methods: Sequence[Method],
  tasks: Sequence[str],
  seeds: Sequence[int],
  episodes: Sequence[int] = (),
  pairs: Sequence[Mapping[str, Any]] = (),
  funnel: Mapping[str, Any] | None = None,
) -> str:
  """Table II of the paper: rows = methods, columns = tasks + Average, caption and footnotes;
  the stage tables, the stage funnel (stage_funnel) and the paired table of `pairs`
  (paired_comparisons) where given."""
  cells, average = summary["cells"], summary["average"]
  names = [m.name for m in methods]
  episode_text = "/".join(str(e) for e in sorted(set(episodes))) or "?"
  lines = [
    (
      f"Success rate (%) on the MJX tasks: mean ± std over seeds {', '.join(map(str, seeds))} (sample "
      f"std, none with one seed), {episode_text} evaluation episodes per run. Average: the mean of the "
      "task means. The best of each column is bold."
    ),
    "",
    "| Method | " + " | ".join(task_label(t) for t in tasks) + " | Average |",
    "|---|" + "---:|" * (len(tasks) + 1),
  ]
  best = {t: _best(cells[n][t]["mean"] for n in names) for t in tasks}
  best_avg = _best(average[n] for n in names)
  for method in methods:
    row = [format_cell(cells[method.name][t], best[t]) for t in tasks]
    avg = average[method.name]
    if avg is None:
      row.append("–")
    else:
      pct = round(100 * avg, 1)
      row.append(f"**{pct:.1f}**" if best_avg is not None and pct == best_avg else f"{pct:.1f}")
    lines.append(f"| {method.label} | " + " | ".join(row) + " |")
  lines += format_subgoals(summary, methods, tasks)
  lines += format_funnel(funnel or {}, methods)
  lines += format_paired(pairs, methods)
  variants = [m for m in methods if m.name not in METHODS]
  if variants:
    lines += ["", "Variants:"]
    for m in variants:
      rest = ", ".join(f"{k}={sweep.format_value(v)}" for k, v in m.overrides.items() if k != "model.method")
      lines.append(
        f"- `{m.name}`: {m.overrides.get('model.method', 'volumedp')}" + (f", {rest}" if rest else "")
      )
  if any(cells[n][t]["nonfinite_physics"] for n in names for t in tasks):
    lines += [
      "",
      "† some evaluation episodes had non-finite physics; they are left out of the rate (compare.json).",
    ]
  failures = [
    (n, t, s) for n in names for t in tasks for s in cells[n][t]["failed"]
  ]  # listed so a failed run is seen, not only counted
  if failures:
    lines += [
      "",
      "Failed runs: " + ", ".join(f"{n}/{t}/seed{s}" for n, t, s in failures) + " (reasons in compare.json).",
    ]
  return "\n".join(lines) + "\n"


def format_subgoals(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]) -> list[str]:
  """Markdown lines of one table per task whose runs report intermediate stages (the envs'
  ``subgoal_names``): % of episodes that ever reached each stage, mean over the finished seeds
  whose reports have them, and the success rate beside them. Where every method scores 0 this is what tells them apart."""
  lines: list[str] = []
  for task, stages in _stage_lists(summary, methods, tasks).items():
    if not lines:
      lines += [
        "",
        "Intermediate stages: % of evaluation episodes that ever reached each, mean over the finished seeds "
        "whose reports have them (the success column: over all finished seeds).",
      ]
    lines += ["", f"{task_label(task)}:", "", "| Method | " + " | ".join(stages) + " | success |"]
    lines.append("|---|" + "---:|" * (len(stages) + 1))
    for m in methods:
      cell = summary["cells"][m.name][task]
      if cell["mean"] is None:
        continue
      values = [cell["subgoals"].get(s) for s in stages] + [cell["mean"]]
      lines.append(
        f"| {m.label} | " + " | ".join("–" if v is None else f"{100 * v:.1f}" for v in values) + " |"
      )
  return lines


def plot_figure(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]):
  """Grouped bars (one group per task and the average, one bar per method), std error bars, and
  each finished seed's rate as a black dot on its bar (with a handful of seeds the spread is
  better seen than summarised); a cell without a finished seed is written as 'failed' or left
  empty (pending). Returns the matplotlib figure (Agg backend)."""
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  from matplotlib.lines import Line2D  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  columns = [task_label(t) for t in tasks] + ["Average"]
  width = 0.8 / max(1, len(methods))
  fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(columns)), 3.8))
  for i, method in enumerate(methods):
    cells = [summary["cells"][method.name][t] for t in tasks]
    means = [c["mean"] for c in cells] + [summary["average"][method.name]]
    stds = [c["std"] for c in cells] + [None]
    xs = [j + (i - (len(methods) - 1) / 2) * width for j in range(len(columns))]
    shown = [j for j, m in enumerate(means) if m is not None]
    bars = ax.bar(
      [xs[j] for j in shown],
      [100 * means[j] for j in shown],
      width,
      yerr=[math.nan if stds[j] is None else 100 * stds[j] for j in shown],  # no bar for one seed
      capsize=3,
      color=f"C{i % 10}",
    )
    ax.bar_label(bars, fmt="%.0f", fontsize=6, padding=1)
    for j, cell in enumerate(cells):
      if len(cell["rates"]) > 1:
        # Spread over the middle half of the bar so equal rates stay distinguishable.
        offsets = [width * (k / (len(cell["rates"]) - 1) - 0.5) / 2 for k in range(len(cell["rates"]))]
        ax.scatter(
          [xs[j] + o for o in offsets],
          [100 * r for r in cell["rates"]],
          s=9,
          color="black",
          zorder=3,
          label="_seed",
        )
      if cell["mean"] is None and cell["failed"]:
        ax.text(xs[j], 2, "failed", rotation=90, ha="center", va="bottom", fontsize=7, color="red")
  ax.set_xticks(range(len(columns)), columns)
  ax.set_ylabel("success rate (%)")
  ax.set_ylim(0, 105)
  # Patches, not the bars: a method without any finished run still gets its own colour.
  handles = [Patch(color=f"C{i % 10}", label=m.label) for i, m in enumerate(methods)]
  handles.append(Line2D([], [], marker="o", linestyle="", markersize=3, color="black", label="one seed"))
  ax.legend(handles=handles, fontsize=8)
  ax.set_title("MJX tasks: mean ± std over seeds")
  fig.tight_layout()
  return fig


def _stage_lists(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]) -> dict:
  """Task -> its stage names in first-seen order, for the tasks whose reports have stages."""
  found = {}
  for task in tasks:
    stages = list(
      dict.fromkeys(s for m in methods for s in summary["cells"][m.name][task].get("subgoals", {}))
    )
    if stages:
      found[task] = stages
  return found


def stage_figure(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]):
  """One panel per task with stages: the stages in task order and then success on the x axis,
  one bar per method (the `format_subgoals` numbers), so the stage where a method falls behind
  is seen at a glance. A method without a finished seed on a task has no bars there. Returns the
  matplotlib figure (Agg backend), or None when no task reports stages."""
  stage_lists = _stage_lists(summary, methods, tasks)
  if not stage_lists:
    return None
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  width = 0.8 / max(1, len(methods))
  # At most three panels a row: five tasks in one row are too wide to read.
  ncols = min(3, len(stage_lists))
  nrows = -(-len(stage_lists) // ncols)
  fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.3 * nrows + 0.4), squeeze=False)
  panels = list(axes.flat)
  for ax in panels[len(stage_lists) :]:
    ax.remove()
  for ax, (task, stages) in zip(panels, stage_lists.items()):
    for i, method in enumerate(methods):
      cell = summary["cells"][method.name][task]
      if cell["mean"] is None:
        continue
      values = [cell["subgoals"].get(s) for s in stages] + [cell["mean"]]
      shown = [j for j, v in enumerate(values) if v is not None]
      bars = ax.bar(
        [j + (i - (len(methods) - 1) / 2) * width for j in shown],
        [100 * values[j] for j in shown],
        width,
        color=f"C{i % 10}",
      )
      ax.bar_label(bars, fmt="%.0f", fontsize=6, padding=1)
    # Stage names are snake_case predicates (the envs' subgoal_names); break them for the axis.
    ax.set_xticks(range(len(stages) + 1), [s.replace("_", "\n") for s in stages] + ["success"], fontsize=7)
    ax.set_title(task_label(task), fontsize=9)
    ax.set_ylim(0, 105)
  for row in axes:
    row[0].set_ylabel("episodes reaching it (%)", fontsize=8)
  handles = [Patch(color=f"C{i % 10}", label=m.label) for i, m in enumerate(methods)]
  panels[0].legend(handles=handles, fontsize=7, loc="upper right")  # success, the last group, is the lowest
  fig.suptitle("Intermediate stages, mean over seeds", fontsize=10)
  fig.tight_layout()
  return fig


def _save(fig, path: str) -> None:
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=120)
  plt.close(fig)


def write_stage_plot(
  summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str], path: str
) -> bool:
  """`stage_figure` as a PNG at `path`; False (nothing written) when no task reports stages."""
  fig = stage_figure(summary, methods, tasks)
  if fig is None:
    return False
  _save(fig, path)
  return True


def write_plot(
  summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str], path: str
) -> None:
  """`plot_figure` as a PNG at `path`."""
  _save(plot_figure(summary, methods, tasks), path)


def write_outputs(
  workdir: str,
  records: list[dict[str, Any]],
  methods: Sequence[Method],
  tasks: Sequence[str],
  seeds: Sequence[int],
  settings: Mapping[str, Any] | None = None,
  plot: bool = True,
  name: str = "compare",
) -> str:
  """<name>.md, <name>.json and (if `plot`) <name>.png, plus <name>_stages.png where the reports have task
  stages, under `workdir`; returns the Markdown."""
  names = [m.name for m in methods]
  summary = aggregate(records, names, tasks)
  episodes = [r["episodes"] for r in records if r["status"] == "done" and r.get("episodes")]
  pairs = paired_comparisons(records, names, tasks)
  funnel = stage_funnel(records, names, tasks)
  table = format_markdown(summary, methods, tasks, seeds, episodes, pairs, funnel)
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, f"{name}.md"), "w", encoding="utf-8") as f:
    f.write(table)
  if plot:
    write_plot(summary, methods, tasks, os.path.join(workdir, f"{name}.png"))
    write_stage_plot(summary, methods, tasks, os.path.join(workdir, f"{name}_stages.png"))
  _write_json(
    os.path.join(workdir, f"{name}.json"),
    {
      "settings": dict(settings or {}),
      "methods": [{"name": m.name, "overrides": m.overrides} for m in methods],
      "tasks": list(tasks),
      "seeds": list(seeds),
      "runs": records,
      "summary": summary,
      "paired": pairs,
      "stage_funnel": funnel,
    },
  )
  return table


# ----------------------------------------------------------------------------- local runs
def subprocess_runner(jax_cache: str = "") -> Runner:
  """A runner of `argv` from the repository root that appends its output to `log_path` and returns
  the exit status. With `jax_cache` (unless JAX_COMPILATION_CACHE_DIR is set already) the children
  share XLA's persistent compilation cache: seeds and tasks with the same shapes compile once."""
  env = dict(os.environ)
  if jax_cache and "JAX_COMPILATION_CACHE_DIR" not in env:
    env["JAX_COMPILATION_CACHE_DIR"] = jax_cache

  def run(argv: list[str], log_path: str) -> int:
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    with open(log_path, "a", encoding="utf-8") as log:
      log.write(f"$ {shlex.join(argv)}\n")
      log.flush()
      proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
      _ACTIVE["child"] = proc
      try:
        return proc.wait()
      finally:
        _ACTIVE["child"] = None

  return run


class Interrupted(Exception):
  """SIGTERM reached launch/compare.py: the running child was stopped; nothing is marked failed."""


# The running child and the signal received, shared with the handler (one compare per process).
_ACTIVE: dict[str, Any] = {"child": None, "signal": None}


def _forward_signal(signum, frame) -> None:  # pylint: disable=unused-argument
  """SIGTERM handler: passes the signal on to the running child (vdp_jax.train then checkpoints
  and exits) and stops the loop after it, so a time-limited job can be re-run to resume."""
  _ACTIVE["signal"] = signum
  child = _ACTIVE["child"]
  if child is not None and child.poll() is None:
    child.send_signal(signum)


def _raise_if_stopped() -> None:
  if _ACTIVE["signal"] is not None:
    raise Interrupted(f"stopped by signal {_ACTIVE['signal']}")


def _point_identity(point: Mapping[str, Any]) -> dict[str, Any]:
  """What must not change between re-runs of one run directory (the data path may move)."""
  overrides = {k: v for k, v in point["overrides"].items() if k != "data.paths"}
  return json.loads(json.dumps({"config": point["config"], "overrides": overrides}, default=str))


def check_existing_points(plan: Plan) -> None:
  """ValueError if a run directory was made with other settings (resuming it would mix them)."""
  for point in plan.points:
    old = _read_json(os.path.join(point["run_dir"], "compare_point.json"))
    if old is not None and _point_identity(old) != _point_identity(point):
      raise ValueError(
        f"{point['run_dir']} was run with {_point_identity(old)}, this call asks for "
        f"{_point_identity(point)}; "
        f"use another --workdir or method name, or delete that directory"
      )


def final_checkpoint(point: Mapping[str, Any]) -> str:
  return os.path.join(point["run_dir"], "checkpoints", str(point["total_steps"]))


def run_point(point: dict[str, Any], runner: Runner, log: Callable[[str], None] = print) -> dict[str, Any]:
  """Trains (unless its final checkpoint exists) and evaluates (unless its report exists) one run;
  writes compare_result.json; returns its record."""
  directory = point["run_dir"]
  os.makedirs(directory, exist_ok=True)
  _write_json(
    os.path.join(directory, "compare_point.json"), {k: v for k, v in point.items() if k != "report"}
  )
  result_path = os.path.join(directory, "compare_result.json")
  result = {k: v for k, v in (_read_json(result_path) or {}).items() if k.endswith("_seconds")}

  def fail(stage: str, reason: str) -> dict[str, Any]:
    _write_json(result_path, {**result, "status": "failed", "stage": stage, "reason": reason})
    log(f"  FAILED ({stage}): {reason}")
    return read_run(directory, point["method"], point["task"], point["seed"])

  if not os.path.exists(point["report"]):
    if not os.path.isdir(final_checkpoint(point)):
      log(f"  train: {shlex.join(point['train_argv'][1:])}")
      t0 = time.time()
      rc = runner(point["train_argv"], os.path.join(directory, "train.log"))
      _raise_if_stopped()  # a signalled training is resumed by the next call, not a failure
      result["train_seconds"] = round(result.get("train_seconds", 0.0) + time.time() - t0, 1)
      if rc != 0:
        return fail("train", f"vdp_jax.train exited with status {rc} (see {directory}/train.log)")
      if not os.path.isdir(final_checkpoint(point)):
        return fail(
          "train",
          f"vdp_jax.train stopped without a checkpoint at step {point['total_steps']} (signal or "
          f"stop_at_step? see {directory}/train.log); a re-run resumes it",
        )
    log(f"  evaluate: {shlex.join(point['eval_argv'][1:])}")
    t0 = time.time()
    rc = runner(point["eval_argv"], os.path.join(directory, "eval.log"))
    _raise_if_stopped()
    result["eval_seconds"] = round(time.time() - t0, 1)
    if not os.path.exists(point["report"]):
      return fail(
        "eval", f"vdp_jax.evaluate exited with status {rc} and wrote no report (see {directory}/eval.log)"
      )
  _write_json(result_path, {**result, "status": "done"})
  return read_run(directory, point["method"], point["task"], point["seed"])


def plan_records(plan: Plan) -> list[dict[str, Any]]:
  return [read_run(p["run_dir"], p["method"], p["task"], p["seed"]) for p in plan.points]


def shard_points(plan: Plan, shard: tuple[int, int] = (0, 1)) -> list[dict[str, Any]]:
  """The runs of shard k of n: every n-th run from the k-th (runs are task-major)."""
  k, n = shard
  return plan.points[k::n]


def run_local(
  plan: Plan,
  runner: Runner | None = None,
  log: Callable[[str], None] = print,
  shard: tuple[int, int] = (0, 1),
  summary_name: str = "compare",
) -> list[dict]:
  """Task by task: collect its demonstrations once, then every method x seed; a failure is
  recorded and the next run goes on; the outputs are rewritten after every run.

  With `shard` = (k, n) only `shard_points` run (n processes, e.g. one per GPU, share the
  workdir); the outputs still cover every run of the plan, read from the run directories.
  Returns the records of every run of the plan."""
  runner = runner or subprocess_runner()
  check_existing_points(plan)
  os.makedirs(plan.workdir, exist_ok=True)
  mine = shard_points(plan, shard)
  index = 0
  for task in plan.tasks:
    points = [p for p in mine if p["task"] == task]
    bad_data: dict[str, str] = {}
    for ds in (d for d in plan.datasets if d["dst"] in {p["data_dir"] for p in points}):
      if os.path.isdir(ds["dst"]):
        continue
      log(f"[collect] {task} at {ds['image_size']}px: {shlex.join(ds['argv'][1:])}")
      rc = runner(ds["argv"], ds["dst"] + ".collect.log")
      _raise_if_stopped()
      # Another shard may have written the same dataset meanwhile (then this one's rename fails).
      if not os.path.isdir(ds["dst"]):
        bad_data[ds["dst"]] = f"vdp_jax.collect exited with status {rc} (see {ds['dst']}.collect.log)"
        log(f"  FAILED (collect): {bad_data[ds['dst']]}")
    for point in points:
      index += 1
      _raise_if_stopped()
      record = read_run(point["run_dir"], point["method"], point["task"], point["seed"])
      log(f"[{index}/{len(mine)}] {point['method']} / {task} / seed {point['seed']}: {record['status']}")
      if record["status"] == "done":
        continue
      if point["data_dir"] in bad_data:
        _write_json(
          os.path.join(point["run_dir"], "compare_result.json"),
          {"status": "failed", "stage": "collect", "reason": bad_data[point["data_dir"]]},
        )
      else:
        run_point(point, runner, log)
      # Table and JSON after every run (the plot at the end; --summary_only redraws it after a crash).
      write_outputs(
        plan.workdir,
        plan_records(plan),
        plan.methods,
        plan.tasks,
        plan.seeds,
        plan.settings,
        plot=False,
        name=summary_name,
      )
  records = plan_records(plan)
  write_outputs(plan.workdir, records, plan.methods, plan.tasks, plan.seeds, plan.settings, name=summary_name)
  return records


# ----------------------------------------------------------------------------- print, summary
def print_script(plan: Plan, launcher: str = "", summary_argv: Sequence[str] = ()) -> str:
  """The shell commands of the plan for a cluster (`python` from the repository root)."""
  prefix = shlex.split(launcher)
  n = len(plan.points)
  lines = [
    (
      f"# launch/compare.py: {len(plan.methods)} methods x {len(plan.tasks)} tasks x {len(plan.seeds)} "
      f"seeds = {n} runs under {plan.workdir}"
    ),
    "export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-"
    + shlex.quote(os.path.join(plan.workdir, "jax_cache"))
    + "}",
    "# 1. demonstrations (skipped where the dataset exists)",
  ]
  for ds in plan.datasets:
    lines.append(f"[ -d {shlex.quote(ds['dst'])} ] || " + shlex.join(["python", *ds["argv"][1:]]))
  lines.append("# 2. training (a re-run resumes from the last checkpoint)")
  lines += [shlex.join(prefix + ["python", *p["train_argv"][1:]]) for p in plan.points]
  lines.append("# 3. evaluation of each final checkpoint, once its training has finished")
  lines += [shlex.join(["python", *p["eval_argv"][1:]]) for p in plan.points]
  lines.append("# 4. table, plot and JSON")
  lines.append(
    shlex.join(["python", "launch/compare.py", f"--workdir={plan.workdir}", "--summary_only", *summary_argv])
  )
  return "\n".join(lines)


def _ordered(found: Iterable[str], order: Sequence[str]) -> list[str]:
  found = set(found)
  return [x for x in dict.fromkeys(order) if x in found] + sorted(found - set(order))


def saved_summary(workdir: str, name: str = "compare") -> dict[str, Any]:
  """<workdir>/<name>.json, else compare.json (the default call's), else {}."""
  for candidate in dict.fromkeys((name, "compare")):
    saved = _read_json(os.path.join(workdir, f"{candidate}.json"))
    if saved is not None:
      return saved
  return {}


def discover(workdir: str, name: str = "compare") -> tuple[list[Method], list[str], list[int]]:
  """Methods, tasks and seeds of the run directories under <workdir>/runs (the saved summary's
  order and method definitions first, see `saved_summary`, then the paper's order)."""
  saved = saved_summary(workdir, name)
  root = os.path.join(workdir, "runs")
  found_methods, found_tasks, found_seeds = set(), set(), set()
  definitions = {m["name"]: m.get("overrides", {}) for m in saved.get("methods", [])}
  for method in sorted(os.listdir(root)) if os.path.isdir(root) else []:
    for task in sorted(os.listdir(os.path.join(root, method))):
      for seed_dir in os.listdir(os.path.join(root, method, task)):
        match = re.fullmatch(r"seed(\d+)", seed_dir)
        if not match:
          continue
        found_methods.add(method)
        found_tasks.add(task)
        found_seeds.add(int(match.group(1)))
        point = _read_json(os.path.join(root, method, task, seed_dir, "compare_point.json")) or {}
        if method not in definitions and "model.method" in point.get("overrides", {}):
          definitions[method] = {"model.method": point["overrides"]["model.method"]}
  names = _ordered(
    found_methods | set(definitions), [m["name"] for m in saved.get("methods", [])] + list(METHODS)
  )
  tasks = _ordered(found_tasks | set(saved.get("tasks", [])), list(saved.get("tasks", [])) + list(TASKS))
  seeds = sorted(found_seeds | set(saved.get("seeds", [])))
  methods = [Method(n, definitions.get(n, {"model.method": n} if n in METHODS else {})) for n in names]
  return methods, tasks, seeds


def summary_records(
  workdir: str, methods: Sequence[Method], tasks: Sequence[str], seeds: Sequence[int]
) -> list[dict]:
  return [
    read_run(run_dir(workdir, m.name, t, s), m.name, t, s) for t in tasks for m in methods for s in seeds
  ]


# ----------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None, runner: Runner | None = None) -> int:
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
  args = parser.parse_args(argv)
  name = args.summary_name
  if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name) or name.endswith((".md", ".json", ".png")):
    parser.error(
      f"--summary_name={name!r}: expected a file base name (letters, digits, _ . -; no folder, no extension)"
    )

  try:
    if args.summary_only:
      methods, tasks, seeds = discover(args.workdir, name)
      if args.methods:
        methods = parse_methods(args.methods)
      tasks = parse_tasks(args.tasks) if args.tasks else tasks
      seeds = parse_seeds(args.seeds) if args.seeds else seeds
      if not (methods and tasks and seeds):
        parser.error(f"--summary_only: no runs under {os.path.join(args.workdir, 'runs')}")
      saved = saved_summary(args.workdir, name)
      records = summary_records(args.workdir, methods, tasks, seeds)
      print(write_outputs(args.workdir, records, methods, tasks, seeds, saved.get("settings"), name=name))
      return 0
    methods = parse_methods(args.methods or DEFAULT_METHODS)
    shard = parse_shard(args.shard)
    tasks = parse_tasks(args.tasks) if args.tasks else list(TASKS)
    seeds = parse_seeds(args.seeds or "0,1,2")
    workdir = args.workdir if args.mode != "local" else os.path.abspath(args.workdir)
    plan = build_plan(
      methods,
      tasks,
      seeds,
      workdir,
      variant=args.variant,
      sets=parse_fixed_sets(args.set),
      steps=args.steps,
      episodes=args.episodes,
      image_size=args.image_size,
      eval_episodes=args.eval_episodes,
      collect_batch_size=args.collect_batch_size,
    )
    if args.mode == "print":
      summary_argv = [] if name == "compare" else [f"--summary_name={name}"]
      print(print_script(plan, args.launcher, summary_argv))
      return 0
    if args.mode == "count":
      print(len(plan.points))
      return 0
    t0 = time.time()
    cache = os.path.join(workdir, "jax_cache") if args.jax_cache is None else args.jax_cache
    _ACTIVE["signal"] = None
    previous = signal.signal(signal.SIGTERM, _forward_signal)
    try:
      records = run_local(plan, runner or subprocess_runner(cache), shard=shard, summary_name=name)
    finally:
      signal.signal(signal.SIGTERM, previous)
  except ValueError as err:
    parser.error(str(err))
  except Interrupted as stop:
    write_outputs(
      plan.workdir, plan_records(plan), plan.methods, plan.tasks, plan.seeds, plan.settings, name=name
    )
    print(f"launch/compare.py: {stop}; the same command resumes ({plan.workdir})", file=sys.stderr)
    return 128 + int(_ACTIVE["signal"])
  with open(os.path.join(plan.workdir, f"{name}.md"), encoding="utf-8") as f:
    print(f.read())
  mine = {p["run_dir"] for p in shard_points(plan, shard)}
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
