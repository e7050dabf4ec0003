"""Voxel grid and pinhole camera geometry (paper Sec. III-A, Eq. 1 and Eq. 2).

Eq. 1 places voxel v = (i, j, k) of size s at p = (i s + x_min, j s + y_min, k s + z_min),
i.e. at the voxel's min corner. We use the voxel *centre*,
``p = min + (i + 0.5) * s`` per axis, so that the grid is symmetric inside the bounds r
(the first and last centres sit half a voxel from the faces) and a voxel query samples the
middle of the space it stands for. ``s = (max - min) / X`` per axis, so non-cubic voxels are
allowed when the bounds and grid shape are not proportional.

Eq. 2 projects a world point with the world -> camera extrinsics E (4, 4, OpenCV axes:
x right, y down, z forward) and the OpenCV pinhole intrinsics K (3, 3):
``[u v 1]^T z = K (E[:3, :3] p + E[:3, 3])``. Pixel coordinates follow the project-wide
pixel-centre convention: pixel (row i, col j) spans [j, j + 1) x [i, i + 1) and has its
centre at u = j + 0.5, v = i + 0.5, with the origin at the top-left image corner.

MuJoCo (and OpenGL) cameras look along their local -z with +y up and +x right; the OpenCV
axes used here flip y and z, so a MuJoCo camera -> world rotation R becomes R diag(1, -1, -1)
(``MUJOCO_TO_OPENCV``, ``mujoco_camera_extrinsics``). A MuJoCo camera keeps pixels square and
fixes the vertical field of view fovy, so f = (H / 2) / tan(fovy / 2) on both axes with the
principal point at the image centre (W / 2, H / 2) in pixel-centre coordinates
(``fovy_intrinsics``; robosuite's ``get_camera_intrinsic_matrix`` is the same K).

Host-side helpers (``voxel_centers``, ``check_*``, ``fovy_intrinsics``) use numpy and run once, outside jit;
``project`` and ``world_to_voxel_index`` are jnp, jittable and differentiable;
``resize_intrinsics``, ``crop_intrinsics`` and ``mujoco_camera_extrinsics`` accept numpy or jax
arrays and return the same kind.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

ArrayLike = np.ndarray | jax.Array | Sequence

# Tolerances for validating camera matrices read from datasets (float32, often after
# a round trip through JSON or quaternions).
_ROTATION_ATOL = 1e-3
_EXACT_ROW_ATOL = 1e-6
# A voxel size must divide the bounds to this relative tolerance.
_VOXEL_SIZE_RTOL = 1e-6

# MuJoCo / OpenGL camera axes (x right, y up, looking along -z) -> OpenCV axes (x right, y down,
# looking along +z): R_opencv = R_mujoco @ MUJOCO_TO_OPENCV for camera -> world rotations.
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------- voxel grid


def check_bounds(bounds: ArrayLike) -> np.ndarray:
  """Validates volume bounds r = ((xmin, ymin, zmin), (xmax, ymax, zmax)).

  Args:
    bounds: array-like of shape (2, 3): row 0 is the min corner, row 1 the max corner,
      in metres (world frame).

  Returns:
    The bounds as a float64 numpy array of shape (2, 3).

  Raises:
    ValueError: if the shape is not (2, 3), a value is not finite, or min >= max on an
      axis (the message names the axis and both values).
  """
  try:
    array = np.asarray(bounds, dtype=np.float64)
  except (TypeError, ValueError) as e:
    raise ValueError(
      f"bounds must be numeric with shape (2, 3) = ((xmin, ymin, zmin), (xmax, ymax, zmax)); got {bounds!r}"
    ) from e
  if array.shape != (2, 3):
    raise ValueError(
      f"bounds must have shape (2, 3) = ((xmin, ymin, zmin), (xmax, ymax, zmax)); got shape {array.shape}"
    )
  for axis, axis_name in enumerate("xyz"):
    low, high = array[0, axis], array[1, axis]
    if not (np.isfinite(low) and np.isfinite(high)):
      raise ValueError(
        f"bounds along {axis_name} must be finite; got {axis_name}min={low}, {axis_name}max={high}"
      )
    if not low < high:
      raise ValueError(
        f"bounds along {axis_name} need {axis_name}min < {axis_name}max; got "
        f"{axis_name}min={low}, {axis_name}max={high}"
      )
  return array


def _check_grid_shape(grid_shape: Sequence[int]) -> tuple[int, int, int]:
  shape = tuple(grid_shape) if np.ndim(grid_shape) == 1 else ()
  if len(shape) != 3 or not all(
    isinstance(n, (int, np.integer)) and not isinstance(n, (bool, np.bool_)) and n >= 1 for n in shape
  ):
    raise ValueError(f"grid_shape must be three positive integers (X, Y, Z); got {grid_shape!r}")
  return tuple(int(n) for n in shape)


def voxel_size_of(bounds: ArrayLike, grid_shape: Sequence[int]) -> np.ndarray:
  """Per-axis voxel size s = (max - min) / (X, Y, Z), in metres.

  Args:
    bounds: (2, 3) volume bounds (see ``check_bounds``).
    grid_shape: (X, Y, Z) number of voxels per axis.

  Returns:
    float64 numpy array of shape (3,).
  """
  array = check_bounds(bounds)
  shape = _check_grid_shape(grid_shape)
  return (array[1] - array[0]) / np.asarray(shape, dtype=np.float64)


def grid_shape_of(bounds: ArrayLike, voxel_size: float | ArrayLike) -> tuple[int, int, int]:
  """Grid shape (X, Y, Z) for voxels of size ``voxel_size`` filling ``bounds``.

  X = round((xmax - xmin) / s) per axis. The bounds must be a whole number of voxels
  along every axis to a relative tolerance of 1e-6, so that the voxels really have the
  size asked for (rather than being silently stretched).

  Args:
    bounds: (2, 3) volume bounds (see ``check_bounds``).
    voxel_size: scalar s (cubic voxels) or per-axis (3,) sizes, metres, > 0.

  Raises:
    ValueError: for a non-positive or non-finite size, or bounds not a multiple of it.
  """
  array = check_bounds(bounds)
  size = np.asarray(voxel_size, dtype=np.float64)
  if size.shape not in ((), (3,)):
    raise ValueError(f"voxel_size must be a scalar or shape (3,); got shape {size.shape}")
  size = np.broadcast_to(size, (3,))
  if not np.all(np.isfinite(size)) or np.any(size <= 0):
    raise ValueError(f"voxel_size must be finite and > 0; got {voxel_size!r}")
  counts = (array[1] - array[0]) / size
  rounded = np.round(counts)
  shape = []
  for axis, axis_name in enumerate("xyz"):
    if rounded[axis] < 1 or abs(counts[axis] - rounded[axis]) > (_VOXEL_SIZE_RTOL * max(rounded[axis], 1.0)):
      raise ValueError(
        f"bounds along {axis_name} ({array[0, axis]} to {array[1, axis]}, extent "
        f"{array[1, axis] - array[0, axis]}) are not a whole number of voxels of size "
        f"{size[axis]} (got {counts[axis]} voxels); adjust the bounds or pass grid_shape"
      )
    shape.append(int(rounded[axis]))
  return tuple(shape)


def voxel_centers(
  bounds: ArrayLike, grid_shape: Sequence[int] | None = None, voxel_size: float | ArrayLike | None = None
) -> np.ndarray:
  """World coordinates of the voxel centres of the volume (Eq. 1, centred).

  Eq. 1 gives the min corner ``i * s + min`` of voxel i; we return the centre
  ``min + (i + 0.5) * s`` along each axis so that the grid is symmetric inside r.

  Args:
    bounds: (2, 3) volume bounds r = ((xmin, ymin, zmin), (xmax, ymax, zmax)), metres.
    grid_shape: (X, Y, Z) voxels per axis; then s = (max - min) / X per axis.
    voxel_size: alternatively the voxel size s in metres (scalar or (3,)); then
      X = round((max - min) / s), and the bounds must be a whole number of voxels
      (see ``grid_shape_of``). Give exactly one of grid_shape and voxel_size.

  Returns:
    float32 numpy array (X, Y, Z, 3); element [i, j, k] = (x_i, y_j, z_k) (ij indexing).
  """
  if (grid_shape is None) == (voxel_size is None):
    raise ValueError(
      "voxel_centers needs exactly one of grid_shape=(X, Y, Z) or voxel_size=s; got "
      f"grid_shape={grid_shape!r}, voxel_size={voxel_size!r}"
    )
  array = check_bounds(bounds)
  if grid_shape is None:
    grid_shape = grid_shape_of(array, voxel_size)
  shape = _check_grid_shape(grid_shape)
  size = voxel_size_of(array, shape)
  # float64 on the host so the centres are exact to float32 rounding for any grid size.
  axes = [array[0, a] + (np.arange(shape[a], dtype=np.float64) + 0.5) * size[a] for a in range(3)]
  centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
  return centers.astype(np.float32)


def world_to_voxel_index(points: jax.Array, bounds: ArrayLike, grid_shape: Sequence[int]) -> jax.Array:
  """Continuous voxel coordinates of world points (inverse of ``voxel_centers``).

  Uses the same convention as pixels: voxel i spans [i, i + 1) along its axis and its
  centre maps to i + 0.5. Hence ``floor`` of the result is the integer index of the voxel
  containing the point, and the point is inside the volume iff 0 <= c < (X, Y, Z).

  Args:
    points: (..., 3) world points, metres.
    bounds: (2, 3) volume bounds (static, numpy-level).
    grid_shape: (X, Y, Z) (static).

  Returns:
    (..., 3) float array ``(points - min) / s``.
  """
  points = jnp.asarray(points)
  if points.ndim < 1 or points.shape[-1] != 3:
    raise ValueError(f"points must have shape (..., 3); got shape {points.shape}")
  array = check_bounds(bounds)
  size = voxel_size_of(array, grid_shape)
  dtype = jnp.promote_types(points.dtype, jnp.float32)
  return (points.astype(dtype) - jnp.asarray(array[0], dtype)) / jnp.asarray(size, dtype)


# --------------------------------------------------------------------------- cameras


def _first_bad_index(bad: np.ndarray) -> tuple[int, ...]:
  return tuple(int(i) for i in np.argwhere(bad)[0])


def check_camera(intrinsics: ArrayLike, extrinsics: ArrayLike, name: str = "camera") -> None:
  """Validates camera matrices with numpy, before they reach jitted code.

  Checks: intrinsics (..., 3, 3) and extrinsics (..., 4, 4) with broadcastable leading
  dims; all values finite; K[2] == (0, 0, 1) and fx, fy > 0 (OpenCV pinhole); extrinsics'
  last row == (0, 0, 0, 1); the rotation block is orthonormal with det +1 (tolerance 1e-3;
  a det of -1 usually means an OpenGL/mirrored camera convention slipped through).

  Args:
    intrinsics: (..., 3, 3) K matrices.
    extrinsics: (..., 4, 4) world -> camera matrices.
    name: what to call the camera in error messages (e.g. a dataset key).

  Raises:
    ValueError: naming ``name``, the matrix, the expected shape or property, and the
      received shape or value (with the index of the first offending matrix).
  """
  K = np.asarray(intrinsics, dtype=np.float64)
  E = np.asarray(extrinsics, dtype=np.float64)
  if K.ndim < 2 or K.shape[-2:] != (3, 3):
    raise ValueError(f"{name}: intrinsics must have shape (..., 3, 3); got shape {K.shape}")
  if E.ndim < 2 or E.shape[-2:] != (4, 4):
    raise ValueError(f"{name}: extrinsics must have shape (..., 4, 4); got shape {E.shape}")
  try:
    np.broadcast_shapes(K.shape[:-2], E.shape[:-2])
  except ValueError:
    raise ValueError(
      f"{name}: leading dims of intrinsics {K.shape} and extrinsics {E.shape} do not broadcast"
    ) from None

  for matrix_name, M in (("intrinsics", K), ("extrinsics", E)):
    bad = ~np.all(np.isfinite(M), axis=(-2, -1))
    if np.any(bad):
      index = _first_bad_index(bad) if bad.ndim else ()
      raise ValueError(
        f"{name}: {matrix_name}{list(index) if index else ''} has non-finite values:\n{M[index]}"
      )

  bad = ~np.all(np.abs(K[..., 2, :] - np.array([0.0, 0.0, 1.0])) <= _EXACT_ROW_ATOL, axis=-1)
  if np.any(bad):
    index = _first_bad_index(bad) if bad.ndim else ()
    raise ValueError(
      f"{name}: intrinsics{list(index) if index else ''} last row must be (0, 0, 1) "
      f"(OpenCV pinhole, not transposed); got {K[index][2]}"
    )
  bad = ~((K[..., 0, 0] > 0) & (K[..., 1, 1] > 0))
  if np.any(bad):
    index = _first_bad_index(bad) if bad.ndim else ()
    raise ValueError(
      f"{name}: intrinsics{list(index) if index else ''} need fx = K[0, 0] > 0 and "
      f"fy = K[1, 1] > 0; got fx={K[index][0, 0]}, fy={K[index][1, 1]}"
    )

  bad = ~np.all(np.abs(E[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) <= _EXACT_ROW_ATOL, axis=-1)
  if np.any(bad):
    index = _first_bad_index(bad) if bad.ndim else ()
    raise ValueError(
      f"{name}: extrinsics{list(index) if index else ''} last row must be (0, 0, 0, 1); got {E[index][3]}"
    )
  R = E[..., :3, :3]
  gram_error = np.max(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)), axis=(-2, -1))
  det = np.linalg.det(R)
  bad = (gram_error > _ROTATION_ATOL) | (np.abs(det - 1.0) > _ROTATION_ATOL)
  if np.any(bad):
    index = _first_bad_index(bad) if bad.ndim else ()
    raise ValueError(
      f"{name}: extrinsics{list(index) if index else ''}[:3, :3] must be a rotation "
      f"(R^T R = I, det R = +1, tolerance {_ROTATION_ATOL}); got max |R^T R - I| = "
      f"{float(np.asarray(gram_error)[index]):.3g}, det = {float(np.asarray(det)[index]):.6g}, "
      f"R =\n{R[index]}"
    )


def _check_image_hw(image_hw: Sequence[int], arg: str = "image_hw") -> tuple[int, int]:
  try:
    height, width = (int(n) for n in image_hw)
    ok = height >= 1 and width >= 1 and tuple(image_hw) == (height, width)
  except (TypeError, ValueError):
    ok = False
  if not ok:
    raise ValueError(f"{arg} must be two positive integers (H, W); got {image_hw!r}")
  return height, width


def project(
  points: jax.Array,
  intrinsics: jax.Array,
  extrinsics: jax.Array,
  image_hw: Sequence[int],
  near: float = 1e-3,
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Projects world points into a pinhole camera (Eq. 2).

  ``[u v 1]^T z = K (R p + t)`` with R, t = extrinsics[:3, :3], extrinsics[:3, 3]
  (world -> camera, OpenCV axes). uv follow the pixel-centre convention (pixel (i, j)
  has centre (j + 0.5, i + 0.5)). K[2] is taken to be (0, 0, 1) (``check_camera``), so
  the homogeneous divisor is the camera-frame depth z.

  Leading dims broadcast numpy-style: points (V, 1, 3) with intrinsics (Ncam, 3, 3) and
  extrinsics (Ncam, 4, 4) give (V, Ncam) outputs. Products are elementwise multiply-sums
  rather than matmuls, so that GPUs do not silently run them in TF32 (a 1e-3 relative
  error is about half a pixel at typical focal lengths) and XLA fuses the whole thing.

  Points with z <= near still get finite uv (the divisor is clamped to ``near``) because
  invalid points are still fed to the sampler; their gradients stay finite as well.

  Args:
    points: (..., 3) world points, metres.
    intrinsics: (..., 3, 3) K for an image of size image_hw.
    extrinsics: (..., 4, 4) world -> camera.
    image_hw: static (H, W) of the image K refers to.
    near: points need z > near (metres) to be valid.

  Returns:
    uv: (..., 2) pixel coordinates (u along width, v along height).
    depth: (...,) camera-frame z, metres (unclamped).
    valid: (...,) bool, z > near and 0 <= u < W and 0 <= v < H.
  """
  height, width = _check_image_hw(image_hw)
  points = jnp.asarray(points)
  intrinsics = jnp.asarray(intrinsics)
  extrinsics = jnp.asarray(extrinsics)
  if points.ndim < 1 or points.shape[-1] != 3:
    raise ValueError(f"project: points must have shape (..., 3); got shape {points.shape}")
  if intrinsics.ndim < 2 or intrinsics.shape[-2:] != (3, 3):
    raise ValueError(f"project: intrinsics must have shape (..., 3, 3); got shape {intrinsics.shape}")
  if extrinsics.ndim < 2 or extrinsics.shape[-2:] != (4, 4):
    raise ValueError(f"project: extrinsics must have shape (..., 4, 4); got shape {extrinsics.shape}")
  try:
    np.broadcast_shapes(points.shape[:-1], intrinsics.shape[:-2], extrinsics.shape[:-2])
  except ValueError:
    raise ValueError(
      f"project: leading dims of points {points.shape}, intrinsics {intrinsics.shape} "
      f"and extrinsics {extrinsics.shape} do not broadcast"
    ) from None

  dtype = jnp.result_type(points.dtype, intrinsics.dtype, extrinsics.dtype, jnp.float32)
  points = points.astype(dtype)
  intrinsics = intrinsics.astype(dtype)
  extrinsics = extrinsics.astype(dtype)

  rotation = extrinsics[..., :3, :3]
  translation = extrinsics[..., :3, 3]
  cam = jnp.sum(rotation * points[..., None, :], axis=-1) + translation  # (..., 3)
  depth = cam[..., 2]
  pixel_h = jnp.sum(intrinsics[..., :2, :] * cam[..., None, :], axis=-1)  # (..., 2) = uv * z
  in_front = depth > near
  divisor = jnp.where(in_front, depth, jnp.asarray(near, dtype))
  uv = pixel_h / divisor[..., None]
  u, v = uv[..., 0], uv[..., 1]
  valid = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
  return uv, depth, valid


# --------------------------------------------------------------------------- intrinsics


def _array_module(K):
  return jnp if isinstance(K, jax.Array) else np


def resize_intrinsics(K: ArrayLike, old_hw: Sequence[int], new_hw: Sequence[int]):
  """K for the same camera after resizing its image from old_hw to new_hw.

  With the pixel-centre convention and the origin at the top-left image corner, resizing
  by sx = W'/W, sy = H'/H maps u' = sx u, v' = sy v exactly, so row 0 of K (fx, skew, cx)
  scales by sx and row 1 (fy, cy) by sy. This is also the K of a stride-s feature map
  (new_hw = (H / s, W / s)): feature pixel j covers image pixels [s j, s j + s).

  Args:
    K: (..., 3, 3) intrinsics, numpy or jax.
    old_hw: (H, W) the image K refers to.
    new_hw: (H', W') the resized image.

  Returns:
    (..., 3, 3) intrinsics of the same array kind and dtype as K.
  """
  xp = _array_module(K)
  K = xp.asarray(K)
  if K.ndim < 2 or K.shape[-2:] != (3, 3):
    raise ValueError(f"resize_intrinsics: K must have shape (..., 3, 3); got {K.shape}")
  old_h, old_w = _check_image_hw(old_hw, "old_hw")
  new_h, new_w = _check_image_hw(new_hw, "new_hw")
  dtype = K.dtype if xp.issubdtype(K.dtype, xp.floating) else xp.float32
  row_scale = xp.asarray([new_w / old_w, new_h / old_h, 1.0], dtype=dtype)
  return K.astype(dtype) * row_scale[:, None]


def crop_intrinsics(K: ArrayLike, top: float, left: float):
  """K for the same camera after cropping its image to start at pixel (top, left).

  A crop shifts the origin: u' = u - left, v' = v - top, i.e. cx -= left and cy -= top.

  Args:
    K: (..., 3, 3) intrinsics, numpy or jax.
    top: rows removed above the crop.
    left: columns removed left of the crop.

  Returns:
    (..., 3, 3) intrinsics of the same array kind and dtype as K.
  """
  xp = _array_module(K)
  K = xp.asarray(K)
  if K.ndim < 2 or K.shape[-2:] != (3, 3):
    raise ValueError(f"crop_intrinsics: K must have shape (..., 3, 3); got {K.shape}")
  dtype = K.dtype if xp.issubdtype(K.dtype, xp.floating) else xp.float32
  shift = xp.zeros((3, 3), dtype=dtype)
  if xp is np:
    shift[0, 2], shift[1, 2] = left, top
  else:
    shift = shift.at[0, 2].set(left).at[1, 2].set(top)
  return K.astype(dtype) - shift


# --------------------------------------------------------------------------- MuJoCo cameras


def fovy_intrinsics(fovy_degrees: float, image_hw: Sequence[int]) -> np.ndarray:
  """OpenCV K of a MuJoCo camera with vertical field of view ``fovy_degrees`` on an (H, W) image.

  f = (H / 2) / tan(fovy / 2) for both axes (square pixels) and (cx, cy) = (W / 2, H / 2), the
  image centre under the pixel-centre-at-+0.5 convention.

  Returns:
    (3, 3) float64 numpy array.
  """
  height, width = _check_image_hw(image_hw)
  if not 0.0 < fovy_degrees < 180.0:
    raise ValueError(f"fovy_degrees must be in (0, 180); got {fovy_degrees!r}")
  focal = 0.5 * height / np.tan(np.radians(fovy_degrees) / 2.0)
  return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def mujoco_camera_extrinsics(position: ArrayLike, rotation: ArrayLike):
  """World -> camera extrinsics (OpenCV axes) of a MuJoCo camera pose.

  The camera -> world pose in MuJoCo axes is (rotation R, position p) (``data.cam_xmat`` and
  ``data.cam_xpos``, or an MJCF camera's composed pose); with R_cv = R ``MUJOCO_TO_OPENCV``
  the extrinsics are [[R_cv^T, -R_cv^T p], [0, 0, 0, 1]]. The axis flip negates columns and
  the products are multiply-sums, so no GPU matmul runs them in reduced precision.

  Args:
    position: (..., 3) camera position in the world, numpy or jax.
    rotation: (..., 3, 3) camera -> world rotation, MuJoCo camera axes.

  Returns:
    (..., 4, 4) world -> camera, jax when either input is a jax array, else float64 numpy.
  """
  xp = jnp if isinstance(position, jax.Array) or isinstance(rotation, jax.Array) else np
  position = xp.asarray(position)
  rotation = xp.asarray(rotation)
  if rotation.ndim < 2 or rotation.shape[-2:] != (3, 3):
    raise ValueError(f"mujoco_camera_extrinsics: rotation must have shape (..., 3, 3); got {rotation.shape}")
  if position.ndim < 1 or position.shape[-1] != 3:
    raise ValueError(f"mujoco_camera_extrinsics: position must have shape (..., 3); got {position.shape}")
  dtype = xp.result_type(position.dtype, rotation.dtype, xp.float32 if xp is jnp else xp.float64)
  flip = xp.asarray(np.diagonal(MUJOCO_TO_OPENCV), dtype)
  world_from_camera = rotation.astype(dtype) * flip  # R @ diag(1, -1, -1): columns 1, 2 negated
  camera_from_world = xp.swapaxes(world_from_camera, -1, -2)
  translation = -xp.sum(camera_from_world * position.astype(dtype)[..., None, :], axis=-1)
  camera_from_world = xp.broadcast_to(camera_from_world, translation.shape[:-1] + (3, 3))
  top = xp.concatenate([camera_from_world, translation[..., None]], axis=-1)  # (..., 3, 4)
  last_row = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], dtype), top.shape[:-2] + (1, 4))
  return xp.concatenate([top, last_row], axis=-2)
