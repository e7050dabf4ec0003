"""ManiSkill3 demonstrations (``trajectory.*.h5`` + ``.json``) -> vdp_jax RLDS.

Source layout (ManiSkill3 ``RecordEpisode``): ``traj_<k>/actions`` (T, 7), ``success`` (T,),
``terminated`` (T,), ``obs/agent/qpos`` (T + 1, 9), ``obs/extra/tcp_pose`` (T + 1, 7: position,
quaternion w x y z), ``obs/sensor_data/<cam>/rgb`` (T + 1, H, W, 3) and
``obs/sensor_param/<cam>/{intrinsic_cv (T + 1, 3, 3), extrinsic_cv (T + 1, 3, 4)}``; the JSON
has ``env_info`` (``env_id``, ``env_kwargs.control_mode``) and ``episodes`` (``episode_id``,
``success``, ...). Observations have one more step than actions: step t pairs obs t with
action t, and the final observation is dropped.

Conversion: images and camera matrices are used as stored (SAPIEN's ``*_cv`` matrices are
OpenCV world -> camera, upright images, principal point at W/2, H/2 as in the project's
pixel-centre convention); state = (tcp position, tcp axis-angle, finger qpos[-2:]); actions of
``pd_ee_delta_pose`` keep their delta position / rotation, and the gripper entry is negated
because ManiSkill's Panda gripper uses +1 open / -1 close while the schema uses -1 open /
+1 close. Failed trajectories are dropped (as for LIBERO, paper Sec. IV-A).
"""

from __future__ import annotations

import glob
import json
import os
import re
from typing import Any, Iterator, Sequence

import numpy as np

from vdp_jax import workspaces
from vdp_jax.convert import common
from vdp_jax.data import rlds, schema
from vdp_jax.paths import as_path

CONTROL_MODE = "pd_ee_delta_pose"
# Instructions of common ManiSkill3 tasks (the demonstrations carry none); the paper's five are
# also clients/maniskill/vdp_maniskill_client/tasks.py's, which the tests keep equal.
INSTRUCTIONS = {
  "PickCube-v1": "pick up the red cube and move it to the goal position",
  "StackCube-v1": "stack the red cube on top of the green cube",
  "PushCube-v1": "push the cube to the goal region",
  "PullCube-v1": "pull the cube to the goal region",
  "PokeCube-v1": "use the peg to poke the cube to the goal region",
  "PlaceSphere-v1": "place the sphere into the bin",
  "PullCubeTool-v1": "use the hook to pull the cube to the goal region",
  "StackPyramid-v1": "stack the three cubes into a pyramid",
  "LiftPegUpright-v1": "lift the peg and stand it upright",
  "PegInsertionSide-v1": "insert the peg into the hole of the box",
  "PlugCharger-v1": "plug the charger into the receptacle",
  "PushT-v1": "push the T-shaped block onto the target",
  "RollBall-v1": "roll the ball to the goal region",
}


def source_files(src: str | os.PathLike) -> list[tuple[str, str]]:
  """(h5, json) pairs of ``src`` (an .h5 file or a directory of ``*.h5``)."""
  src = os.fspath(src)
  files = sorted(glob.glob(os.path.join(src, "*.h5"))) if os.path.isdir(src) else [src]
  if not files or not os.path.exists(files[0]):
    raise common.ConversionError(f"{src}: no ManiSkill trajectory .h5 file(s)")
  pairs = []
  for h5 in files:
    meta = os.path.splitext(h5)[0] + ".json"
    if not os.path.exists(meta):
      raise common.ConversionError(f"{h5}: missing its metadata file {meta}")
    pairs.append((h5, meta))
  return pairs


def _read(group, key: str, where: str) -> np.ndarray:
  node = group
  for part in key.split("/"):
    if part not in node:
      raise common.ConversionError(f"{where}: missing key {key!r}")
    node = node[part]
  try:
    return node[()]
  except (OSError, ValueError) as e:
    raise common.ConversionError(f"{where}: key {key!r}: cannot read (truncated file?): {e}") from e


def _camera_key(name: str) -> str:
  return re.sub(r"[^A-Za-z0-9_]", "_", name)


def iter_episodes(
  pairs: Sequence[tuple[str, str]],
  stats: common.ConversionStats,
  instruction: str | None = None,
  volume_bounds: workspaces.Bounds | None = None,
  drop_failed: bool = True,
  cameras: Sequence[str] | None = None,
) -> Iterator[dict[str, Any]]:
  """Yields schema episodes of ManiSkill3 trajectory files (see the module docstring).

  ``volume_bounds`` None stores the bounds of each file's env_id (``vdp_jax.workspaces``).
  """
  import h5py  # pylint: disable=import-outside-toplevel

  for h5_path, json_path in pairs:
    try:
      with open(json_path, encoding="utf-8") as f:
        meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
      raise common.ConversionError(f"{json_path}: cannot read JSON: {e}") from e
    env_info = meta.get("env_info")
    if env_info is None or "episodes" not in meta:
      raise common.ConversionError(f"{json_path}: missing key 'env_info' or 'episodes'")
    env_id = env_info.get("env_id", "")
    control_mode = env_info.get("env_kwargs", {}).get("control_mode")
    text = instruction or INSTRUCTIONS.get(env_id)
    bounds = volume_bounds if volume_bounds is not None else workspaces.maniskill_bounds(env_id)
    if text is None:
      raise common.ConversionError(
        f"{json_path}: no instruction known for env_id {env_id!r}; pass instruction= (--instruction)"
      )
    try:
      handle = h5py.File(h5_path, "r")
    except OSError as e:
      raise common.ConversionError(f"{h5_path}: cannot open as HDF5 (truncated or not HDF5?): {e}") from e
    stats.source_files += 1
    with handle:
      for record in meta["episodes"]:
        episode_id = record.get("episode_id")
        where = f"{h5_path}: traj_{episode_id}"
        mode = record.get("control_mode", control_mode)
        if mode != CONTROL_MODE:
          raise common.ConversionError(
            f"{where}: control mode {mode!r}; only {CONTROL_MODE!r} "
            "demonstrations are supported (replay them with "
            "mani_skill.trajectory.replay_trajectory -c pd_ee_delta_pose)"
          )
        if f"traj_{episode_id}" not in handle:
          raise common.ConversionError(f"{where}: missing key 'traj_{episode_id}' (listed in {json_path})")
        traj = handle[f"traj_{episode_id}"]
        actions = np.asarray(_read(traj, "actions", where), np.float64)
        num_steps = len(actions)
        stats.episodes_read += 1
        stats.steps_read += num_steps
        success = record.get("success")
        if success is None:
          success = bool(np.asarray(_read(traj, "success", where)).reshape(-1)[-1])
        if drop_failed and not success:
          stats.episodes_dropped_failed += 1
          continue
        if actions.ndim != 2 or actions.shape[1] != schema.ACTION_DIM:
          raise common.ConversionError(
            f"{where}: key 'actions': expected (T, 7) for {CONTROL_MODE}, got {actions.shape}"
          )
        tcp = np.asarray(_read(traj, "obs/extra/tcp_pose", where), np.float64)
        qpos = np.asarray(_read(traj, "obs/agent/qpos", where), np.float64)
        for key, value in (("obs/extra/tcp_pose", tcp), ("obs/agent/qpos", qpos)):
          if len(value) != num_steps + 1:
            raise common.ConversionError(
              f"{where}: key {key!r}: expected T + 1 = {num_steps + 1} steps "
              f"(one more than 'actions'), got {len(value)}"
            )
        if "obs/sensor_data" not in traj:
          raise common.ConversionError(f"{where}: missing key 'obs/sensor_data' (record with obs_mode rgb)")
        names = list(cameras) if cameras else sorted(traj["obs/sensor_data"].keys())
        observation = {}
        for cam in names:
          rgb = _read(traj, f"obs/sensor_data/{cam}/rgb", where)
          K = np.asarray(_read(traj, f"obs/sensor_param/{cam}/intrinsic_cv", where), np.float64)
          E = np.asarray(_read(traj, f"obs/sensor_param/{cam}/extrinsic_cv", where), np.float64)
          for key, value in (("rgb", rgb), ("intrinsic_cv", K), ("extrinsic_cv", E)):
            if len(value) != num_steps + 1:
              raise common.ConversionError(
                f"{where}: key 'obs/sensor_*/{cam}/{key}': expected T + 1 = "
                f"{num_steps + 1} steps, got {len(value)}"
              )
          if E.shape[1:] == (3, 4):
            E = np.concatenate([E, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (len(E), 1, 4))], 1)
          key = _camera_key(cam)
          observation[f"image_{key}"] = rgb[:num_steps]
          observation[f"intrinsics_{key}"] = K[:num_steps]
          observation[f"extrinsics_{key}"] = E[:num_steps]
        observation["state"] = np.concatenate(
          [tcp[:num_steps, :3], common.quat_wxyz_to_axis_angle(tcp[:num_steps, 3:7]), qpos[:num_steps, -2:]],
          1,
        )
        action = actions.copy()
        action[:, 6] = -action[:, 6]  # ManiSkill +1 open / -1 close -> schema -1 open / +1 close
        terminated = (
          bool(np.asarray(traj["terminated"][()]).reshape(-1)[-1]) if "terminated" in traj else True
        )
        episode = {
          "steps": {
            "observation": observation,
            "action": action,
            "language_instruction": text,
            **common.rlds_flags(num_steps, terminated),
          },
          "episode_metadata": {
            "file_path": os.fspath(as_path(h5_path)),
            "success": bool(success),
            "volume_bounds": np.asarray(bounds, np.float32),
            "episode_id": f"traj_{episode_id}",
            "env_id": env_id,
          },
        }
        episode = schema.validate_episode(episode, where=where)
        stats.episodes_written += 1
        stats.steps_written += num_steps
        yield episode


def convert(
  src: str | os.PathLike,
  dst: str | os.PathLike,
  *,
  dataset_name: str | None = None,
  embed_fn: rlds.EmbedFn | None = None,
  instruction: str | None = None,
  volume_bounds: workspaces.Bounds | None = None,
  drop_failed: bool = True,
  cameras: Sequence[str] | None = None,
  overwrite: bool = False,
  progress: bool = True,
) -> tuple[rlds.WriteSummary, common.ConversionStats]:
  """Converts ManiSkill3 trajectory file(s) at ``src`` into one RLDS dataset at ``dst``.

  Args:
    src: a ``trajectory.*.h5`` (its ``.json`` beside it) or a directory of them.
    dst: dataset directory to create.
    dataset_name: TFDS name (default: from dst's basename).
    embed_fn: text encoder (default: vdp_jax.data.text).
    instruction: task text (default: ``INSTRUCTIONS[env_id]``).
    volume_bounds: stored in the episode metadata (default: the env_id's, see ``iter_episodes``).
    drop_failed: drop trajectories that do not succeed.
    cameras: sensor names to keep (default: all).
    overwrite: replace an existing dst.
    progress: tqdm bar.
  """
  stats = common.ConversionStats()
  summary = rlds.write_episodes(
    iter_episodes(source_files(src), stats, instruction, volume_bounds, drop_failed, cameras),
    dst,
    dataset_name or common.default_dataset_name(dst),
    embed_fn=embed_fn,
    overwrite=overwrite,
    progress=progress,
    description="ManiSkill3 demonstrations converted by vdp_jax.convert",
    extra_info=lambda: {"source": "maniskill3", "conversion": stats.as_dict()},
  )
  return summary, stats
