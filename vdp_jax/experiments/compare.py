"""Methods x MJX tasks x seeds: the plan of collect, train and evaluate commands, and its runs.

The command line and the layout of its workdir are described in launch/compare.py. A `Plan`
holds every dataset and every (method, task, seed) run with its exact argv; `run_local` runs
them task by task through a `vdp_jax.experiments.runner.Runner`, skipping what is finished, and
rewrites the summary (`vdp_jax.eval.report.write_compare_outputs`) after every run. Every method
of a seed is evaluated on the same resets (seed `EVAL_SEED_OFFSET` + training seed), so the runs can be
paired episode by episode (`vdp_jax.eval.stats.paired_comparisons`).
"""

from __future__ import annotations

import difflib
import json
import math
import os
import re
import shlex
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from vdp_jax.eval import artifacts, report
from vdp_jax.experiments import sweep
from vdp_jax.experiments.runner import Runner, load_config_module, raise_if_stopped, subprocess_runner
from vdp_jax.paths import as_path

CONFIG_FILE = "configs/mjx.py"
mjx_configs = load_config_module(CONFIG_FILE)
# The backends: the MJX look-alike tasks (vdp_jax.collect / vdp_jax.evaluate), or the paper's
# ManiSkill3 tasks themselves (vdp_jax.experiments.maniskill: motion-planning demonstrations and
# closed-loop evaluation in ManiSkill's own environment). Both configs name the same five tasks.
CONFIG_FILES = {"mjx": CONFIG_FILE, "maniskill": "configs/maniskill.py"}
BACKENDS = tuple(CONFIG_FILES)
maniskill_configs = load_config_module(CONFIG_FILES["maniskill"])
# ManiSkill3 renders the demonstrations at the tasks' camera size; training resizes them.
MANISKILL_RENDER_SIZE = 128
# Paper order of Table II: baselines first, the paper's method last.
METHODS = ("bc", "diffusion_policy", "dit_block_policy", "volumedp")
DEFAULT_METHODS = "volumedp,diffusion_policy,dit_block_policy"
TASKS = tuple(mjx_configs.TASKS)
RESERVED_FIELDS = ("seed", "data.paths")  # set per run by the plan
EVAL_SEED_OFFSET = 1000  # evaluation reset seed = 1000 + training seed (away from collect's seed 0)
COLLECT_SEED = 0
NAME_RE = re.compile(r"[A-Za-z][\w-]*")
FIELD_RE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
SUMMARY_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


# ----------------------------------------------------------------------------- parsing
@dataclass(frozen=True)
class Method:
  """One row of the table: its name and the config overrides that define it."""

  name: str
  overrides: dict[str, Any] = field(default_factory=dict)

  @property
  def label(self) -> str:
    return report.method_label(self.name)

  @property
  def is_variant(self) -> bool:
    """A named variant (NAME=OVERRIDE;...), not one of METHODS."""
    return self.name not in METHODS

  @property
  def description(self) -> str:
    """The base method and the other overrides, e.g. 'volumedp, model.tokens.aux_weight=0.0'."""
    rest = ", ".join(f"{k}={sweep.format_value(v)}" for k, v in self.overrides.items() if k != "model.method")
    return self.overrides.get("model.method", "volumedp") + (f", {rest}" if rest else "")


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


def check_summary_name(name: str) -> None:
  """ValueError unless `name` is a file base name (letters, digits, _ . -; no folder, no extension)."""
  if not SUMMARY_NAME_RE.fullmatch(name) or name.endswith((".md", ".json", ".png")):
    raise ValueError(
      f"--summary_name={name!r}: expected a file base name (letters, digits, _ . -; no folder, no extension)"
    )


# ----------------------------------------------------------------------------- configs, plan
def config_arg(task: str, variant: str, backend: str = "mjx") -> str:
  return f"{CONFIG_FILES[backend]}:{task}" + (f",{variant}" if variant else "")


def resolve_config(task: str, variant: str, overrides: Mapping[str, Any], context: str, backend: str = "mjx"):
  """configs/mjx.py (or configs/maniskill.py) get_config('<task>[,variant]') with `overrides`
  applied, as train would.

  Raises ValueError naming `context` and the field for an unknown field or a wrong type."""
  module = mjx_configs if backend == "mjx" else maniskill_configs
  try:
    config = module.get_config(f"{task},{variant}" if variant else task)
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
        f"{context}: cannot set config.{key}={value!r} in {config_arg(task, variant, backend)}: {message}"
      ) from None
  return config


def config_flag(key: str, value: Any) -> str:
  """`--config.KEY=VALUE` as config_flags parses it: strings bare (config_flags keeps quotes of a
  str field literally), other values as Python literals."""
  return f"--config.{key}={value if isinstance(value, str) else sweep.format_value(value)}"


def dataset_dir(workdir: str, task: str, image_size: int, episodes: int, backend: str = "mjx") -> str:
  prefix = "" if backend == "mjx" else f"{backend}_"
  return os.path.join(workdir, "data", f"{prefix}{task}_{image_size}px_{episodes}ep")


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
  backend: str = "mjx",
  eval_max_steps: int | None = None,
  eval_num_envs: int = 1,
) -> Plan:
  """Every dataset and (method, task, seed) run with its exact commands; checks every override.

  backend "maniskill": demonstrations and evaluation in ManiSkill3 (vdp_jax.experiments.maniskill)
  with configs/maniskill.py; ``eval_max_steps`` None keeps each task's own step limit."""
  if backend not in BACKENDS:
    raise ValueError(f"--backend {backend!r}: expected one of {list(BACKENDS)}")
  if backend == "mjx" and (eval_max_steps is not None or eval_num_envs != 1):
    raise ValueError("--eval_max_steps and --eval_num_envs apply to --backend=maniskill, not mjx")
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
    resolve_config(
      task, variant, {**({"total_steps": steps} if steps is not None else {}), **sets}, "--set", backend
    )
    for method in methods:
      overrides = {**({"total_steps": steps} if steps is not None else {}), **sets, **method.overrides}
      config = resolve_config(task, variant, overrides, f"--methods {method.name!r}", backend)
      h, w = tuple(config.model.image_hw)
      if h != w:
        raise ValueError(
          f"--methods {method.name!r}: model.image_hw {(h, w)} of {config_arg(task, variant, backend)} is not "
          f"square; vdp_jax.collect renders square images"
        )
      if image_size is not None and image_size != h:
        raise ValueError(
          f"--image_size {image_size}: method {method.name!r} on {config_arg(task, variant, backend)} uses "
          f"model.image_hw {(h, w)}; drop --image_size (it is read from the config) or pass "
          f"--set 'model.image_hw=({image_size}, {image_size})'"
        )
      if backend == "maniskill":
        dst = dataset_dir(workdir, task, MANISKILL_RENDER_SIZE, episodes, backend)
        argv = [
          python,
          "-m",
          "vdp_jax.experiments.maniskill",
          "demos",
          f"--env_id={maniskill_configs.TASKS[task]['env_id']}",
          f"--num={episodes}",
          f"--demos_dir={dst}_source",
          f"--dst={dst}",
          f"--seed={COLLECT_SEED}",
        ]
      else:
        dst = dataset_dir(workdir, task, h, episodes)
        argv = [
          python,
          "-m",
          "vdp_jax.collect",
          f"--task={task}",
          f"--episodes={episodes}",
          f"--dst={dst}",
          f"--image_size={h}",
          f"--batch_size={collect_batch_size}",
          f"--seed={COLLECT_SEED}",
        ]
      if dst not in datasets:
        size = MANISKILL_RENDER_SIZE if backend == "maniskill" else h
        datasets[dst] = {"task": task, "image_size": size, "dst": dst, "argv": argv}
      for seed in seeds:
        directory = run_dir(workdir, method.name, task, seed)
        full = {"seed": seed, "data.paths": (dst,), **overrides}
        total = int(config.total_steps)
        eval_dir = os.path.dirname(report_path(directory, task, method.name))
        if backend == "maniskill":
          eval_argv = [
            python,
            "-m",
            "vdp_jax.experiments.maniskill",
            "evaluate",
            f"--checkpoint={os.path.join(directory, 'checkpoints')}",
            f"--step={total}",
            f"--env_id={maniskill_configs.TASKS[task]['env_id']}",
            f"--task={task}",
            f"--episodes={eval_episodes}",
            f"--seed={EVAL_SEED_OFFSET + seed}",
            f"--name={method.name}",
            f"--out={eval_dir}",
            f"--num_envs={eval_num_envs}",
            *([f"--max_steps={eval_max_steps}"] if eval_max_steps is not None else []),
          ]
        else:
          eval_argv = [
            python,
            "-m",
            "vdp_jax.evaluate",
            f"--checkpoint={os.path.join(directory, 'checkpoints')}",
            f"--step={total}",
            f"--episodes={eval_episodes}",
            f"--seed={EVAL_SEED_OFFSET + seed}",
            f"--name={method.name}",
            f"--out={eval_dir}",
          ]
        points.append(
          {
            "method": method.name,
            "task": task,
            "seed": seed,
            "run_dir": directory,
            "data_dir": dst,
            "config": config_arg(task, variant, backend),
            "overrides": full,
            "total_steps": total,
            "report": report_path(directory, task, method.name),
            "train_argv": [
              python,
              "-m",
              "vdp_jax.train",
              f"--config={config_arg(task, variant, backend)}",
              f"--workdir={directory}",
              *(config_flag(k, v) for k, v in full.items()),
            ],
            "eval_argv": eval_argv,
          }
        )
  settings = {
    "backend": backend,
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
def stage_order(task: str, names: Iterable[str]) -> list[str]:
  """The stages of `names` (a report's stage flags) for the tables, in the order an episode reaches
  them. A ManiSkill3 report has every boolean flag of its env's info, alphabetically; where the
  task declares its stages (configs/maniskill.py TASKS[task]["stages"]) only those are kept, in
  that order, so a flag that is a state rather than a step (PlaceSphere's is_obj_static holds from
  the reset) stays in the report and out of the tables. Names the task does not declare at all
  (the MJX envs', already in order) are kept as given."""
  names = list(names)
  declared = [s for s in maniskill_configs.TASKS.get(task, {}).get("stages", ()) if s in names]
  return declared or names


def read_run(directory: str, method: str, task: str, seed: int) -> dict[str, Any]:
  """The record of one run from its directory: status done | failed | pending, and its numbers."""
  result = artifacts.read_json(os.path.join(directory, "compare_result.json")) or {}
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
    evaluation = artifacts.read_json(path)
    if evaluation is None:
      return {**record, "status": "failed", "reason": f"eval: unreadable report {path}"}
    rate = evaluation.get("success_rate")
    if not isinstance(rate, (int, float)) or not math.isfinite(rate):
      return {**record, "status": "failed", "reason": f"eval: no valid episodes (success_rate {rate})"}
    record.update(
      status="done",
      success_rate=float(rate),
      success_ci95=evaluation.get("success_ci95"),
      episodes=evaluation.get("episodes"),
      mean_length=evaluation.get("mean_length"),
      errors=list(evaluation.get("errors", [])),
      subgoal_rates={
        stage: evaluation["subgoal_rates"][stage]
        for stage in stage_order(task, evaluation.get("subgoal_rates") or {})
      },
      # Per-episode outcomes and the reset seed: runs that share them played the same resets,
      # so they can be compared episode by episode (paired_comparisons).
      episode_success=[bool(x) for x in evaluation.get("success", [])],
      episode_subgoals={
        stage: [bool(x) for x in evaluation["subgoals_reached"][stage]]
        for stage in stage_order(task, evaluation.get("subgoals_reached") or {})
      },
      eval_seed=evaluation.get("seed"),
    )
    return record
  if result.get("status") == "failed":
    record.update(status="failed", reason=result.get("reason", ""), stage=result.get("stage"))
  return record


# ----------------------------------------------------------------------------- local runs
def _point_identity(point: Mapping[str, Any]) -> dict[str, Any]:
  """What must not change between re-runs of one run directory (the data path may move)."""
  overrides = {k: v for k, v in point["overrides"].items() if k != "data.paths"}
  return json.loads(json.dumps({"config": point["config"], "overrides": overrides}, default=str))


def check_existing_points(plan: Plan) -> None:
  """ValueError if a run directory was made with other settings (resuming it would mix them)."""
  for point in plan.points:
    old = artifacts.read_json(os.path.join(point["run_dir"], "compare_point.json"))
    if old is not None and _point_identity(old) != _point_identity(point):
      raise ValueError(
        f"{point['run_dir']} was run with {_point_identity(old)}, this call asks for "
        f"{_point_identity(point)}; "
        f"use another --workdir or method name, or delete that directory"
      )


def final_checkpoint(point: Mapping[str, Any]) -> str:
  return os.path.join(point["run_dir"], "checkpoints", str(point["total_steps"]))


STAGES = ("all", "train")


def export_run(point: Mapping[str, Any], export_to: str, workdir: str) -> str:
  """Copies a trained run to `export_to` under the same relative path as in `workdir`: its final
  checkpoint as a serving checkpoint (checkpoint.export_policy: EMA parameters, config,
  statistics), compare_point.json, compare_result.json and metrics.jsonl. Copied into another
  machine's workdir, the same compare command there evaluates it without training."""
  from vdp_jax import checkpoint  # pylint: disable=import-outside-toplevel  (jax, orbax: only here)

  relative = os.path.relpath(point["run_dir"], workdir)
  if relative.startswith(".."):
    raise ValueError(f"run directory {point['run_dir']} is outside the workdir {workdir}")
  target = os.path.join(export_to, relative)
  checkpoint.export_policy(
    os.path.join(point["run_dir"], "checkpoints"), os.path.join(target, "checkpoints"), point["total_steps"]
  )
  for name in ("compare_point.json", "compare_result.json", "metrics.jsonl"):
    source = as_path(point["run_dir"]) / name
    if source.exists():
      source.copy(as_path(target) / name, overwrite=True)
  return target


def run_point(
  point: dict[str, Any],
  runner: Runner,
  log: Callable[[str], None] = print,
  stage: str = "all",
) -> dict[str, Any]:
  """Trains (unless its final checkpoint exists) and, with stage "all", evaluates (unless its
  report exists) one run; writes compare_result.json (status "trained" after stage "train");
  returns its record."""
  if stage not in STAGES:
    raise ValueError(f"stage {stage!r}: expected one of {list(STAGES)}")
  directory = point["run_dir"]
  as_path(directory).mkdir(parents=True, exist_ok=True)
  artifacts.write_json(
    os.path.join(directory, "compare_point.json"), {k: v for k, v in point.items() if k != "report"}
  )
  result_path = os.path.join(directory, "compare_result.json")
  result = {k: v for k, v in (artifacts.read_json(result_path) or {}).items() if k.endswith("_seconds")}

  def fail(stage: str, reason: str) -> dict[str, Any]:
    artifacts.write_json(result_path, {**result, "status": "failed", "stage": stage, "reason": reason})
    log(f"  FAILED ({stage}): {reason}")
    return read_run(directory, point["method"], point["task"], point["seed"])

  if not os.path.exists(point["report"]):
    if not os.path.isdir(final_checkpoint(point)):
      log(f"  train: {shlex.join(point['train_argv'][1:])}")
      t0 = time.time()
      rc = runner(point["train_argv"], os.path.join(directory, "train.log"))
      raise_if_stopped()  # a signalled training is resumed by the next call, not a failure
      result["train_seconds"] = round(result.get("train_seconds", 0.0) + time.time() - t0, 1)
      if rc != 0:
        return fail("train", f"vdp_jax.train exited with status {rc} (see {directory}/train.log)")
      if not os.path.isdir(final_checkpoint(point)):
        return fail(
          "train",
          f"vdp_jax.train stopped without a checkpoint at step {point['total_steps']} (signal or "
          f"stop_at_step? see {directory}/train.log); a re-run resumes it",
        )
    if stage == "train":
      artifacts.write_json(result_path, {**result, "status": "trained"})
      return read_run(directory, point["method"], point["task"], point["seed"])
    log(f"  evaluate: {shlex.join(point['eval_argv'][1:])}")
    t0 = time.time()
    rc = runner(point["eval_argv"], os.path.join(directory, "eval.log"))
    raise_if_stopped()
    result["eval_seconds"] = round(time.time() - t0, 1)
    if not os.path.exists(point["report"]):
      return fail(
        "eval", f"vdp_jax.evaluate exited with status {rc} and wrote no report (see {directory}/eval.log)"
      )
  artifacts.write_json(result_path, {**result, "status": "done"})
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
  stage: str = "all",
  export_to: str | None = None,
) -> list[dict]:
  """Task by task: collect its demonstrations once, then every method x seed; a failure is
  recorded and the next run goes on; the outputs are rewritten after every run.

  With `shard` = (k, n) only `shard_points` run (n processes, e.g. one per GPU, share the
  workdir); the outputs still cover every run of the plan, read from the run directories.
  With `stage` "train" the runs are trained and not evaluated, and `export_to` (if given)
  receives each trained run (`export_run`) for evaluation elsewhere.
  Returns the records of every run of the plan."""
  if stage not in STAGES:
    raise ValueError(f"stage {stage!r}: expected one of {list(STAGES)}")
  if export_to and stage != "train":
    raise ValueError("export_to applies to stage 'train' (the trained runs are exported for evaluation elsewhere)")
  runner = runner or subprocess_runner()
  check_existing_points(plan)
  as_path(plan.workdir).mkdir(parents=True, exist_ok=True)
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
      raise_if_stopped()
      # Another shard may have written the same dataset meanwhile (then this one's rename fails).
      if not os.path.isdir(ds["dst"]):
        bad_data[ds["dst"]] = f"vdp_jax.collect exited with status {rc} (see {ds['dst']}.collect.log)"
        log(f"  FAILED (collect): {bad_data[ds['dst']]}")
    for point in points:
      index += 1
      raise_if_stopped()
      record = read_run(point["run_dir"], point["method"], point["task"], point["seed"])
      log(f"[{index}/{len(mine)}] {point['method']} / {task} / seed {point['seed']}: {record['status']}")
      if record["status"] == "done":
        continue
      if point["data_dir"] in bad_data:
        artifacts.write_json(
          os.path.join(point["run_dir"], "compare_result.json"),
          {"status": "failed", "stage": "collect", "reason": bad_data[point["data_dir"]]},
        )
      else:
        run_point(point, runner, log, stage=stage)
        if export_to and os.path.isdir(final_checkpoint(point)):
          log(f"  exported to {export_run(point, export_to, plan.workdir)}")
      # Table and JSON after every run (the plot at the end; --summary_only redraws it after a crash).
      report.write_compare_outputs(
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
  report.write_compare_outputs(
    plan.workdir, records, plan.methods, plan.tasks, plan.seeds, plan.settings, name=summary_name
  )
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
    saved = artifacts.read_json(os.path.join(workdir, f"{candidate}.json"))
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
        point = artifacts.read_json(os.path.join(root, method, task, seed_dir, "compare_point.json")) or {}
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


def write_summary(
  workdir: str,
  name: str = "compare",
  methods: Sequence[Method] | None = None,
  tasks: Sequence[str] | None = None,
  seeds: Sequence[int] | None = None,
  backend: str = "mjx",
) -> str:
  """Rewrites <workdir>/<name>.md/.json/.png from the run directories (what `discover` finds,
  unless given) with the saved summary's settings, or, where none is saved (run directories
  gathered from elsewhere), with `backend`'s; returns the Markdown. ValueError without runs."""
  found_methods, found_tasks, found_seeds = discover(workdir, name)
  methods, tasks, seeds = methods or found_methods, tasks or found_tasks, seeds or found_seeds
  if not (methods and tasks and seeds):
    raise ValueError(f"--summary_only: no runs under {os.path.join(workdir, 'runs')}")
  records = summary_records(workdir, methods, tasks, seeds)
  settings = saved_summary(workdir, name).get("settings") or {"backend": backend}
  return report.write_compare_outputs(workdir, records, methods, tasks, seeds, settings, name=name)
