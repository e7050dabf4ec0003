"""The one trajectory schema (RLDS) every source is converted into.

An episode in memory is a nested dict of per-episode stacked numpy arrays (T steps):

    {"steps": {"observation": {"image_<cam>": uint8 (T, H, W, 3),       upright, un-mirrored
                               "intrinsics_<cam>": float32 (T, 3, 3),   K for that image
                               "extrinsics_<cam>": float32 (T, 4, 4),   world -> camera (OpenCV)
                               "depth_<cam>": float32 (T, H, W),        optional, metres, 0 = no hit
                               "state": float32 (T, 8)},                eef pos, axis-angle, gripper qpos
               "action": float32 (T, 7),         delta pos (3), delta rot (3), gripper (-1 open, +1 close)
               "language_instruction": str,      one per episode (repeated per step on disk)
               "language_embedding": float32 (T, D),
               "reward": float32 (T,), "discount": float32 (T,),
               "is_first" / "is_last" / "is_terminal": bool (T,)},
     "episode_metadata": {"file_path": str, "success": bool, "volume_bounds": float32 (2, 3), ...}}

Camera matrices are per step so a wrist camera is handled like a fixed one. Every float per-step
array (state, action, camera matrices, depth, embedding, reward, discount) must be finite: the
writer, the reader and the normalisation statistics check it (``check_finite_steps``). The functions
here validate episodes against that schema (numpy, before anything is written) and build the
matching TFDS ``FeaturesDict`` so the files are readable by ``tfds.builder_from_directory``.
"""

from __future__ import annotations

import re
from typing import Any, Mapping

import numpy as np

from vdp_jax import geometry

STATE_DIM = 8
ACTION_DIM = 7
# Text embedding width of the default frozen encoder (all-MiniLM-L6-v2).
DEFAULT_TEXT_DIM = 384

# Keys of the batched observation a policy reads (B batch, T = obs_horizon frames oldest first,
# Ncam cameras in the config's camera order), stacked from the RLDS step keys above by the data
# pipeline, the MJX evaluator and the policy server alike.
IMAGES = "images"  # uint8 (B, T, Ncam, H, W, 3), from image_<cam>
INTRINSICS = "intrinsics"  # float32 (B, T, Ncam, 3, 3), from intrinsics_<cam>
EXTRINSICS = "extrinsics"  # float32 (B, T, Ncam, 4, 4), from extrinsics_<cam>
STATE = "state"  # float32 (B, T, 8)
LANGUAGE_EMBEDDING = "language_embedding"  # float32 (B, D)
DEPTH = "depth"  # float32 (B, T, Ncam, H, W) metres, from depth_<cam>; GT-depth ablation only
# What every method reads; a method adds its own (DEPTH) through its observation keys.
POLICY_OBS_KEYS = (IMAGES, INTRINSICS, EXTRINSICS, STATE, LANGUAGE_EMBEDDING)
# Training targets beside the observation in a batch.
ACTIONS = "actions"  # float32 (B, Ha, 7), env units
ACTION_PAD_MASK = "action_pad_mask"  # bool (B, Ha): False past an episode's end
AUX_POINTS = "aux_points"  # float32 (B, K, 3): where the gripper state changes (Sec. III-B)
AUX_POINTS_VALID = "aux_points_valid"  # bool (B, K)

_CAMERA_KEY = re.compile(r"^image_(.+)$")
_STEP_FLAGS = ("is_first", "is_last", "is_terminal")
_STEP_SCALARS = ("reward", "discount")
REQUIRED_METADATA = ("file_path", "success", "volume_bounds")


class SchemaError(ValueError):
  """An episode does not match the RLDS schema; the message names where and which key."""


def camera_names(observation: Mapping[str, Any]) -> list[str]:
  """Camera names <cam> of an observation dict, from its ``image_<cam>`` keys (sorted)."""
  return sorted(m.group(1) for k in observation if (m := _CAMERA_KEY.match(k)))


def _shape_error(where: str, key: str, expected: str, value: Any) -> SchemaError:
  got = getattr(value, "shape", None)
  got = f"shape {tuple(got)} dtype {value.dtype}" if got is not None else repr(type(value))
  return SchemaError(f"{where}: key {key!r}: expected {expected}, got {got}")


def _get(tree: Mapping[str, Any], path: str, where: str) -> Any:
  node: Any = tree
  for part in path.split("/"):
    if not isinstance(node, Mapping) or part not in node:
      raise SchemaError(f"{where}: missing key {path!r}")
    node = node[part]
  return node


def _check_array(
  where: str, key: str, value: Any, shape: tuple, dtype_kind: str, finite: bool = False
) -> np.ndarray:
  """Checks a numpy-convertible value against a shape with None wildcards and a dtype kind."""
  array = np.asarray(value)
  expected = f"shape ({', '.join('*' if s is None else str(s) for s in shape)}{',' if len(shape) == 1 else ''}) ({dtype_kind})"
  if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
    raise _shape_error(where, key, expected, array)
  kinds = {
    "uint8": array.dtype == np.uint8,
    "float": np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer),
    "bool": array.dtype == np.bool_ or np.issubdtype(array.dtype, np.integer),
  }
  if not kinds[dtype_kind]:
    raise _shape_error(where, key, expected, array)
  if finite:
    check_finite(where, key, array)
  return array


def check_finite(where: str, key: str, array: np.ndarray, hint: str = "") -> None:
  """Raises a SchemaError naming ``where``, ``key``, the step (index 0) and the index of the first
  non-finite value of a per-step (T, ...) array, followed by ``hint`` (what to do)."""
  array = np.asarray(array)
  if array.dtype.kind not in "fc" or np.isfinite(array).all():
    return
  bad = np.argwhere(~np.isfinite(array))[0]
  raise SchemaError(
    f"{where}: key {key!r}: non-finite value at index {tuple(int(i) for i in bad)} "
    f"(step {int(bad[0])}): {array[tuple(bad)]}{hint}"
  )


def finite_step_keys(steps: Mapping[str, Any]) -> list[str]:
  """The keys (``steps/...`` paths) of an episode's float per-step arrays that must be finite:
  action, state, camera matrices, depth, text embedding, reward and discount."""
  keys = [f"steps/{k}" for k in ("action", "language_embedding", *_STEP_SCALARS) if k in steps]
  observation = steps.get("observation", {})
  keys += [
    f"steps/observation/{k}"
    for k in sorted(observation)
    if k == "state" or k.startswith(("intrinsics_", "extrinsics_", "depth_"))
  ]
  return keys


def check_finite_steps(steps: Mapping[str, Any], where: str, hint: str = "") -> None:
  """``check_finite`` on every key of ``finite_step_keys(steps)``: what a reader or the statistics
  run on a stored episode (``steps`` as parsed, stacked over steps)."""
  for key in finite_step_keys(steps):
    node: Any = steps
    for part in key.split("/")[1:]:
      node = node[part]
    check_finite(where, key, node, hint)


def validate_episode(episode: Mapping[str, Any], where: str = "episode") -> dict[str, Any]:
  """Checks one in-memory episode against the schema and returns a normalized copy.

  The copy has float32 / uint8 / bool arrays, ``language_instruction`` as one str, and the
  metadata with ``volume_bounds`` as float32 (2, 3). ``language_embedding`` may be absent (the
  writer fills it).

  Args:
    episode: the nested dict described in the module docstring.
    where: how to name the episode in errors, e.g. "demo.hdf5 episode 3".

  Returns:
    The normalized episode (new dicts; arrays are converted, not copied when already right).

  Raises:
    SchemaError: naming ``where``, the key, the expected and received shape, or the first
      non-finite value.
  """
  if not isinstance(episode, Mapping):
    raise SchemaError(
      f"{where}: an episode must be a dict with 'steps' and 'episode_metadata'; got {type(episode)}"
    )
  steps = _get(episode, "steps", where)
  observation = _get(episode, "steps/observation", where)
  meta = _get(episode, "episode_metadata", where)
  file_path = meta.get("file_path")
  if file_path is not None:
    where = f"{where} ({file_path})"

  action = _check_array(
    where, "steps/action", _get(episode, "steps/action", where), (None, ACTION_DIM), "float", finite=True
  )
  num_steps = action.shape[0]
  if num_steps < 1:
    raise SchemaError(f"{where}: key 'steps/action': an episode needs at least one step; got T=0")
  T = num_steps

  out_obs: dict[str, np.ndarray] = {}
  cams = camera_names(observation)
  if not cams:
    raise SchemaError(
      f"{where}: key 'steps/observation': needs at least one 'image_<cam>' key; "
      f"got keys {sorted(observation)}"
    )
  allowed = {"state"} | {f"{p}_{c}" for c in cams for p in ("image", "intrinsics", "extrinsics", "depth")}
  extra = sorted(set(observation) - allowed)
  if extra:
    raise SchemaError(
      f"{where}: key 'steps/observation': unexpected keys {extra} (cameras found: "
      f"{cams}; every camera needs image_/intrinsics_/extrinsics_<cam>)"
    )
  for cam in cams:
    key = f"steps/observation/image_{cam}"
    image = _check_array(where, key, observation[f"image_{cam}"], (T, None, None, 3), "uint8")
    out_obs[f"image_{cam}"] = image
    K = _check_array(
      where,
      f"steps/observation/intrinsics_{cam}",
      _get(episode, f"steps/observation/intrinsics_{cam}", where),
      (T, 3, 3),
      "float",
      finite=True,
    )
    E = _check_array(
      where,
      f"steps/observation/extrinsics_{cam}",
      _get(episode, f"steps/observation/extrinsics_{cam}", where),
      (T, 4, 4),
      "float",
      finite=True,
    )
    try:
      geometry.check_camera(
        K,
        E,
        name=f"{where}: camera {cam!r} (steps/observation/intrinsics_{cam}, "
        f"extrinsics_{cam}; index [t] = step)",
      )
    except ValueError as e:
      raise SchemaError(str(e)) from e
    out_obs[f"intrinsics_{cam}"] = K.astype(np.float32)
    out_obs[f"extrinsics_{cam}"] = E.astype(np.float32)
    if f"depth_{cam}" in observation:
      depth = _check_array(
        where,
        f"steps/observation/depth_{cam}",
        observation[f"depth_{cam}"],
        (T,) + image.shape[1:3],
        "float",
        finite=True,  # no hit is 0, never inf or NaN
      )
      out_obs[f"depth_{cam}"] = depth.astype(np.float32)
  out_obs["state"] = _check_array(
    where,
    "steps/observation/state",
    _get(episode, "steps/observation/state", where),
    (T, STATE_DIM),
    "float",
    finite=True,
  ).astype(np.float32)

  out_steps: dict[str, Any] = {"observation": out_obs, "action": action.astype(np.float32)}
  instruction = _get(episode, "steps/language_instruction", where)
  if isinstance(instruction, bytes):
    instruction = instruction.decode("utf-8")
  if not isinstance(instruction, str):
    values = {v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(instruction).ravel()}
    if len(values) != 1:
      raise SchemaError(
        f"{where}: key 'steps/language_instruction': expected one str per episode; "
        f"got {len(values)} distinct values"
      )
    instruction = values.pop()
  out_steps["language_instruction"] = instruction
  if "language_embedding" in steps:
    out_steps["language_embedding"] = _check_array(
      where, "steps/language_embedding", steps["language_embedding"], (T, None), "float", finite=True
    ).astype(np.float32)
  for key in _STEP_SCALARS:
    out_steps[key] = _check_array(
      where, f"steps/{key}", _get(episode, f"steps/{key}", where), (T,), "float", finite=True
    ).astype(np.float32)
  for key in _STEP_FLAGS:
    out_steps[key] = _check_array(
      where, f"steps/{key}", _get(episode, f"steps/{key}", where), (T,), "bool"
    ).astype(bool)
  if not out_steps["is_first"][0]:
    raise SchemaError(f"{where}: key 'steps/is_first': step 0 must have is_first=True")
  if not out_steps["is_last"][-1]:
    raise SchemaError(f"{where}: key 'steps/is_last': the last step must have is_last=True")
  extra = sorted(
    set(steps)
    - {"observation", "action", "language_instruction", "language_embedding", *_STEP_SCALARS, *_STEP_FLAGS}
  )
  if extra:
    raise SchemaError(f"{where}: key 'steps': unexpected keys {extra}")

  out_meta: dict[str, Any] = {}
  for key in REQUIRED_METADATA:
    if key not in meta:
      raise SchemaError(f"{where}: missing key 'episode_metadata/{key}'")
  out_meta["file_path"] = str(meta["file_path"])
  out_meta["success"] = bool(meta["success"])
  bounds = _check_array(where, "episode_metadata/volume_bounds", meta["volume_bounds"], (2, 3), "float")
  try:
    out_meta["volume_bounds"] = geometry.check_bounds(bounds).astype(np.float32)
  except ValueError as e:
    raise SchemaError(f"{where}: key 'episode_metadata/volume_bounds': {e}") from e
  for key, value in meta.items():
    if key not in out_meta:
      out_meta[key] = value
  return {"steps": out_steps, "episode_metadata": out_meta}


def episode_signature(episode: Mapping[str, Any]) -> dict[str, Any]:
  """Static layout of a validated episode: per-camera image size, depth cameras, text width,
  extra metadata kinds. All episodes of a dataset must share it (TFDS features are fixed)."""
  obs = episode["steps"]["observation"]
  cams = camera_names(obs)
  meta_spec = {}
  for key, value in episode["episode_metadata"].items():
    if key in REQUIRED_METADATA:
      continue
    meta_spec[key] = _metadata_kind(key, value)
  return {
    "cameras": {c: tuple(int(s) for s in obs[f"image_{c}"].shape[1:3]) for c in cams},
    "depth_cameras": [c for c in cams if f"depth_{c}" in obs],
    "text_dim": int(episode["steps"]["language_embedding"].shape[1]),
    "metadata": meta_spec,
  }


def signature_difference(expected: Mapping[str, Any], got: Mapping[str, Any]) -> str:
  """Human-readable difference of two ``episode_signature``s, naming the keys."""
  parts = []
  for cam in sorted(set(expected["cameras"]) | set(got["cameras"])):
    want, have = expected["cameras"].get(cam), got["cameras"].get(cam)
    if want != have:
      parts.append(f"key 'steps/observation/image_{cam}': expected (H, W) = {want}, got {have}")
  if expected["depth_cameras"] != got["depth_cameras"]:
    parts.append(
      f"depth_<cam> keys: expected cameras {expected['depth_cameras']}, got {got['depth_cameras']}"
    )
  if expected["text_dim"] != got["text_dim"]:
    parts.append(
      f"key 'steps/language_embedding': expected width {expected['text_dim']}, got {got['text_dim']}"
    )
  if expected["metadata"] != got["metadata"]:
    parts.append(f"key 'episode_metadata': expected extra keys {expected['metadata']}, got {got['metadata']}")
  return "; ".join(parts)


def _metadata_kind(key: str, value: Any) -> tuple:
  if isinstance(value, (str, bytes)):
    return ("text",)
  if isinstance(value, (bool, np.bool_)):
    return ("bool",)
  if isinstance(value, (int, np.integer)):
    return ("int64",)
  if isinstance(value, (float, np.floating)):
    return ("float32",)
  array = np.asarray(value)
  if array.dtype.kind in "fiub":
    dtype = {"f": "float32", "i": "int64", "u": "int64", "b": "bool"}[array.dtype.kind]
    return ("tensor", tuple(int(s) for s in array.shape), dtype)
  raise SchemaError(
    f"key 'episode_metadata/{key}': unsupported metadata value of type {type(value)}; "
    "use str, bool, int, float or a numeric array"
  )


def tfds_features(signature: Mapping[str, Any]):
  """The TFDS ``FeaturesDict`` of a dataset with the given ``episode_signature``.

  Images are JPEG (encoded by the writer with PIL, so TensorFlow is not needed); the rest are
  fixed-shape tensors so TFDS's numpy parser returns stacked (T, ...) arrays.
  """
  import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel

  obs: dict[str, Any] = {}
  for cam, (height, width) in signature["cameras"].items():
    obs[f"image_{cam}"] = tfds.features.Image(
      shape=(height, width, 3), encoding_format="jpeg", doc=f"camera {cam}, upright, un-mirrored"
    )
    obs[f"intrinsics_{cam}"] = tfds.features.Tensor(
      shape=(3, 3), dtype=np.float32, doc="OpenCV pinhole K of that image"
    )
    obs[f"extrinsics_{cam}"] = tfds.features.Tensor(
      shape=(4, 4), dtype=np.float32, doc="world -> camera, OpenCV axes"
    )
    if cam in signature["depth_cameras"]:
      obs[f"depth_{cam}"] = tfds.features.Tensor(shape=(height, width), dtype=np.float32, doc="metres")
  obs["state"] = tfds.features.Tensor(
    shape=(STATE_DIM,), dtype=np.float32, doc="eef pos (3), eef axis-angle (3), gripper qpos (2)"
  )
  steps = {
    "observation": tfds.features.FeaturesDict(obs),
    "action": tfds.features.Tensor(
      shape=(ACTION_DIM,), dtype=np.float32, doc="delta pos (3), delta rot (3), gripper -1 open / +1 close"
    ),
    "language_instruction": tfds.features.Text(),
    "language_embedding": tfds.features.Tensor(shape=(signature["text_dim"],), dtype=np.float32),
    "reward": tfds.features.Scalar(dtype=np.float32),
    "discount": tfds.features.Scalar(dtype=np.float32),
    "is_first": tfds.features.Scalar(dtype=np.bool_),
    "is_last": tfds.features.Scalar(dtype=np.bool_),
    "is_terminal": tfds.features.Scalar(dtype=np.bool_),
  }
  meta: dict[str, Any] = {
    "file_path": tfds.features.Text(),
    "success": tfds.features.Scalar(dtype=np.bool_),
    "volume_bounds": tfds.features.Tensor(
      shape=(2, 3), dtype=np.float32, doc="((xmin, ymin, zmin), (xmax, ymax, zmax)) metres"
    ),
  }
  for key, kind in signature["metadata"].items():
    if kind[0] == "text":
      meta[key] = tfds.features.Text()
    elif kind[0] == "tensor":
      meta[key] = tfds.features.Tensor(shape=kind[1], dtype=np.dtype(kind[2]))
    else:
      meta[key] = tfds.features.Scalar(dtype=np.dtype(kind[0]))
  return tfds.features.FeaturesDict(
    {
      "steps": tfds.features.Dataset(steps),
      "episode_metadata": tfds.features.FeaturesDict(meta),
    }
  )
