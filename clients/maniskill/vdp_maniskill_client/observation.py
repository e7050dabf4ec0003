"""One wire frame of vdp_jax.serve from a ManiSkill3 observation, built as the ManiSkill converter
(``vdp_jax.convert.maniskill``) builds training data from a recorded one.

ManiSkill3 ``obs_mode="rgb"`` observations hold, batched over the env's sub-scenes (one here):
``sensor_data/<cam>/rgb`` (1, H, W, 3) uint8, upright; ``sensor_param/<cam>/intrinsic_cv``
(1, 3, 3) and ``extrinsic_cv`` (1, 3, 4), OpenCV world -> camera; ``extra/tcp_pose`` (1, 7:
position, quaternion w x y z); ``agent/qpos`` (1, 9). The frame takes them as the converter does:

  * image_<cam>: the rendered image, resized bilinearly (PIL) to the checkpoint's image size with
    K's rows scaled by W'/W and H'/H (``vdp_jax.data.transforms.resize``);
  * extrinsics_<cam>: extrinsic_cv with the row (0, 0, 0, 1) appended;
  * state (8): tcp position, tcp axis-angle (``quat_wxyz_to_axis_angle``, the converter's
    ``common.quat_wxyz_to_axis_angle``: the quaternion with w >= 0, angle in [0, pi]), the two
    finger joints qpos[-2:].

The client cannot import vdp_jax (numpy 2, JAX), so the two formulas are repeated here; the
tests compare the client's frame with the converted dataset's first step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def to_numpy(value: Any) -> np.ndarray:
  """A torch tensor (any device) or array -> numpy."""
  if hasattr(value, "detach"):
    value = value.detach().cpu().numpy()
  return np.asarray(value)


def first(value: Any) -> np.ndarray:
  """The first sub-scene's entry of a batched observation array."""
  return to_numpy(value)[0]


def quat_wxyz_to_axis_angle(quat: np.ndarray) -> np.ndarray:
  """(..., 3) axis-angle of (..., 4) (w, x, y, z) quaternions, the one with w >= 0."""
  q = np.asarray(quat, np.float64)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  q = np.where(q[..., :1] < 0, -q, q)
  sin_half = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
  angle = 2 * np.arctan2(sin_half, q[..., :1])
  return np.where(sin_half > 1e-12, q[..., 1:] / np.maximum(sin_half, 1e-12) * angle, 2 * q[..., 1:])


def resize_intrinsics(K: np.ndarray, old_hw: Sequence[int], new_hw: Sequence[int]) -> np.ndarray:
  """K after resizing its image from old_hw to new_hw (pixel-centre convention: u' = u W'/W)."""
  scale = np.array([new_hw[1] / old_hw[1], new_hw[0] / old_hw[0], 1.0])
  return np.asarray(K, np.float64) * scale[:, None]


def resize_image(image: np.ndarray, new_hw: Sequence[int]) -> np.ndarray:
  """Bilinear PIL resize of an (H, W, 3) uint8 image, the data pipeline's resize."""
  from PIL import Image  # pylint: disable=import-outside-toplevel

  new_h, new_w = (int(s) for s in new_hw)
  if image.shape[:2] == (new_h, new_w):
    return image
  return np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BILINEAR))


def state(obs: Mapping[str, Any]) -> np.ndarray:
  """(8,) tcp position, tcp axis-angle, two finger joint positions."""
  try:
    tcp = first(obs["extra"]["tcp_pose"]).astype(np.float64)
    qpos = first(obs["agent"]["qpos"]).astype(np.float64)
  except KeyError as e:
    raise KeyError(
      f"observation: no {e} (has extra {sorted(obs.get('extra', {}))}, agent {sorted(obs.get('agent', {}))}); "
      "a Panda observation with extra/tcp_pose and agent/qpos is needed"
    ) from e
  return np.concatenate([tcp[:3], quat_wxyz_to_axis_angle(tcp[3:7]), qpos[-2:]]).astype(np.float32)


def camera_image(obs: Mapping[str, Any], camera: str) -> np.ndarray:
  """(H, W, 3) uint8 rendered image of one camera."""
  sensors = obs.get("sensor_data", {})
  if camera not in sensors or "rgb" not in sensors[camera]:
    raise KeyError(
      f"observation: checkpoint camera {camera!r} is not rendered by this env "
      f"(its sensors: {sorted(sensors)}); make the env with obs_mode='rgb' and a robot that has it"
    )
  return np.ascontiguousarray(first(sensors[camera]["rgb"]).astype(np.uint8))


def build_frame(obs: Mapping[str, Any], cameras: Sequence[str], image_hw: Sequence[int]) -> dict[str, np.ndarray]:
  """The wire frame (image_/intrinsics_/extrinsics_<cam> of each checkpoint camera, state) of one
  observation; ``cameras`` are the server metadata's names, ``image_hw`` its image_size."""
  frame: dict[str, np.ndarray] = {}
  for camera in cameras:
    rendered = camera_image(obs, camera)
    params = obs["sensor_param"][camera]
    K = first(params["intrinsic_cv"]).astype(np.float64)
    E = first(params["extrinsic_cv"]).astype(np.float64)
    if E.shape == (3, 4):
      E = np.concatenate([E, [[0.0, 0.0, 0.0, 1.0]]], 0)
    frame[f"image_{camera}"] = np.ascontiguousarray(resize_image(rendered, image_hw))
    frame[f"intrinsics_{camera}"] = resize_intrinsics(K, rendered.shape[:2], image_hw).astype(np.float32)
    frame[f"extrinsics_{camera}"] = E.astype(np.float32)
  frame["state"] = state(obs)
  return frame


def to_env_action(action: np.ndarray, gripper: Mapping[str, float] | None = None) -> np.ndarray:
  """A schema action (delta position, delta axis-angle, gripper with the server metadata's open /
  close values, default -1 / +1) -> ManiSkill's pd_ee_delta_pose action, whose gripper opens at +1
  and closes at -1 (the converter negates it the other way)."""
  out = np.asarray(action, np.float64).reshape(-1).copy()
  if out.shape != (7,):
    raise ValueError(f"action: expected 7 entries (pd_ee_delta_pose), got {out.shape}")
  gripper = gripper or {"open": -1.0, "close": 1.0}
  lo, hi = float(gripper["open"]), float(gripper["close"])
  schema_sign = np.clip(-1.0 + 2.0 * (out[-1] - lo) / (hi - lo), -1.0, 1.0)
  out[-1] = -schema_sign
  return out.astype(np.float32)
