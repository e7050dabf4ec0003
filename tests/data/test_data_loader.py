"""Loader: shuffling, mixture weights, determinism across workers, multi-host slices, sharding
over 8 fake CPU devices (subprocess)."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vdp_jax.data import loader as loader_lib
from vdp_jax.data import rlds, transforms

from data_fixtures import fake_embed, make_episode

SAMPLE = transforms.SampleConfig(
  cameras=("front",),
  action_horizon=4,
  max_aux_points=2,
  frames=transforms.FrameConfig(image_hw=(24, 24), augment="shift", shift_pad=2),
)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
  root = tmp_path_factory.mktemp("loader")
  paths = []
  for d, (count, instruction) in enumerate([(3, "open the drawer"), (2, "close the drawer")]):
    episodes = [
      make_episode(seed=10 * d + i, num_steps=5 + i, instruction=instruction, cameras=("front",))
      for i in range(count)
    ]
    paths.append(str(root / f"ds{d}"))
    rlds.write_episodes(episodes, paths[-1], f"ds{d}", embed_fn=fake_embed)
  return paths


def _config(**kwargs):
  return loader_lib.LoaderConfig(**{"batch_size": 8, "sample": SAMPLE, "num_workers": 0, **kwargs})


def test_epoch_covers_every_step_once_and_mixture_weights(datasets):
  loader = loader_lib.Loader(datasets[0], _config(), process_index=0, process_count=1)
  specs = loader._global_specs()
  first = np.concatenate([next(specs) for _ in range(3)])[:18]  # one epoch: 5 + 6 + 7 steps
  pairs = sorted(map(tuple, first[:, 1:3].tolist()))
  assert pairs == [(e, t) for e, n in enumerate((5, 6, 7)) for t in range(n)]

  # Block shuffle: with one-episode windows the epoch visits episodes one at a time.
  windowed = loader_lib.Loader(
    datasets[0], _config(batch_size=6, shuffle_window_episodes=1), process_index=0, process_count=1
  )
  specs = windowed._global_specs()
  epoch = np.concatenate([next(specs) for _ in range(3)])  # 18 rows = one epoch
  runs = [int(e) for i, e in enumerate(epoch[:, 1]) if i == 0 or e != epoch[i - 1, 1]]
  assert sorted(runs) == [0, 1, 2]
  assert sorted(map(tuple, epoch[:, 1:3].tolist())) == pairs

  mix = loader_lib.Loader(datasets, _config(batch_size=64), weights=[3, 1], process_index=0, process_count=1)
  specs = mix._global_specs()
  chosen = np.concatenate([next(specs)[:, 0] for _ in range(20)])
  assert abs((chosen == 0).mean() - 0.75) < 0.04  # 1280 draws: std 0.012


def test_batches_shapes_and_determinism_across_workers(datasets):
  reference = loader_lib.Loader(datasets, _config(), process_index=0, process_count=1)
  threaded = loader_lib.Loader(
    datasets, _config(num_workers=2, prefetch_batches=2), process_index=0, process_count=1
  )
  it_ref, it_thr = iter(reference), iter(threaded)
  for _ in range(2):
    a, b = next(it_ref), next(it_thr)
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)
  it_thr.close()
  assert a["images"].shape == (8, 2, 1, 24, 24, 3) and a["images"].dtype == np.uint8
  assert a["intrinsics"].shape == (8, 2, 1, 3, 3) and a["extrinsics"].shape == (8, 2, 1, 4, 4)
  assert a["state"].shape == (8, 2, 8) and a["language_embedding"].shape == (8, 16)
  assert a["actions"].shape == (8, 4, 7) and a["action_pad_mask"].shape == (8, 4)
  assert a["aux_points"].shape == (8, 2, 3) and a["aux_points_valid"].dtype == bool
  # Every row carries the embedding of its dataset's instruction.
  allowed = fake_embed(["open the drawer", "close the drawer"])
  assert all(np.any(np.all(row == allowed, axis=1)) for row in a["language_embedding"])


def test_start_batch_resumes_the_stream_exactly(datasets):
  """A resumed run (start_batch = its step) sees the batches an uninterrupted one sees next,
  across an epoch boundary of the smaller dataset (augmentation seeds included)."""
  whole = iter(loader_lib.Loader(datasets, _config(augment=True), process_index=0, process_count=1))
  expected = [next(whole) for _ in range(7)][5:]
  resumed = iter(
    loader_lib.Loader(datasets, _config(augment=True), process_index=0, process_count=1, start_batch=5)
  )
  for want in expected:
    got = next(resumed)
    for key in want:
      np.testing.assert_array_equal(got[key], want[key], err_msg=key)
  with pytest.raises(ValueError, match="start_batch must be >= 0"):
    loader_lib.Loader(datasets, _config(), process_index=0, process_count=1, start_batch=-1)


def test_hosts_load_disjoint_halves_of_the_global_batch(datasets):
  whole = next(iter(loader_lib.Loader(datasets, _config(), process_index=0, process_count=1)))
  halves = [
    next(iter(loader_lib.Loader(datasets, _config(), process_index=p, process_count=2))) for p in range(2)
  ]
  for key in whole:
    np.testing.assert_array_equal(np.concatenate([h[key] for h in halves]), whole[key], err_msg=key)
  with pytest.raises(ValueError, match=r"has cameras \['front'\], not \['side'\]"):
    loader_lib.Loader(
      datasets, _config(sample=transforms.SampleConfig(cameras=("side",))), process_index=0, process_count=1
    )
  with pytest.raises(ValueError, match="divisible by the process count"):
    loader_lib.Loader(datasets, _config(batch_size=7), process_index=0, process_count=2)


def test_process_workers_match_threads(datasets):
  config = _config(num_workers=1, worker_type="process", prefetch_batches=1, batch_size=4)
  it = iter(loader_lib.Loader(datasets[1], config, process_index=0, process_count=1))
  batch = next(it)
  it.close()
  assert not [f for f in os.listdir("/dev/shm") if f.startswith(f"vdp_loader_{os.getpid()}_")]
  reference = next(
    iter(loader_lib.Loader(datasets[1], _config(batch_size=4), process_index=0, process_count=1))
  )
  for key in batch:
    np.testing.assert_array_equal(batch[key], reference[key], err_msg=key)


def test_norm_stats_of_mixture(datasets, tmp_path):
  loader = loader_lib.Loader(datasets, _config(), process_index=0, process_count=1)
  stats = loader.norm_stats(cache_dir=tmp_path)
  actions = np.concatenate([e["steps"]["action"] for p in datasets for e in rlds.read_episodes(p)])
  np.testing.assert_allclose(stats["action"]["max"], actions.max(0), rtol=1e-6)
  assert stats["num_steps"] == 18 + 11


def test_sharded_over_8_devices(datasets):
  script = textwrap.dedent(f"""
      import numpy as np, jax
      from jax.sharding import Mesh
      from vdp_jax.data import loader as loader_lib, transforms
      sample = transforms.SampleConfig(cameras=("front",), action_horizon=4, max_aux_points=2,
                                       frames=transforms.FrameConfig(image_hw=(24, 24)))
      config = loader_lib.LoaderConfig(batch_size=16, sample=sample, num_workers=1)
      mesh = Mesh(np.array(jax.devices()).reshape(4, 2), ("data", "model"))
      assert len(jax.devices()) == 8
      it = iter(loader_lib.Loader({datasets!r}, config, mesh=mesh))
      batch = next(it)
      reference = next(iter(loader_lib.Loader({datasets!r}, config)))
      for key, value in batch.items():
        assert isinstance(value, jax.Array) and value.shape == reference[key].shape, key
        assert value.sharding.spec[0] == "data", value.sharding
        for shard in value.addressable_shards:
          np.testing.assert_array_equal(np.asarray(shard.data), reference[key][shard.index], err_msg=key)
        assert len({{s.index[0] for s in value.addressable_shards}}) == 4
      it.close()
      print("OK")
  """)
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
  result = subprocess.run(
    [sys.executable, "-c", script],
    env=env,
    capture_output=True,
    text=True,
    timeout=120,
    cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))),
  )
  assert result.returncode == 0 and "OK" in result.stdout, result.stderr[-3000:]
