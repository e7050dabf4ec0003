"""OpenVLA's LIBERO RLDS (``libero_*_no_noops``, TFRecord) -> vdp_jax RLDS.

OpenVLA regenerated LIBERO at 256x256 with no-op steps and failed demonstrations removed, and
stored ``steps/observation/{image, wrist_image, state, joint_state}``, ``steps/action`` and
``steps/language_instruction`` (plus ``episode_metadata/file_path``, the source HDF5 file).
Read here with TFDS's numpy example parser and a plain TFRecord reader (no TensorFlow).

Its images are the robosuite (OpenGL, upside-down) frames turned by ``[::-1, ::-1]``, i.e.
upright but mirrored left-right against robosuite's camera matrices; flipping the columns
back makes them consistent with the camera matrices added here. The dataset has no scene XML,
so the agentview pose is the documented one of the episode's scene type (from the source
file name: LIVING_ROOM_* / STUDY_* / KITCHEN_*, LIBERO-Object's floor scene, else table-top);
the wrist camera follows the end effector of ``state`` (eef pos, axis-angle, 2 finger qpos).
"""

from __future__ import annotations

import os
from typing import Any, Iterator

import numpy as np

from vdp_jax import geometry, workspaces
from vdp_jax.convert import common, libero
from vdp_jax.data import rlds, schema


def scene_for(dataset_name: str, file_path: str, override: str | None = None) -> str:
  """LIBERO scene type (a key of ``libero.AGENTVIEW_POS``) of one episode."""
  if override:
    if override not in libero.AGENTVIEW_POS:
      raise ValueError(f"scene must be one of {sorted(libero.AGENTVIEW_POS)}; got {override!r}")
    return override
  base = os.path.basename(file_path).upper()
  if base.startswith("LIVING_ROOM"):
    return "living_room"
  if base.startswith("STUDY"):
    return "study"
  if "libero_object" in dataset_name.lower() or "libero_object" in file_path.lower():
    return "floor"
  return "table"


def _find_dataset_dir(src: str) -> str:
  if os.path.exists(os.path.join(src, "dataset_info.json")):
    return src
  versions = sorted(
    d
    for d in (os.listdir(src) if os.path.isdir(src) else [])
    if os.path.exists(os.path.join(src, d, "dataset_info.json"))
  )
  if not versions:
    raise common.ConversionError(
      f"{src}: not a TFDS dataset directory (no dataset_info.json here or in a version subdirectory)"
    )
  return os.path.join(src, versions[-1])


def _get(tree: dict, path: str, where: str) -> Any:
  node = tree
  for part in path.split("/"):
    if part not in node:
      raise common.ConversionError(f"{where}: missing key {path!r}")
    node = node[part]
  return node


def iter_episodes(
  src: str,
  stats: common.ConversionStats,
  scene: str | None = None,
  volume_bounds: workspaces.Bounds | None = None,
) -> Iterator[dict[str, Any]]:
  """Yields schema episodes of an OpenVLA LIBERO RLDS dataset directory.

  ``volume_bounds`` None stores the bounds of the LIBERO suite (``vdp_jax.workspaces``) named by
  the dataset's name (``libero_spatial_no_noops``) or each episode's source file path.
  """
  path = _find_dataset_dir(os.fspath(src))
  try:
    dataset = rlds.RLDSDataset(path)
  except (ValueError, OSError) as e:
    raise common.ConversionError(f"{path}: {e}") from e
  stats.source_files += 1
  for index in range(len(dataset)):
    where = f"{path}: episode {index}"
    raw = dataset.raw(index)
    steps = _get(raw, "steps", where)
    _get(raw, "steps/observation", where)  # presence check: names the missing key
    state = np.asarray(_get(raw, "steps/observation/state", where), np.float64)
    actions = np.asarray(_get(raw, "steps/action", where), np.float64)
    num_steps = len(actions)
    stats.episodes_read += 1
    stats.steps_read += num_steps
    file_path = raw.get("episode_metadata", {}).get("file_path", b"")
    file_path = file_path.decode() if isinstance(file_path, bytes) else str(file_path)
    where = f"{where} ({file_path})" if file_path else where
    images = {}
    for name, key in (("agentview", "image"), ("wrist", "wrist_image")):
      encoded = _get(raw, f"steps/observation/{key}", where)
      if len(encoded) != num_steps:
        raise common.ConversionError(
          f"{where}: key 'steps/observation/{key}': {len(encoded)} steps, 'steps/action' has {num_steps}"
        )
      # [::-1, ::-1] of the upside-down frame = upright but mirrored: flip the columns back.
      frames = np.stack([rlds.decode_image(b) for b in encoded]) if encoded.dtype == object else encoded
      images[name] = np.ascontiguousarray(frames[:, :, ::-1])
    if state.ndim != 2 or state.shape[1] != schema.STATE_DIM:
      raise common.ConversionError(
        f"{where}: key 'steps/observation/state': expected (T, 8), got {state.shape}"
      )
    texts = _get(raw, "steps/language_instruction", where)
    instruction = (texts[0].decode() if isinstance(texts[0], bytes) else str(texts[0])) if len(texts) else ""
    scene_type = scene_for(dataset.name, file_path, scene)
    hw = images["agentview"].shape[1:3]
    agentview_pose = libero.agentview_camera_to_world(scene_type)
    observation = {
      "image_agentview": images["agentview"],
      "intrinsics_agentview": np.broadcast_to(
        geometry.fovy_intrinsics(libero.AGENTVIEW_FOVY, hw), (num_steps, 3, 3)
      ),
      "extrinsics_agentview": np.broadcast_to(
        geometry.mujoco_camera_extrinsics(agentview_pose[:3, 3], agentview_pose[:3, :3]), (num_steps, 4, 4)
      ),
      "image_wrist": images["wrist"],
      "intrinsics_wrist": np.broadcast_to(
        geometry.fovy_intrinsics(libero.EYE_IN_HAND_FOVY, images["wrist"].shape[1:3]), (num_steps, 3, 3)
      ),
      "extrinsics_wrist": libero.eye_in_hand_extrinsics(state[:, :3], state[:, 3:6]),
      "state": state,
    }
    flags = {
      k: np.asarray(steps[k])
      for k in ("reward", "discount", "is_first", "is_last", "is_terminal")
      if k in steps
    }
    flags = {**common.rlds_flags(num_steps, True), **flags}
    episode = {
      "steps": {"observation": observation, "action": actions, "language_instruction": instruction, **flags},
      "episode_metadata": {
        "file_path": file_path or path,
        "success": True,
        "volume_bounds": np.asarray(
          workspaces.libero_bounds(dataset.name, file_path) if volume_bounds is None else volume_bounds,
          np.float32,
        ),
        "episode_id": str(index),
        "scene": scene_type,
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
  scene: str | None = None,
  volume_bounds: workspaces.Bounds | None = None,
  overwrite: bool = False,
  progress: bool = True,
) -> tuple[rlds.WriteSummary, common.ConversionStats]:
  """Converts one OpenVLA LIBERO RLDS dataset directory into a vdp_jax RLDS dataset at dst.

  Args:
    src: the TFDS directory (``.../libero_spatial_no_noops/1.0.0`` or its parent).
    dst: dataset directory to create.
    dataset_name: TFDS name (default: from dst's basename).
    embed_fn: text encoder (default: vdp_jax.data.text).
    scene: force the LIBERO scene type for every episode (default: from each file name).
    volume_bounds: stored in the episode metadata (default: the suite's, see ``iter_episodes``).
    overwrite: replace an existing dst.
    progress: tqdm bar.
  """
  stats = common.ConversionStats()
  summary = rlds.write_episodes(
    iter_episodes(os.fspath(src), stats, scene, volume_bounds),
    dst,
    dataset_name or common.default_dataset_name(dst),
    embed_fn=embed_fn,
    overwrite=overwrite,
    progress=progress,
    description="OpenVLA LIBERO RLDS converted by vdp_jax.convert (un-mirrored)",
    extra_info=lambda: {"source": "openvla_rlds", "conversion": stats.as_dict()},
  )
  return summary, stats
