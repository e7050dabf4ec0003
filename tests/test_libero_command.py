"""The README's LIBERO commands, end to end: convert LIBERO-layout HDF5 (the converter tests'
fixture) with `python -m vdp_jax.convert libero`, train two steps with `python -m vdp_jax.train
--config=configs/libero.py` (no variant: the documented default, LIBERO-Spatial), and serve the
checkpoint with `checkpoint.load_policy`. The commands are the README's, run from a directory
laid out as the README assumes; only the model is shrunk (`--config.model.*`) to CPU size."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

import numpy as np
import test_train_utils as tu
from libero_fixture import make_demo, write_libero_hdf5

# CPU-sized model and a two-step run; everything else is configs/libero.py's.
SMALL = [
  "--config.model.image_hw=(16, 16)",
  "--config.model.backbone.channels=8",
  "--config.model.backbone.width=16",
  "--config.model.volume.grid_shape=(4, 4, 4)",
  "--config.model.tokens.num_tokens=4",
  "--config.model.tokens.hidden=8",
  "--config.model.tokens.num_conv_layers=1",
  "--config.model.decoder.width=32",
  "--config.model.decoder.depth=1",
  "--config.model.decoder.num_heads=2",
  "--config.model.action_horizon=4",
  "--config.batch_size=2",
  "--config.total_steps=2",
  "--config.data.num_workers=0",
  "--config.data.shuffle_window_episodes=0",
  "--config.progress=False",
  "--config.checkpoint.async_save=False",
]


def _readme_command(pattern: str) -> list[str]:
  with open(os.path.join(tu.ROOT, "README.md"), encoding="utf-8") as f:
    line = next(l for l in f if re.match(pattern, l.strip()))
  return shlex.split(line.split("#")[0])


def test_readme_convert_then_train_with_configs_libero_then_serve(tmp_path):
  convert = _readme_command(r"python -m vdp_jax\.convert libero ")
  train = _readme_command(r"python -m vdp_jax\.train --config=configs/libero.py ")
  assert train[3] == "--config=configs/libero.py", train  # the card's command, without a variant
  src = next(a.split("=", 1)[1] for a in convert if a.startswith("--src="))
  dst = next(a.split("=", 1)[1] for a in convert if a.startswith("--dst="))
  workdir = next(a.split("=", 1)[1] for a in train if a.startswith("--workdir="))
  # The README's convert writes where configs/libero.py (no variant) reads.
  sys.path.insert(0, tu.ROOT)
  from configs import libero  # pylint: disable=import-outside-toplevel

  assert libero.get_config("spatial").data.paths == (dst,), (libero.get_config("spatial").data.paths, dst)

  (tmp_path / src).mkdir(parents=True)
  write_libero_hdf5(
    tmp_path / src / "pick_up_the_black_bowl_demo.hdf5",
    [make_demo(seed=0, num_steps=12), make_demo(seed=1, num_steps=12)],
  )
  os.symlink(os.path.join(tu.ROOT, "configs"), tmp_path / "configs")
  env = tu.child_env(str(tmp_path / "jax_cache"))
  env["HOME"] = str(tmp_path)  # norm-statistics cache under the test's directory

  def run(argv):
    proc = subprocess.run(
      [sys.executable, *argv[1:]],
      cwd=tmp_path,
      env=env,
      capture_output=True,
      text=True,
      timeout=900,
      check=False,
    )
    assert proc.returncode == 0, (
      f"{argv[:4]} (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    )
    return proc

  converted = run(convert + ["--no_progress"])
  assert "2/2 episodes written" in converted.stdout, converted.stdout
  trained = run(train + SMALL)
  assert "configs/libero.py: no suite given, training libero_spatial" in trained.stderr, trained.stderr[
    -3000:
  ]
  assert sorted(os.listdir(tmp_path / workdir / "checkpoints")) == ["2"]

  import jax  # pylint: disable=import-outside-toplevel

  from vdp_jax import checkpoint  # pylint: disable=import-outside-toplevel

  policy, params, config = checkpoint.load_policy(tmp_path / workdir / "checkpoints")
  assert config.name == "libero_spatial" and list(config.data.cameras) == ["agentview"]
  assert list(config.data.paths) == [dst]
  actions = policy.sample_actions(params, policy.fake_obs(1), jax.random.key(0), num_steps=2, sampler="ddim")
  assert actions.shape == (1, 4, 7) and np.all(np.isfinite(np.asarray(actions)))
