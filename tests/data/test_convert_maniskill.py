"""ManiSkill3 converter: a tiny trajectory .h5 + .json in ManiSkill3's layout, with a marker at
the true projection of the TCP; obs/action alignment, gripper sign, filtering, bad input."""

import json
import os

import h5py
import numpy as np
import pytest

from vdp_jax import workspaces
from vdp_jax.convert import common, maniskill
from vdp_jax.data import rlds, schema

from data_fixtures import fake_embed, look_at, pinhole
from libero_fixture import assert_eef_on_markers, draw_marker, project


def _quat_wxyz(axis, angle):
  axis = np.asarray(axis, float) / np.linalg.norm(axis)
  return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def write_maniskill(
  path, lengths=(6, 5), successes=(True, True), hw=(32, 32), control_mode="pd_ee_delta_pose"
):
  rng = np.random.default_rng(0)
  K = pinhole(28.0, 28.0, hw[1] / 2, hw[0] / 2)
  E = look_at((0.45, 0.25, 0.45), (0.0, 0.0, 0.1))
  episodes = []
  with h5py.File(path, "w") as f:
    for k, (T, success) in enumerate(zip(lengths, successes)):
      traj = f.create_group(f"traj_{k}")
      tcp_pos = np.linspace([-0.05, -0.05, 0.05], [0.05, 0.08, 0.2], T + 1)
      quats = np.stack([_quat_wxyz([1, 0.1 * t, 0], np.pi * 0.9) for t in range(T + 1)])
      qpos = np.concatenate([rng.normal(size=(T + 1, 7)), np.full((T + 1, 2), 0.04)], 1)
      qpos[T // 2 :, 7:] = 0.0
      rgb = rng.integers(0, 50, (T + 1,) + hw + (3,)).astype(np.uint8)
      for t in range(T + 1):
        draw_marker(rgb[t], project(tcp_pos[t], K, E))
      actions = np.concatenate(
        [rng.uniform(-1, 1, (T, 6)), np.where(np.arange(T) < T // 2, 1.0, -1.0)[:, None]], 1
      )
      traj["actions"] = actions.astype(np.float32)
      traj["success"] = np.arange(T) == T - 1 if success else np.zeros(T, bool)
      traj["terminated"] = np.arange(T) == T - 1
      traj["truncated"] = np.zeros(T, bool)
      traj["obs/agent/qpos"] = qpos.astype(np.float32)
      traj["obs/agent/qvel"] = np.zeros((T + 1, 9), np.float32)
      traj["obs/extra/tcp_pose"] = np.concatenate([tcp_pos, quats], 1).astype(np.float32)
      traj["obs/sensor_data/base_camera/rgb"] = rgb
      traj["obs/sensor_param/base_camera/intrinsic_cv"] = np.broadcast_to(K, (T + 1, 3, 3)).astype(np.float32)
      traj["obs/sensor_param/base_camera/extrinsic_cv"] = np.broadcast_to(E[:3], (T + 1, 3, 4)).astype(
        np.float32
      )
      traj["obs/sensor_param/base_camera/cam2world_gl"] = np.broadcast_to(np.eye(4), (T + 1, 4, 4)).astype(
        np.float32
      )
      episodes.append(
        {
          "episode_id": k,
          "episode_seed": k,
          "control_mode": control_mode,
          "elapsed_steps": T,
          "reset_kwargs": {"seed": k},
          "info": {"success": success},
          "success": success,
        }
      )
  with open(os.path.splitext(path)[0] + ".json", "w") as f:
    json.dump(
      {
        "env_info": {
          "env_id": "PickCube-v1",
          "max_episode_steps": 50,
          "env_kwargs": {"obs_mode": "rgb", "control_mode": control_mode, "render_mode": "rgb_array"},
        },
        "commit_info": {},
        "episodes": episodes,
      },
      f,
    )


def test_convert_projects_tcp_onto_marker(tmp_path):
  path = tmp_path / "trajectory.rgb.pd_ee_delta_pose.physx_cpu.h5"
  write_maniskill(path, lengths=(6, 5, 4), successes=(True, False, True))
  summary, stats = maniskill.convert(path, tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert stats.episodes_read == 3 and stats.episodes_dropped_failed == 1 and summary.num_steps == 10
  episodes = list(rlds.read_episodes(tmp_path / "out"))
  with h5py.File(path) as f:
    raw_actions = f["traj_0/actions"][()]
    tcp = f["traj_0/obs/extra/tcp_pose"][()]
  # PickCube is not one of the paper's tasks: the generic table-top box.
  rlds.check_dataset_bounds([tmp_path / "out"], workspaces.MANISKILL_TABLE)
  first = episodes[0]["steps"]
  assert first["language_instruction"] == maniskill.INSTRUCTIONS["PickCube-v1"]
  np.testing.assert_allclose(first["action"][:, :6], raw_actions[:, :6])
  np.testing.assert_allclose(first["action"][:, 6], -raw_actions[:, 6])
  np.testing.assert_allclose(first["observation"]["state"][:, :3], tcp[:6, :3])
  # Axis-angle of the stored quaternion: angle 0.9 pi about (1, 0.1 t, 0) / norm.
  axis = np.array([1.0, 0.1, 0.0]) / np.linalg.norm([1.0, 0.1, 0.0])
  np.testing.assert_allclose(first["observation"]["state"][1, 3:6], axis * 0.9 * np.pi, rtol=1e-5)
  assert first["observation"]["state"][0, 6:].tolist() == pytest.approx([0.04, 0.04])
  for episode in episodes:
    assert_eef_on_markers(episode, ("base_camera",))


@pytest.mark.parametrize(
  "problem,error,message",
  [
    ("control", common.ConversionError, r"traj_0: control mode 'pd_joint_pos'"),
    ("missing", common.ConversionError, r"traj_1: missing key 'obs/extra/tcp_pose'"),
    ("obs_length", common.ConversionError, r"traj_1: key 'obs/agent/qpos': expected T \+ 1 = 6 steps"),
    ("nan", schema.SchemaError, r"traj_1.*'steps/action': non-finite"),
  ],
)
def test_bad_input(tmp_path, problem, error, message):
  path = tmp_path / "trajectory.h5"
  write_maniskill(path, control_mode="pd_joint_pos" if problem == "control" else "pd_ee_delta_pose")
  with h5py.File(path, "a") as f:
    if problem == "missing":
      del f["traj_1/obs/extra/tcp_pose"]
    elif problem == "obs_length":
      qpos = f["traj_1/obs/agent/qpos"][()]
      del f["traj_1/obs/agent/qpos"]
      f["traj_1/obs/agent/qpos"] = qpos[:-1]
    elif problem == "nan":
      f["traj_1/actions"][2, 0] = np.nan
  with pytest.raises(error, match=message):
    maniskill.convert(path, tmp_path / "out", embed_fn=fake_embed, progress=False)
  assert sorted(os.listdir(tmp_path)) == ["trajectory.h5", "trajectory.json"]
