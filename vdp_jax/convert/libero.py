"""LIBERO HDF5 demonstrations -> vdp_jax RLDS (paper Sec. IV-A).

Source layout (LIBERO's ``scripts/create_dataset.py``): ``data`` with attributes
``problem_info`` (JSON with ``language_instruction``), ``bddl_file_name`` and ``env_args``, and
groups ``data/demo_i`` holding ``obs/{agentview_rgb, eye_in_hand_rgb, ee_pos, ee_ori,
gripper_states, joint_states}``, ``actions``, ``dones``, ``rewards`` and the attribute
``model_file`` (the scene's MJCF XML).

What the conversion does:
  * images: robosuite renders in the OpenGL convention (row 0 at the bottom), so both
    cameras are flipped vertically to the upright convention of the project;
  * cameras: the agentview camera's fixed pose and fovy are read from ``model_file`` (the
    scenes differ: table-top, floor, living room, study, coffee table, ...); the eye-in-hand
    camera is rigidly mounted on the hand, so its per-step pose is the end-effector pose
    (ee_pos, ee_ori as axis-angle of the hand body) times the hand -> camera offset, also read
    from ``model_file`` (camera and grip site inside ``robot0_right_hand``); K from fovy;
  * state = (ee_pos, ee_ori, gripper_states) (8); actions unchanged (robosuite OSC deltas,
    gripper -1 open / +1 close);
  * no-op steps are removed with OpenVLA's rule and demonstrations that do not end in success
    are dropped (paper Sec. IV-A); the counts are reported and stored in metadata.json.
"""

from __future__ import annotations

import glob
import os
import re
from typing import Any, Iterator, Sequence

import numpy as np

from vdp_jax import geometry, workspaces
from vdp_jax.convert import common
from vdp_jax.data import rlds, schema
from vdp_jax.paths import as_path

# Dataset camera name -> (HDF5 obs key, MJCF camera name).
CAMERAS = {"agentview": ("agentview_rgb", "agentview"), "wrist": ("eye_in_hand_rgb", "robot0_eye_in_hand")}
HAND_BODY = "robot0_right_hand"
EEF_SITE = "gripper0_grip_site"

# Known LIBERO camera facts (robosuite Panda in LIBERO scenes). The converter reads the scene
# XML; these are the documented values, used by the OpenVLA-RLDS converter (which has no XML)
# and by the tests that check the XML reading.
AGENTVIEW_FOVY = 45.0
EYE_IN_HAND_FOVY = 75.0
AGENTVIEW_QUAT_WXYZ = (0.638, 0.3048, 0.3048, 0.638)
AGENTVIEW_POS = {
  "table": (0.6586, 0.0, 1.6104),  # table-top and kitchen scenes
  "floor": (0.8966, 0.0, 0.65),  # LIBERO-Object
  "living_room": (0.6066, 0.0, 0.96),
  "study": (0.4586, 0.0, 1.6104),
}
# End effector (eef position, hand orientation) -> eye-in-hand camera, OpenCV axes.
EYE_IN_HAND_OFFSET = np.array(
  [[0.0, -1.0, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, -0.097], [0.0, 0.0, 0.0, 1.0]]
)


def agentview_camera_to_world(scene: str) -> np.ndarray:
  """(4, 4) documented agentview pose (camera -> world, MuJoCo axes) of a LIBERO scene type."""
  if scene not in AGENTVIEW_POS:
    raise ValueError(f"scene must be one of {sorted(AGENTVIEW_POS)}; got {scene!r}")
  return common.pose_matrix(common.quat_wxyz_to_matrix(AGENTVIEW_QUAT_WXYZ), AGENTVIEW_POS[scene])


def scene_cameras(model_xml: str, where: str) -> dict[str, Any]:
  """Camera facts of one demo's scene XML.

  Returns:
    {"agentview_extrinsics": (4, 4) world -> camera (OpenCV), "agentview_fovy": float,
     "eye_in_hand_offset": (4, 4) end effector -> camera (OpenCV), "eye_in_hand_fovy": float}
  """
  cameras = common.mjcf_cameras(model_xml, where)
  if "agentview" not in cameras:
    raise common.ConversionError(
      f"{where}: key 'model_file': the scene XML has no camera 'agentview' (cameras: {sorted(cameras)})"
    )
  agentview = cameras["agentview"]
  if agentview.chain_has_joint:
    raise common.ConversionError(
      f"{where}: key 'model_file': camera 'agentview' is on a moving body "
      f"{agentview.frame!r}; only fixed agentview cameras are supported"
    )
  out = {
    "agentview_extrinsics": geometry.mujoco_camera_extrinsics(agentview.pose[:3, 3], agentview.pose[:3, :3]),
    "agentview_fovy": agentview.fovy,
  }
  wrist = cameras.get(CAMERAS["wrist"][1])
  if wrist is None:
    raise common.ConversionError(
      f"{where}: key 'model_file': the scene XML has no camera "
      f"{CAMERAS['wrist'][1]!r} (cameras: {sorted(cameras)})"
    )
  hand_camera = common.mjcf_relative_pose(model_xml, HAND_BODY, CAMERAS["wrist"][1], where)
  hand_site = common.mjcf_relative_pose(model_xml, HAND_BODY, EEF_SITE, where)
  # robosuite's eef position is the grip site's, its orientation the hand body's.
  offset = common.pose_matrix(
    hand_camera[:3, :3] @ geometry.MUJOCO_TO_OPENCV, hand_camera[:3, 3] - hand_site[:3, 3]
  )
  out.update(eye_in_hand_offset=offset, eye_in_hand_fovy=wrist.fovy)
  return out


def eye_in_hand_extrinsics(
  eef_pos: np.ndarray, eef_axis_angle: np.ndarray, offset: np.ndarray = EYE_IN_HAND_OFFSET
) -> np.ndarray:
  """(T, 4, 4) world -> wrist camera (OpenCV) from per-step end-effector poses."""
  world_eef = common.pose_matrix(common.axis_angle_to_matrix(eef_axis_angle), eef_pos)  # (T, 4, 4)
  return common.invert_pose(world_eef @ offset)


def _read(group, key: str, where: str) -> np.ndarray:
  if key not in group:
    raise common.ConversionError(f"{where}: missing key {key!r} (has {sorted(group.keys())})")
  try:
    return group[key][()]
  except (OSError, KeyError, ValueError) as e:
    raise common.ConversionError(
      f"{where}: key {key!r}: cannot read (truncated or corrupt file?): {e}"
    ) from e


def _attr(node, key: str, where: str) -> Any:
  if key not in node.attrs:
    raise common.ConversionError(f"{where}: missing attribute {key!r} (has {sorted(node.attrs.keys())})")
  value = node.attrs[key]
  return value.decode("utf-8") if isinstance(value, bytes) else value


def _demo_success(demo, dones: np.ndarray, rewards: np.ndarray) -> bool:
  """A demo's success flag: its own ``success`` entry when present, else LIBERO's marking of a
  successful replay on the last step (dones[-1] == 1 or rewards[-1] > 0)."""
  if "success" in demo:
    return bool(np.asarray(demo["success"][()]).reshape(-1)[-1])
  if "success" in demo.attrs:
    return bool(demo.attrs["success"])
  return bool(len(dones) and (dones[-1] or rewards[-1] > 0))


def source_files(src: str | os.PathLike) -> list[str]:
  """The HDF5 files of ``src`` (a file, or a directory searched for *.hdf5 / *.h5, sorted)."""
  src = os.fspath(src)
  if os.path.isdir(src):
    files = sorted(glob.glob(os.path.join(src, "*.hdf5")) + glob.glob(os.path.join(src, "*.h5")))
    if not files:
      raise common.ConversionError(f"{src}: no *.hdf5 files")
    return files
  if not os.path.exists(src):
    raise common.ConversionError(f"{src}: no such file")
  return [src]


def _demo_names(data) -> list[str]:
  names = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
  return sorted(names, key=lambda k: int(k.split("_")[1]))


def iter_episodes(
  files: Sequence[str],
  stats: common.ConversionStats,
  volume_bounds: workspaces.Bounds | None = None,
  remove_noops: bool = True,
  drop_failed: bool = True,
) -> Iterator[dict[str, Any]]:
  """Yields the schema episodes of LIBERO HDF5 files (validated; see the module docstring).

  ``volume_bounds`` None stores the bounds of each file's suite (``vdp_jax.workspaces``), named
  by its ``bddl_file_name`` or its path.
  """
  import h5py  # pylint: disable=import-outside-toplevel

  for path in files:
    try:
      handle = h5py.File(path, "r")
    except OSError as e:
      raise common.ConversionError(f"{path}: cannot open as HDF5 (truncated or not HDF5?): {e}") from e
    stats.source_files += 1
    with handle:
      if "data" not in handle:
        raise common.ConversionError(f"{path}: missing key 'data'")
      data = handle["data"]
      problem = common.load_json_attr(
        _attr(data, "problem_info", f"{path}: data"), f"{path}: data", "problem_info"
      )
      if "language_instruction" not in problem:
        raise common.ConversionError(f"{path}: data attribute 'problem_info' has no 'language_instruction'")
      instruction = str(problem["language_instruction"]).strip()
      bddl = _attr(data, "bddl_file_name", f"{path}: data")
      bounds = volume_bounds if volume_bounds is not None else workspaces.libero_bounds(str(bddl), path)
      image_hw = None
      for demo_name in _demo_names(data):
        where = f"{path}: data/{demo_name}"
        demo = data[demo_name]
        obs_group = demo["obs"] if "obs" in demo else None
        if obs_group is None:
          raise common.ConversionError(f"{where}: missing key 'obs'")
        actions = np.asarray(_read(demo, "actions", where), np.float64)
        obs = {
          k: _read(obs_group, k, f"{where}/obs")
          for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "gripper_states")
        }
        dones = np.asarray(_read(demo, "dones", where)).reshape(-1)
        rewards = np.asarray(_read(demo, "rewards", where)).reshape(-1)
        num_steps = len(actions)
        stats.episodes_read += 1
        stats.steps_read += num_steps
        for key, value in obs.items():
          if len(value) != num_steps:
            raise common.ConversionError(
              f"{where}/obs: key {key!r}: {len(value)} steps, but 'actions' has {num_steps}"
            )
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
          value = obs[key]
          if value.ndim != 4 or value.shape[-1] != 3 or value.dtype != np.uint8:
            raise common.ConversionError(
              f"{where}/obs: key {key!r}: expected uint8 (T, H, W, 3), got {value.dtype} {value.shape}"
            )
          if image_hw is None:
            image_hw = value.shape[1:3]
          if value.shape[1:3] != image_hw:
            raise common.ConversionError(
              f"{where}/obs: key {key!r}: image size {value.shape[1:3]} differs "
              f"from the first image's {tuple(image_hw)}"
            )
        if drop_failed and not _demo_success(demo, dones, rewards):
          stats.episodes_dropped_failed += 1
          continue
        keep = ~common.noop_mask(actions) if remove_noops else np.ones(num_steps, bool)
        stats.noop_steps_removed += int((~keep).sum())
        if not keep.any():
          stats.episodes_dropped_failed += 1
          continue
        cameras = scene_cameras(_attr(demo, "model_file", where), where)
        ee_pos, ee_ori = obs["ee_pos"][keep], obs["ee_ori"][keep]
        kept = int(keep.sum())
        height, width = image_hw
        observation = {
          # OpenGL convention (row 0 at the bottom) -> upright.
          "image_agentview": np.ascontiguousarray(obs["agentview_rgb"][keep][:, ::-1]),
          "intrinsics_agentview": np.broadcast_to(
            geometry.fovy_intrinsics(cameras["agentview_fovy"], (height, width)), (kept, 3, 3)
          ),
          "extrinsics_agentview": np.broadcast_to(cameras["agentview_extrinsics"], (kept, 4, 4)),
          "image_wrist": np.ascontiguousarray(obs["eye_in_hand_rgb"][keep][:, ::-1]),
          "intrinsics_wrist": np.broadcast_to(
            geometry.fovy_intrinsics(cameras["eye_in_hand_fovy"], (height, width)), (kept, 3, 3)
          ),
          "extrinsics_wrist": eye_in_hand_extrinsics(ee_pos, ee_ori, cameras["eye_in_hand_offset"]),
          "state": np.concatenate([ee_pos, ee_ori, obs["gripper_states"][keep]], axis=1),
        }
        episode = {
          "steps": {
            "observation": observation,
            "action": actions[keep],
            "language_instruction": instruction,
            **common.rlds_flags(kept, True),
          },
          "episode_metadata": {
            "file_path": os.fspath(as_path(path)),
            "success": True,
            "volume_bounds": np.asarray(bounds, np.float32),
            "episode_id": demo_name,
            "bddl_file_name": str(bddl),
          },
        }
        episode = schema.validate_episode(episode, where=where)
        stats.episodes_written += 1
        stats.steps_written += kept
        yield episode


def convert(
  src: str | os.PathLike,
  dst: str | os.PathLike,
  *,
  dataset_name: str | None = None,
  embed_fn: rlds.EmbedFn | None = None,
  volume_bounds: workspaces.Bounds | None = None,
  remove_noops: bool = True,
  drop_failed: bool = True,
  overwrite: bool = False,
  progress: bool = True,
) -> tuple[rlds.WriteSummary, common.ConversionStats]:
  """Converts LIBERO HDF5 file(s) at ``src`` into one RLDS dataset at ``dst`` (atomically).

  Args:
    src: an HDF5 file or a directory of them (e.g. one suite, one file per task).
    dst: dataset directory to create.
    dataset_name: TFDS name (default: from dst's basename).
    embed_fn: text encoder (default: vdp_jax.data.text).
    volume_bounds: stored in the episode metadata (default: the suite's, see ``iter_episodes``).
    remove_noops / drop_failed: OpenVLA's no-op rule and the paper's failed-demo filter.
    overwrite: replace an existing dst.
    progress: tqdm bar over episodes.

  Returns:
    (WriteSummary, ConversionStats).
  """
  files = source_files(src)
  stats = common.ConversionStats()
  name = dataset_name or common.default_dataset_name(dst)
  summary = rlds.write_episodes(
    iter_episodes(files, stats, volume_bounds, remove_noops, drop_failed),
    dst,
    name,
    embed_fn=embed_fn,
    overwrite=overwrite,
    progress=progress,
    description=f"LIBERO demonstrations converted from {len(files)} HDF5 file(s) by vdp_jax.convert",
    extra_info=lambda: {"source": "libero_hdf5", "conversion": stats.as_dict()},
  )
  return summary, stats
