"""Trained comparison runs x perturbation levels: the plan of perturbed evaluations and its runs.

The command line and its outputs are described in launch/robustness.py. A point is one
(task, method, seed, level) evaluation of a launch/compare.py run's final checkpoint on the
reset seeds of its nominal evaluation, so perturbed and nominal episodes with the same index
start from the same layout and pair up (`vdp_jax.eval.stats.level_summary`). The nominal level
reuses the run's eval_final report when it has the same number of episodes.
"""

from __future__ import annotations

import functools
import math
import os
import shlex
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from vdp_jax.envs.perturb import Perturbation
from vdp_jax.eval import artifacts
from vdp_jax.experiments import compare
from vdp_jax.experiments.runner import Runner, raise_if_stopped

NOMINAL = "nominal"
DEFAULT_LEVELS = (
  ("camera", "camera_rot=0.087,camera_pos=0.02"),
  ("camera_stale", "camera_rot=0.087,camera_pos=0.02,stale_calibration=true"),
  ("robot_init", "robot_init=0.03"),
  ("light", "light_dir=0.5,light_scale=0.5"),
  ("table", "table_color=0.3"),
  ("noise", "image_noise=0.05"),
  ("layout", "layout_noise=0.03"),
  ("language", "paraphrase=true"),
)


@dataclass(frozen=True)
class Level:
  """One column: its name and the perturbation (`Perturbation.parse` text; "" is nominal)."""

  name: str
  spec: str

  @property
  def perturbation(self) -> dict[str, Any]:
    return Perturbation.parse(self.spec).changed()


def parse_level(text: str) -> Level:
  name, sep, spec = text.partition("=")
  name = name.strip()
  if not sep or not compare.NAME_RE.fullmatch(name):
    raise ValueError(
      f"--level {text!r}: expected NAME=SPEC with NAME letters, digits, _ and - (starting with a "
      "letter) and SPEC field=value,... of vdp_jax.envs.Perturbation"
    )
  level = Level(name, spec.strip())
  if name == NOMINAL and level.perturbation:
    raise ValueError(f"--level {text!r}: '{NOMINAL}' is the unperturbed level; name this one otherwise")
  if name != NOMINAL and not level.perturbation:
    raise ValueError(f"--level {text!r}: SPEC changes nothing; the nominal level is always included")
  return level


def parse_levels(texts: Sequence[str]) -> list[Level]:
  """The nominal level first, then --level items (default: DEFAULT_LEVELS)."""
  levels = [parse_level(t) for t in texts] if texts else [Level(n, s) for n, s in DEFAULT_LEVELS]
  levels = [lv for lv in levels if lv.name != NOMINAL]
  names = [lv.name for lv in levels]
  repeated = sorted({n for n in names if names.count(n) > 1})
  if repeated:
    raise ValueError(f"--level: names {repeated} given more than once")
  return [Level(NOMINAL, ""), *levels]


def parse_names(text: str) -> list[str]:
  names = [n.strip() for n in text.split(",") if n.strip()]
  bad = [n for n in names if not compare.NAME_RE.fullmatch(n)]
  if not names or bad:
    raise ValueError(f"--methods {text!r}: expected a comma list of run names (compare.py's methods)")
  return list(dict.fromkeys(names))


# ----------------------------------------------------------------------------- plan
def replace_flag(argv: Sequence[str], flag: str, value: Any) -> list[str]:
  """argv with `--flag=value` replacing any `--flag=...` (appended when absent)."""
  kept = [a for a in argv if not a.startswith(f"--{flag}=")]
  return [*kept, f"--{flag}={value}"]


def build_points(
  workdir: str,
  methods: Sequence[str],
  tasks: Sequence[str],
  seeds: Sequence[int],
  levels: Sequence[Level],
  episodes: int | None = None,
) -> list[dict[str, Any]]:
  """One point per (task, method, seed, level): its report path, the evaluate argv, and the
  nominal eval_final report it may reuse. Raises, naming the directory, for a run that
  launch/compare.py never planned; a run not trained yet gives points with `missing_checkpoint`."""
  points = []
  for task in tasks:
    for method in methods:
      for seed in seeds:
        directory = compare.run_dir(workdir, method, task, seed)
        run_point = artifacts.read_json(os.path.join(directory, "compare_point.json"))
        if run_point is None or "eval_argv" not in run_point:
          raise FileNotFoundError(
            f"{directory}: no compare_point.json; train and evaluate it with launch/compare.py first"
          )
        run_episodes = next(
          (int(a.split("=", 1)[1]) for a in run_point["eval_argv"] if a.startswith("--episodes=")), None
        )
        n = episodes or run_episodes
        checkpoint = compare.final_checkpoint(run_point)
        for level in levels:
          out = os.path.join(directory, "robustness", level.name)
          argv = replace_flag(run_point["eval_argv"], "out", out)
          argv = replace_flag(argv, "episodes", n)
          if level.spec:
            argv = replace_flag(argv, "perturb", level.spec)
          points.append(
            {
              "method": method,
              "task": task,
              "seed": seed,
              "level": level.name,
              "perturbation": level.perturbation,
              "episodes": n,
              "run_dir": directory,
              "report": os.path.join(out, f"{task}_{method}.json"),
              "reuse": compare.report_path(directory, task, method) if not level.spec else None,
              "missing_checkpoint": None if os.path.isdir(checkpoint) else checkpoint,
              "eval_argv": argv,
            }
          )
  return points


def finished_report(point: Mapping[str, Any]) -> tuple[str | None, dict | None]:
  """(path, report) of the point's finished evaluation, or (None, None). Raises, naming the file,
  when the report there was made with another perturbation or episode count."""
  for path in (point["report"], point["reuse"]):
    report = artifacts.read_json(path) if path and os.path.exists(path) else None
    if report is None:
      continue
    if path == point["reuse"] and len(report.get("success", [])) != point["episodes"]:
      continue  # eval_final with another episode count: evaluate the nominal level anew
    made_with = report.get("perturbation", {})
    if made_with != point["perturbation"] or len(report.get("success", [])) != point["episodes"]:
      raise ValueError(
        f"{path}: made with perturbation {made_with} and {len(report.get('success', []))} episodes, "
        f"but level {point['level']!r} asks for {point['perturbation']} and {point['episodes']}; "
        "delete it or name the level differently"
      )
    return path, report
  return None, None


@functools.lru_cache(maxsize=64)
def _recompute_draws(task: str, wrist: bool, perturbation: Perturbation, seed: int, episodes: int) -> dict:
  """rollout.perturbation_draws of an evaluation; cached, as every method of a seed shares them."""
  from vdp_jax import envs  # pylint: disable=import-outside-toplevel
  from vdp_jax.eval import rollout  # pylint: disable=import-outside-toplevel

  env = envs.make(task, render=False, wrist_camera=wrist, perturbation=perturbation)
  return rollout.perturbation_draws(env, rollout.EvalConfig(num_episodes=episodes, seed=seed))


def report_draws(point: Mapping[str, Any], path: str, report: dict) -> dict[str, list]:
  """The report's per-episode ``perturbation_draws``. A report from before vdp_jax.evaluate wrote
  them gets them recomputed from its reset seed (the draws are a function of the reset keys, the
  perturbation and the camera count: ``TabletopEnv.perturbation_draws``, no rollout) and saved
  back into it, so this happens once. {} when the run's config.json, which gives the cameras, is
  gone."""
  if "perturbation_draws" in report:
    return report["perturbation_draws"]
  config = artifacts.read_json(os.path.join(point["run_dir"], "config.json"))
  if config is None or "num_cameras" not in config.get("model", {}):
    return {}
  report["perturbation_draws"] = _recompute_draws(
    point["task"],
    int(config["model"]["num_cameras"]) > 1,
    Perturbation.from_dict(point["perturbation"]),
    int(report["seed"]),
    len(report["success"]),
  )
  report["perturbation_draws_recomputed"] = True  # by launch/robustness.py, after the evaluation
  artifacts.write_json(path, report)
  return report["perturbation_draws"]


def read_point(point: Mapping[str, Any]) -> dict[str, Any]:
  """The record of one point: status done | pending | failed, and its per-episode outcomes."""
  record = {k: point[k] for k in ("method", "task", "seed", "level", "perturbation", "episodes")}
  path, report = finished_report(point)
  if report is None:
    failed = artifacts.read_json(point["report"] + ".failed")
    status = "failed" if failed else "pending"
    return {
      **record,
      "status": status,
      "reason": (failed or {}).get("reason", point["missing_checkpoint"] or ""),
    }
  rate = report.get("success_rate")
  if not isinstance(rate, (int, float)) or not math.isfinite(rate):
    return {**record, "status": "failed", "reason": f"{path}: no valid episodes (success_rate {rate})"}
  return {
    **record,
    "status": "done",
    "report": path,
    "success_rate": float(rate),
    "episode_success": [bool(x) for x in report.get("success", [])],
    "subgoal_rates": dict(report.get("subgoal_rates", {})),
    "errors": list(report.get("errors", [])),
    "eval_seed": report.get("seed"),
    "draws": report_draws(point, path, report) if point["perturbation"] else {},
    "instructions": list(report.get("instructions", [])),  # what draws["instruction_index"] indexes
    "instruction_cosine": list(report.get("instruction_cosine", [])),  # each one's, to the trained-with
  }


def run_points(
  points: Sequence[dict[str, Any]], runner: Runner, known: Sequence[dict] | None = None, log=print
) -> list[dict[str, Any]]:
  """Evaluates every point without a finished report; returns all records. `known`: the points'
  records already read (`read_point`), so their reports are not read again."""
  records = []
  for i, point in enumerate(points):
    head = (
      f"[{i + 1}/{len(points)}] {point['method']} / {point['task']} / seed {point['seed']} / {point['level']}"
    )
    record = known[i] if known is not None else read_point(point)
    if record["status"] == "done":
      log(f"{head}: done ({100 * record['success_rate']:.1f}%)")
    elif point["missing_checkpoint"]:
      log(f"{head}: skipped, no checkpoint {point['missing_checkpoint']} (train it with launch/compare.py)")
    else:
      log(f"{head}: evaluate {shlex.join(point['eval_argv'][1:])}")
      t0 = time.time()
      out = os.path.dirname(point["report"])
      rc = runner(point["eval_argv"], os.path.join(out, "eval.log"))
      raise_if_stopped()
      if not os.path.exists(point["report"]):
        reason = f"vdp_jax.evaluate exited with status {rc} and wrote no report (see {out}/eval.log)"
        artifacts.write_json(point["report"] + ".failed", {"reason": reason})
        log(f"  FAILED: {reason}")
      else:
        if os.path.exists(point["report"] + ".failed"):
          os.remove(point["report"] + ".failed")
      record = read_point(point)
      if record["status"] == "done":
        log(f"  {100 * record['success_rate']:.1f}% in {time.time() - t0:.0f}s")
    records.append(record)
  return records
