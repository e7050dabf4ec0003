"""RLDS writer/reader: round trip (also through TFDS's own reader), bad input, atomicity."""

import os

import numpy as np
import pytest

from vdp_jax.data import rlds, schema

from data_fixtures import TEXT_DIM, fake_embed, make_episode


def _episodes(n=3, **kwargs):
  return [make_episode(seed=i, num_steps=8 + i, instruction=f"task {i % 2}", **kwargs) for i in range(n)]


def test_round_trip(tmp_path):
  episodes = _episodes(3, depth=True)
  dst = tmp_path / "ds"
  summary = rlds.write_episodes(episodes, dst, "toy", embed_fn=fake_embed, episodes_per_shard=2)
  assert summary.num_episodes == 3 and summary.num_steps == 8 + 9 + 10
  assert summary.cameras == {"front": (32, 32), "wrist": (32, 32)}
  assert sorted(p for p in os.listdir(dst) if "array_record" in p) == [
    "toy-train.array_record-00000-of-00002",
    "toy-train.array_record-00001-of-00002",
  ]
  assert [p for p in os.listdir(tmp_path) if p != "ds"] == []  # no temp dir left
  read = list(rlds.read_episodes(dst))
  assert len(read) == 3
  for original, back in zip(episodes, read):
    o, b = original["steps"], back["steps"]
    for key in ("action", "reward", "discount", "is_first", "is_last", "is_terminal"):
      np.testing.assert_array_equal(b[key], o[key])
    for key, value in o["observation"].items():
      if key.startswith("image_"):
        assert b["observation"][key].shape == value.shape and b["observation"][key].dtype == np.uint8
        assert np.abs(b["observation"][key].astype(int) - value).mean() < 2.0  # JPEG q95
      else:
        np.testing.assert_array_equal(b["observation"][key], value)
    assert b["language_instruction"] == o["language_instruction"]
    expected = np.broadcast_to(fake_embed([o["language_instruction"]])[0], (len(o["action"]), TEXT_DIM))
    np.testing.assert_array_equal(b["language_embedding"], expected)
    assert back["episode_metadata"]["file_path"] == original["episode_metadata"]["file_path"]
    assert back["episode_metadata"]["success"] is True or back["episode_metadata"]["success"] == True  # noqa: E712
    np.testing.assert_array_equal(
      back["episode_metadata"]["volume_bounds"], original["episode_metadata"]["volume_bounds"]
    )
  dataset = rlds.RLDSDataset(dst)
  assert dataset.cameras == ["front", "wrist"] and dataset.dataset_hash == summary.dataset_hash
  assert dataset.metadata["num_steps"] == 27


def test_tfds_reads_it_without_tensorflow(tmp_path):
  import sys
  import tensorflow_datasets as tfds

  rlds.write_episodes(_episodes(2), tmp_path / "ds", "toy", embed_fn=fake_embed)
  source = tfds.builder_from_directory(str(tmp_path / "ds")).as_data_source(split="train")
  assert len(source) == 2
  episode = source[1]
  step = episode["steps"][3]
  assert step["observation"]["image_front"].shape == (32, 32, 3)
  np.testing.assert_array_equal(step["action"], make_episode(seed=1, num_steps=9)["steps"]["action"][3])
  assert episode["episode_metadata"]["file_path"] == b"synthetic_1.hdf5"
  assert "tensorflow" not in sys.modules


def test_tfrecord_framing_round_trip(tmp_path):
  records = [b"", b"abc", os.urandom(1000)]
  rlds.write_tfrecord(tmp_path / "f.tfrecord", records)
  reader = rlds.TFRecordFile(tmp_path / "f.tfrecord")
  assert [reader[i] for i in range(len(reader))] == records
  # Known CRC-32C check value ("123456789" -> 0xE3069283).
  assert rlds._crc32c(b"123456789") == 0xE3069283
  with open(tmp_path / "f.tfrecord", "rb") as f:
    data = f.read()
  with open(tmp_path / "cut.tfrecord", "wb") as f:
    f.write(data[:-5])
  with pytest.raises(ValueError, match="truncated TFRecord record"):
    rlds.TFRecordFile(tmp_path / "cut.tfrecord")


def _break(episode, path, value):
  node = episode
  parts = path.split("/")
  for part in parts[:-1]:
    node = node[part]
  if value is None:
    del node[parts[-1]]
  else:
    node[parts[-1]] = value(node[parts[-1]]) if callable(value) else value
  return episode


def _nan_at(index):
  def apply(array):
    array = np.array(array)
    array[index] = np.nan
    return array

  return apply


def _bad_rotation(extrinsics):
  extrinsics = np.array(extrinsics)
  extrinsics[:, 0, :3] *= -1  # mirrored camera: det -1
  return extrinsics


@pytest.mark.parametrize(
  "path,value,message",
  [
    (
      "steps/observation/state",
      None,
      r"episode 1 \(synthetic_1.hdf5\): missing key 'steps/observation/state'",
    ),
    (
      "steps/observation/image_front",
      lambda a: a[..., :2],
      r"key 'steps/observation/image_front': expected shape \(9, \*, \*, 3\)",
    ),
    ("steps/action", _nan_at((3, 2)), r"key 'steps/action': non-finite value at index \(3, 2\) \(step 3\)"),
    ("steps/reward", lambda a: a[:-1], r"key 'steps/reward': expected shape \(9,\)"),
    ("steps/observation/extrinsics_wrist", _bad_rotation, r"camera 'wrist'.*det R = \+1"),
    (
      "steps/observation/intrinsics_front",
      lambda a: a[:, :2],
      r"intrinsics_front': expected shape \(9, 3, 3\)",
    ),
    ("episode_metadata/volume_bounds", None, r"missing key 'episode_metadata/volume_bounds'"),
    (
      "steps/observation/image_wrist",
      lambda a: a[:, :16, :16],
      r"layout differs from episode 0: key 'steps/observation/image_wrist': expected \(H, W\) = \(32, 32\), got \(16, 16\)",
    ),
  ],
)
def test_bad_input_names_episode_and_key_and_leaves_nothing(tmp_path, path, value, message):
  episodes = _episodes(3)
  _break(episodes[1], path, value)
  with pytest.raises(schema.SchemaError, match=message):
    rlds.write_episodes(iter(episodes), tmp_path / "ds", "toy", embed_fn=fake_embed)
  assert os.listdir(tmp_path) == []


def test_crash_mid_write_leaves_old_dataset_untouched(tmp_path):
  dst = tmp_path / "ds"
  rlds.write_episodes(_episodes(1), dst, "toy", embed_fn=fake_embed)
  before = sorted(os.listdir(dst))

  def crashing():
    yield make_episode(seed=5)
    raise RuntimeError("simulated crash")

  with pytest.raises(RuntimeError, match="simulated crash"):
    rlds.write_episodes(crashing(), dst, "toy", embed_fn=fake_embed, overwrite=True)
  assert os.listdir(tmp_path) == ["ds"] and sorted(os.listdir(dst)) == before
  with pytest.raises(FileExistsError, match="overwrite=True"):
    rlds.write_episodes(_episodes(1), dst, "toy", embed_fn=fake_embed)
  rlds.write_episodes(_episodes(2), dst, "toy", embed_fn=fake_embed, overwrite=True)
  assert len(rlds.RLDSDataset(dst)) == 2 and os.listdir(tmp_path) == ["ds"]


def test_no_episodes_and_bad_embedding(tmp_path):
  with pytest.raises(ValueError, match="no episodes"):
    rlds.write_episodes([], tmp_path / "ds", "toy", embed_fn=fake_embed)
  with pytest.raises(schema.SchemaError, match=r"embed_fn.*\(1, D\)"):
    rlds.write_episodes(_episodes(1), tmp_path / "ds", "toy", embed_fn=lambda t: np.zeros(4))
  assert os.listdir(tmp_path) == []
