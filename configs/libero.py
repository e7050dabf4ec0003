r"""VolumeDP on the four LIBERO suites (paper Sec. IV-A, Table I).

Paper settings: one third-person camera (agentview), 256x256 images, two frames (t-1, t),
40^3 voxels, N = 200 spatial tokens projected to 512, 100 DDPM steps for training and sampling.

    python -m vdp_jax.convert libero --src=LIBERO/datasets/libero_spatial --dst=data/rlds/libero_spatial
    python -m vdp_jax.train --config=configs/libero.py:spatial --workdir=runs/libero_spatial
    python -m vdp_jax.train --config=configs/libero.py:spatial,runlocal --workdir=/tmp/smoke \
        --config.data.paths="('data/rlds/libero_spatial',)"

Variants: spatial, object, goal, long; append ',tiny' (CPU-sized model) or ',runlocal' (tiny
model, 20 steps, batch 4) for a smoke run. Without a variant (`--config=configs/libero.py`) the
config is LIBERO-Spatial's, the suite of the paper's first Table I column, and says so on stderr.
"""

import sys

import ml_collections

from vdp_jax import presets, workspaces

# Volume bounds r per suite: vdp_jax.workspaces.LIBERO_SUITES (how they were chosen is written
# there). vdp_jax.train refuses a dataset whose stored bounds differ, and warns when the
# dataset's end-effector range (its norm statistics) leaves the box; check that warning on a new
# dataset before a long run.
SUITES = {
  suite: {"dataset": dataset, "bounds": workspaces.LIBERO_SUITES[dataset]}
  for suite, dataset in (
    ("spatial", "libero_spatial"),
    ("object", "libero_object"),
    ("goal", "libero_goal"),
    ("long", "libero_10"),
  )
}


DEFAULT_SUITE = "spatial"


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Locked config for `arg` = '<suite>[,tiny|,runlocal]'; no arg: DEFAULT_SUITE."""
  if not (arg or "").strip():
    print(
      f"configs/libero.py: no suite given, training libero_{DEFAULT_SUITE} "
      f"(variants: {', '.join(SUITES)}; e.g. --config=configs/libero.py:object)",
      file=sys.stderr,
    )
    arg = DEFAULT_SUITE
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
