"""Making ManiSkill3 envs the way the demonstrations were recorded and the client evaluates."""

from __future__ import annotations

import os
from collections.abc import Sequence

CONTROL_MODE = "pd_ee_delta_pose"


def backends() -> tuple[str, str]:
  """(sim_backend, render_backend): physx on the CPU always (the motion planners and
  replay_trajectory's control-mode conversion run on it, and one env per process gains nothing
  from GPU physics, so demonstrations and evaluation share one simulator); SAPIEN's renderer on
  the GPU where torch sees CUDA, else on lavapipe."""
  import torch  # pylint: disable=import-outside-toplevel

  return ("cpu", "gpu") if torch.cuda.is_available() else ("cpu", "cpu")


def max_steps(env_id: str) -> int:
  """The task's own step limit (its gymnasium registration)."""
  import gymnasium as gym  # pylint: disable=import-outside-toplevel
  import mani_skill.envs  # noqa: F401  # pylint: disable=import-outside-toplevel,unused-import

  return int(gym.spec(env_id).max_episode_steps)


def make(
  env_id: str,
  obs_mode: str = "rgb",
  control_mode: str = CONTROL_MODE,
  render_hw: Sequence[int] | None = None,
  max_episode_steps: int | None = None,
  render_mode: str | None = None,
):
  """One ManiSkill3 env (one sub-scene). ``render_hw`` None keeps the task's camera size (128 x 128
  for the five tasks); ``max_episode_steps`` None keeps the task's limit."""
  import gymnasium as gym  # pylint: disable=import-outside-toplevel
  import mani_skill.envs  # noqa: F401  # pylint: disable=import-outside-toplevel,unused-import

  sim_backend, render_backend = backends()
  kwargs = {}
  if render_hw is not None:
    kwargs["sensor_configs"] = {"height": int(render_hw[0]), "width": int(render_hw[1])}
  if max_episode_steps is not None:
    kwargs["max_episode_steps"] = int(max_episode_steps)
  return gym.make(
    env_id,
    num_envs=1,
    obs_mode=obs_mode,
    control_mode=control_mode,
    sim_backend=sim_backend,
    render_backend=render_backend,
    render_mode=render_mode,
    **kwargs,
  )
