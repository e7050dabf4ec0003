"""Tiny synthetic episodes in the vdp_jax RLDS schema and a deterministic fake text embedder."""

from __future__ import annotations

import hashlib

import numpy as np

TEXT_DIM = 16


def fake_embed(texts: list[str]) -> np.ndarray:
  """(len(texts), TEXT_DIM) float32, seeded by a hash of each text (stable across runs)."""
  rows = []
  for text in texts:
    seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
    rows.append(np.random.default_rng(seed).standard_normal(TEXT_DIM))
  return np.asarray(rows, dtype=np.float32)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """(4, 4) world -> camera (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
  eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
  forward = target - eye
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, up)
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  rotation = np.stack([right, down, forward])  # rows: camera axes in world coordinates
  extrinsics = np.eye(4)
  extrinsics[:3, :3] = rotation
  extrinsics[:3, 3] = -rotation @ eye
  return extrinsics


def pinhole(fx, fy, cx, cy) -> np.ndarray:
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def make_episode(
  num_steps: int = 10,
  hw=(32, 32),
  cameras=("front", "wrist"),
  seed: int = 0,
  instruction: str = "pick up the red block",
  depth: bool = False,
  gripper_flips=(4,),
) -> dict:
  """A random-but-valid episode; state[:3] moves along a line, the gripper closes at
  ``gripper_flips`` (the action's last entry switches sign there)."""
  rng = np.random.default_rng(seed)
  T = num_steps
  height, width = hw
  obs = {}
  for index, cam in enumerate(cameras):
    # Smooth images (JPEG keeps them to a few levels) that differ per step and camera.
    rows, cols = np.mgrid[0:height, 0:width]
    base = np.stack([rows * 255 / height, cols * 255 / width, np.full_like(rows, 40.0 * index)], -1)
    shift = rng.integers(0, 100, (T, 1, 1, 3))
    obs[f"image_{cam}"] = ((base[None] + shift) % 256).astype(np.uint8)
    K = pinhole(30.0 + index, 31.0, width / 2, height / 2)
    E = look_at((1.0 + 0.1 * index, 0.2, 1.0), (0.0, 0.0, 0.2))
    obs[f"intrinsics_{cam}"] = np.broadcast_to(K, (T, 3, 3)).astype(np.float32)
    obs[f"extrinsics_{cam}"] = np.broadcast_to(E, (T, 4, 4)).astype(np.float32)
    if depth:
      obs[f"depth_{cam}"] = rng.uniform(0.5, 2.0, (T, height, width)).astype(np.float32)
  positions = np.linspace([0.0, 0.0, 0.1], [0.2, 0.1, 0.3], T)
  gripper = -np.ones(T)
  for flip in gripper_flips:
    gripper[flip:] *= -1
  finger = np.where(gripper > 0, 0.001, 0.04)  # Panda finger qpos: closed ~0, open 0.04
  state = np.concatenate([positions, rng.normal(size=(T, 3)) * 0.1, np.stack([finger, -finger], 1)], axis=1)
  obs["state"] = state.astype(np.float32)
  action = np.concatenate([rng.normal(size=(T, 6)) * 0.1, gripper[:, None]], axis=1)
  return {
    "steps": {
      "observation": obs,
      "action": action.astype(np.float32),
      "language_instruction": instruction,
      "reward": (np.arange(T) == T - 1).astype(np.float32),
      "discount": np.ones(T, np.float32),
      "is_first": np.arange(T) == 0,
      "is_last": np.arange(T) == T - 1,
      "is_terminal": np.arange(T) == T - 1,
    },
    "episode_metadata": {
      "file_path": f"synthetic_{seed}.hdf5",
      "success": True,
      "volume_bounds": np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]], np.float32),
    },
  }
