"""OpenVLA LIBERO RLDS (TFRecord) converter: written here in OpenVLA's layout without
TensorFlow, converted, and the end effector projects onto its marker in the un-mirrored images."""

import io
import os

import numpy as np
import pytest

from vdp_jax import workspaces
from vdp_jax.convert import common, openvla_rlds
from vdp_jax.data import rlds

from data_fixtures import fake_embed
from libero_fixture import assert_eef_on_markers, make_demo


def _jpeg(image):
  from PIL import Image

  buffer = io.BytesIO()
  Image.fromarray(image).save(buffer, format="JPEG", quality=95, subsampling=0)
  return buffer.getvalue()


def write_openvla_libero(directory, demos, name="libero_spatial_no_noops", without=None):
  """OpenVLA's LIBERO RLDS layout (its rlds_dataset_builder features), TFRecord shards;
  ``without`` leaves one observation key out (bad-input test)."""
  import tensorflow_datasets as tfds
  from tensorflow_datasets.core import example_serializer, naming, splits

  hw = demos[0]["agentview_upright"].shape[1:3]
  observation_features = {
    "image": tfds.features.Image(shape=hw + (3,), dtype=np.uint8, encoding_format="jpeg"),
    "wrist_image": tfds.features.Image(shape=hw + (3,), dtype=np.uint8, encoding_format="jpeg"),
    "state": tfds.features.Tensor(shape=(8,), dtype=np.float32),
    "joint_state": tfds.features.Tensor(shape=(7,), dtype=np.float32),
  }
  observation_features.pop(without, None)
  features = tfds.features.FeaturesDict(
    {
      "steps": tfds.features.Dataset(
        {
          "observation": tfds.features.FeaturesDict(observation_features),
          "action": tfds.features.Tensor(shape=(7,), dtype=np.float32),
          "discount": tfds.features.Scalar(dtype=np.float32),
          "reward": tfds.features.Scalar(dtype=np.float32),
          "is_first": tfds.features.Scalar(dtype=np.bool_),
          "is_last": tfds.features.Scalar(dtype=np.bool_),
          "is_terminal": tfds.features.Scalar(dtype=np.bool_),
          "language_instruction": tfds.features.Text(),
        }
      ),
      "episode_metadata": tfds.features.FeaturesDict({"file_path": tfds.features.Text()}),
    }
  )
  serializer = example_serializer.ExampleSerializer(features.get_serialized_info())
  records = []
  for demo in demos:
    T = len(demo["actions"])
    last = np.arange(T) == T - 1
    example = {
      "steps": {
        # OpenVLA: robosuite's upside-down frame [::-1, ::-1] = upright mirrored left-right.
        "observation": {
          "image": [_jpeg(im[:, ::-1]) for im in demo["agentview_upright"]],
          "wrist_image": [_jpeg(im[:, ::-1]) for im in demo["wrist_upright"]],
          "state": np.concatenate([demo["ee_pos"], demo["ee_ori"], demo["gripper_states"]], 1).astype(
            np.float32
          ),
          "joint_state": np.zeros((T, 7), np.float32),
        },
        "action": demo["actions"].astype(np.float32),
        "discount": np.ones(T, np.float32),
        "reward": last.astype(np.float32),
        "is_first": np.arange(T) == 0,
        "is_last": last,
        "is_terminal": last,
        "language_instruction": ["put the bowl on the plate"] * T,
      },
      "episode_metadata": {"file_path": "/data/libero_spatial/put_the_bowl_on_the_plate_demo.hdf5"},
    }
    example["steps"]["observation"].pop(without, None)
    records.append(serializer.serialize_example(features.encode_example(example)))
  os.makedirs(directory)
  template = naming.ShardedFileTemplate(
    data_dir=directory,
    template="{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
    dataset_name=name,
    split="train",
    filetype_suffix="tfrecord",
  )
  paths = template.sharded_filepaths(2)
  rlds.write_tfrecord(paths[0], records[:1])
  rlds.write_tfrecord(paths[1], records[1:])
  split = splits.SplitInfo(
    name="train",
    shard_lengths=[1, len(records) - 1],
    num_bytes=sum(os.path.getsize(p) for p in paths),
    filename_template=template,
  )
  tfds.folder_dataset.write_metadata(
    data_dir=directory,
    features=features,
    split_infos=[split],
    filename_template=template,
    version="1.0.0",
    check_data=False,
  )


def test_convert_unmirrors_and_projects_eef_onto_marker(tmp_path):
  demos = [make_demo(seed=3), make_demo(seed=4, num_steps=7)]
  src = tmp_path / "libero_spatial_no_noops" / "1.0.0"
  write_openvla_libero(str(src), demos)
  summary, stats = openvla_rlds.convert(
    tmp_path / "libero_spatial_no_noops", tmp_path / "out", embed_fn=fake_embed, progress=False
  )
  assert stats.episodes_written == 2 and summary.num_steps == 17
  rlds.check_dataset_bounds([tmp_path / "out"], workspaces.LIBERO_SUITES["libero_spatial"])
  episodes = list(rlds.read_episodes(tmp_path / "out"))
  for episode, demo in zip(episodes, demos):
    np.testing.assert_allclose(episode["steps"]["action"], demo["actions"], rtol=1e-6)
    assert episode["episode_metadata"]["scene"] == "table"
    assert_eef_on_markers(episode, ("agentview", "wrist"))
    # Un-mirrored: the marker is where the upright robosuite frame has it.
    assert (
      np.abs(
        episode["steps"]["observation"]["image_agentview"].astype(int) - demo["agentview_upright"]
      ).mean()
      < 6
    )


def test_scene_types_from_file_names():
  assert (
    openvla_rlds.scene_for("libero_10_no_noops", "/x/LIVING_ROOM_SCENE2_put_both_demo.hdf5") == "living_room"
  )
  assert openvla_rlds.scene_for("libero_10_no_noops", "/x/STUDY_SCENE1_pick_up_the_book_demo.hdf5") == "study"
  assert openvla_rlds.scene_for("libero_10_no_noops", "/x/KITCHEN_SCENE3_turn_on_demo.hdf5") == "table"
  assert openvla_rlds.scene_for("libero_object_no_noops", "/x/pick_up_the_ketchup_demo.hdf5") == "floor"
  assert openvla_rlds.scene_for("libero_goal_no_noops", "/x/open_the_drawer_demo.hdf5") == "table"


def test_truncated_shard_and_wrong_directory(tmp_path):
  demos = [make_demo(seed=3, num_steps=5), make_demo(seed=4, num_steps=5)]
  src = tmp_path / "src"
  write_openvla_libero(str(src), demos)
  shard = sorted(p for p in os.listdir(src) if "tfrecord" in p)[1]
  data = (src / shard).read_bytes()
  (src / shard).write_bytes(data[:-100])
  with pytest.raises(common.ConversionError, match=r"truncated TFRecord record"):
    openvla_rlds.convert(src, tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert sorted(os.listdir(tmp_path)) == ["src"]
  with pytest.raises(common.ConversionError, match="not a TFDS dataset directory"):
    openvla_rlds.convert(tmp_path / "nothing", tmp_path / "out", embed_fn=fake_embed, progress=False)


def test_missing_key(tmp_path):
  write_openvla_libero(str(tmp_path / "src"), [make_demo(seed=3, num_steps=5)], without="wrist_image")
  with pytest.raises(
    common.ConversionError,
    match=r"episode 0 \(.*_demo\.hdf5\): missing key "
    r"'steps/observation/wrist_image'",
  ):
    openvla_rlds.convert(tmp_path / "src", tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert sorted(os.listdir(tmp_path)) == ["src"]
