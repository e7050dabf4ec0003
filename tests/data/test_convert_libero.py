"""LIBERO HDF5 converter: the recorded end effector projects onto the marker drawn at its true
projection (both cameras, upright images), XML camera reading, no-op / failed-demo filtering,
and bad input."""

import os

import h5py
import numpy as np
import pytest

from vdp_jax import workspaces
from vdp_jax.convert import common, libero
from vdp_jax.data import rlds, schema

from data_fixtures import fake_embed
from libero_fixture import (
  OFFSET,
  assert_eef_on_markers,
  SCENE_POS,
  agentview_world_to_opencv,
  make_demo,
  scene_xml,
  write_libero_hdf5,
)


def test_reads_documented_cameras_from_scene_xml():
  for scene in SCENE_POS:
    cameras = libero.scene_cameras(scene_xml(scene), "test.hdf5")
    np.testing.assert_allclose(cameras["agentview_extrinsics"], agentview_world_to_opencv(scene), atol=1e-6)
    assert cameras["agentview_fovy"] == 45.0 and cameras["eye_in_hand_fovy"] == 75.0
    np.testing.assert_allclose(cameras["eye_in_hand_offset"], OFFSET, atol=1e-5)
    np.testing.assert_allclose(
      libero.agentview_camera_to_world(scene),
      np.linalg.inv(agentview_world_to_opencv(scene)) @ np.diag([1, -1, -1, 1]),
      atol=1e-6,
    )
  np.testing.assert_allclose(libero.EYE_IN_HAND_OFFSET, OFFSET)
  with pytest.raises(common.ConversionError, match="no camera 'agentview'"):
    libero.scene_cameras(scene_xml().replace('name="agentview"', 'name="other"'), "x.hdf5: data/demo_0")


def test_noop_rule_matches_openvla():
  actions = np.array(
    [
      [0, 0, 0, 0, 0, 0, -1],
      [1, 0, 0, 0, 0, 0, -1],
      [0, 0, 0, 0, 0, 0, -1],
      [0, 0, 0, 0, 0, 0, 1],
      [0, 0, 0, 0, 0, 5e-5, 1],
      [0, 0, 0, 0, 0, 0, -1],
    ],
    float,
  )
  # Step 0: small motion, no previous -> no-op. Step 3: gripper changes -> kept. Step 4: same
  # gripper as kept step 3 and tiny motion -> no-op. Step 5: gripper changes -> kept.
  np.testing.assert_array_equal(common.noop_mask(actions), [True, False, True, False, True, False])


@pytest.fixture
def libero_file(tmp_path):
  demos = [
    make_demo(seed=0, noop_steps=(2, 3)),
    make_demo(seed=1, num_steps=8, noop_steps=(0,)),
    make_demo(seed=2, success=False),
  ]
  path = tmp_path / "put_the_bowl_on_the_plate_demo.hdf5"
  write_libero_hdf5(path, demos)
  return path, demos


def test_convert_stores_the_suite_bounds_unless_given(libero_file, tmp_path):
  path, _ = libero_file
  with h5py.File(path, "r+") as f:
    f["data"].attrs["bddl_file_name"] = "libero/bddl_files/libero_object/pick_up_the_ketchup.bddl"
  libero.convert(path, tmp_path / "suite", embed_fn=fake_embed, progress=False)
  for episode in rlds.read_episodes(tmp_path / "suite", decode_images=False):
    np.testing.assert_allclose(
      episode["episode_metadata"]["volume_bounds"], workspaces.LIBERO_SUITES["libero_object"], atol=1e-7
    )
  given = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
  libero.convert(path, tmp_path / "given", embed_fn=fake_embed, progress=False, volume_bounds=given)
  rlds.check_dataset_bounds([tmp_path / "given"], given)


def test_convert_projects_eef_onto_marker_and_filters(libero_file, tmp_path):
  path, demos = libero_file
  summary, stats = libero.convert(path, tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert stats.episodes_read == 3 and stats.episodes_dropped_failed == 1 and stats.episodes_written == 2
  assert stats.noop_steps_removed == 3 and stats.steps_written == 8 + 7
  dataset = rlds.RLDSDataset(tmp_path / "out")
  assert dataset.metadata["conversion"] == stats.as_dict()
  episodes = list(rlds.read_episodes(tmp_path / "out"))
  assert [len(e["steps"]["action"]) for e in episodes] == [8, 7]
  for episode, demo, keep in zip(episodes, demos, ([0, 1, 4, 5, 6, 7, 8, 9], list(range(1, 8)))):
    assert episode["steps"]["language_instruction"] == "put the bowl on the plate"
    np.testing.assert_allclose(episode["steps"]["action"], demo["actions"][keep], rtol=1e-6)
    np.testing.assert_allclose(
      episode["steps"]["observation"]["state"],
      np.concatenate([demo["ee_pos"], demo["ee_ori"], demo["gripper_states"]], 1)[keep],
      rtol=1e-6,
    )
    assert episode["episode_metadata"]["file_path"] == str(path)
    assert_eef_on_markers(episode, ("agentview", "wrist"))


def _corrupt(path, demo, key, fn):
  with h5py.File(path, "a") as f:
    if fn is None:
      del f[f"data/{demo}/{key}"]
    else:
      value = fn(f[f"data/{demo}/{key}"][()])
      del f[f"data/{demo}/{key}"]
      f[f"data/{demo}/{key}"] = value


def _with_nan(actions):
  actions = actions.copy()
  actions[4, 1] = np.nan
  return actions


@pytest.mark.parametrize(
  "key,fn,error,message",
  [
    ("obs/ee_pos", None, common.ConversionError, r"\.hdf5: data/demo_1/obs: missing key 'ee_pos'"),
    (
      "obs/agentview_rgb",
      lambda a: a[:, :16, :16],
      common.ConversionError,
      r"data/demo_1/obs: key 'agentview_rgb': image size \(16, 16\) differs",
    ),
    ("actions", _with_nan, schema.SchemaError, r"data/demo_1.*key 'steps/action': non-finite value"),
    (
      "obs/gripper_states",
      lambda a: a[:-2],
      common.ConversionError,
      r"data/demo_1/obs: key 'gripper_states': 6 steps",
    ),
  ],
)
def test_bad_input_names_file_demo_key_and_writes_nothing(libero_file, tmp_path, key, fn, error, message):
  path, _ = libero_file
  _corrupt(path, "demo_1", key, fn)
  with pytest.raises(error, match=message):
    libero.convert(path, tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert sorted(os.listdir(tmp_path)) == [path.name]


def test_truncated_file(libero_file, tmp_path):
  path, _ = libero_file
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 2])
  with pytest.raises(common.ConversionError, match=r"put_the_bowl_on_the_plate_demo\.hdf5: cannot"):
    libero.convert(path, tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert sorted(os.listdir(tmp_path)) == [path.name]


def test_cli(libero_file, tmp_path, capsys):
  from vdp_jax.convert import __main__ as cli

  path, _ = libero_file
  assert (
    cli.main(["libero", f"--src={path}", f"--dst={tmp_path / 'cli'}", "--no_progress"], embed_fn=fake_embed)
    == 0
  )
  out = capsys.readouterr().out
  assert "2/3 episodes written" in out and "1 failed demonstrations dropped" in out and "3/28 no-op" in out
  assert len(rlds.RLDSDataset(tmp_path / "cli")) == 2
  assert (
    cli.main(["libero", f"--src={path}", f"--dst={tmp_path / 'cli'}", "--no_progress"], embed_fn=fake_embed)
    == 2
  )
  assert "overwrite" in capsys.readouterr().err
