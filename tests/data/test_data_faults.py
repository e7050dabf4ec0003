"""Bad data and damaged files: a non-finite value is refused by the writer, the reader and the
statistics with the dataset, episode, step and key; the statistics cache misses on a changed or
damaged dataset; a damaged shard names the dataset and the file; a killed writer's staging
directory is removed by the next write."""

import fcntl
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from vdp_jax import geometry
from vdp_jax.data import rlds, schema, transforms

from data_fixtures import TEXT_DIM, fake_embed, make_episode

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
BAD_EPISODE, BAD_STEP = 1, 3


def _episodes(n=3, depth=False):
  return [make_episode(seed=i, num_steps=6 + i, depth=depth) for i in range(n)]


def _poison(episode, key, index):
  """Sets one entry of ``key`` (a ``steps/...`` path) of ``episode`` to NaN; index[0] is the step."""
  steps = episode["steps"]
  if key == "steps/language_embedding":  # given by the source instead of computed by the writer
    vector = fake_embed([steps["language_instruction"]])[0]
    steps["language_embedding"] = np.broadcast_to(vector, (len(steps["action"]), TEXT_DIM))
  node, parts = steps, key.split("/")[1:]
  for part in parts[:-1]:
    node = node[part]
  array = np.array(node[parts[-1]])
  array[index] = np.nan
  node[parts[-1]] = array


# (key, index of the NaN): one step's state, action, camera matrix, depth pixel or text embedding.
NAN_CASES = [
  ("steps/observation/state", (BAD_STEP, 5)),
  ("steps/action", (BAD_STEP, 2)),
  ("steps/observation/intrinsics_front", (BAD_STEP, 0, 2)),
  ("steps/observation/extrinsics_wrist", (BAD_STEP, 1, 3)),
  ("steps/observation/depth_front", (BAD_STEP, 4, 7)),
  ("steps/language_embedding", (BAD_STEP, 0)),
]


def _names_it(message, dataset, key):
  assert str(dataset) in message, message
  assert f"episode {BAD_EPISODE} (synthetic_{BAD_EPISODE}.hdf5)" in message, message
  assert f"key '{key}'" in message and f"(step {BAD_STEP})" in message and "nan" in message, message


@pytest.mark.parametrize("key,index", NAN_CASES)
def test_writer_refuses_a_nan_naming_dataset_episode_step_and_key(tmp_path, key, index):
  episodes = _episodes(depth=True)
  _poison(episodes[BAD_EPISODE], key, index)
  dst = tmp_path / "ds"
  with pytest.raises(schema.SchemaError) as error:
    rlds.write_episodes(iter(episodes), dst, "toy", embed_fn=fake_embed)
  _names_it(str(error.value), dst, key)
  assert os.listdir(tmp_path) == []  # nothing staged is left, no lock file either


def _write_unchecked(monkeypatch, episodes, dst, **kwargs):
  """Writes as a writer without the finite checks did (datasets made before them, or elsewhere)."""
  with monkeypatch.context() as patch:
    patch.setattr(schema, "check_finite", lambda *args, **kw: None)
    patch.setattr(geometry, "check_camera", lambda *args, **kw: None)
    rlds.write_episodes(episodes, dst, "toy", embed_fn=fake_embed, **kwargs)


@pytest.mark.parametrize("key,index", NAN_CASES)
def test_reader_and_statistics_refuse_a_nan_in_an_old_dataset(tmp_path, monkeypatch, key, index):
  episodes = _episodes(depth=True)
  _poison(episodes[BAD_EPISODE], key, index)
  dst = tmp_path / "ds"
  _write_unchecked(monkeypatch, episodes, dst)
  dataset = rlds.RLDSDataset(dst)
  dataset.raw(0)  # the good episodes still read
  with pytest.raises(schema.SchemaError) as error:
    dataset.raw(BAD_EPISODE)
  _names_it(str(error.value), dst, key)
  assert "convert or collect the dataset again" in str(error.value)
  with pytest.raises(schema.SchemaError, match=re.escape(f"key '{key}'")):
    list(rlds.read_episodes(dst))
  with pytest.raises(schema.SchemaError) as error:
    transforms.compute_norm_stats(dataset, cache_dir=tmp_path / "cache")
  _names_it(str(error.value), dst, key)
  assert not (tmp_path / "cache").exists()  # no statistics cached


@pytest.mark.parametrize("key", ["steps/action", "steps/observation/state"])
def test_statistics_refuse_a_nan_from_any_source(tmp_path, key):
  """A dataset object other than RLDSDataset (no reader check): the statistics check themselves."""
  episodes = _episodes()
  _poison(episodes[BAD_EPISODE], key, (BAD_STEP, 1))

  class InMemory:
    path = "in-memory dataset"
    dataset_hash = "0" * 64

    def __len__(self):
      return len(episodes)

    def raw(self, index):
      return episodes[index]

  with pytest.raises(schema.SchemaError) as error:
    transforms.compute_norm_stats(InMemory(), cache_dir=tmp_path / "cache")
  _names_it(str(error.value), "in-memory dataset", key)
  assert "statistics would be NaN" in str(error.value)


def test_cached_nan_statistics_are_computed_again(tmp_path, caplog):
  rlds.write_episodes(_episodes(), tmp_path / "ds", "toy", embed_fn=fake_embed)
  dataset = rlds.RLDSDataset(tmp_path / "ds")
  good = transforms.compute_norm_stats(dataset, cache_dir=tmp_path / "cache")
  (cached,) = (tmp_path / "cache").iterdir()
  bad = json.loads(cached.read_text())
  bad["state"]["min"][5] = float("nan")  # what an earlier version cached for a NaN dataset
  cached.write_text(json.dumps(bad))
  with caplog.at_level(logging.WARNING):
    assert transforms.compute_norm_stats(dataset, cache_dir=tmp_path / "cache") == good
  assert "computing the statistics again" in caplog.text and "state/min" in caplog.text
  cached.write_text("{truncated")
  assert transforms.compute_norm_stats(dataset, cache_dir=tmp_path / "cache") == good
  with pytest.raises(ValueError, match=r"statistics 1 .*key 'state/min': non-finite"):
    transforms.merge_norm_stats([good, bad])


def _shards(path):
  return sorted(path / p for p in os.listdir(path) if "array_record" in p)


def test_statistics_cache_misses_on_same_size_content_and_on_damage(tmp_path):
  """A shard replaced by another of the same size (its mtime set back, as cp -p or rsync -t do)
  and a shard damaged in place both change the cache key; neither reuses the old statistics."""
  cache = tmp_path / "cache"
  rlds.write_episodes(_episodes(2), tmp_path / "a", "toy", embed_fn=fake_embed, episodes_per_shard=1)
  other = [make_episode(seed=10 + i, num_steps=6 + i) for i in range(2)]
  rlds.write_episodes(other, tmp_path / "b", "toy", embed_fn=fake_embed, episodes_per_shard=1)
  first = transforms.compute_norm_stats(rlds.RLDSDataset(tmp_path / "a"), cache)
  key = rlds.RLDSDataset(tmp_path / "a").fingerprint()
  assert rlds.RLDSDataset(tmp_path / "a").fingerprint() == key  # stable while nothing changes

  target, source = _shards(tmp_path / "a")[0], _shards(tmp_path / "b")[0]
  assert os.path.getsize(target) == os.path.getsize(source)  # array_record pads to 64 KiB blocks
  before = os.stat(target)
  shutil.copyfile(source, target)
  os.utime(target, ns=(before.st_atime_ns, before.st_mtime_ns))
  assert os.stat(target).st_size == before.st_size and os.stat(target).st_mtime_ns == before.st_mtime_ns
  dataset = rlds.RLDSDataset(tmp_path / "a")
  assert dataset.dataset_hash == first["dataset_hash"]  # the writer's hash is stale: not the key
  assert dataset.fingerprint() != key
  changed = transforms.compute_norm_stats(dataset, cache)
  episodes = [other[0], _episodes(2)[1]]
  actions = np.concatenate([e["steps"]["action"] for e in episodes])
  np.testing.assert_allclose(changed["action"]["min"], actions.min(0), rtol=1e-6)
  assert changed != first

  # Damage in place (bytes in the middle flipped, same size, mtime set back): a miss, then the
  # read names the shard.
  key = dataset.fingerprint()
  target = _shards(tmp_path / "a")[1]
  before = os.stat(target)
  data = bytearray(target.read_bytes())
  data[1000:1100] = bytes(b ^ 0xFF for b in data[1000:1100])
  target.write_bytes(bytes(data))
  os.utime(target, ns=(before.st_atime_ns, before.st_mtime_ns))
  damaged = rlds.RLDSDataset(tmp_path / "a")  # opens: the damage is inside a record
  assert damaged.fingerprint() != key
  with pytest.raises(rlds.DatasetError, match=re.escape(f"shard file {target.name}")):
    transforms.compute_norm_stats(damaged, cache)


@pytest.mark.parametrize("damage", ["truncated", "missing", "flipped"])
def test_damaged_shard_names_dataset_and_file(tmp_path, damage):
  dst = tmp_path / "ds"
  rlds.write_episodes(_episodes(4), dst, "toy", embed_fn=fake_embed, episodes_per_shard=2)
  shard = _shards(dst)[1]
  data = shard.read_bytes()
  if damage == "truncated":
    shard.write_bytes(data[: len(data) // 2])  # a copy or a download cut short
  elif damage == "missing":
    shard.unlink()
  else:
    shard.write_bytes(data[:1000] + bytes(b ^ 0xFF for b in data[1000:1100]) + data[1100:])
  with pytest.raises(rlds.DatasetError) as error:
    dataset = rlds.RLDSDataset(dst)
    for index in range(len(dataset)):
      dataset.raw(index)
  message = str(error.value)
  assert message.startswith(f"{dst}: shard file {shard.name}"), message
  assert ("is missing" if damage == "missing" else "is damaged or truncated") in message
  assert "convert or collect the dataset again" in message and "\n" not in message


def test_truncated_tfrecord_shard_names_dataset_and_file(tmp_path):
  """The TFRecord path (datasets built elsewhere): the same error."""
  dst = tmp_path / "ds"
  rlds.write_episodes(_episodes(2), dst, "toy", embed_fn=fake_embed)
  dataset = rlds.RLDSDataset(dst)
  records = [dataset._source[i] for i in range(len(dataset))]
  info_path = dst / "dataset_info.json"
  info = json.loads(info_path.read_text())
  info["fileFormat"] = "tfrecord"
  info_path.write_text(json.dumps(info))
  for shard in _shards(dst):
    shard.unlink()
  name = "toy-train.tfrecord-00000-of-00001"
  rlds.write_tfrecord(dst / name, records)
  assert len(rlds.RLDSDataset(dst)) == 2
  (dst / name).write_bytes((dst / name).read_bytes()[:-10])
  expected = re.escape(f"{dst}: shard file {name}") + ".*truncated TFRecord"
  with pytest.raises(rlds.DatasetError, match=expected):
    rlds.RLDSDataset(dst)


def _held_lock(path):
  fd = os.open(path, os.O_RDWR | os.O_CREAT)
  fcntl.flock(fd, fcntl.LOCK_EX)
  return fd


def test_next_write_removes_stale_staging_directories(tmp_path):
  dst = tmp_path / "ds"
  stale = tmp_path / ".ds.incomplete-0badc0de"  # a killed writer's: its lock is free
  (stale / "shard-00000.partial").parent.mkdir()
  (stale / "shard-00000.partial").write_bytes(b"x" * 100)
  (tmp_path / ".ds.writer-0badc0de.lock").touch()
  older = tmp_path / ".ds.incomplete-12345678"  # an older writer's (no lock at all)
  older.mkdir()
  live = tmp_path / ".ds.incomplete-aaaaaaaa"  # a writer running now holds its lock
  live.mkdir()
  fd = _held_lock(tmp_path / ".ds.writer-aaaaaaaa.lock")
  other = tmp_path / ".ds2.incomplete-0badc0de"  # another destination's
  other.mkdir()
  lines = []
  try:
    rlds.write_episodes(_episodes(1), dst, "toy", embed_fn=fake_embed, log_fn=lines.append)
    assert live.exists() and (tmp_path / ".ds.writer-aaaaaaaa.lock").exists()
  finally:
    os.close(fd)
  assert not stale.exists() and not older.exists() and other.exists()
  assert not (tmp_path / ".ds.writer-0badc0de.lock").exists()
  assert lines == [
    f"{dst}: removed 2 staging directories left by a writer that stopped "
    "(.ds.incomplete-0badc0de, .ds.incomplete-12345678)"
  ]


def test_replaced_dataset_left_by_a_stopped_overwrite(tmp_path):
  """``.old-*``: removed when the dataset is in place; kept, and said so, when it is the only copy."""
  dst = tmp_path / "ds"
  rlds.write_episodes(_episodes(1), dst, "toy", embed_fn=fake_embed)
  (tmp_path / ".ds.old-00000001").mkdir()
  lines = []
  rlds.write_episodes(_episodes(2), dst, "toy", embed_fn=fake_embed, overwrite=True, log_fn=lines.append)
  assert sorted(os.listdir(tmp_path)) == ["ds"] and "(.ds.old-00000001)" in lines[0]
  os.rename(dst, tmp_path / ".ds.old-00000002")  # stopped between the two renames of an overwrite
  lines.clear()
  assert rlds.remove_stale_staging(dst, lines.append) == []
  assert (tmp_path / ".ds.old-00000002").exists()
  assert len(lines) == 1 and "kept" in lines[0] and "rename it back to ds" in lines[0]


KILLED_WRITER = """
import sys, time
sys.path[:0] = sys.argv[2:]
from vdp_jax.data import rlds
from data_fixtures import fake_embed, make_episode

def episodes():
  yield make_episode(seed=0)
  yield make_episode(seed=1)
  print("writing", flush=True)
  time.sleep(600)  # killed here, with one shard open in the staging directory

rlds.write_episodes(episodes(), sys.argv[1], "toy", embed_fn=fake_embed, episodes_per_shard=1)
"""


def test_sigkill_mid_write_then_the_next_write_cleans_up(tmp_path):
  dst = tmp_path / "killed"
  proc = subprocess.Popen(
    [sys.executable, "-c", KILLED_WRITER, str(dst), ROOT, HERE],
    stdout=subprocess.PIPE,
    text=True,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
  )
  try:
    assert proc.stdout.readline().strip() == "writing"
    staged = [p for p in os.listdir(tmp_path) if p.startswith(".killed.incomplete-")]
    assert len(staged) == 1 and os.listdir(tmp_path / staged[0])
    # While the writer runs, another write leaves its staging directory alone.
    rlds.write_episodes(_episodes(1), tmp_path / "elsewhere", "toy", embed_fn=fake_embed)
    assert rlds.remove_stale_staging(dst, print) == [] and (tmp_path / staged[0]).exists()
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
  time.sleep(0.1)
  assert not dst.exists() and (tmp_path / staged[0]).exists()  # what SIGKILL leaves
  lines = []
  rlds.write_episodes(_episodes(1), dst, "toy", embed_fn=fake_embed, log_fn=lines.append)
  assert sorted(os.listdir(tmp_path)) == ["elsewhere", "killed"]
  assert lines == [f"{dst}: removed 1 staging directory left by a writer that stopped ({staged[0]})"]
