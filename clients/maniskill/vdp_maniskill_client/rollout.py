"""Closed-loop ManiSkill3 rollouts against one vdp_jax policy server, with action chunking as in
``vdp_jax.evaluate``.

Each env process holds one env per task and one websocket connection. An episode resets the env
with its seed (``env.reset(seed=...)``: the same initial state as a demonstration recorded from
that seed). Per control step it builds the wire frame (``observation.build_frame``); when the
current chunk is used up it asks for a new one (``infer``; the first of an episode with
``is_first``, each with a seed that is a fixed function of the episode's seed and the chunk
index), else it sends the frame with ``infer=False`` so the server's history holds consecutive
steps as in training; it executes the first ``execute`` actions (server metadata) of each chunk.
An episode ends at the first step whose ``info["success"]`` is true or after the step limit (the
task's own unless overridden). Every other boolean entry of ``info`` (the task's stage flags,
e.g. PokeCube's ``is_peg_grasped``) is recorded as ever reached or not.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import multiprocessing
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from vdp_maniskill_client import envs, observation

VIDEO_CAMERA = "base_camera"


@dataclasses.dataclass(frozen=True)
class Job:
  """One episode: task, instruction, its index and reset seed, whether to record its video (kept or
  not by ``keep_videos`` once every outcome is known)."""

  env_id: str
  instruction: str
  episode: int
  seed: int
  video: bool


@dataclasses.dataclass(frozen=True)
class Settings:
  host: str
  port: int
  max_steps: int
  out: str
  render_hw: tuple[int, int] | None = None
  connect_timeout_s: float = 120.0
  videos_per_outcome: int = 2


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


def info_flags(info: dict[str, Any]) -> dict[str, bool]:
  """The boolean entries of a ManiSkill info dict (first sub-scene), success and stage flags."""
  flags = {}
  for key, value in info.items():
    array = observation.to_numpy(value)
    if array.dtype == np.bool_ and array.size >= 1:
      flags[key] = bool(array.reshape(-1)[0])
  return flags


def stage_names(flags: dict[str, bool]) -> list[str]:
  """Stage flags: the boolean info entries other than the success ones."""
  return sorted(k for k in flags if not k.startswith("success") and k not in ("fail",))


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


def _env(env_id: str, settings: Settings):
  """This process's env of the task (made once, reused across its episodes)."""
  cache = _STATE.setdefault("envs", {})
  if env_id not in cache:
    cache[env_id] = envs.make(env_id, render_hw=settings.render_hw, max_episode_steps=settings.max_steps + 1)
  return cache[env_id]


def run_episode(job: Job, settings: Settings) -> dict[str, Any]:
  env = _env(job.env_id, settings)  # before connecting: building the scene blocks this process
  if "client" not in _STATE:
    client = _connect(settings)
    _STATE.update(client=client, meta=client.get_server_metadata())
  client, meta = _STATE["client"], _STATE["meta"]
  cameras, image_hw, execute = meta["cameras"], tuple(meta["image_size"]), int(meta["execute"])
  t0 = time.monotonic()
  obs, _ = env.reset(seed=job.seed)
  plan: list[np.ndarray] = []
  frames, server_ms, chunks, success, steps = [], [], 0, False, 0
  reached: dict[str, bool] = {}
  while steps < settings.max_steps:
    frame = observation.build_frame(obs, cameras, image_hw)
    if job.video:
      frames.append(observation.camera_image(obs, VIDEO_CAMERA))
    if not plan:
      reply = client.infer(
        {**frame, "prompt": job.instruction, "is_first": steps == 0, "seed": chunk_seed(job.seed, chunks)}
      )
      actions = np.asarray(reply["actions"])
      if actions.ndim != 2 or actions.shape[1] != 7 or not np.isfinite(actions).all():
        raise ValueError(f"server reply: expected finite actions (Ha, 7), got {actions.dtype} {actions.shape}")
      plan = list(actions[:execute])
      chunks += 1
      server_ms.append(float(reply.get("server_timing", {}).get("server_ms", float("nan"))))
    else:
      client.infer({**frame, "infer": False})
    obs, _, _, _, info = env.step(observation.to_env_action(plan.pop(0), meta.get("gripper"))[None])
    steps += 1
    flags = info_flags(info)
    for name in stage_names(flags):
      reached[name] = reached.get(name, False) or flags[name]
    if flags.get("success", False):
      success = True
      break
  video = None
  if job.video and frames:
    frames.append(observation.camera_image(obs, VIDEO_CAMERA))
    video = os.path.join("videos", f"{job.env_id}_ep{job.episode:03d}_{'success' if success else 'failure'}.gif")
    write_video(frames, os.path.join(settings.out, video))
  return {
    "task": job.env_id,
    "instruction": job.instruction,
    "episode": job.episode,
    "seed": job.seed,
    "success": success,
    "length": steps,
    "stages": reached,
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
def summarize(env_id: str, results: list[dict[str, Any]], meta: dict[str, Any], settings: Settings, extra):
  """The JSON report of one task, in ``vdp_jax.evaluate``'s layout (success rate with its Wilson
  interval, lengths, per-episode success, subgoal_rates / subgoals_reached from the stage flags)
  plus the per-episode seeds and results."""
  results = sorted(results, key=lambda r: r["episode"])
  wins, trials = sum(r["success"] for r in results), len(results)
  low, high = wilson_interval(wins, trials)
  stages = sorted({name for r in results for name in r["stages"]})
  reached = {name: [bool(r["stages"].get(name, False)) for r in results] for name in stages}
  return {
    "task": env_id,
    "policy": meta.get("method"),
    "episodes": trials,
    "successes": wins,
    "success_rate": wins / trials if trials else float("nan"),
    "success_ci95": [low, high],
    "ci_method": "wilson",
    "mean_length": float(np.mean([r["length"] for r in results])) if results else float("nan"),
    "lengths": [r["length"] for r in results],
    "success": [bool(r["success"]) for r in results],
    "seeds": [r["seed"] for r in results],
    "subgoal_rates": {name: float(np.mean(v)) for name, v in reached.items()},
    "subgoals_reached": reached,
    "horizon": meta.get("action_horizon"),
    "execute": meta.get("execute"),
    "seed": results[0]["seed"] if results else None,
    "episode_length": settings.max_steps,
    "render_size": list(settings.render_hw) if settings.render_hw else None,
    "server": {
      k: meta.get(k) for k in ("method", "cameras", "image_size", "sampler", "num_inference_steps", "seed")
    },
    "episode_results": results,
    "errors": [],
    **extra,
  }


def keep_videos(results: list[dict[str, Any]], per_outcome: int) -> set[int]:
  """Episode indices whose videos are kept: the first ``per_outcome`` successes and the first
  ``per_outcome`` failures by episode index, among the episodes that recorded one, so the set is
  the same however the env processes interleaved."""
  kept: set[int] = set()
  for outcome in (True, False):
    recorded = sorted(r["episode"] for r in results if r["video"] and r["success"] == outcome)
    kept.update(recorded[:per_outcome])
  return kept


def prune_videos(results: list[dict[str, Any]], settings: Settings) -> None:
  """Deletes the recorded videos ``keep_videos`` does not keep and clears their ``video`` entries."""
  kept = keep_videos(results, settings.videos_per_outcome)
  for r in results:
    if r["video"] and r["episode"] not in kept:
      os.remove(os.path.join(settings.out, r["video"]))
      r["video"] = None


def run_jobs(jobs: list[Job], settings: Settings, num_envs: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
  """Runs the jobs on ``num_envs`` env processes (spawned: SAPIEN's render contexts do not survive
  a fork); returns (episode results, server metadata)."""
  ctx = multiprocessing.get_context("spawn")
  results: list[dict[str, Any]] = []
  with ctx.Pool(processes=max(1, min(num_envs, len(jobs)))) as pool:
    for i, result in enumerate(pool.imap_unordered(functools.partial(run_episode, settings=settings), jobs)):
      results.append(result)
      print(
        f"[{i + 1}/{len(jobs)}] {result['task']} episode {result['episode']} (seed {result['seed']}): "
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


def report_name(env_id: str, policy: str | None) -> str:
  """``<task>_<policy>.json``, vdp_jax.evaluate's report name."""
  return f"{env_id}_{policy or 'policy'}.json"


def evaluate(env_id: str, jobs: list[Job], settings: Settings, num_envs: int) -> dict[str, Any]:
  """Runs one task's episodes; writes <out>/<task>_<policy>.json and returns the report."""
  os.makedirs(settings.out, exist_ok=True)
  t0 = time.monotonic()
  results, meta = run_jobs(jobs, settings, num_envs)
  prune_videos(results, settings)
  report = summarize(env_id, results, meta, settings, {"seconds": time.monotonic() - t0, "num_envs": num_envs})
  path = os.path.join(settings.out, report_name(env_id, report["policy"]))
  write_json(path, report)
  lo, hi = report["success_ci95"]
  print(
    f"{env_id} / {report['policy']}: success rate {report['success_rate']:.3f} (95% CI [{lo:.3f}, {hi:.3f}]) "
    f"over {report['episodes']} episodes, mean length {report['mean_length']:.1f}; {path}",
    flush=True,
  )
  return report
