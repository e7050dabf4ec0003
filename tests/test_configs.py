"""configs/*.py: every variant loads locked with the paper's settings; bad overrides fail early."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import numpy as np
import pytest
import test_train_utils as tu

from vdp_jax import geometry, train

VARIANTS = {
  "libero": ("spatial", "object", "goal", "long"),
  "maniskill": ("poke_cube", "place_sphere", "hook_cube", "stack_pyramid", "insert_peg"),
  "mjx": ("poke_cube", "place_sphere", "hook_cube", "stack_pyramid", "insert_peg"),
}
ALL = [(module, name) for module, names in VARIANTS.items() for name in names]


def _get(module: str, arg: str):
  return importlib.import_module(f"configs.{module}").get_config(arg)


@pytest.mark.parametrize("module,name", ALL)
def test_paper_settings_and_bounds(module, name):
  c = _get(module, name)
  m = c.model
  # Sec. IV-A: 256x256, frames (t-1, t), 40^3 voxels, N = 200 tokens to 512, 100 DDPM steps.
  assert tuple(m.image_hw) == (256, 256) and m.obs_horizon == 2
  assert tuple(m.volume.grid_shape) == (40, 40, 40) and m.backbone.channels == 32
  assert m.tokens.num_tokens == 200 and m.decoder.width == 512
  assert m.diffusion.num_train_steps == 100 and m.diffusion.num_inference_steps == 100
  bounds = np.asarray(m.volume.bounds, np.float64)
  geometry.check_bounds(bounds)
  voxel = (bounds[1] - bounds[0]) / np.asarray(m.volume.grid_shape)
  assert np.all(voxel > 0.005) and np.all(voxel < 0.025), voxel  # ~1 cm voxels (Sec. IV-A)
  assert len([x for x in c.data.cameras if x]) == m.num_cameras
  assert c.data.paths and all(c.data.paths)


def test_camera_counts_follow_the_paper():
  assert _get("libero", "spatial").model.num_cameras == 1  # agentview only
  # Hook Cube: the paper's wrist camera does not exist on PullCubeTool-v1's robots in ManiSkill3.
  single = {"poke_cube", "place_sphere", "hook_cube"}
  for name in VARIANTS["maniskill"]:
    assert _get("maniskill", name).model.num_cameras == (1 if name in single else 2), name


def test_mjx_configs_match_the_environments():
  from configs import mjx  # pylint: disable=import-outside-toplevel
  from vdp_jax import envs  # pylint: disable=import-outside-toplevel

  for name in VARIANTS["mjx"]:
    cls = envs._REGISTRY[name]  # pylint: disable=protected-access
    np.testing.assert_allclose(mjx.BOUNDS, cls.volume_bounds)
    expected = ("front", "wrist") if cls.default_wrist_camera else ("front",)
    assert tuple(_get("mjx", name).data.cameras) == expected, name
    assert _get("mjx", name).eval.task == name


@pytest.mark.parametrize("module,name", ALL)
def test_tiny_and_runlocal_variants_are_small(module, name):
  tiny = _get(module, f"{name},tiny")
  assert tuple(tiny.model.volume.grid_shape) == (6, 6, 6) and tiny.model.decoder.depth == 2
  assert tiny.total_steps == _get(module, name).total_steps
  local = _get(module, f"{name},runlocal")
  assert local.batch_size == 4 and local.total_steps == 20 and local.data.num_workers == 0
  assert tuple(local.model.volume.bounds) == tuple(_get(module, name).model.volume.bounds)


def test_quickstart_variant():
  c = _get("mjx", "poke_cube,quickstart")
  assert tuple(c.model.image_hw) == (64, 64) and c.checkpoint.best_mode == "max"
  # Evaluated once, after training, by launch/quickstart.sh, with room past the 60-step limit.
  assert c.eval.every == 0 and c.checkpoint.keep_best == 0 and c.eval.episode_length == 150


def test_maniskill_quickstart_trains_the_cpu_recipe_model():
  """The ManiSkill3 and MJX CPU-budget tables train the CPU recipe's model with the same optimiser;
  the MJX quickstart alone trades voxels for steps (8^3 for 12^3, 8000 steps)."""
  mjx, ms = _get("mjx", "poke_cube,quickstart"), _get("maniskill", "poke_cube,quickstart")
  assert tuple(mjx.model.volume.grid_shape) == (8, 8, 8) and mjx.total_steps == 8000
  assert tuple(ms.model.volume.grid_shape) == (12, 12, 12) and ms.total_steps == 2000
  assert ms.model.to_dict() == {**mjx.model.to_dict(), "volume": ms.model.volume.to_dict()}
  skip = ("bounds", "grid_shape")
  volume = {k: v for k, v in ms.model.volume.to_dict().items() if k not in skip}
  assert volume == {k: v for k, v in mjx.model.volume.to_dict().items() if k not in skip}
  assert tuple(ms.model.image_hw) == (64, 64) and ms.model.tokens.conv3d == "stacked2d"
  assert ms.batch_size == mjx.batch_size
  assert ms.optim.to_dict() == mjx.optim.to_dict() and ms.data.augment == mjx.data.augment == "shift"
  assert ms.env_id == "PokeCube-v1" and tuple(ms.data.cameras) == ("base_camera",)


def test_configs_are_locked():
  c = _get("libero", "spatial")
  with pytest.raises(AttributeError, match="batch_sizee"):
    c.batch_sizee = 3
  with pytest.raises(TypeError):
    c.batch_size = "large"


def test_unknown_variants_are_named():
  with pytest.raises(ValueError, match="'spatail'.*expected one of"):
    _get("libero", "spatail")
  with pytest.raises(ValueError, match=r"unknown flags \['fast'\]"):
    _get("maniskill", "poke_cube,fast")
  with pytest.raises(ValueError, match="expected one of"):
    _get("mjx", "")


def test_validate_config_names_the_field(tmp_path):
  c = _get("mjx", "poke_cube,runlocal")
  with c.unlocked():
    c.data.paths = (str(tmp_path),)
  with pytest.raises(ValueError, match=r"config\.data\.paths: .*not a TFDS dataset"):
    train.validate_config(c)  # an empty directory is no dataset: its volume bounds cannot be read
  with c.unlocked():
    c.data.check_bounds = False
  train.validate_config(c)  # a valid config passes
  cases = [
    (("data", "cameras"), ("front", "wrist"), "config.data.cameras"),
    (("data", "paths"), (str(tmp_path / "missing"),), "config.data.paths"),
    (("checkpoint", "best_mode"), "lowest", "config.checkpoint.best_mode"),
    (("data", "augment"), "flip", "config.data.augment"),
    (("model", "volume"), None, "config.model.volume.bounds"),
    (
      ("model", "sampler"),
      "triton",
      "config.model.volume.sampler: must be one of 'gather', 'stacked', 'fused', 'pallas', got 'triton'",
    ),
  ]
  for (group, field), value, name in cases:
    bad = _get("mjx", "poke_cube,runlocal")
    with bad.unlocked():
      bad.data.paths = (str(tmp_path),)
      bad.data.check_bounds = False
      if (group, field) == ("model", "volume"):
        bad.model.volume.bounds = ((0.0, 0.0, 0.0), (1.0, 1.0, -1.0))
      elif group == "model":
        bad.model.volume[field] = value
      else:
        bad[group][field] = value
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
      train.validate_config(bad)


@pytest.mark.parametrize(
  "override,named",
  [
    ("--config.batch_sizee=3", "batch_sizee"),
    ("--config.batch_size=abc", "config.batch_size"),
    ("--config.optim.lrr=0.1", "lrr"),
  ],
)
def test_bad_override_fails_before_any_work(override, named, tmp_path):
  workdir = tmp_path / "never_created"
  proc = subprocess.run(
    [
      sys.executable,
      "-m",
      "vdp_jax.train",
      "--config=configs/mjx.py:poke_cube,runlocal",
      override,
      f"--workdir={workdir}",
    ],
    cwd=tu.ROOT,
    env=tu.child_env(str(tmp_path / "cache")),
    capture_output=True,
    check=False,
    text=True,
    timeout=120,
  )
  assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
  assert named in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
  assert not os.path.exists(workdir)


def test_libero_without_a_variant_is_spatial_and_says_so(capsys):
  c = _get("libero", None)
  assert c.name == "libero_spatial" and c.data.paths == ("data/rlds/libero_spatial",)
  assert "no suite given, training libero_spatial" in capsys.readouterr().err
  assert _get("libero", "object").name == "libero_object"  # the variants stay
  assert capsys.readouterr().err == ""
