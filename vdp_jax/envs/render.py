"""Batched pure-JAX ray-cast renderer on ``mjx.ray``: RGB + depth with exact camera matrices.

It produces the multi-view observations VolumeDP lifts into its voxel volume (Sec. III-A):
for each camera, the image and the OpenCV intrinsics K and world -> camera extrinsics E of
Eq. 2, ``[u v 1]^T z = K (E[:3, :3] p + E[:3, 3])``, with pixel (row i, col j) centred at
``(u, v) = (j + 0.5, i + 0.5)`` (K and E of a MuJoCo camera: ``geometry.fovy_intrinsics`` and
``geometry.mujoco_camera_extrinsics``). One ray per pixel centre is cast with ``mjx.ray`` (vmapped
over pixels, so it jits and batches with the physics on any JAX device). Shading is
Lambertian from one directional light plus ambient; depth is the camera-frame z (metres),
0 where the ray hits nothing.

``mjx.ray`` handles plane, sphere, capsule, ellipsoid, box and mesh geoms; the surface normal
is computed here for the primitive types the scenes use (plane, sphere, capsule, ellipsoid,
box). Geoms in group >= 3 are not rendered (helpers such as sites are never hit).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

RENDER_GROUPS = (1, 1, 1, 0, 0, 0)
BACKGROUND_RGB = (0.78, 0.84, 0.92)


def pixel_rays(K: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
  """Camera-frame (OpenCV) ray directions with unit z through every pixel centre, (H*W, 3)."""
  height, width = image_hw
  u = np.arange(width, dtype=np.float64) + 0.5
  v = np.arange(height, dtype=np.float64) + 0.5
  uu, vv = np.meshgrid(u, v)  # (H, W), row-major like the image
  x = (uu - K[0, 2]) / K[0, 0]
  y = (vv - K[1, 2]) / K[1, 1]
  return np.stack([x, y, np.ones_like(x)], axis=-1).reshape(-1, 3).astype(np.float32)


def geom_colors(mj_model: mujoco.MjModel) -> np.ndarray:
  """Base RGB (ngeom, 3) of every geom: its material colour if it has one, else its rgba."""
  rgb = mj_model.geom_rgba[:, :3].copy()
  has_mat = mj_model.geom_matid >= 0
  rgb[has_mat] = mj_model.mat_rgba[mj_model.geom_matid[has_mat], :3]
  return rgb.astype(np.float32)


def _local_normals(geom_type: jax.Array, size: jax.Array, p: jax.Array) -> jax.Array:
  """Outward surface normal (3,) at local point ``p`` of a primitive geom."""
  plane = jnp.array([0.0, 0.0, 1.0])
  sphere = p
  capsule = p - jnp.array([0.0, 0.0, 1.0]) * jnp.clip(p[2], -size[1], size[1])
  ellipsoid = p / jnp.maximum(size, 1e-9) ** 2
  scaled = jnp.abs(p) / jnp.maximum(size, 1e-9)
  axis = jnp.argmax(scaled)
  box = jax.nn.one_hot(axis, 3) * jnp.sign(p[axis])
  n = jnp.select(
    [
      geom_type == mujoco.mjtGeom.mjGEOM_PLANE,
      geom_type == mujoco.mjtGeom.mjGEOM_SPHERE,
      geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE,
      geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID,
      geom_type == mujoco.mjtGeom.mjGEOM_BOX,
    ],
    [plane, sphere, capsule, ellipsoid, box],
    plane,
  )
  return n / jnp.maximum(jnp.linalg.norm(n), 1e-9)


def cast(
  m: mjx.Model, d: mjx.Data, origin: jax.Array, dirs_world: jax.Array, geom_type: np.ndarray
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Casts rays from one origin; returns distance (P,) (-1 miss), geom id (P,), normal (P, 3).

  ``dirs_world`` (P, 3) need not be unit: distances are in multiples of each direction.
  """
  dist, gid = jax.vmap(lambda v: mjx.ray(m, d, origin, v, geomgroup=RENDER_GROUPS))(dirs_world)
  hit = gid >= 0
  safe = jnp.where(hit, gid, 0)
  p_world = origin + jnp.maximum(dist, 0.0)[:, None] * dirs_world
  xmat = d.geom_xmat[safe]  # (P, 3, 3)
  p_local = jnp.einsum("pji,pj->pi", xmat, p_world - d.geom_xpos[safe])
  n_local = jax.vmap(_local_normals)(jnp.asarray(geom_type)[safe], m.geom_size[safe], p_local)
  normal = jnp.einsum("pij,pj->pi", xmat, n_local)
  # Face the viewer: a ray can only see the side it came from.
  facing = jnp.sum(normal * dirs_world, axis=-1, keepdims=True) > 0
  normal = jnp.where(facing, -normal, normal)
  return dist, gid, normal


def render_camera(
  m: mjx.Model,
  d: mjx.Data,
  extrinsic: jax.Array,
  rays_cam: np.ndarray,
  image_hw: tuple[int, int],
  geom_rgb: jax.Array,
  geom_type: np.ndarray,
  light_dir: jax.Array,
  ambient: float = 0.35,
  diffuse: float = 0.65,
  background: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Renders one camera.

  Args:
    m, d: MJX model and data (after kinematics, so geom poses are current).
    extrinsic: (4, 4) world -> camera (OpenCV) of this camera.
    rays_cam: (H*W, 3) camera-frame rays with unit z (``pixel_rays``).
    image_hw: (H, W).
    geom_rgb: (ngeom, 3) float base colours in [0, 1].
    geom_type: (ngeom,) numpy geom types (static).
    light_dir: (3,) direction the light travels (world).
    ambient, diffuse: shading weights.
    background: (3,) colour of rays that hit nothing.

  Returns:
    rgb float32 (H, W, 3) in [0, 1], depth float32 (H, W) camera z in metres (0 = no hit),
    geom id int32 (H, W) (-1 = no hit).
  """
  height, width = image_hw
  rot = extrinsic[:3, :3]
  origin = -rot.T @ extrinsic[:3, 3]
  dirs_world = jnp.asarray(rays_cam) @ rot  # rows: R^T r (camera -> world)
  dist, gid, normal = cast(m, d, origin, dirs_world, geom_type)
  hit = gid >= 0
  light = light_dir / jnp.linalg.norm(light_dir)
  lambert = jnp.maximum(-normal @ light, 0.0)
  base = geom_rgb[jnp.where(hit, gid, 0)]
  shaded = base * (ambient + diffuse * lambert)[:, None]
  bg = jnp.asarray(BACKGROUND_RGB if background is None else background, jnp.float32)
  rgb = jnp.where(hit[:, None], shaded, bg)
  depth = jnp.where(hit, dist, 0.0)  # rays have unit camera z, so distance == depth
  return (
    jnp.clip(rgb, 0.0, 1.0).reshape(height, width, 3),
    depth.reshape(height, width),
    gid.reshape(height, width).astype(jnp.int32),
  )


def to_uint8(rgb: jax.Array) -> jax.Array:
  return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
