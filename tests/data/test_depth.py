"""Data path of the GT-depth ablation (Table IV e): depth rendered by the MJX env, written by the
collector, read back by the loader unchanged; resize / shift / crop keep every depth pixel on the
ray of its pixel under the updated intrinsics; the evaluator feeds depth to a policy that reads it.

MJX compiles are slow on CPU, so the collection test uses a stand-in for ``collect.make_rollout``
with the same contract whose steps are independent env resets (rendering compiled once, no
physics step); collection, writing and loading are the real code.
"""

import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mujoco.mjx  # noqa: F401  (sim extra: fail, not skip, when missing)

from vdp_jax import collect, envs
from vdp_jax.data import loader as loader_lib
from vdp_jax.data import rlds, transforms
from vdp_jax.eval import rollout

from data_fixtures import fake_embed, look_at, make_episode, pinhole

HW = (16, 16)
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@pytest.fixture(scope="module")
def env():
  return envs.make("poke_cube", image_hw=HW, depth=True)


def _reset_rollout(env, num_steps):
  """``collect.make_rollout``'s contract (keys (B, 2) -> obs (T, B, ...), actions, success, nan,
  state, subgoals) with step t of each episode an independent reset; the last step succeeds."""
  reset = jax.jit(jax.vmap(env.reset), compiler_options=FAST_COMPILE)

  def run(keys):
    batch = keys.shape[0]
    state = reset(jax.vmap(lambda k: jax.random.split(k, num_steps))(keys).reshape(batch * num_steps, -1))
    obs = {k: jnp.swapaxes(v.reshape((batch, num_steps) + v.shape[1:]), 0, 1) for k, v in state.obs.items()}
    moving = jnp.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])  # never a no-op: every step is kept
    actions = jnp.broadcast_to(moving, (num_steps, batch, 7))
    success = jnp.broadcast_to((jnp.arange(num_steps) == num_steps - 1)[:, None], (num_steps, batch))
    subgoals = jnp.zeros((num_steps, batch, len(env.subgoal_names)), bool)
    return obs, actions, success, jnp.zeros((num_steps, batch), bool), state, subgoals

  return run


def _source_pixels(K_out, K_src, out_hw):
  """Continuous source-image (u, v) (H', W', 2) of every output pixel centre, via the rays of
  the two pinholes (skew-free)."""
  rows, cols = np.mgrid[0 : out_hw[0], 0 : out_hw[1]].astype(np.float64) + 0.5
  x = (cols - K_out[0, 2]) / K_out[0, 0]
  y = (rows - K_out[1, 2]) / K_out[1, 1]
  return np.stack([K_src[0, 0] * x + K_src[0, 2], K_src[1, 1] * y + K_src[1, 2]], -1)


def _unproject(depth, K, E):
  """World points (H, W, 3) float64 of a depth map (camera z) with K, E (world -> camera)."""
  h, w = depth.shape
  rows, cols = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
  pix = np.stack([cols, rows, np.ones_like(cols)], -1) * depth[..., None].astype(np.float64)
  cam = pix @ np.linalg.inv(np.asarray(K, np.float64)).T
  E = np.asarray(E, np.float64)
  return (cam - E[:3, 3]) @ E[:3, :3]


def test_collected_depth_reads_back_through_the_loader(env, tmp_path):
  """collect -> RLDS writer -> Loader(depth=True): bit-exact rendered depth, and under a random
  shift each depth pixel is the rendered pixel its shifted K points at (0 outside the image)."""
  num_steps, batch = 3, 2
  run = _reset_rollout(env, num_steps)
  rendered = jax.device_get(run(collect.batch_keys(0, 0, batch))[0]["depth_front"])  # (T, B, H, W)
  episodes = list(collect.collect(env, batch, batch_size=batch, seed=0, rollout=run))
  assert len(episodes) == batch
  for i, ep in enumerate(episodes):
    depth = ep["steps"]["observation"]["depth_front"]
    assert depth.dtype == np.float32 and depth.shape == (num_steps, *HW)
    np.testing.assert_array_equal(depth, rendered[:, i])
  dst = tmp_path / "demos"
  rlds.write_episodes(episodes, dst, "poke_depth", embed_fn=fake_embed)
  assert rlds.RLDSDataset(dst).metadata["depth_cameras"] == ["front"]

  K_src = env.intrinsics[0]
  for augment in ("none", "shift"):
    sample = transforms.SampleConfig(
      action_horizon=4,
      max_aux_points=2,
      depth=True,
      frames=transforms.FrameConfig(image_hw=HW, augment=augment, shift_pad=3),
    )
    config = loader_lib.LoaderConfig(batch_size=6, sample=sample, num_workers=0, augment=augment != "none")
    loader = loader_lib.Loader(str(dst), config, process_index=0, process_count=1)
    specs = next(loader._global_specs())
    got = next(iter(loader))
    assert got["depth"].shape == (6, 2, 1, *HW) and got["depth"].dtype == np.float32
    shifted = 0
    for row, (_, e, t, _, _) in enumerate(specs.tolist()):
      for k, frame in enumerate((max(t - 1, 0), t)):
        src = rendered[frame, e]
        out = got["depth"][row, k, 0]
        if augment == "none":
          np.testing.assert_array_equal(out, src)
          np.testing.assert_array_equal(got["intrinsics"][row, k, 0], K_src)
          continue
        uv = np.floor(_source_pixels(got["intrinsics"][row, k, 0], K_src, HW)).astype(int)
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < HW[1]) & (uv[..., 1] >= 0) & (uv[..., 1] < HW[0])
        expected = np.where(
          inside, src[np.clip(uv[..., 1], 0, HW[0] - 1), np.clip(uv[..., 0], 0, HW[1] - 1)], 0
        )
        np.testing.assert_array_equal(out, expected)
        shifted += int(not inside.all())
    if augment == "shift":
      assert shifted > 0  # some windows did stick out of the image

  # The depth is the camera z of the surface (not the ray length): unprojected with the stored
  # K and E, no hit lies below the table top z = 0 and the table pixels lie on it.
  obs = episodes[0]["steps"]["observation"]
  points = _unproject(obs["depth_front"][0], obs["intrinsics_front"][0], obs["extrinsics_front"][0])
  hit = obs["depth_front"][0] > 0
  assert hit.mean() > 0.5
  assert points[hit][:, 2].min() > -2e-3
  assert (np.abs(points[hit][:, 2]) < 2e-3).mean() > 0.3


def _position_episode():
  """Two 32x32 cameras whose depth encodes (frame t, camera c, row i, col j) as
  1 + 100 t + 50 c + i + j / 64 and whose image is (8 i, 8 j, 0); decoded uint8, no JPEG."""
  episode = make_episode(num_steps=4, hw=(32, 32), cameras=("front", "wrist"), depth=True)
  obs = episode["steps"]["observation"]
  rows, cols = np.mgrid[0:32, 0:32]
  image = np.stack([8 * rows, 8 * cols, np.zeros_like(rows)], -1).astype(np.uint8)
  for c, cam in enumerate(("front", "wrist")):
    obs[f"image_{cam}"] = np.broadcast_to(image, (4, 32, 32, 3)).copy()
    t = np.arange(4)[:, None, None]
    obs[f"depth_{cam}"] = (1 + 100 * t + 50 * c + rows + cols / 64).astype(np.float32)
    obs[f"intrinsics_{cam}"][:] = pinhole(30.0 + 5 * c, 28.0, 15.0 + c, 17.0)
    obs[f"extrinsics_{cam}"][:] = look_at((1.0, 0.2 * c, 1.0), (0.0, 0.0, 0.2))
  episode["steps"]["language_embedding"] = fake_embed(["x"]).repeat(4, 0)
  return episode


@pytest.mark.parametrize(
  "augment,out_hw,crop_scale",
  [
    ("none", (32, 32), 1.0),
    ("none", (20, 24), 1.0),
    ("none", (44, 40), 1.0),
    ("shift", (32, 32), 1.0),
    ("shift", (24, 24), 1.0),
    ("crop", (20, 20), 0.75),
    ("crop", (24, 24), 0.75),
  ],
)
def test_depth_stays_on_its_pixel_through_resize_shift_crop(augment, out_hw, crop_scale):
  episode = _position_episode()
  obs = episode["steps"]["observation"]
  frames = transforms.FrameConfig(image_hw=out_hw, augment=augment, shift_pad=5, crop_scale=crop_scale)
  config = transforms.SampleConfig(action_horizon=2, max_aux_points=2, frames=frames, depth=True)
  for seed in range(4):
    sample = transforms.make_sample(episode, 1, config, np.random.default_rng(seed))
    plain = transforms.make_sample(
      episode,
      1,
      transforms.SampleConfig(action_horizon=2, max_aux_points=2, frames=frames),
      np.random.default_rng(seed),
    )
    # Asking for depth changes nothing else (same random windows, same images and K).
    assert set(sample) == set(plain) | {"depth"}
    for key in plain:
      np.testing.assert_array_equal(sample[key], plain[key], err_msg=key)
    assert sample["depth"].shape == (2, 2, *out_hw) and sample["depth"].dtype == np.float32
    for k, t in enumerate((0, 1)):
      for c, cam in enumerate(("front", "wrist")):
        depth, image = sample["depth"][k, c], sample["images"][k, c].astype(float)
        uv = _source_pixels(sample["intrinsics"][k, c], obs[f"intrinsics_{cam}"][t], out_hw)
        code = depth - (1 + 100 * t + 50 * c)
        row, col = np.floor(code), np.round((code - np.floor(code)) * 64)
        valid = depth > 0
        # Each depth pixel comes from the source pixel that holds its centre (1e-3 for float32
        # K at pixel borders), of this camera and this frame; none is interpolated.
        assert np.all(np.abs(row + 0.5 - uv[..., 1])[valid] <= 0.5 + 1e-3)
        assert np.all(np.abs(col + 0.5 - uv[..., 0])[valid] <= 0.5 + 1e-3)
        assert np.all((code - row)[valid] * 64 == col[valid])
        # 0 exactly where the pixel's source lies outside the image.
        outside = (
          (uv[..., 0] < -1e-3) | (uv[..., 0] > 32 + 1e-3) | (uv[..., 1] < -1e-3) | (uv[..., 1] > 32 + 1e-3)
        )
        assert not np.any(valid & outside)
        strictly_inside = (uv > 1e-3).all(-1) & (uv < 32 - 1e-3).all(-1)
        assert np.all(valid[strictly_inside])
        # The image shows the same source pixel (exact without a resize; bilinear within a pixel).
        if tuple(out_hw) == (32, 32) or (augment == "crop" and out_hw == (24, 24)):
          np.testing.assert_array_equal(image[..., 0][valid], 8 * row[valid])
          np.testing.assert_array_equal(image[..., 1][valid], 8 * col[valid])
        else:
          interior = valid & (row > 0) & (row < 31) & (col > 0) & (col < 31)
          assert np.abs(image[..., 0] / 8 - row)[interior].max() <= 1.0
          assert np.abs(image[..., 1] / 8 - col)[interior].max() <= 1.0


def test_resize_depth_is_nearest_by_hand():
  depth = np.arange(12, dtype=np.float32).reshape(1, 3, 4)  # rows 0..2, cols 0..3
  # 3 -> 2 rows: centres 0.5, 1.5 map to 0.75, 2.25 -> rows 0, 2; 4 -> 8 cols: each col twice.
  np.testing.assert_array_equal(
    transforms.resize_depth(depth, (2, 8)), [[[0, 0, 1, 1, 2, 2, 3, 3], [8, 8, 9, 9, 10, 10, 11, 11]]]
  )
  np.testing.assert_array_equal(transforms.crop_depth(depth, -1, 2, (2, 3)), [[[0, 0, 0], [2, 3, 0]]])


def test_missing_depth_is_an_error_naming_the_dataset_and_key(tmp_path):
  rlds.write_episodes(
    [make_episode(num_steps=4, cameras=("front",))], tmp_path / "rgb", "rgb", embed_fn=fake_embed
  )
  sample = transforms.SampleConfig(
    cameras=("front",),
    action_horizon=2,
    max_aux_points=2,
    depth=True,
    frames=transforms.FrameConfig(image_hw=(32, 32)),
  )
  config = loader_lib.LoaderConfig(batch_size=2, sample=sample, num_workers=0)
  with pytest.raises(
    ValueError, match=re.escape(f"{tmp_path / 'rgb'}: no key 'steps/observation/depth_front'")
  ):
    loader_lib.Loader(str(tmp_path / "rgb"), config, process_index=0, process_count=1)
  raw = rlds.RLDSDataset(tmp_path / "rgb").raw(0)
  with pytest.raises(KeyError, match="depth_front"):
    transforms.make_sample(raw, 0, sample)
  # Without depth asked for, a dataset with depth gives the usual sample (no 'depth' key).
  rlds.write_episodes(
    [make_episode(num_steps=4, cameras=("front",), depth=True)], tmp_path / "d", "d", embed_fn=fake_embed
  )
  plain = dict(vars(sample), depth=False)
  loader = loader_lib.Loader(
    str(tmp_path / "d"),
    loader_lib.LoaderConfig(batch_size=2, sample=transforms.SampleConfig(**plain), num_workers=0),
    process_index=0,
    process_count=1,
  )
  assert "depth" not in next(iter(loader))
  with_depth = loader_lib.Loader(str(tmp_path / "d"), config, process_index=0, process_count=1)
  batch = next(iter(with_depth))
  assert batch["depth"].shape == (2, 2, 1, 32, 32)


def test_policy_observation_stacks_depth_per_camera():
  cams = types.SimpleNamespace(camera_names=("front", "wrist"))
  b, t, h, w = 2, 3, 4, 5
  rng = np.random.default_rng(0)
  history = {"state": np.zeros((b, t, 8), np.float32)}
  for cam in cams.camera_names:
    history[f"image_{cam}"] = np.zeros((b, t, h, w, 3), np.uint8)
    history[f"intrinsics_{cam}"] = np.zeros((b, t, 3, 3), np.float32)
    history[f"extrinsics_{cam}"] = np.zeros((b, t, 4, 4), np.float32)
  text = np.zeros((b, 7), np.float32)
  assert "depth" not in rollout.policy_observation(cams, history, text)
  with pytest.raises(ValueError, match=r"depth_front.*EnvConfig.depth=True"):
    rollout.policy_observation(cams, history, text, depth=True)
  for cam in cams.camera_names:
    history[f"depth_{cam}"] = rng.uniform(0, 2, (b, t, h, w)).astype(np.float32)
  obs = rollout.policy_observation(cams, history, text, depth=True)
  assert obs["depth"].shape == (b, t, 2, h, w) and obs["depth"].dtype == jnp.float32
  np.testing.assert_array_equal(obs["depth"][:, :, 1], history["depth_wrist"])
  np.testing.assert_array_equal(obs["depth"][:, :, 0], history["depth_front"])
  assert rollout.history_keys(envs.make("poke_cube", image_hw=HW), depth=True)[-1] == "depth_front"


def test_evaluator_feeds_depth_to_a_policy_that_reads_it(env):
  seen = {}

  class DepthProbe:
    privileged = False
    obs_keys = ("images", "intrinsics", "extrinsics", "state", "language_embedding", "depth")

    def sample_actions(self, params, obs, rng):
      seen.update({k: (v.shape, v.dtype) for k, v in obs.items()})
      return jnp.zeros((obs["state"].shape[0], 16, 7))

  run = rollout.make_evaluator(
    env, DepthProbe(), rollout.EvalConfig(num_episodes=2, num_frames=2), text_dim=4
  )
  jax.eval_shape(run, None, jnp.zeros(4))
  assert seen["depth"] == ((2, 2, 1, *HW), jnp.float32)
  assert seen["images"][0] == (2, 2, 1, *HW, 3)
  with pytest.raises(ValueError, match="does not render depth"):
    rollout.make_evaluator(envs.make("poke_cube", image_hw=HW), DepthProbe(), rollout.EvalConfig())
