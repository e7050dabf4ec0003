"""Trajectory and frame transforms that turn RLDS episodes into training samples.

Two stages, as in octo: cheap whole-trajectory transforms first (window indices with pad
masks, auxiliary-mask inputs, normalization statistics), then per-frame work only for the
frames a sample uses (JPEG decode, resize, random shift / crop), each frame transform
updating the intrinsics so that Eq. 2 still projects world points onto the right pixels.

A sample (one time step t of one episode) is the policy's observation plus training targets
(paper Sec. IV: frames (t-1, t), 8-D state, action chunks of 16):

    images             uint8   (T_obs, Ncam, H, W, 3)   oldest first, index -1 is t
    intrinsics         float32 (T_obs, Ncam, 3, 3)      K of the (H, W) image after transforms
    extrinsics         float32 (T_obs, Ncam, 4, 4)      world -> camera
    state              float32 (T_obs, 8)
    obs_pad_mask       bool    (T_obs,)                 False where t - k < 0 (frame 0 repeated)
    language_embedding float32 (D,)
    actions            float32 (Ha, 7)                  env units (the policy normalizes)
    action_pad_mask    bool    (Ha,)                    False past the episode end (last action repeated)
    aux_points         float32 (K, 3)                   eef positions where the gripper opens / closes
    aux_points_valid   bool    (K,)
    depth              float32 (T_obs, Ncam, H, W)      only with SampleConfig.depth (GT-depth
                                                        ablation, Table IV e): camera z in metres,
                                                        0 = no hit, pixel-aligned with images

Masks follow octo's convention: True marks a real entry.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vdp_jax import geometry
from vdp_jax.data import schema

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- trajectory level


def window_indices(num_steps: int, obs_horizon: int = 2, action_horizon: int = 16) -> dict[str, np.ndarray]:
  """Observation-window and action-chunk indices for every step of one episode (octo style).

  Args:
    num_steps: T, steps in the episode.
    obs_horizon: frames per observation, ending at t (2: t-1 and t).
    action_horizon: actions per chunk, starting at t.

  Returns:
    obs_index (T, obs_horizon) int: step of each frame, clamped to 0 at the episode start.
    obs_pad_mask (T, obs_horizon) bool: False where the unclamped index was < 0.
    action_index (T, action_horizon) int: step of each action, clamped to T - 1 at the end.
    action_pad_mask (T, action_horizon) bool: False where the unclamped index was >= T.
  """
  if num_steps < 1 or obs_horizon < 1 or action_horizon < 1:
    raise ValueError(
      f"window_indices needs num_steps, obs_horizon, action_horizon >= 1; got "
      f"{num_steps}, {obs_horizon}, {action_horizon}"
    )
  steps = np.arange(num_steps)[:, None]  # (T, 1)
  obs_index = steps + np.arange(-obs_horizon + 1, 1)[None, :]  # (T, Ho): t-Ho+1 .. t
  action_index = steps + np.arange(action_horizon)[None, :]  # (T, Ha): t .. t+Ha-1
  return {
    "obs_index": np.maximum(obs_index, 0),  # (T, Ho)
    "obs_pad_mask": obs_index >= 0,  # (T, Ho)
    "action_index": np.minimum(action_index, num_steps - 1),  # (T, Ha)
    "action_pad_mask": action_index < num_steps,  # (T, Ha)
  }


def gripper_opening_width(states: np.ndarray) -> np.ndarray:
  """Gripper opening |q6| + |q7| from the 8-D state (eef pos 3, axis-angle 3, finger qpos 2).

  The sum of absolute finger positions is the opening width for both sign conventions in
  use: robosuite/LIBERO's Panda fingers move symmetrically with opposite signs (+q, -q) and
  ManiSkill's with equal signs (+q, +q).

  Args:
    states: (T, 8) states.

  Returns:
    (T,) float64 widths.
  """
  states = np.asarray(states, dtype=np.float64)
  return np.abs(states[:, 6]) + np.abs(states[:, 7])


def gripper_change_points(states: np.ndarray, min_width_range: float = 0.01) -> np.ndarray:
  """End-effector positions where the gripper switches between open and closed.

  The opening width (``gripper_opening_width``) is binarised at the midpoint between the
  episode's min and max width (closed = below it); a change point is a step t >= 1 whose
  state differs from step t - 1, and its position is the eef position states[t, :3] at
  that step. If the width varies by less than ``min_width_range`` over the episode the
  gripper never really moved (only sensor noise) and no change is reported.

  Args:
    states: (T, 8) per-step states of one episode (host numpy).
    min_width_range: minimum max - min opening width (metres of finger travel, summed
      over both fingers) for any change to be detected. The Panda's full range is 0.08.

  Returns:
    (K, 3) float32 positions in time order; (0, 3) when the gripper never changes.
  """
  states = np.asarray(states, dtype=np.float64)
  if states.ndim != 2 or states.shape[1] != 8:
    raise ValueError(
      f"states: expected (T, 8) = eef pos (3), axis-angle (3), gripper qpos (2), got {states.shape}"
    )
  if states.shape[0] < 2:
    return np.zeros((0, 3), np.float32)
  width = gripper_opening_width(states)
  low, high = width.min(), width.max()
  if high - low < min_width_range:
    return np.zeros((0, 3), np.float32)
  closed = width < 0.5 * (low + high)
  steps = np.nonzero(closed[1:] != closed[:-1])[0] + 1
  return states[steps, :3].astype(np.float32)


def pad_points(points: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
  """Pads (k, 3) points to a fixed (K, 3) with a validity mask (host numpy).

  Args:
    points: (k, 3) points, k <= num_points.
    num_points: K.

  Returns:
    points (K, 3) float32 (zeros after the first k), valid (K,) bool.

  Raises:
    ValueError: if k > K (raise K rather than silently dropping supervision).
  """
  points = np.asarray(points, dtype=np.float32)
  if points.size == 0:
    points = np.zeros((0, 3), np.float32)
  elif points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"points: expected (k, 3), got {points.shape}")
  if points.shape[0] > num_points:
    raise ValueError(
      f"points: got {points.shape[0]} points, more than num_points = {num_points}; increase num_points"
    )
  padded = np.zeros((num_points, 3), np.float32)
  padded[: points.shape[0]] = points
  valid = np.arange(num_points) < points.shape[0]
  return padded, valid


def aux_points(state: np.ndarray, max_points: int = 8) -> tuple[np.ndarray, np.ndarray]:
  """Auxiliary-mask inputs of an episode (paper Sec. III-B): eef positions where the gripper
  opens or closes, padded to ``max_points``.

  The change points are ``gripper_change_points`` (the finger opening width binarised at its
  mid-range), the definition the auxiliary loss of ``vdp_jax.models.tokens`` reads too. The
  current end-effector position is also part of the mask; the policy reads it from the state.

  Args:
    state: (T, 8) eef position (3), axis-angle (3), finger qpos (2).
    max_points: K; an episode with more changes raises (increase K rather than silently
      dropping supervision).

  Returns:
    points (K, 3) float32 (zeros where invalid), valid (K,) bool.
  """
  return pad_points(gripper_change_points(state), max_points)


# --------------------------------------------------------------------------- normalization


def _episode_minmax(raw: Mapping[str, Any]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  steps = raw["steps"]
  return {
    "action": (steps["action"].min(0), steps["action"].max(0)),
    "state": (steps["observation"]["state"].min(0), steps["observation"]["state"].max(0)),
  }


# Statistics keys and the episode keys they come from.
_STATS_KEYS = {"action": "steps/action", "state": "steps/observation/state"}


def _stats_cache_key(dataset) -> str:
  """``dataset.fingerprint()`` where the dataset has one (RLDSDataset: changes with any file),
  else its ``dataset_hash``."""
  fingerprint = getattr(dataset, "fingerprint", None)
  return fingerprint() if callable(fingerprint) else dataset.dataset_hash


def check_norm_stats(stats: Mapping[str, Any], where: str) -> None:
  """Raises ValueError naming ``where`` and the key unless ``stats`` holds finite action and state
  min / max lists of matching lengths (a NaN there passes every later check and makes the policy
  output NaN)."""
  for key in _STATS_KEYS:
    try:
      low = np.asarray(stats[key]["min"], np.float64)
      high = np.asarray(stats[key]["max"], np.float64)
    except (KeyError, TypeError, ValueError) as e:
      raise ValueError(f"{where}: key '{key}': expected {{'min': [...], 'max': [...]}}; got {e!r}") from e
    if low.ndim != 1 or low.shape != high.shape:
      raise ValueError(f"{where}: key '{key}': min {low.shape} and max {high.shape} must be equal 1-D")
    for side, values in (("min", low), ("max", high)):
      if not np.isfinite(values).all():
        raise ValueError(f"{where}: key '{key}/{side}': non-finite values {values.tolist()}")


def compute_norm_stats(dataset, cache_dir: str | os.PathLike | None = None) -> dict[str, Any]:
  """Min/max of actions and states over a dataset (maps them to [-1, 1] in the policy).

  Computed once and cached as JSON under ``cache_dir`` (default ``~/.cache/vdp_jax/norm_stats``)
  keyed by the dataset's ``fingerprint()`` (``RLDSDataset.fingerprint``: changes when any file
  of the dataset is rewritten, truncated or replaced), so a changed or damaged dataset never
  reuses stale statistics. A cache file that is unreadable or holds non-finite values is
  computed again.

  Args:
    dataset: a ``vdp_jax.data.rlds.RLDSDataset`` (anything with ``dataset_hash``, ``__len__``
      and ``raw(i)`` returning stacked ``steps/action`` and ``steps/observation/state``;
      ``fingerprint()`` and ``path`` are used where present).
    cache_dir: where to keep ``<key>.json``; None for the default.

  Returns:
    {"action": {"min": [7], "max": [7]}, "state": {"min": [8], "max": [8]},
     "num_steps": int, "dataset_hash": str} (lists of floats; JSON-able, the format
    ``make_policy(config, norm_stats=...)`` takes).

  Raises:
    schema.SchemaError: an action or state is not finite; naming the dataset, episode, key and
      step (``RLDSDataset.raw`` raises it first for every float key).
  """
  cache = Path(cache_dir if cache_dir is not None else Path.home() / ".cache" / "vdp_jax" / "norm_stats")
  path = cache / f"{_stats_cache_key(dataset)[:32]}.json"
  if path.exists():
    try:
      with open(path, encoding="utf-8") as f:
        cached = json.load(f)
      check_norm_stats(cached, str(path))
      return cached
    except ValueError as e:  # json.JSONDecodeError is a ValueError
      log.warning("%s: computing the statistics again (cache file unusable: %s)", path, e)
  name = getattr(dataset, "path", type(dataset).__name__)
  low: dict[str, np.ndarray] = {}
  high: dict[str, np.ndarray] = {}
  num_steps = 0
  for index in range(len(dataset)):
    raw = dataset.raw(index)
    num_steps += len(raw["steps"]["action"])
    for key, (lo, hi) in _episode_minmax(raw).items():
      if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        values = raw["steps"]["action"] if key == "action" else raw["steps"]["observation"]["state"]
        file_path = raw.get("episode_metadata", {}).get("file_path")
        file_path = file_path.decode("utf-8") if isinstance(file_path, bytes) else file_path
        schema.check_finite(
          f"{name}: episode {index}" + (f" ({file_path})" if file_path else ""),
          _STATS_KEYS[key],
          values,
          "; the min/max statistics would be NaN: fix the source data and convert or collect it again",
        )
      low[key] = lo if key not in low else np.minimum(low[key], lo)
      high[key] = hi if key not in high else np.maximum(high[key], hi)
  stats = {
    key: {"min": low[key].astype(float).tolist(), "max": high[key].astype(float).tolist()} for key in low
  }
  stats.update(num_steps=num_steps, dataset_hash=dataset.dataset_hash)
  cache.mkdir(parents=True, exist_ok=True)
  tmp = path.with_suffix(f".tmp{os.getpid()}")
  with open(tmp, "w", encoding="utf-8") as f:
    json.dump(stats, f, indent=1)
  os.replace(tmp, path)
  return stats


def merge_norm_stats(stats: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
  """Statistics of a mixture: elementwise min of mins and max of maxes (each must be finite)."""
  if not stats:
    raise ValueError("merge_norm_stats needs at least one statistics dict")
  for index, item in enumerate(stats):
    check_norm_stats(item, f"merge_norm_stats: statistics {index} (dataset_hash {item.get('dataset_hash')})")
  merged: dict[str, Any] = {}
  for key in _STATS_KEYS:
    merged[key] = {
      "min": np.min([s[key]["min"] for s in stats], 0).tolist(),
      "max": np.max([s[key]["max"] for s in stats], 0).tolist(),
    }
  merged["num_steps"] = int(sum(s.get("num_steps", 0) for s in stats))
  merged["dataset_hash"] = hashlib.sha256(
    "".join(sorted(s.get("dataset_hash", "") for s in stats)).encode()
  ).hexdigest()
  return merged


def normalize(x: np.ndarray, stats: Mapping[str, Any], constant_halfwidth: float = 1.0) -> np.ndarray:
  """[min, max] -> [-1, 1] per dimension, as the policy does (models/policy.py `_minmax`).

  Constant dimensions get the range [c - constant_halfwidth, c + constant_halfwidth]: 1 for the
  state, policy.ACTION_CONSTANT_HALFWIDTH (0: the dimension maps to 0) for actions.
  """
  low = np.asarray(stats["min"], np.float32)
  high = np.asarray(stats["max"], np.float32)
  same = (high - low) < 1e-6
  low, high = np.where(same, low - constant_halfwidth, low), np.where(same, low + constant_halfwidth, high)
  span = high - low
  out = 2.0 * (np.asarray(x, np.float32) - low) / np.where(span > 0, span, 1.0) - 1.0
  return np.where(span > 0, out, 0.0).astype(np.float32)


# --------------------------------------------------------------------------- frame level


def decode_frames(encoded: Sequence[bytes]) -> np.ndarray:
  """(N, H, W, 3) uint8 from N JPEG / PNG byte strings."""
  from vdp_jax.data.rlds import decode_image  # pylint: disable=import-outside-toplevel

  return np.stack([decode_image(b) for b in encoded])


def resize(
  images: np.ndarray, intrinsics: np.ndarray, new_hw: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
  """Bilinear resize of images and the matching intrinsics.

  PIL samples output pixel centre u' at input u = u' W / W' (pixel-centre convention), which is
  exactly the map ``geometry.resize_intrinsics`` assumes.

  Args:
    images: (N, H, W, 3) uint8.
    intrinsics: (N, 3, 3) K of each image.
    new_hw: (H', W').

  Returns:
    images (N, H', W', 3) uint8, intrinsics (N, 3, 3) float32.
  """
  from PIL import Image  # pylint: disable=import-outside-toplevel

  new_h, new_w = (int(s) for s in new_hw)
  old_hw = images.shape[1:3]
  if tuple(old_hw) == (new_h, new_w):
    return images, np.asarray(intrinsics, np.float32)
  out = np.stack([np.asarray(Image.fromarray(im).resize((new_w, new_h), Image.BILINEAR)) for im in images])
  return out, geometry.resize_intrinsics(np.asarray(intrinsics, np.float32), old_hw, (new_h, new_w))


def crop(
  images: np.ndarray, intrinsics: np.ndarray, top: int, left: int, crop_hw: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
  """Crops (N, H, W, 3) images to rows [top, top + h), cols [left, left + w); the window may
  stick out of the image (edge pixels are replicated, as in DrQ's random shift) but must
  overlap it.

  Returns:
    images (N, h, w, 3), intrinsics (N, 3, 3) float32 with cx -= left, cy -= top.
  """
  height, width = images.shape[1:3]
  crop_h, crop_w = (int(s) for s in crop_hw)
  top, left = int(top), int(left)
  row_in, row_end = max(top, 0), min(top + crop_h, height)  # source rows inside the image
  col_in, col_end = max(left, 0), min(left + crop_w, width)
  if row_in >= row_end or col_in >= col_end:
    raise ValueError(
      f"crop: window rows [{top}, {top + crop_h}) x cols [{left}, {left + crop_w}) does not "
      f"overlap the ({height}, {width}) image"
    )
  # Copy the part of the window inside the image, then replicate its edge rows / columns into the
  # part that sticks out (DrQ's replicate padding); far cheaper than np.pad or index arrays.
  r0, r1, c0, c1 = row_in - top, row_end - top, col_in - left, col_end - left
  out = np.empty((images.shape[0], crop_h, crop_w) + images.shape[3:], images.dtype)  # (N, h, w, 3)
  out[:, r0:r1, c0:c1] = images[:, row_in:row_end, col_in:col_end]
  out[:, :r0, c0:c1] = out[:, r0 : r0 + 1, c0:c1]
  out[:, r1:, c0:c1] = out[:, r1 - 1 : r1, c0:c1]
  out[:, :, :c0] = out[:, :, c0 : c0 + 1]
  out[:, :, c1:] = out[:, :, c1 - 1 : c1]
  return out, geometry.crop_intrinsics(np.asarray(intrinsics, np.float32), top, left)


def resize_depth(depth: np.ndarray, new_hw: Sequence[int]) -> np.ndarray:
  """Nearest-neighbour resize of depth maps (never interpolated: a blend of a foreground and a
  background depth across an edge is a point on neither surface).

  Output pixel centre v' = i' + 0.5 maps to input v = v' H / H' (the map of
  ``geometry.resize_intrinsics``, as for the images); the output takes the input pixel that
  contains it, row floor(v) (a centre exactly on a pixel border takes the later pixel).

  Args:
    depth: (N, H, W) float.
    new_hw: (H', W').

  Returns:
    (N, H', W') float32.
  """
  new_h, new_w = (int(s) for s in new_hw)
  height, width = depth.shape[1:3]
  depth = np.asarray(depth, np.float32)
  if (height, width) == (new_h, new_w):
    return depth
  rows = np.minimum(((np.arange(new_h) + 0.5) * height / new_h).astype(np.int64), height - 1)  # (H',)
  cols = np.minimum(((np.arange(new_w) + 0.5) * width / new_w).astype(np.int64), width - 1)  # (W',)
  return depth[:, rows[:, None], cols[None, :]]


def crop_depth(depth: np.ndarray, top: int, left: int, crop_hw: Sequence[int]) -> np.ndarray:
  """Crops (N, H, W) depth maps with the window of ``crop``; where the window sticks out of the
  map the depth is 0 ("no hit"), not replicated as the image edges are: a replicated depth
  unprojected along the shifted pixel's ray would invent a surface point.

  Returns:
    (N, h, w) float32.
  """
  height, width = depth.shape[1:3]
  crop_h, crop_w = (int(s) for s in crop_hw)
  top, left = int(top), int(left)
  row_in, row_end = max(top, 0), min(top + crop_h, height)
  col_in, col_end = max(left, 0), min(left + crop_w, width)
  if row_in >= row_end or col_in >= col_end:
    raise ValueError(
      f"crop_depth: window rows [{top}, {top + crop_h}) x cols [{left}, {left + crop_w}) does not "
      f"overlap the ({height}, {width}) depth map"
    )
  out = np.zeros((depth.shape[0], crop_h, crop_w), np.float32)  # (N, h, w)
  out[:, row_in - top : row_end - top, col_in - left : col_end - left] = depth[
    :, row_in:row_end, col_in:col_end
  ]
  return out


@dataclasses.dataclass(frozen=True)
class FrameConfig:
  """Per-frame processing of one sample.

  Attributes:
    image_hw: (H, W) every output image has.
    augment: "none", "shift" (DrQ: replicate-pad by ``shift_pad`` pixels of the output and
      crop back at a random offset) or "crop" (random crop of ``crop_scale`` of each side,
      resized to image_hw).
    shift_pad: pixels for "shift".
    crop_scale: side fraction for "crop".
  """

  image_hw: tuple[int, int] = (256, 256)
  augment: str = "none"
  shift_pad: int = 8
  crop_scale: float = 0.9

  def __post_init__(self):
    if self.augment not in ("none", "shift", "crop"):
      raise ValueError(f"FrameConfig.augment must be 'none', 'shift' or 'crop'; got {self.augment!r}")
    if not 0.0 < self.crop_scale <= 1.0:
      raise ValueError(f"FrameConfig.crop_scale must be in (0, 1]; got {self.crop_scale}")


def _draw_windows(
  config: FrameConfig, in_hw: Sequence[int], rng: np.random.Generator | None
) -> tuple[tuple[int, int, int, int] | None, tuple[int, int] | None]:
  """The random windows of one sample's frames of one camera: the crop (top, left, h, w) on the
  input before the resize ("crop"), or the shift (top, left) after it ("shift"); None if unused."""
  augment = config.augment if rng is not None else "none"
  if augment == "crop":
    height, width = (int(s) for s in in_hw)
    crop_h = max(1, int(round(height * config.crop_scale)))
    crop_w = max(1, int(round(width * config.crop_scale)))
    top = int(rng.integers(0, height - crop_h + 1))
    left = int(rng.integers(0, width - crop_w + 1))
    return (top, left, crop_h, crop_w), None
  if augment == "shift":
    pad = config.shift_pad
    top, left = (int(v) for v in rng.integers(-pad, pad + 1, size=2))
    return None, (top, left)
  return None, None


def process_frames(
  images: np.ndarray, intrinsics: np.ndarray, config: FrameConfig, rng: np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray]:
  """Resize and augment the frames of one camera in one sample (same crop for all frames, so
  the (t-1, t) pair stays aligned).

  Args:
    images: (N, H, W, 3) uint8 decoded frames of one camera.
    intrinsics: (N, 3, 3).
    config: FrameConfig.
    rng: numpy Generator for augmentation (None: no augmentation).

  Returns:
    images (N, H', W', 3) uint8 and intrinsics (N, 3, 3) float32 at config.image_hw.
  """
  images, intrinsics, _ = process_frames_with_depth(images, None, intrinsics, config, rng)
  return images, intrinsics


def process_frames_with_depth(
  images: np.ndarray,
  depth: np.ndarray | None,
  intrinsics: np.ndarray,
  config: FrameConfig,
  rng: np.random.Generator | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
  """``process_frames`` that also takes the camera's depth maps through the same windows.

  Depth is resized nearest-neighbour (``resize_depth``) and is 0 where a shift window leaves the
  map (``crop_depth``), so every depth pixel stays on the ray of its pixel under the returned
  intrinsics (the GT-depth ablation unprojects it with them).

  Args:
    images: (N, H, W, 3) uint8 decoded frames of one camera.
    depth: (N, H, W) float metres of the same frames, or None.
    intrinsics: (N, 3, 3).
    config: FrameConfig.
    rng: numpy Generator for augmentation (None: no augmentation).

  Returns:
    images (N, H', W', 3) uint8, intrinsics (N, 3, 3) float32 and depth (N, H', W') float32 (None
    if depth is None) at config.image_hw.
  """
  out_hw = tuple(int(s) for s in config.image_hw)
  if depth is not None and tuple(depth.shape) != tuple(images.shape[:3]):
    raise ValueError(
      f"depth: expected (N, H, W) = {tuple(images.shape[:3])} to match the images, got {tuple(depth.shape)}"
    )
  crop_window, shift = _draw_windows(config, images.shape[1:3], rng)
  if crop_window is not None:
    top, left, crop_h, crop_w = crop_window
    images, intrinsics = crop(images, intrinsics, top, left, (crop_h, crop_w))
    if depth is not None:
      depth = crop_depth(depth, top, left, (crop_h, crop_w))
  images, intrinsics = resize(images, intrinsics, out_hw)
  if depth is not None:
    depth = resize_depth(depth, out_hw)
  if shift is not None:
    images, intrinsics = crop(images, intrinsics, shift[0], shift[1], out_hw)
    if depth is not None:
      depth = crop_depth(depth, shift[0], shift[1], out_hw)
  return images, np.asarray(intrinsics, np.float32), depth


# --------------------------------------------------------------------------- one sample


@dataclasses.dataclass(frozen=True)
class SampleConfig:
  """What a training sample contains.

  Attributes:
    cameras: camera names in the order of the Ncam axis (None: the dataset's, sorted).
    obs_horizon: frames per observation (2: t-1, t).
    action_horizon: actions per chunk (16).
    max_aux_points: K for aux_points.
    frames: per-frame processing.
    depth: also stack the episode's ``depth_<cam>`` into ``depth`` (T_obs, Ncam, H, W), through
      the same frame windows as the images (GT-depth ablation); the dataset must have them.
  """

  cameras: tuple[str, ...] | None = None
  obs_horizon: int = 2
  action_horizon: int = 16
  max_aux_points: int = 8
  frames: FrameConfig = FrameConfig()
  depth: bool = False


def make_sample(
  raw: Mapping[str, Any],
  step: int,
  config: SampleConfig,
  rng: np.random.Generator | None = None,
  windows: Mapping[str, np.ndarray] | None = None,
  aux: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
  """One training sample at ``step`` of a parsed episode (``RLDSDataset.raw``), decoding only
  the frames it uses. Shapes are in the module docstring.

  Args:
    raw: parsed episode (images as encoded bytes or already-decoded uint8 arrays).
    step: t.
    config: SampleConfig.
    rng: generator for augmentation; None disables augmentation.
    windows / aux: precomputed ``window_indices`` / ``aux_points`` of this episode (computed
      here when None).
  """
  steps = raw["steps"]
  obs = steps["observation"]
  num_steps = len(steps["action"])
  if not 0 <= step < num_steps:
    raise IndexError(f"step {step} out of range for an episode of {num_steps} steps")
  if windows is None:
    windows = window_indices(num_steps, config.obs_horizon, config.action_horizon)
  if aux is None:
    aux = aux_points(obs["state"], config.max_aux_points)
  cameras = config.cameras or sorted(k[len("image_") :] for k in obs if k.startswith("image_"))
  frames = windows["obs_index"][step]  # (T_obs,)
  images, intrinsics, extrinsics, depths = [], [], [], []
  for cam in cameras:
    if f"image_{cam}" not in obs:
      raise KeyError(
        f"camera {cam!r} not in the episode (has {sorted(k for k in obs if k.startswith('image_'))})"
      )
    if config.depth and f"depth_{cam}" not in obs:
      raise KeyError(
        f"key 'steps/observation/depth_{cam}' not in the episode (SampleConfig.depth=True needs "
        f"per-step depth of every camera; the episode has {sorted(k for k in obs if k.startswith('depth_'))})"
      )
    stored = obs[f"image_{cam}"]
    picked = decode_frames(stored[frames]) if stored.dtype == object else stored[frames]
    depth = obs[f"depth_{cam}"][frames] if config.depth else None  # (T_obs, H, W)
    ims, ks, depth = process_frames_with_depth(
      picked, depth, obs[f"intrinsics_{cam}"][frames], config.frames, rng
    )
    images.append(ims)
    intrinsics.append(ks)
    extrinsics.append(obs[f"extrinsics_{cam}"][frames])
    depths.append(depth)
  chunk = windows["action_index"][step]  # (Ha,)
  sample = {
    schema.IMAGES: np.stack(images, 1),  # (T_obs, Ncam, H, W, 3)
    schema.INTRINSICS: np.stack(intrinsics, 1).astype(np.float32),  # (T_obs, Ncam, 3, 3)
    schema.EXTRINSICS: np.stack(extrinsics, 1).astype(np.float32),  # (T_obs, Ncam, 4, 4)
    schema.STATE: obs["state"][frames].astype(np.float32),  # (T_obs, 8)
    "obs_pad_mask": windows["obs_pad_mask"][step],  # (T_obs,)
    schema.LANGUAGE_EMBEDDING: steps["language_embedding"][step].astype(np.float32),  # (D,)
    schema.ACTIONS: steps["action"][chunk].astype(np.float32),  # (Ha, 7)
    schema.ACTION_PAD_MASK: windows["action_pad_mask"][step],  # (Ha,)
    schema.AUX_POINTS: aux[0],  # (K, 3)
    schema.AUX_POINTS_VALID: aux[1],  # (K,)
  }
  if config.depth:
    sample[schema.DEPTH] = np.stack(depths, 1)  # (T_obs, Ncam, H, W) float32
  return sample
