r"""VolumeDP on the four LIBERO suites (paper Sec. IV-A, Table I).

Paper settings: one third-person camera (agentview), 256x256 images, two frames (t-1, t),
40^3 voxels, N = 200 spatial tokens projected to 512, 100 DDPM steps for training and sampling.

    python -m vdp_jax.convert libero --src=LIBERO/datasets/libero_spatial --dst=data/rlds/libero_spatial
    python -m vdp_jax.train --config=configs/libero.py:spatial --workdir=runs/libero_spatial
    python -m vdp_jax.train --config=configs/libero.py:spatial,runlocal --workdir=/tmp/smoke \
        --config.data.paths="('data/rlds/libero_spatial',)"

Variants: spatial, object, goal, long; append ',tiny' (CPU-sized model) or ',runlocal' (tiny
model, 20 steps, batch 4) for a smoke run.
"""

import ml_collections

from vdp_jax import presets

# Volume bounds r per suite, robosuite world coordinates in metres ((xmin, ymin, zmin), (xmax,
# ymax, zmax)). How they were chosen (Sec. III-A: "cover the objects of interest and the end
# effector"): LIBERO's table-top scenes put the table surface at z ~ 0.90 with the objects
# within ~0.25 m of the table centre (the origin in x, y) and the gripper working up to ~0.35 m
# above the table; LIBERO-Object is a floor scene (agentview camera at z = 0.65 instead of 1.61,
# vdp_jax/convert/libero.py AGENTVIEW_POS) whose objects lie near z = 0; LIBERO-Long mixes
# kitchen, living-room and study scenes, so its box is the widest. The extent along each axis
# is kept near 0.4-0.6 m so a 40-voxel axis has the paper's ~1-1.5 cm voxels (0.9 m in z for Long,
# whose scenes differ in table height: 2.3 cm voxels there). vdp_jax.train
# warns when the dataset's end-effector range (its norm statistics) leaves the box; check that
# warning on a new dataset before a long run.
SUITES = {
  "spatial": {
    "dataset": "libero_spatial",
    "bounds": ((-0.30, -0.30, 0.85), (0.30, 0.30, 1.25)),  # bowls / plates / cabinet on one table
  },
  "object": {
    "dataset": "libero_object",
    "bounds": ((-0.30, -0.30, -0.05), (0.30, 0.30, 0.35)),  # floor scene: grocery items and basket near z = 0
  },
  "goal": {
    "dataset": "libero_goal",
    "bounds": ((-0.30, -0.30, 0.85), (0.30, 0.30, 1.25)),  # same table scene as spatial, stove / rack on it
  },
  "long": {
    "dataset": "libero_10",
    "bounds": ((-0.35, -0.35, 0.40), (0.35, 0.35, 1.30)),  # mixed scenes: lowest living-room table to kitchen
  },
}


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Locked config for `arg` = '<suite>[,tiny|,runlocal]'."""
  suite, flags = presets.parse_variant(arg, set(SUITES))
  spec = SUITES[suite]
  c = presets.train_config("tiny" if "tiny" in flags else "paper")
  c.name = f"libero_{suite}"
  c.model.num_cameras = 1  # agentview only (Sec. IV-A)
  c.model.volume.bounds = spec["bounds"]
  c.data.paths = (f"data/rlds/{spec['dataset']}",)
  c.data.cameras = ("agentview",)
  c.batch_size = 64
  c.total_steps = 100_000
  c.checkpoint.every = 5000
  if "runlocal" in flags:
    presets.apply_runlocal(c)
  c.lock()
  return c
