"""One wire frame of vdp_jax.serve from a robosuite / LIBERO env, built as the LIBERO converter
(``vdp_jax.convert.libero``) builds training data.

  * images: robosuite renders in the OpenGL convention (row 0 at the bottom), so each camera image
    is flipped vertically (``img[::-1]``), never mirrored left-right;
  * K from the MuJoCo camera's fovy at the rendered size (f = (H / 2) / tan(fovy / 2), c = (W / 2,
    H / 2)), then the image is resized bilinearly (PIL) to the checkpoint's image size and K's rows
    scaled by W'/W and H'/H, as ``vdp_jax.data.transforms.resize`` does to the converted images;
  * extrinsics world -> camera in OpenCV axes from the camera's pose in the simulation
    (``data.cam_xpos`` / ``cam_xmat``, MuJoCo axes, flipped by diag(1, -1, -1)). For the fixed
    agentview camera this is the pose the converter reads from the scene XML; for the eye-in-hand
    camera the converter composes the same pose from the end-effector pose and the XML's
    hand -> camera offset;
  * state (8) = robot0_eef_pos (the grip site), the axis-angle of robot0_eef_quat (xyzw, the hand
    body) by robosuite's ``quat2axisangle`` (what LIBERO's create_dataset.py stores as ee_ori), and
    robot0_gripper_qpos (the two finger joints, LIBERO's gripper_states).

This module repeats ``vdp_jax.geometry``'s ``fovy_intrinsics``, ``mujoco_camera_extrinsics`` and
``resize_intrinsics`` because the client cannot import vdp_jax (numpy 2, JAX); the tests compare
both on the same camera.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
# Checkpoint camera name (the converter's dataset names) -> MuJoCo camera of robosuite / LIBERO.
CAMERAS = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}


def mujoco_camera(name: str) -> str:
  """The MuJoCo camera that a checkpoint camera name stands for (names not in CAMERAS are taken as
  MuJoCo camera names)."""
  return CAMERAS.get(name, name)


def fovy_intrinsics(fovy_degrees: float, image_hw: Sequence[int]) -> np.ndarray:
  """(3, 3) OpenCV K of a MuJoCo camera of vertical field of view fovy on an (H, W) image."""
  height, width = (int(s) for s in image_hw)
  focal = 0.5 * height / np.tan(np.radians(fovy_degrees) / 2.0)
  return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def resize_intrinsics(K: np.ndarray, old_hw: Sequence[int], new_hw: Sequence[int]) -> np.ndarray:
  """K after resizing its image from old_hw to new_hw (pixel-centre convention: u' = u W'/W)."""
  scale = np.array([new_hw[1] / old_hw[1], new_hw[0] / old_hw[0], 1.0])
  return np.asarray(K, np.float64) * scale[:, None]


def mujoco_camera_extrinsics(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
  """(4, 4) world -> camera (OpenCV axes) of a camera -> world pose (R, p) in MuJoCo camera axes."""
  world_from_camera = np.asarray(rotation, np.float64).reshape(3, 3) @ MUJOCO_TO_OPENCV
  out = np.eye(4)
  out[:3, :3] = world_from_camera.T
  out[:3, 3] = -world_from_camera.T @ np.asarray(position, np.float64)
  return out


def quat2axisangle(quat_xyzw: np.ndarray) -> np.ndarray:
  """robosuite's ``transform_utils.quat2axisangle`` (LIBERO's ee_ori), on a copy of the input."""
  from robosuite.utils import transform_utils  # pylint: disable=import-outside-toplevel

  return np.asarray(transform_utils.quat2axisangle(np.array(quat_xyzw, np.float64)), np.float64)


def resize_image(image: np.ndarray, new_hw: Sequence[int]) -> np.ndarray:
  """Bilinear PIL resize of an (H, W, 3) uint8 image, the data pipeline's resize."""
  from PIL import Image  # pylint: disable=import-outside-toplevel

  new_h, new_w = (int(s) for s in new_hw)
  if image.shape[:2] == (new_h, new_w):
    return image
  return np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BILINEAR))


def camera_pose(sim, camera: str) -> tuple[np.ndarray, np.ndarray, float]:
  """(position (3,), rotation (3, 3) camera -> world in MuJoCo axes, fovy degrees) of a camera."""
  cam_id = sim.model.camera_name2id(camera)
  return (
    np.array(sim.data.cam_xpos[cam_id], np.float64),
    np.array(sim.data.cam_xmat[cam_id], np.float64).reshape(3, 3),
    float(sim.model.cam_fovy[cam_id]),
  )


def state(obs: Mapping[str, Any]) -> np.ndarray:
  """(8,) eef position, eef axis-angle, two finger joint positions."""
  for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"):
    if key not in obs:
      raise KeyError(
        f"observation: the env gives no {key!r} (has {sorted(obs)}); a Panda with a gripper is needed"
      )
  return np.concatenate(
    [
      np.asarray(obs["robot0_eef_pos"], np.float64),
      quat2axisangle(obs["robot0_eef_quat"]),
      np.asarray(obs["robot0_gripper_qpos"], np.float64),
    ]
  ).astype(np.float32)


def build_frame(
  obs: Mapping[str, Any], sim, cameras: Sequence[str], image_hw: Sequence[int]
) -> dict[str, np.ndarray]:
  """The wire frame (image_/intrinsics_/extrinsics_<cam> of each checkpoint camera, state) of one
  env observation; ``cameras`` are the server metadata's names, ``image_hw`` its image_size."""
  frame: dict[str, np.ndarray] = {}
  for name in cameras:
    camera = mujoco_camera(name)
    key = f"{camera}_image"
    if key not in obs:
      raise KeyError(
        f"observation: checkpoint camera {name!r} needs the env to render MuJoCo camera {camera!r} "
        f"(no {key!r}; the env renders {sorted(k for k in obs if k.endswith('_image'))})"
      )
    rendered = np.ascontiguousarray(np.asarray(obs[key], np.uint8)[::-1])  # OpenGL rows -> upright
    position, rotation, fovy = camera_pose(sim, camera)
    K = fovy_intrinsics(fovy, rendered.shape[:2])
    frame[f"image_{name}"] = np.ascontiguousarray(resize_image(rendered, image_hw))
    frame[f"intrinsics_{name}"] = resize_intrinsics(K, rendered.shape[:2], image_hw).astype(np.float32)
    frame[f"extrinsics_{name}"] = mujoco_camera_extrinsics(position, rotation).astype(np.float32)
  frame["state"] = state(obs)
  return frame


def project(points_world: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
  """(N, 2) pixel coordinates (u right, v down, pixel-centre convention) of world points."""
  points = np.asarray(points_world, np.float64).reshape(-1, 3)
  camera = points @ np.asarray(E, np.float64)[:3, :3].T + np.asarray(E, np.float64)[:3, 3]
  uvw = camera @ np.asarray(K, np.float64).T
  return uvw[:, :2] / uvw[:, 2:3]
