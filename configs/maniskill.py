r"""VolumeDP on the five ManiSkill3 tasks of the paper's Table II (Sec. IV-A).

Paper settings: 256x256 images, two frames, 40^3 voxels, N = 200, 100 DDPM steps, ~150
scripted demonstrations per task; one third-person camera for Poke Cube and Place Sphere, the
third-person plus a wrist camera for Hook Cube, Stack Pyramid and Insert Peg. In ManiSkill3 Hook
Cube (PullCubeTool-v1) has no wrist camera (its robots have none), so it has the third-person one.

    python launch/maniskill_demos.py --env_ids=PokeCube-v1 --num=150 --workdir=data

    python -m vdp_jax.train --config=configs/maniskill.py:poke_cube --workdir=runs/ms_poke_cube

Variants: poke_cube, place_sphere, hook_cube, stack_pyramid, insert_peg; ',tiny' / ',runlocal', and
',quickstart': the 2-core CPU recipe of configs/mjx.py's quickstart (presets.apply_cpu_recipe), so a
ManiSkill3 table and an MJX table at that budget train the same models.
"""

import ml_collections

from vdp_jax import presets, workspaces

# Volume bounds per task: vdp_jax.workspaces.MANISKILL_TASKS by env_id (how they were chosen is
# written there). Checked at start-up against the dataset's stored bounds and end-effector range
# (vdp_jax.train warns when the latter leaves the box).
TASKS = {
  "poke_cube": {
    "env_id": "PokeCube-v1",
    "cameras": ("base_camera",),
    # The env's boolean info flags that mark progress, in the order an episode reaches them: the
    # tables' stages (the reports keep every flag).
    "stages": ("is_peg_grasped", "is_peg_cube_fit", "is_cube_placed"),
  },
  "place_sphere": {
    "env_id": "PlaceSphere-v1",
    "cameras": ("base_camera",),
    # Not is_obj_static: the sphere rests from the reset on, so every episode "reaches" it.
    "stages": ("is_obj_grasped", "is_obj_on_bin"),
  },
  "hook_cube": {
    "env_id": "PullCubeTool-v1",
    # The paper adds a wrist camera here, but PullCubeTool-v1's robots (panda, fetch) have none.
    "cameras": ("base_camera",),
  },
  "stack_pyramid": {
    "env_id": "StackPyramid-v1",
    "cameras": ("base_camera", "hand_camera"),
  },
  "insert_peg": {
    "env_id": "PegInsertionSide-v1",
    "cameras": ("base_camera", "hand_camera"),
  },
}


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Locked config for `arg` = '<task>[,tiny|,runlocal|,quickstart]'."""
  parts = [p.strip() for p in (arg or "").split(",") if p.strip()]
  quickstart = "quickstart" in parts
  task, flags = presets.parse_variant(",".join(p for p in parts if p != "quickstart"), set(TASKS))
  spec = TASKS[task]
  c = presets.train_config("tiny" if ("tiny" in flags or quickstart) else "paper")
  c.name = f"maniskill_{task}"
  c.env_id = spec["env_id"]
  c.model.num_cameras = len(spec["cameras"])
  c.model.volume.bounds = workspaces.MANISKILL_TASKS[spec["env_id"]]
  c.data.paths = (f"data/rlds/{task}",)
  c.data.cameras = spec["cameras"]
  c.batch_size = 64
  c.total_steps = 60_000
  c.checkpoint.every = 5000
  if quickstart:
    presets.apply_cpu_recipe(c)
  if "runlocal" in flags:
    presets.apply_runlocal(c)
  c.lock()
  return c
