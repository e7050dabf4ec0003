"""Closed-loop rollouts of robosuite / LIBERO envs against one vdp_jax policy server.

Each env process holds one env and one websocket connection. Per control step it builds the wire
frame (``observation.build_frame``); when the current chunk is used up it asks for a new one
(``infer``, the first of an episode with ``is_first``), else it sends the frame with
``infer=False`` so the server's history holds consecutive steps as in training; it executes the
first ``execute`` actions (server metadata) of each chunk. Episodes start after ``settle_steps``
no-op actions (zero motion, gripper open) that let the objects come to rest, and end on success
or after the step limit.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from vdp_libero_client import libero_check, observation

# Step limits of the LIBERO literature (OpenVLA, openpi), counted after the settle steps.
SUITE_MAX_STEPS = {
  "libero_spatial": 220,
  "libero_object": 280,
  "libero_goal": 300,
  "libero_10": 520,
  "libero_90": 400,
}
# Instructions of robosuite's own tasks (they have none).
ROBOSUITE_PROMPTS = {
  "Lift": "lift the red cube",
  "Stack": "stack the red cube on the green cube",
  "PickPlaceCan": "put the can in its bin",
  "NutAssemblySquare": "put the square nut on the square peg",
  "Door": "open the door",
}
VIDEO_CAMERA = "agentview"


@dataclasses.dataclass(frozen=True)
class Job:
  """One episode: task, which fixed initial state, the seed of its sampling noise."""

  suite: str  # a LIBERO suite, or "robosuite"
  task_id: int
  task: str
  instruction: str
  episode: int  # index within the task; LIBERO: the initial state's index
  seed: int
  video: bool


@dataclasses.dataclass(frozen=True)
class Settings:
  host: str
  port: int
  render_hw: tuple[int, int]
  max_steps: int
  settle_steps: int
  out: str
  robosuite_env: str | None = None
  connect_timeout_s: float = 120.0


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
  """Wilson score interval (95% for z = 1.96), vdp_jax.eval.stats.wilson_interval's formula."""
  if trials == 0:
    return (0.0, 1.0)
  p = successes / trials
  denom = 1.0 + z * z / trials
  centre = (p + z * z / (2 * trials)) / denom
  half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
  return (max(0.0, centre - half), min(1.0, centre + half))


def chunk_seed(episode_seed: int, chunk: int) -> int:
  """The seed of one inference request: a fixed function of the episode's seed and chunk index."""
  return int((episode_seed * 1_000_003 + chunk * 7919 + 1) % (2**32))


# ----------------------------------------------------------------------------- envs
def make_robosuite_env(name: str, render_hw: Sequence[int], cameras: Sequence[str]):
  """A robosuite 1.4 env with the Panda under OSC_POSE (7-D delta pose + gripper, the LIBERO
  action), rendering the given MuJoCo cameras offscreen."""
  import robosuite  # pylint: disable=import-outside-toplevel

  return robosuite.make(
    name,
    robots="Panda",
    controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"),
    has_renderer=False,
    has_offscreen_renderer=True,
    use_camera_obs=True,
    camera_names=list(cameras),
    camera_heights=int(render_hw[0]),
    camera_widths=int(render_hw[1]),
    control_freq=20,
    horizon=100_000,  # the step limit is this loop's
    ignore_done=True,
    reward_shaping=False,
  )


class EnvSlot:
  """The env of the current task in one process, made again when the task changes."""

  def __init__(self, settings: Settings, cameras: Sequence[str]):
    self.settings = settings
    self.mujoco_cameras = sorted({observation.mujoco_camera(c) for c in cameras} | {VIDEO_CAMERA})
    self.key = None
    self.env = None
    self.init_states = None

  def close(self):
    if self.env is not None:
      self.env.close()
    self.env = None
    self.key = None

  def reset(self, job: Job) -> dict[str, Any]:
    """The first observation of the job's episode (before the settle steps)."""
    key = (job.suite, job.task_id)
    if key != self.key:
      self.close()
      if job.suite == "robosuite":
        self.env = make_robosuite_env(
          self.settings.robosuite_env, self.settings.render_hw, self.mujoco_cameras
        )
      else:
        self.env, self.init_states = libero_check.make_env(
          job.suite, job.task_id, self.settings.render_hw, self.mujoco_cameras
        )
      self.key = key
    if job.suite == "robosuite":
      np.random.seed(job.seed)  # robosuite 1.4's placement samplers draw from np.random
      return self.env.reset()
    self.env.seed(job.seed)
    self.env.reset()
    return self.env.set_init_state(self.init_states[job.episode % len(self.init_states)])

  @property
  def sim(self):
    env = self.env
    return env.sim if hasattr(env, "sim") else env.env.sim

  def succeeded(self, done: bool) -> bool:
    if self.key[0] == "robosuite":
      return bool(self.env._check_success())  # pylint: disable=protected-access
    return bool(done)  # LIBERO's done is its task's success predicate


# ----------------------------------------------------------------------------- one process
_STATE: dict[str, Any] = {}


def _connect(settings: Settings):
  from openpi_client import websocket_client_policy  # pylint: disable=import-outside-toplevel

  deadline = time.monotonic() + settings.connect_timeout_s
  while True:
    try:
      return websocket_client_policy.WebsocketClientPolicy(host=settings.host, port=settings.port)
    except Exception as e:  # any failure to connect is retried until the deadline
      if time.monotonic() > deadline:
        raise ConnectionError(
          f"no policy server at ws://{settings.host}:{settings.port} after {settings.connect_timeout_s:.0f}s "
          f"({e}); start one with `python -m vdp_jax.serve --checkpoint=DIR --port={settings.port}`"
        ) from e
      time.sleep(1.0)


def _init_worker(settings: Settings):
  """Connects this process, on its first episode: a failing Pool initializer is retried forever,
  a failing task reaches the caller."""
  os.environ.setdefault("MUJOCO_GL", "egl")
  client = _connect(settings)
  meta = client.get_server_metadata()
  _STATE.update(settings=settings, client=client, meta=meta, slot=EnvSlot(settings, meta["cameras"]))


def to_env_action(action: np.ndarray, meta: dict[str, Any]) -> np.ndarray:
  """The server's action (schema units; gripper open/close from the metadata) -> robosuite's OSC
  action, whose gripper closes at +1 and opens at -1."""
  out = np.asarray(action, np.float64).copy()
  gripper = meta.get("gripper", {"open": -1.0, "close": 1.0})
  lo, hi = float(gripper["open"]), float(gripper["close"])
  out[-1] = np.clip(-1.0 + 2.0 * (out[-1] - lo) / (hi - lo), -1.0, 1.0)
  return out


def run_episode(job: Job, settings: Settings) -> dict[str, Any]:
  if "client" not in _STATE:
    _init_worker(settings)
  settings, client, meta, slot = (_STATE[k] for k in ("settings", "client", "meta", "slot"))
  cameras, image_hw, execute = meta["cameras"], tuple(meta["image_size"]), int(meta["execute"])
  t0 = time.monotonic()
  obs = slot.reset(job)
  noop = np.zeros(7)
  noop[-1] = -1.0
  for _ in range(settings.settle_steps):
    obs, _, _, _ = slot.env.step(noop)
  plan: list[np.ndarray] = []
  frames, server_ms, chunks, success, steps = [], [], 0, False, 0
  while steps < settings.max_steps:
    frame = observation.build_frame(obs, slot.sim, cameras, image_hw)
    if job.video:
      frames.append(np.ascontiguousarray(np.asarray(obs[f"{VIDEO_CAMERA}_image"], np.uint8)[::-1]))
    if not plan:
      reply = client.infer(
        {**frame, "prompt": job.instruction, "is_first": steps == 0, "seed": chunk_seed(job.seed, chunks)}
      )
      actions = np.asarray(reply["actions"])
      if actions.ndim != 2 or actions.shape[1] != 7 or not np.isfinite(actions).all():
        raise ValueError(
          f"server reply: expected finite actions (Ha, 7), got {actions.dtype} {actions.shape}"
        )
      plan = list(actions[:execute])
      chunks += 1
      server_ms.append(float(reply.get("server_timing", {}).get("server_ms", float("nan"))))
    else:
      client.infer({**frame, "infer": False})
    obs, _, done, _ = slot.env.step(to_env_action(plan.pop(0), meta))
    steps += 1
    if slot.succeeded(done):
      success = True
      break
  video = None
  if job.video and frames:
    video = os.path.join(
      "videos", f"{job.task}_ep{job.episode:03d}_{'success' if success else 'failure'}.gif"
    )
    write_video(frames, os.path.join(settings.out, video))
  return {
    "suite": job.suite,
    "task_id": job.task_id,
    "task": job.task,
    "instruction": job.instruction,
    "episode": job.episode,
    "init_state": job.episode if job.suite != "robosuite" else None,
    "seed": job.seed,
    "success": success,
    "length": steps,
    "chunks": chunks,
    "server_ms_mean": float(np.nanmean(server_ms)) if server_ms else None,
    "seconds": time.monotonic() - t0,
    "video": video,
  }


def write_video(frames: Sequence[np.ndarray], path: str, fps: int = 20) -> None:
  import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel

  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = f"{path}.tmp.gif"
  imageio.mimsave(tmp, [np.asarray(f, np.uint8) for f in frames], duration=1.0 / fps, loop=0)
  os.replace(tmp, path)


# ----------------------------------------------------------------------------- the run
def summarize(name: str, results: list[dict[str, Any]], meta: dict[str, Any], settings: Settings, extra):
  """The JSON report of one suite (or robosuite env): success with its Wilson interval, per-episode
  outcomes and seeds, per-task rates."""
  results = sorted(results, key=lambda r: (r["task_id"], r["episode"]))
  wins, trials = sum(r["success"] for r in results), len(results)
  per_task = {}
  for r in results:
    entry = per_task.setdefault(
      r["task"], {"task_id": r["task_id"], "instruction": r["instruction"], "s": 0, "n": 0}
    )
    entry["s"] += int(r["success"])
    entry["n"] += 1
  return {
    "task": name,
    "policy": meta.get("method"),
    "episodes": trials,
    "successes": wins,
    "success_rate": wins / trials if trials else float("nan"),
    "success_ci95": list(wilson_interval(wins, trials)),
    "ci_method": "wilson",
    "mean_length": float(np.mean([r["length"] for r in results])) if results else float("nan"),
    "lengths": [r["length"] for r in results],
    "success": [bool(r["success"]) for r in results],
    "seeds": [r["seed"] for r in results],
    "per_task": {
      task: {
        "task_id": e["task_id"],
        "instruction": e["instruction"],
        "episodes": e["n"],
        "successes": e["s"],
        "success_rate": e["s"] / e["n"],
        "success_ci95": list(wilson_interval(e["s"], e["n"])),
      }
      for task, e in per_task.items()
    },
    "episode_results": results,
    "max_steps": settings.max_steps,
    "settle_steps": settings.settle_steps,
    "render_size": list(settings.render_hw),
    "execute": meta.get("execute"),
    "action_horizon": meta.get("action_horizon"),
    "server": {
      k: meta.get(k) for k in ("method", "cameras", "image_size", "sampler", "num_inference_steps", "seed")
    },
    "errors": [],
    **extra,
  }


def run_jobs(
  jobs: list[Job], settings: Settings, num_envs: int
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
  """Runs the jobs on ``num_envs`` env processes (spawned: MuJoCo's GL contexts do not survive a
  fork); returns (episode results, server metadata)."""
  ctx = multiprocessing.get_context("spawn")
  results: list[dict[str, Any]] = []
  with ctx.Pool(processes=max(1, min(num_envs, len(jobs)))) as pool:
    for i, result in enumerate(pool.imap_unordered(functools.partial(run_episode, settings=settings), jobs)):
      results.append(result)
      print(
        f"[{i + 1}/{len(jobs)}] {result['task']} episode {result['episode']}: "
        f"{'success' if result['success'] else 'failure'} after {result['length']} steps "
        f"({result['seconds']:.1f}s)",
        flush=True,
      )
  metadata = _connect(settings).get_server_metadata()
  return results, metadata


def write_json(path: str, data: Any) -> None:
  tmp = f"{path}.tmp"
  with open(tmp, "w", encoding="utf-8") as f:
    json.dump(data, f, indent=1, default=str)
  os.replace(tmp, path)


def table(reports: Sequence[dict[str, Any]]) -> str:
  """A per-suite success table (markdown) like the paper's Table I."""
  names = [r["task"] for r in reports]
  rates = [
    f"{100 * r['success_rate']:.1f} [{100 * r['success_ci95'][0]:.1f}, {100 * r['success_ci95'][1]:.1f}]"
    for r in reports
  ]
  lines = [
    "| policy | " + " | ".join(names) + (" | average |" if len(reports) > 1 else " |"),
    "|---" * (len(names) + 1 + (len(reports) > 1)) + "|",
  ]
  row = f"| {reports[0]['policy']} | " + " | ".join(rates)
  if len(reports) > 1:
    row += f" | {100 * float(np.mean([r['success_rate'] for r in reports])):.1f}"
  lines.append(row + " |")
  lines.append("")
  lines.append(
    "Success rate in %, 95% Wilson interval in brackets; episodes: "
    + ", ".join(f"{r['task']} {r['episodes']}" for r in reports)
    + "."
  )
  return "\n".join(lines) + "\n"


def evaluate(
  names: Sequence[str],
  make_jobs: Callable[[str], list[Job]],
  settings_for: Callable[[str], Settings],
  num_envs: int,
  out: str,
) -> list[dict[str, Any]]:
  """Runs each suite (or robosuite env) in ``names``; writes <out>/<name>.json, <out>/table.md."""
  os.makedirs(out, exist_ok=True)
  reports = []
  for name in names:
    settings = settings_for(name)
    jobs = make_jobs(name)
    t0 = time.monotonic()
    results, meta = run_jobs(jobs, settings, num_envs)
    report = summarize(
      name, results, meta, settings, {"seconds": time.monotonic() - t0, "num_envs": num_envs}
    )
    write_json(os.path.join(out, f"{name}.json"), report)
    lo, hi = report["success_ci95"]
    print(
      f"{name} / {report['policy']}: success rate {report['success_rate']:.3f} (95% CI [{lo:.3f}, {hi:.3f}]) "
      f"over {report['episodes']} episodes, mean length {report['mean_length']:.1f}",
      flush=True,
    )
    reports.append(report)
  with open(os.path.join(out, "table.md"), "w", encoding="utf-8") as f:
    f.write(table(reports))
  return reports
