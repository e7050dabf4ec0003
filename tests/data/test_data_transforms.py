"""Trajectory transforms (windows, aux points, normalization stats) and frame transforms
(resize / crop / shift keep projection exact)."""

import json

import numpy as np
import pytest

from vdp_jax import geometry
from vdp_jax.data import rlds, transforms

from data_fixtures import fake_embed, look_at, make_episode, pinhole


def test_window_indices_hand_computed():
  w = transforms.window_indices(5, obs_horizon=2, action_horizon=4)
  np.testing.assert_array_equal(w["obs_index"], [[0, 0], [0, 1], [1, 2], [2, 3], [3, 4]])
  np.testing.assert_array_equal(w["obs_pad_mask"][:, 0], [False, True, True, True, True])
  assert w["obs_pad_mask"][:, 1].all()
  np.testing.assert_array_equal(w["action_index"][2:], [[2, 3, 4, 4], [3, 4, 4, 4], [4, 4, 4, 4]])
  np.testing.assert_array_equal(w["action_pad_mask"][3], [True, True, False, False])
  assert w["action_pad_mask"][:2].all()
  with pytest.raises(ValueError, match="num_steps"):
    transforms.window_indices(0)


def test_aux_points_are_gripper_change_positions():
  episode = make_episode(num_steps=10, gripper_flips=(3, 7))
  state = episode["steps"]["observation"]["state"]
  points, valid = transforms.aux_points(state, max_points=4)
  np.testing.assert_array_equal(valid, [True, True, False, False])
  np.testing.assert_array_equal(points[:2], state[[3, 7], :3])
  np.testing.assert_array_equal(points[2:], 0.0)
  with pytest.raises(ValueError, match="num_points"):
    transforms.aux_points(state, max_points=1)
  none = make_episode(num_steps=6, gripper_flips=())
  assert not transforms.aux_points(none["steps"]["observation"]["state"])[1].any()


def test_norm_stats_match_numpy_and_are_cached(tmp_path):
  episodes = [make_episode(seed=i, num_steps=6 + i) for i in range(3)]
  rlds.write_episodes(episodes, tmp_path / "ds", "toy", embed_fn=fake_embed)
  dataset = rlds.RLDSDataset(tmp_path / "ds")
  stats = transforms.compute_norm_stats(dataset, cache_dir=tmp_path / "cache")
  actions = np.concatenate([e["steps"]["action"] for e in episodes])
  states = np.concatenate([e["steps"]["observation"]["state"] for e in episodes])
  np.testing.assert_allclose(stats["action"]["min"], actions.min(0), rtol=1e-6)
  np.testing.assert_allclose(stats["state"]["max"], states.max(0), rtol=1e-6)
  assert stats["num_steps"] == 21
  cached = tmp_path / "cache" / f"{dataset.fingerprint()[:32]}.json"
  assert json.loads(cached.read_text()) == stats

  class NoReads:
    dataset_hash = dataset.dataset_hash
    fingerprint = dataset.fingerprint

    def __len__(self):
      return 3

    def raw(self, index):
      raise AssertionError("cache not used")

  assert transforms.compute_norm_stats(NoReads(), cache_dir=tmp_path / "cache") == stats
  normalized = transforms.normalize(actions, stats["action"])
  assert normalized.min() >= -1 - 1e-6 and normalized.max() <= 1 + 1e-6
  np.testing.assert_allclose(normalized.min(0), -1, atol=1e-6)
  other = transforms.merge_norm_stats([stats, {**stats, "action": {"min": [-9.0] * 7, "max": [0.0] * 7}}])
  assert other["action"]["min"] == [-9.0] * 7 and other["action"]["max"] == stats["action"]["max"]


def _blob_image(uv, hw, sigma=1.5):
  """A Gaussian blob centred at sub-pixel uv (pixel-centre convention)."""
  rows, cols = np.mgrid[0 : hw[0], 0 : hw[1]]
  d2 = (cols + 0.5 - uv[0]) ** 2 + (rows + 0.5 - uv[1]) ** 2
  gray = (255 * np.exp(-d2 / (2 * sigma**2))).astype(np.uint8)
  return np.repeat(gray[..., None], 3, -1)


def _centroid(image):
  weight = image[..., 0].astype(np.float64)
  weight = np.where(weight > 0.2 * weight.max(), weight, 0.0)
  rows, cols = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
  return np.array([(weight * (cols + 0.5)).sum(), (weight * (rows + 0.5)).sum()]) / weight.sum()


@pytest.mark.parametrize("op", ["upsize", "downsize", "crop", "shift", "augment_crop", "augment_shift"])
def test_frame_transforms_keep_projection_exact(op):
  hw = (48, 64)
  K = pinhole(50.0, 52.0, 30.0, 25.0)
  E = look_at((1.0, 0.3, 0.8), (0.0, 0.0, 0.1))
  point = np.array([0.05, -0.04, 0.12])
  uv, _, valid = geometry.project(point, K, E, image_hw=hw)
  assert bool(valid)
  images = _blob_image(np.asarray(uv), hw)[None]
  Ks = K[None].astype(np.float32)
  rng = np.random.default_rng(3)
  if op == "upsize":
    out, K2 = transforms.resize(images, Ks, (96, 128))
  elif op == "downsize":
    out, K2 = transforms.resize(images, Ks, (24, 32))
  elif op == "crop":
    out, K2 = transforms.crop(images, Ks, 5, 9, (36, 40))
  elif op == "shift":
    out, K2 = transforms.crop(images, Ks, -4, 3, hw)
  else:
    config = transforms.FrameConfig(image_hw=(40, 40), augment=op.split("_")[1], shift_pad=4, crop_scale=0.85)
    out, K2 = transforms.process_frames(images, Ks, config, rng)
  uv2, _, valid2 = geometry.project(point, K2[0], E, image_hw=out.shape[1:3])
  assert bool(valid2)
  tolerance = 0.35 if op != "downsize" else 0.5
  np.testing.assert_allclose(_centroid(out[0]), np.asarray(uv2), atol=tolerance)


def test_make_sample_shapes_and_values(tmp_path):
  episode = make_episode(num_steps=10, gripper_flips=(4,))
  rlds.write_episodes([episode], tmp_path / "ds", "toy", embed_fn=fake_embed)
  raw = rlds.RLDSDataset(tmp_path / "ds").raw(0)
  config = transforms.SampleConfig(
    cameras=("wrist", "front"),
    action_horizon=16,
    max_aux_points=3,
    frames=transforms.FrameConfig(image_hw=(32, 32)),
  )
  sample = transforms.make_sample(raw, 0, config)
  assert sample["images"].shape == (2, 2, 32, 32, 3) and sample["images"].dtype == np.uint8
  assert sample["intrinsics"].shape == (2, 2, 3, 3) and sample["extrinsics"].shape == (2, 2, 4, 4)
  assert sample["actions"].shape == (16, 7) and sample["state"].shape == (2, 8)
  np.testing.assert_array_equal(sample["obs_pad_mask"], [False, True])
  np.testing.assert_array_equal(sample["state"], episode["steps"]["observation"]["state"][[0, 0]])
  np.testing.assert_array_equal(sample["action_pad_mask"], np.arange(16) < 10)
  np.testing.assert_array_equal(sample["actions"][9:], np.repeat(episode["steps"]["action"][9:], 7, 0))
  assert (
    np.abs(sample["images"][1, 0].astype(int) - episode["steps"]["observation"]["image_wrist"][0]).mean() < 2
  )
  np.testing.assert_array_equal(sample["aux_points_valid"], [True, False, False])
  np.testing.assert_array_equal(
    sample["language_embedding"], fake_embed([episode["steps"]["language_instruction"]])[0]
  )
  sample = transforms.make_sample(raw, 6, config)
  np.testing.assert_array_equal(sample["state"], episode["steps"]["observation"]["state"][[5, 6]])
  np.testing.assert_array_equal(sample["action_pad_mask"], np.arange(16) < 4)
  with pytest.raises(KeyError, match="camera 'side'"):
    transforms.make_sample(raw, 0, transforms.SampleConfig(cameras=("side",)))


@pytest.mark.parametrize(
  "top,left,hw", [(0, 0, (6, 7)), (-3, 2, (8, 8)), (4, -5, (9, 12)), (-2, -2, (14, 13)), (7, 9, (5, 5))]
)
def test_crop_replicates_edges_like_np_pad(top, left, hw):
  images = np.random.default_rng(0).integers(0, 255, (2, 10, 11, 3)).astype(np.uint8)
  pad = 20
  padded = np.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
  expected = padded[:, pad + top : pad + top + hw[0], pad + left : pad + left + hw[1]]
  out, K = transforms.crop(images, np.eye(3)[None], top, left, hw)
  np.testing.assert_array_equal(out, expected)
  np.testing.assert_allclose(K[0, :2, 2], [-left, -top])
  with pytest.raises(ValueError, match="does not overlap"):
    transforms.crop(images, np.eye(3)[None], 10, 0, (3, 3))
