"""Helpers shared by the converters: errors that name where, rigid-pose maths and MJCF camera
poses for MuJoCo scenes (robosuite / LIBERO), OpenVLA's no-op rule, and conversion counts.

The MuJoCo camera conventions (axes flip, K from fovy) live in ``vdp_jax.geometry``.
"""

from __future__ import annotations

import dataclasses
import json
import re
import xml.etree.ElementTree as ElementTree
from typing import Any, Sequence

import numpy as np

from vdp_jax.paths import as_path

# OpenVLA's LIBERO regeneration (regenerate_libero_dataset.py) threshold on |action[:6]|.
NOOP_THRESHOLD = 1e-4


class ConversionError(ValueError):
  """Bad source data; the message names the file, the episode and the key."""


@dataclasses.dataclass
class ConversionStats:
  """Counts a converter reports (also stored in the dataset's metadata.json)."""

  source_files: int = 0
  episodes_read: int = 0
  episodes_written: int = 0
  episodes_dropped_failed: int = 0
  steps_read: int = 0
  steps_written: int = 0
  noop_steps_removed: int = 0

  def as_dict(self) -> dict[str, int]:
    return dataclasses.asdict(self)

  def summary(self) -> str:
    return (
      f"{self.episodes_written}/{self.episodes_read} episodes written from {self.source_files} "
      f"file(s); {self.episodes_dropped_failed} failed demonstrations dropped; "
      f"{self.noop_steps_removed}/{self.steps_read} no-op steps removed; "
      f"{self.steps_written} steps written"
    )


# --------------------------------------------------------------------------- rotations


def quat_wxyz_to_matrix(quat: Sequence[float]) -> np.ndarray:
  """(3, 3) rotation of a (w, x, y, z) quaternion (MuJoCo order), normalized first."""
  w, x, y, z = np.asarray(quat, np.float64) / np.linalg.norm(quat)
  return np.array(
    [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
  )


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
  """(..., 3, 3) rotations of (..., 3) axis-angle vectors (Rodrigues)."""
  v = np.asarray(axis_angle, np.float64)
  angle = np.linalg.norm(v, axis=-1, keepdims=True)  # (..., 1)
  axis = np.where(angle > 1e-12, v / np.maximum(angle, 1e-12), 0.0)  # (..., 3)
  x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
  zero = np.zeros_like(x)
  cross = np.stack(
    [np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2
  )  # (..., 3, 3)
  s, c = np.sin(angle)[..., None], np.cos(angle)[..., None]
  return np.eye(3) + s * cross + (1 - c) * (cross @ cross)


def quat_wxyz_to_axis_angle(quat: np.ndarray) -> np.ndarray:
  """(..., 3) axis-angle of (..., 4) (w, x, y, z) quaternions; q and -q give the same rotation,
  the one with w >= 0 (angle in [0, pi]) is returned."""
  q = np.asarray(quat, np.float64)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  q = np.where(q[..., :1] < 0, -q, q)
  sin_half = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
  angle = 2 * np.arctan2(sin_half, q[..., :1])
  return np.where(sin_half > 1e-12, q[..., 1:] / np.maximum(sin_half, 1e-12) * angle, 2 * q[..., 1:])


def pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
  """(..., 4, 4) rigid transforms of (..., 3, 3) rotations and (..., 3) translations."""
  rotation = np.asarray(rotation, np.float64)
  out = np.zeros(rotation.shape[:-2] + (4, 4))
  out[..., :3, :3] = rotation
  out[..., :3, 3] = translation
  out[..., 3, 3] = 1.0
  return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
  """(..., 4, 4) inverse of rigid transforms."""
  R = np.swapaxes(pose[..., :3, :3], -1, -2)
  return pose_matrix(R, -(R @ pose[..., :3, 3:])[..., 0])


# --------------------------------------------------------------------------- MJCF scenes


def _local_pose(element) -> np.ndarray:
  pos = np.array([float(v) for v in element.get("pos", "0 0 0").split()])
  if element.get("quat") is not None:
    rotation = quat_wxyz_to_matrix([float(v) for v in element.get("quat").split()])
  elif element.get("axisangle") is not None:
    values = [float(v) for v in element.get("axisangle").split()]
    rotation = axis_angle_to_matrix(np.asarray(values[:3]) / np.linalg.norm(values[:3]) * values[3])
  elif (
    element.get("euler") is not None or element.get("xyaxes") is not None or element.get("zaxis") is not None
  ):
    raise ConversionError(
      f"MJCF element {element.tag} {element.get('name')!r}: only pos/quat/axisangle "
      "orientations are supported"
    )
  else:
    rotation = np.eye(3)
  return pose_matrix(rotation, pos)


@dataclasses.dataclass(frozen=True)
class MJCFCamera:
  """A camera of an MJCF scene: pose relative to ``frame`` (world or a body), MuJoCo axes.

  Attributes:
    name: camera name.
    fovy: vertical field of view, degrees.
    pose: (4, 4) camera -> frame (MuJoCo camera axes).
    frame: "world" for a camera fixed in the world (no joint on its body chain), else the
      name of its parent body.
    chain_has_joint: whether some body between the world and the camera has a joint.
  """

  name: str
  fovy: float
  pose: np.ndarray
  frame: str
  chain_has_joint: bool


def mjcf_cameras(xml: str, where: str) -> dict[str, MJCFCamera]:
  """Cameras of an MJCF XML string (a LIBERO demo's ``model_file``), poses composed along
  their body chain up to the first body with a joint (or the world)."""
  try:
    root = ElementTree.fromstring(xml)
  except ElementTree.ParseError as e:
    raise ConversionError(f"{where}: cannot parse the MJCF XML: {e}") from e
  worldbody = root.find("worldbody")
  if worldbody is None:
    raise ConversionError(f"{where}: MJCF XML has no <worldbody>")
  cameras: dict[str, MJCFCamera] = {}

  def visit(element, pose_in_frame, frame, chain_has_joint):
    for child in element:
      if child.tag == "camera":
        cameras[child.get("name", "")] = MJCFCamera(
          name=child.get("name", ""),
          fovy=float(child.get("fovy", "45")),
          pose=pose_in_frame @ _local_pose(child),
          frame=frame,
          chain_has_joint=chain_has_joint,
        )
      elif child.tag == "body":
        moving = any(g.tag in ("joint", "freejoint") for g in child)
        if moving or chain_has_joint:
          visit(child, np.eye(4), child.get("name", ""), True)
        else:
          visit(child, pose_in_frame @ _local_pose(child), frame, False)

  visit(worldbody, np.eye(4), "world", False)
  return cameras


def mjcf_relative_pose(xml: str, body: str, child: str, where: str) -> np.ndarray:
  """(4, 4) pose of element ``child`` (camera, site or body, by name) in the frame of body
  ``body``, composing local poses down the tree (``child`` must be inside ``body``)."""
  root = ElementTree.fromstring(xml)
  for element in root.iter("body"):
    if element.get("name") == body:
      found = _find_below(element, child, np.eye(4))
      if found is None:
        raise ConversionError(f"{where}: MJCF element {child!r} is not inside body {body!r}")
      return found
  raise ConversionError(f"{where}: MJCF XML has no body {body!r}")


def _find_below(element, name, pose):
  for child in element:
    if child.tag in ("camera", "site", "body") and child.get("name") == name:
      return pose @ _local_pose(child)
    if child.tag == "body":
      found = _find_below(child, name, pose @ _local_pose(child))
      if found is not None:
        return found
  return None


# --------------------------------------------------------------------------- steps


def noop_mask(actions: np.ndarray, threshold: float = NOOP_THRESHOLD) -> np.ndarray:
  """(T,) bool, True for steps OpenVLA's LIBERO regeneration removes as no-ops.

  A step is a no-op when |action[:6]| < threshold and its gripper command equals that of the
  previous *kept* step (the first step only needs the small motion), as in
  ``is_noop(action, prev_action)`` of openvla/experiments/robot/libero/regenerate_libero_dataset.py.
  """
  actions = np.asarray(actions)
  mask = np.zeros(len(actions), bool)
  previous = None
  for t, action in enumerate(actions):
    still = np.linalg.norm(action[:-1]) < threshold
    if still and (previous is None or action[-1] == previous[-1]):
      mask[t] = True
    else:
      previous = action
  return mask


def rlds_flags(num_steps: int, terminal: bool) -> dict[str, np.ndarray]:
  """RLDS reward / discount / is_first / is_last / is_terminal of a demonstration."""
  last = np.arange(num_steps) == num_steps - 1
  return {
    "reward": (last & terminal).astype(np.float32),
    "discount": np.ones(num_steps, np.float32),
    "is_first": np.arange(num_steps) == 0,
    "is_last": last,
    "is_terminal": last & terminal,
  }


def load_json_attr(value: Any, where: str, key: str) -> Any:
  if isinstance(value, bytes):
    value = value.decode("utf-8")
  try:
    return json.loads(value)
  except (TypeError, json.JSONDecodeError) as e:
    raise ConversionError(f"{where}: key {key!r}: not valid JSON: {e}") from e


def default_dataset_name(dst) -> str:
  """A valid TFDS dataset name from the destination directory's basename."""
  base = re.sub(r"[^a-z0-9_]", "_", as_path(dst).name.lower())
  return base if re.match(r"[a-z]", base) else f"ds_{base}"
