"""Volume bounds r of every task and suite: the world box the voxel volume covers (paper Sec. III-A).

Bounds are ((xmin, ymin, zmin), (xmax, ymax, zmax)) in metres, in the world frame of the
simulator that produced the data. Sec. III-A chooses r to "cover the objects of interest and
the end effector"; the extent along each axis is kept near 0.4-0.6 m so that a 40-voxel axis
has the paper's ~1-1.5 cm voxels (Sec. IV-A). Task configs (configs/), the MJX envs
(``TabletopEnv.volume_bounds``) and the converters (stored as ``episode_metadata/volume_bounds``)
read them from here; ``vdp_jax.data.rlds.check_dataset_bounds`` compares a dataset's stored
bounds with the model's before training.

Plain tuples only, so this module imports without numpy, MuJoCo or TensorFlow.
"""

from __future__ import annotations

import re

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]

# --------------------------------------------------------------------------- MJX tabletop

# The box the MJX scenes clamp the gripper's TCP to (vdp_jax.envs.WORKSPACE): x 0.15-0.85 m in
# front of the robot, y within 0.35 m, from just above the table surface (z = 0) to 0.40 m.
MJX_TCP_BOX: Bounds = ((0.15, -0.35, 0.012), (0.85, 0.35, 0.40))
# All five MJX tasks share one table-top layout: the TCP box extended 2 cm below the table
# surface so that objects resting on it are inside the volume.
MJX_TABLETOP: Bounds = ((0.15, -0.35, -0.02), (0.85, 0.35, 0.40))

# --------------------------------------------------------------------------- LIBERO

# robosuite world coordinates. LIBERO's table-top scenes put the table surface at z ~ 0.90
# with the objects within ~0.25 m of the table centre (the origin in x, y) and the gripper
# working up to ~0.35 m above the table. Also the box of converted data whose suite is unknown.
LIBERO_TABLE: Bounds = ((-0.30, -0.30, 0.85), (0.30, 0.30, 1.25))
# Per suite, keyed by LIBERO's dataset names (the directories of its HDF5 files).
LIBERO_SUITES: dict[str, Bounds] = {
  "libero_spatial": LIBERO_TABLE,  # bowls / plates / cabinet on one table
  # Floor scene (agentview camera at z = 0.65 instead of 1.61, vdp_jax/convert/libero.py
  # AGENTVIEW_POS): grocery items and basket near z = 0.
  "libero_object": ((-0.30, -0.30, -0.05), (0.30, 0.30, 0.35)),
  "libero_goal": LIBERO_TABLE,  # same table scene as spatial, stove / rack on it
  # Kitchen, living-room and study scenes mixed, from the lowest living-room table to the
  # kitchen: the widest box, 0.9 m in z (2.3 cm voxels at 40 per axis).
  "libero_10": ((-0.35, -0.35, 0.40), (0.35, 0.35, 1.30)),
}

# --------------------------------------------------------------------------- ManiSkill3

# ManiSkill3 world coordinates. The table-top scenes put the table surface at z = 0 with the
# robot base at x = -0.615. Each box spans the reset positions of the task's objects, goals and
# tools (the centres over reset seeds, with at least 3 cm to spare: tests/test_maniskill_client.py
# resets every task and checks it) and the end effector's range in the motion-planning
# demonstrations. Keyed by env_id (the paper's Table II tasks).
MANISKILL_TASKS: dict[str, Bounds] = {
  # peg x in [-0.1, 0.1] (0.24 m long), cube 0.22 m ahead of it, goal 0.1 m beyond the cube:
  # x in [-0.22, 0.46]; end effector z <= 0.21.
  "PokeCube-v1": ((-0.25, -0.25, -0.02), (0.50, 0.25, 0.30)),
  "PlaceSphere-v1": ((-0.20, -0.20, -0.02), (0.20, 0.20, 0.38)),  # sphere and bin both within 0.1 m
  # L tool at x in [-0.29, -0.10], y in [-0.27, -0.10]; cube at x in [0.07, 0.25], y in [-0.25, 0]
  "PullCubeTool-v1": ((-0.40, -0.35, -0.02), (0.35, 0.15, 0.38)),
  "StackPyramid-v1": ((-0.20, -0.25, -0.02), (0.20, 0.25, 0.38)),  # cubes within 0.2 m in y
  # peg at y in [-0.30, -0.05], box with the hole at y in [0.21, 0.40], z up to 0.12
  "PegInsertionSide-v1": ((-0.25, -0.35, -0.02), (0.25, 0.45, 0.38)),
}
# Other ManiSkill3 table-top tasks: the central 0.8 m of the table up to 0.5 m above it.
MANISKILL_TABLE: Bounds = ((-0.40, -0.40, 0.0), (0.40, 0.40, 0.50))


def libero_suite(*names: str) -> str | None:
  """The LIBERO suite (a key of ``LIBERO_SUITES``) named in the first of ``names`` that names
  one (a path, a ``bddl_file_name``, a dataset name such as ``libero_spatial_no_noops``)."""
  for name in names:
    for suite in LIBERO_SUITES:
      # Whole names only: libero_10 is not a prefix match of libero_100.
      if re.search(rf"(?<![a-z0-9]){suite}(?![a-z0-9])", str(name).lower()):
        return suite
  return None


def libero_bounds(*names: str) -> Bounds:
  """Bounds of the LIBERO suite named in ``names`` (see ``libero_suite``), else ``LIBERO_TABLE``."""
  suite = libero_suite(*names)
  return LIBERO_SUITES[suite] if suite else LIBERO_TABLE


def maniskill_bounds(env_id: str) -> Bounds:
  """Bounds of a ManiSkill3 task by env_id; ``MANISKILL_TABLE`` for tasks outside ``MANISKILL_TASKS``."""
  return MANISKILL_TASKS.get(env_id, MANISKILL_TABLE)
