"""Perturbations for robustness evaluation (in the spirit of LIBERO-Plus), one config field each.

All perturbations are sampled per episode at ``reset`` from the episode's rng (so a batch of
episodes sees a batch of different perturbations), except image noise, drawn per frame.
Defaults are all zero: the nominal task. Units: metres, radians, colours in [0, 1].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax.envs import rotations


@dataclasses.dataclass(frozen=True)
class Perturbation:
  """Perturbation magnitudes (uniform in [-x, x] unless said otherwise).

  Attributes:
    camera_pos: camera centre shift per axis (m), every camera, in its own frame.
    camera_rot: camera rotation per axis (rad), in its own frame.
    robot_init: initial TCP position noise per axis (m), on top of the task's own.
    light_dir: tilt of the key light direction per axis (rad).
    light_scale: relative change of light intensity (diffuse and ambient scaled by 1 +- x).
    object_color: per-channel change of the task objects' colours.
    table_rgb: replaces the table colour when set (r, g, b).
    table_color: per-channel change of the table colour.
    image_noise: std of Gaussian pixel noise (colour units), per frame.
    layout_shift: fixed (dx, dy) shift of every object's sampled position (m).
    layout_noise: extra uniform noise per axis on object x, y positions (m).
    stale_calibration: observations carry the cameras' unperturbed extrinsics while the images
      come from the perturbed cameras (a camera that moved after calibration). False: the
      policy is told the true, perturbed poses.
    paraphrase: the policy is told, instead of the task's instruction, one of the task's
      meaning-preserving rewrites (``TabletopEnv.paraphrases``): episode i gets rewrite
      i mod K, so every rewrite gets an equal share of the episodes. The scene is unchanged
      (LIBERO-Plus's language dimension, the paper's Table III "Language").
  """

  camera_pos: float = 0.0
  camera_rot: float = 0.0
  robot_init: float = 0.0
  light_dir: float = 0.0
  light_scale: float = 0.0
  object_color: float = 0.0
  table_rgb: Optional[tuple[float, float, float]] = None
  table_color: float = 0.0
  image_noise: float = 0.0
  layout_shift: tuple[float, float] = (0.0, 0.0)
  layout_noise: float = 0.0
  stale_calibration: bool = False
  paraphrase: bool = False

  @classmethod
  def from_dict(cls, values: dict) -> "Perturbation":
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
      raise ValueError(f"perturbation: unknown field(s) {unknown}; known: {sorted(names)}")
    fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return cls(**fixed)

  @classmethod
  def parse(cls, spec: str) -> "Perturbation":
    """From ``"camera_rot=0.087,layout_shift=0.02:0,stale_calibration=true"``: comma-separated
    ``field=value``; tuples as ``a:b[:c]``; booleans true / false; "" is the nominal task."""
    kinds = {f.name: f.type for f in dataclasses.fields(cls)}
    values = {}
    for item in filter(None, (part.strip() for part in spec.split(","))):
      name, sep, text = item.partition("=")
      name = name.strip()
      if not sep or name not in kinds:
        raise ValueError(
          f"perturbation {spec!r}: expected field=value items with field one of {sorted(kinds)}, got {item!r}"
        )
      if name in values:
        raise ValueError(f"perturbation {spec!r}: {name} given twice")
      text = text.strip()
      try:
        if "bool" in str(kinds[name]):
          if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(text)
          values[name] = text.lower() in ("true", "1")
        elif "tuple" in str(kinds[name]):
          values[name] = tuple(float(v) for v in text.split(":"))
        else:
          values[name] = float(text)
      except ValueError:
        raise ValueError(f"perturbation {spec!r}: {name}={text!r} is not a {kinds[name]}") from None
    for name, value in values.items():
      length = str(kinds[name]).count("float") if isinstance(value, tuple) else None
      if length is not None and len(value) != length:
        raise ValueError(f"perturbation {spec!r}: {name} takes {length} values a:b{':c' * (length == 3)}")
    negative = [k for k, v in values.items() if isinstance(v, float) and v < 0]
    if negative:
      raise ValueError(f"perturbation {spec!r}: magnitudes must be >= 0, got {negative} < 0")
    return cls(**values)

  def changed(self) -> dict:
    """The fields that differ from the nominal task, JSON-ready ({} when nominal)."""
    nominal = type(self)()
    return {
      f.name: list(v) if isinstance(v, tuple) else v
      for f in dataclasses.fields(self)
      if (v := getattr(self, f.name)) != getattr(nominal, f.name)
    }


def camera_deltas(rng: jax.Array, p: Perturbation, num_cameras: int) -> jax.Array:
  """Per-camera rigid offsets (Ncam, 4, 4) in camera coordinates: E' = delta @ E."""
  k_rot, k_pos = jax.random.split(rng)
  aa = jax.random.uniform(k_rot, (num_cameras, 3), minval=-1.0, maxval=1.0) * p.camera_rot
  shift = jax.random.uniform(k_pos, (num_cameras, 3), minval=-1.0, maxval=1.0) * p.camera_pos
  rot = rotations.quat_to_mat(rotations.axis_angle_to_quat(aa))
  top = jnp.concatenate([rot, shift[..., None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), (num_cameras, 1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def light(rng: jax.Array, p: Perturbation, base_dir: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Perturbed light direction (3,) and intensity scale ()."""
  k_dir, k_scale = jax.random.split(rng)
  aa = jax.random.uniform(k_dir, (3,), minval=-1.0, maxval=1.0) * p.light_dir
  direction = rotations.quat_to_mat(rotations.axis_angle_to_quat(aa)) @ base_dir
  scale = 1.0 + jax.random.uniform(k_scale, (), minval=-1.0, maxval=1.0) * p.light_scale
  return direction, scale


def colors(
  rng: jax.Array, p: Perturbation, base_rgb: jax.Array, object_mask: jax.Array, table_index: int
) -> jax.Array:
  """Per-geom colours (ngeom, 3) after object and table colour changes."""
  k_obj, k_table = jax.random.split(rng)
  jitter = jax.random.uniform(k_obj, base_rgb.shape, minval=-1.0, maxval=1.0) * p.object_color
  rgb = base_rgb + jnp.where(object_mask[:, None], jitter, 0.0)
  table = jnp.asarray(p.table_rgb, jnp.float32) if p.table_rgb is not None else base_rgb[table_index]
  table = table + jax.random.uniform(k_table, (3,), minval=-1.0, maxval=1.0) * p.table_color
  rgb = rgb.at[table_index].set(table)
  return jnp.clip(rgb, 0.0, 1.0)


def layout_offset(rng: jax.Array, p: Perturbation) -> jax.Array:
  """(2,) xy offset applied to every object of one episode."""
  noise = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0) * p.layout_noise
  return jnp.asarray(p.layout_shift, jnp.float32) + noise


def robot_init_offset(rng: jax.Array, p: Perturbation) -> jax.Array:
  """(3,) extra initial TCP offset (m), added to the task's own initial noise."""
  return jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0) * p.robot_init


# Per-episode sizes of what a reset drew (TabletopEnv.perturbation_draws), by the field that
# draws them; image_noise (per frame), stale_calibration (no draw) and paraphrase (episode i gets
# rewrite i mod K, recorded as ``instruction_index``) have none.
DRAW_OF_FIELD = {
  "camera_rot": "camera_rot_deg",
  "camera_pos": "camera_shift_cm",
  "robot_init": "robot_init_cm",
  "light_dir": "light_tilt_deg",
  "light_scale": "light_scale",
  "object_color": "object_color_shift",
  "table_rgb": "table_color_shift",
  "table_color": "table_color_shift",
  "layout_shift": "layout_offset_cm",
  "layout_noise": "layout_offset_cm",
}


def recorded_draws(p: Perturbation, draws: dict) -> dict[str, list]:
  """The draws of the fields ``p`` changes, JSON-ready: {name: per-episode list} ({} when nominal).

  ``draws``: ``TabletopEnv.perturbation_draws`` over a batch of reset keys (leading axis episodes)."""
  names = sorted({DRAW_OF_FIELD[field] for field in p.changed() if field in DRAW_OF_FIELD})
  return {name: np.round(np.asarray(draws[name], np.float64), 6).tolist() for name in names}


# The one size per episode a robustness summary sorts episodes by when a level changes several
# fields, in this order of preference: (draw name, what of it). Per-camera draws take the front
# camera's (camera 0 of every task; the wrist camera, where there is one, rides on the hand).
DOSE_ORDER = (
  ("camera_rot_deg", "front camera rotation (deg)"),
  ("camera_shift_cm", "front camera shift (cm)"),
  ("light_tilt_deg", "key-light tilt (deg)"),
  ("light_scale", "light intensity change |scale - 1|"),
  ("table_color_shift", "table colour change (RGB distance)"),
  ("object_color_shift", "largest object colour change (RGB distance)"),
  ("robot_init_cm", "extra initial TCP offset (cm)"),
  ("layout_offset_cm", "object layout offset (cm)"),
)


def episode_dose(draws: dict[str, Sequence]) -> tuple[str, str, np.ndarray] | None:
  """(draw name, description, (episodes,) size) of the first draw of DOSE_ORDER in ``draws`` (a
  report's ``perturbation_draws``), or None when it has none."""
  for name, what in DOSE_ORDER:
    if name in draws:
      values = np.asarray(draws[name], np.float64)
      values = values.reshape(len(values), -1)[:, 0]
      return name, what, np.abs(values - 1.0) if name == "light_scale" else values
  return None
