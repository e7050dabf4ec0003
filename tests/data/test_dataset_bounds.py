"""Volume bounds: the task/suite table (vdp_jax.workspaces) and the check of a dataset's stored
bounds against the configured ones (rlds.check_dataset_bounds)."""

import json
import os
import re

import numpy as np
import pytest

from vdp_jax import workspaces
from vdp_jax.data import rlds

from data_fixtures import fake_embed, make_episode

STORED = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))  # make_episode's episode_metadata/volume_bounds


def _write(path, episodes):
  rlds.write_episodes(episodes, path, "toy", embed_fn=fake_embed)
  return path


def _drop_bounds_from_metadata_json(path):
  """Makes a dataset look written elsewhere: no bounds in metadata.json, only in the records."""
  metadata_path = os.path.join(path, "metadata.json")
  with open(metadata_path, encoding="utf-8") as f:
    metadata = json.load(f)
  del metadata["volume_bounds"]
  with open(metadata_path, "w", encoding="utf-8") as f:
    json.dump(metadata, f)


def test_writer_records_distinct_bounds_in_metadata_json(tmp_path):
  other = make_episode(seed=2)
  other["episode_metadata"]["volume_bounds"] = np.array([[-0.4, -0.5, 0.0], [0.5, 0.5, 1.0]], np.float32)
  dataset = rlds.RLDSDataset(_write(tmp_path / "ds", [make_episode(seed=0), make_episode(seed=1), other]))
  found = dataset.volume_bounds()
  assert len(found) == 2
  np.testing.assert_allclose(found[0][0], STORED, atol=1e-7)
  np.testing.assert_allclose(found[1][0], [[-0.4, -0.5, 0.0], [0.5, 0.5, 1.0]], atol=1e-7)


def test_matching_bounds_pass_for_paths_and_datasets(tmp_path):
  path = _write(tmp_path / "ds", [make_episode(seed=0), make_episode(seed=1)])
  rlds.check_dataset_bounds([path], STORED)  # float64 config vs float32 storage
  rlds.check_dataset_bounds([rlds.RLDSDataset(path)], np.asarray(STORED))
  _drop_bounds_from_metadata_json(path)
  rlds.check_dataset_bounds([str(path)], STORED)


def test_differing_bounds_name_path_values_and_coordinates(tmp_path):
  good = _write(tmp_path / "good", [make_episode(seed=0)])
  bad = _write(tmp_path / "bad", [make_episode(seed=1)])
  configured = ((-0.5, -0.4, 0.0), (0.5, 0.5, 0.9))  # ymin and zmax differ
  with pytest.raises(ValueError) as info:
    rlds.check_dataset_bounds([bad, good], configured)
  message = str(info.value)
  assert message.startswith(f"{bad}: stored episode_metadata/volume_bounds ")
  assert "((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))" in message  # stored
  assert "config.model.volume.bounds ((-0.5, -0.4, 0.0), (0.5, 0.5, 0.9))" in message
  assert "at ymin -0.5 vs -0.4, zmax 1 vs 0.9 (stored vs configured)" in message
  assert not re.search(r"[xz]min|[xy]max", message.split(" at ")[1])  # equal coordinates not named


def test_records_are_read_when_metadata_json_has_no_bounds(tmp_path):
  other = make_episode(seed=3)
  other["episode_metadata"]["volume_bounds"] = np.array([[-0.5, -0.5, 0.0], [0.6, 0.5, 1.0]], np.float32)
  path = _write(tmp_path / "ds", [make_episode(seed=0), make_episode(seed=1), other])
  _drop_bounds_from_metadata_json(path)
  with pytest.raises(ValueError, match=re.escape(f"{path} episode 2: stored") + r".* at xmax 0\.6 vs 0\.5 "):
    rlds.check_dataset_bounds([path], STORED)


def test_bad_configured_bounds_raise():
  with pytest.raises(ValueError, match="bounds along z need zmin < zmax"):
    rlds.check_dataset_bounds([], ((0.0, 0.0, 1.0), (1.0, 1.0, 0.0)))


# --------------------------------------------------------------------------- workspaces


@pytest.mark.parametrize(
  "names, suite",
  [
    (("libero/bddl_files/libero_object/pick_up_the_ketchup.bddl",), "libero_object"),
    (("libero_spatial_no_noops",), "libero_spatial"),
    (("unknown.bddl", "/data/LIBERO/libero_10/KITCHEN_SCENE3_demo.hdf5"), "libero_10"),
    (("/data/libero_100/demo.hdf5",), None),  # libero_10 is matched as a whole name only
    (("/data/libero_90/demo.hdf5",), None),
  ],
)
def test_libero_suite_from_names(names, suite):
  assert workspaces.libero_suite(*names) == suite
  expected = workspaces.LIBERO_SUITES[suite] if suite else workspaces.LIBERO_TABLE
  assert workspaces.libero_bounds(*names) == expected


def test_maniskill_bounds_by_env_id():
  assert workspaces.maniskill_bounds("PokeCube-v1") == ((-0.25, -0.25, -0.02), (0.50, 0.25, 0.30))
  assert workspaces.maniskill_bounds("PickCube-v1") == workspaces.MANISKILL_TABLE


def test_every_box_is_valid_and_the_mjx_volume_holds_the_tcp_box():
  from vdp_jax import geometry

  boxes = [workspaces.MJX_TABLETOP, workspaces.MJX_TCP_BOX, workspaces.LIBERO_TABLE, workspaces.MANISKILL_TABLE]
  boxes += [*workspaces.LIBERO_SUITES.values(), *workspaces.MANISKILL_TASKS.values()]
  for box in boxes:
    geometry.check_bounds(box)
  lo, hi = np.asarray(workspaces.MJX_TABLETOP), np.asarray(workspaces.MJX_TCP_BOX)
  assert np.all(lo[0] <= hi[0]) and np.all(lo[1] >= hi[1]) and lo[0, 2] < 0.0  # table surface inside


def test_configs_read_their_bounds_from_workspaces():
  from configs import libero, maniskill, mjx

  for suite, spec in libero.SUITES.items():
    assert libero.get_config(suite).model.volume.bounds == workspaces.LIBERO_SUITES[spec["dataset"]]
  for task, spec in maniskill.TASKS.items():
    assert maniskill.get_config(task).model.volume.bounds == workspaces.MANISKILL_TASKS[spec["env_id"]]
  assert mjx.get_config("poke_cube").model.volume.bounds == workspaces.MJX_TABLETOP
