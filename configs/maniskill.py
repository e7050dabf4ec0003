r"""VolumeDP on the five ManiSkill3 tasks of the paper's Table II (Sec. IV-A).

Paper settings: 256x256 images, two frames, 40^3 voxels, N = 200, 100 DDPM steps, ~150
scripted demonstrations per task; one third-person camera for Poke Cube and Place Sphere, the
third-person plus a wrist camera for Hook Cube, Stack Pyramid and Insert Peg.

    python -m vdp_jax.convert maniskill --src=demos/PokeCube-v1/motionplanning --dst=data/rlds/poke_cube
    python -m vdp_jax.train --config=configs/maniskill.py:poke_cube --workdir=runs/ms_poke_cube

Variants: poke_cube, place_sphere, hook_cube, stack_pyramid, insert_peg; ',tiny' / ',runlocal'.
"""

import ml_collections

from vdp_jax import presets

# Volume bounds per task, ManiSkill3 world coordinates in metres. ManiSkill's table-top scenes
# put the table surface at z = 0 with the robot base at x = -0.615; the tasks spawn their
# objects and goals within ~0.2 m of the origin. Each box spans the spawn region of the
# objects, goals and tools plus the end effector's approach height (Sec. III-A), 0.4-0.5 m per
# side, so 40 voxels per axis give ~1 cm voxels as in Sec. IV-A. Tool tasks (poke, hook) extend
# towards the robot (-x), where the tool is grasped. Checked at start-up against the dataset's
# end-effector range (vdp_jax.train warns when it leaves the box).
TASKS = {
  "poke_cube": {
    "env_id": "PokeCube-v1",
    "cameras": ("base_camera",),
    "bounds": ((-0.35, -0.25, -0.02), (0.15, 0.25, 0.38)),  # peg grasped near the robot, cube ahead
  },
  "place_sphere": {
    "env_id": "PlaceSphere-v1",
    "cameras": ("base_camera",),
    "bounds": ((-0.20, -0.20, -0.02), (0.20, 0.20, 0.38)),  # sphere and bin both within 0.2 m
  },
  "hook_cube": {
    "env_id": "PullCubeTool-v1",
    "cameras": ("base_camera", "hand_camera"),
    "bounds": ((-0.35, -0.25, -0.02), (0.25, 0.25, 0.38)),  # L tool near the robot, cube pulled back
  },
  "stack_pyramid": {
    "env_id": "StackPyramid-v1",
    "cameras": ("base_camera", "hand_camera"),
    "bounds": ((-0.20, -0.20, -0.02), (0.20, 0.20, 0.38)),  # three cubes, top cube lifted ~0.1 m
  },
  "insert_peg": {
    "env_id": "PegInsertionSide-v1",
    "cameras": ("base_camera", "hand_camera"),
    "bounds": ((-0.25, -0.25, -0.02), (0.25, 0.25, 0.38)),  # peg and box with its side hole
  },
}


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Locked config for `arg` = '<task>[,tiny|,runlocal]'."""
  task, flags = presets.parse_variant(arg, set(TASKS))
  spec = TASKS[task]
  c = presets.train_config("tiny" if "tiny" in flags else "paper")
  c.name = f"maniskill_{task}"
  c.env_id = spec["env_id"]
  c.model.num_cameras = len(spec["cameras"])
  c.model.volume.bounds = spec["bounds"]
  c.data.paths = (f"data/rlds/{task}",)
  c.data.cameras = spec["cameras"]
  c.batch_size = 64
  c.total_steps = 60_000
  c.checkpoint.every = 5000
  if "runlocal" in flags:
    presets.apply_runlocal(c)
  c.lock()
  return c
