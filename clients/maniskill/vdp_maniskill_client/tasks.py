"""The paper's five ManiSkill3 tasks (Table II): instruction, cameras, demonstration planner.

Pure Python (no ManiSkill import), so vdp_jax's tests can compare the instructions with
``vdp_jax.convert.maniskill.INSTRUCTIONS``.

Cameras follow the paper (Sec. IV-A): the third-person ``base_camera`` for Poke Cube and Place
Sphere, ``base_camera`` + the wrist ``hand_camera`` for the others where the task's robot has one.
In mani-skill 3.0.1 StackPyramid-v1 and PegInsertionSide-v1 use ``panda_wristcam`` (a hand
camera); PullCubeTool-v1 supports only ``panda`` and ``fetch``, neither with a hand camera, so
Hook Cube has the base camera alone.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Task:
  env_id: str
  paper_name: str
  instruction: str
  cameras: tuple[str, ...]


TASKS = {
  t.env_id: t
  for t in (
    Task("PokeCube-v1", "Poke Cube", "use the peg to poke the cube to the goal region", ("base_camera",)),
    Task("PlaceSphere-v1", "Place Sphere", "place the sphere into the bin", ("base_camera",)),
    Task(
      "PullCubeTool-v1",
      "Hook Cube",
      "use the hook to pull the cube to the goal region",
      ("base_camera",),
    ),
    Task(
      "StackPyramid-v1",
      "Stack Pyramid",
      "stack the three cubes into a pyramid",
      ("base_camera", "hand_camera"),
    ),
    Task(
      "PegInsertionSide-v1",
      "Insert Peg",
      "insert the peg into the hole of the box",
      ("base_camera", "hand_camera"),
    ),
  )
}


def task(env_id: str) -> Task:
  if env_id not in TASKS:
    raise KeyError(f"unknown ManiSkill task {env_id!r}; known: {', '.join(TASKS)}")
  return TASKS[env_id]
