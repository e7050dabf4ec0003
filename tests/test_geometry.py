"""Tests for vdp_jax.geometry: voxel grid (Eq. 1), projection (Eq. 2), K resize/crop.

References are hand-computed values or float64 numpy written here independently.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vdp_jax import geometry

# Tests call a jitted project: one compilation per shape instead of one per primitive.
project = jax.jit(geometry.project, static_argnames=("image_hw", "near"))

IMAGE_HW = (480, 640)
K_HAND = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])


def _rotation(axis, angle):
  """Rodrigues' formula in float64."""
  axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
  cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _extrinsics(rotation, translation):
  E = np.eye(4)
  E[:3, :3] = rotation
  E[:3, 3] = translation
  return E


E_HAND = _extrinsics(_rotation([0.3, -1.0, 0.5], 0.4), [0.1, -0.2, 1.5])


def _project_reference(points, K, E):
  """float64 numpy Eq. 2: z [u v 1]^T = K (R p + t)."""
  cam = points @ E[:3, :3].T + E[:3, 3]
  pix = cam @ K.T
  return pix[..., :2] / pix[..., 2:3], cam[..., 2]


# --------------------------------------------------------------------------- voxel grid


def test_voxel_centers_hand_computed_2x2x2():
  bounds = ((0.0, 0.0, 0.0), (2.0, 4.0, 6.0))  # voxel size (1, 2, 3)
  centers = geometry.voxel_centers(bounds, grid_shape=(2, 2, 2))
  assert centers.shape == (2, 2, 2, 3) and centers.dtype == np.float32
  xs, ys, zs = (0.5, 1.5), (1.0, 3.0), (1.5, 4.5)
  for i in range(2):
    for j in range(2):
      for k in range(2):
        np.testing.assert_array_equal(centers[i, j, k], [xs[i], ys[j], zs[k]])
  np.testing.assert_array_equal(geometry.voxel_size_of(bounds, (2, 2, 2)), [1.0, 2.0, 3.0])


def test_voxel_centers_symmetric_in_bounds():
  bounds = ((-0.5, -0.3, 0.0), (0.5, 0.3, 0.4))
  centers = geometry.voxel_centers(bounds, grid_shape=(5, 3, 4))
  mid = 0.5 * (np.asarray(bounds[0]) + np.asarray(bounds[1]))
  np.testing.assert_allclose(centers.reshape(-1, 3).mean(0), mid, atol=1e-6)
  np.testing.assert_allclose(centers[0, 0, 0], [-0.4, -0.2, 0.05], atol=1e-7)
  np.testing.assert_allclose(centers[-1, -1, -1], [0.4, 0.2, 0.35], atol=1e-7)


def test_voxel_centers_from_voxel_size():
  bounds = ((-0.2, 0.0, 0.1), (0.2, 0.4, 0.5))
  centers = geometry.voxel_centers(bounds, voxel_size=0.1)
  assert centers.shape == (4, 4, 4, 3)
  np.testing.assert_allclose(centers[0, 0, 0], [-0.15, 0.05, 0.15], atol=1e-7)
  np.testing.assert_array_equal(centers, geometry.voxel_centers(bounds, grid_shape=(4, 4, 4)))
  # Per-axis sizes.
  assert geometry.voxel_centers(bounds, voxel_size=(0.2, 0.1, 0.05)).shape == (2, 4, 8, 3)


def test_voxel_size_must_divide_bounds():
  with pytest.raises(ValueError, match=r"along y .*not a whole number of voxels"):
    geometry.voxel_centers(((0, 0, 0), (0.4, 0.45, 0.4)), voxel_size=0.1)
  with pytest.raises(ValueError, match="voxel_size must be finite and > 0"):
    geometry.voxel_centers(((0, 0, 0), (1, 1, 1)), voxel_size=-0.1)


def test_voxel_centers_needs_exactly_one_of_shape_and_size():
  with pytest.raises(ValueError, match="exactly one of"):
    geometry.voxel_centers(((0, 0, 0), (1, 1, 1)))
  with pytest.raises(ValueError, match="exactly one of"):
    geometry.voxel_centers(((0, 0, 0), (1, 1, 1)), grid_shape=(2, 2, 2), voxel_size=0.5)
  with pytest.raises(ValueError, match="grid_shape must be three positive integers"):
    geometry.voxel_centers(((0, 0, 0), (1, 1, 1)), grid_shape=(2, 0, 2))


@pytest.mark.parametrize(
  "bounds, pattern",
  [
    (((0, 0, 0), (1, 0, 1)), r"along y need ymin < ymax; got ymin=0.0, ymax=0.0"),
    (((0, 0, 2), (1, 1, 1)), r"along z need zmin < zmax; got zmin=2.0, zmax=1.0"),
    (((0, 0, 0), (1, 1, 1), (2, 2, 2)), r"shape \(2, 3\).*got shape \(3, 3\)"),
    (((0, 0), (1, 1)), r"got shape \(2, 2\)"),
    (((np.nan, 0, 0), (1, 1, 1)), r"along x must be finite; got xmin=nan"),
    (((0, 0, 0), (1, 1, np.inf)), r"along z must be finite"),
  ],
)
def test_bad_bounds_raise_naming_axis(bounds, pattern):
  with pytest.raises(ValueError, match=pattern):
    geometry.check_bounds(bounds)
  with pytest.raises(ValueError, match=pattern):
    geometry.voxel_centers(bounds, grid_shape=(2, 2, 2))


def test_world_to_voxel_index_inverts_centers():
  bounds = ((-0.5, -0.3, 0.0), (0.5, 0.3, 0.4))
  shape = (5, 3, 4)
  centers = geometry.voxel_centers(bounds, grid_shape=shape)
  coords = np.asarray(jax.jit(lambda p: geometry.world_to_voxel_index(p, bounds, shape))(centers))
  expected = np.stack(np.meshgrid(*[np.arange(n) + 0.5 for n in shape], indexing="ij"), -1)
  np.testing.assert_allclose(coords, expected, atol=1e-5)
  np.testing.assert_array_equal(
    np.floor(
      np.asarray(
        geometry.world_to_voxel_index(np.array([[-0.5, -0.3, 0.0], [0.49, 0.29, 0.39]]), bounds, shape)
      )
    ),
    [[0, 0, 0], [4, 2, 3]],
  )


# --------------------------------------------------------------------------- projection


def test_project_matches_float64_numpy():
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.4, 0.4, size=(7, 3))
  uv, depth, valid = project(
    jnp.asarray(points, jnp.float32),
    jnp.asarray(K_HAND, jnp.float32),
    jnp.asarray(E_HAND, jnp.float32),
    IMAGE_HW,
  )
  uv_ref, depth_ref = _project_reference(points, K_HAND, E_HAND)
  assert uv.shape == (7, 2) and depth.shape == (7,) and valid.dtype == jnp.bool_
  np.testing.assert_allclose(np.asarray(uv), uv_ref, rtol=1e-5, atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth), depth_ref, rtol=1e-6, atol=1e-6)
  inside = (
    (depth_ref > 1e-3)
    & (uv_ref[:, 0] >= 0)
    & (uv_ref[:, 0] < 640)
    & (uv_ref[:, 1] >= 0)
    & (uv_ref[:, 1] < 480)
  )
  assert inside.all()  # The random points all land in the image for this camera...
  np.testing.assert_array_equal(np.asarray(valid), inside)  # ...and are all valid.


def test_project_broadcasts_points_against_cameras():
  rng = np.random.default_rng(1)
  points = rng.uniform(-0.3, 0.3, size=(5, 1, 3))
  E2 = _extrinsics(_rotation([1.0, 0.2, 0.0], -0.3), [0.0, 0.1, 2.0])
  K2 = geometry.resize_intrinsics(K_HAND, IMAGE_HW, (240, 320))
  Ks, Es = np.stack([K_HAND, K2]), np.stack([E_HAND, E2])
  uv, depth, valid = project(points, Ks, Es, IMAGE_HW)
  assert uv.shape == (5, 2, 2) and depth.shape == (5, 2) and valid.shape == (5, 2)
  for cam in range(2):
    uv_ref, depth_ref = _project_reference(points[:, 0], Ks[cam], Es[cam])
    np.testing.assert_allclose(np.asarray(uv[:, cam]), uv_ref, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(depth[:, cam]), depth_ref, rtol=1e-6, atol=1e-6)


def test_project_validity_behind_and_outside():
  # Powers of two so that the image borders are hit exactly in float32.
  K = np.array([[512.0, 0.0, 320.0], [0.0, 512.0, 240.0], [0.0, 0.0, 1.0]])
  E = np.eye(4)
  z = 2.0
  u_to_x = lambda u: (u - K[0, 2]) * z / K[0, 0]
  v_to_y = lambda v: (v - K[1, 2]) * z / K[1, 1]
  points = np.array(
    [
      [0.0, 0.0, z],  # centre of the image: valid
      [0.0, 0.0, -z],  # behind the camera
      [0.0, 0.0, 0.0],  # at the camera centre (z = 0)
      [0.0, 0.0, 5e-4],  # in front but closer than near = 1e-3
      [u_to_x(0.0), v_to_y(0.0), z],  # exactly the top-left image corner: valid
      [u_to_x(640.0), 0.0, z],  # u == W: outside
      [0.0, v_to_y(480.0), z],  # v == H: outside
      [u_to_x(-1.0), 0.0, z],  # left of the image
      [0.0, v_to_y(-5.0), z],  # above the image
    ]
  )
  uv, depth, valid = project(jnp.asarray(points, jnp.float32), K, E, IMAGE_HW)
  np.testing.assert_array_equal(np.asarray(uv)[[4, 5, 6], :], [[0, 0], [640, 240], [320, 480]])
  np.testing.assert_array_equal(
    np.asarray(valid), [True, False, False, False, True, False, False, False, False]
  )
  assert np.all(np.isfinite(np.asarray(uv)))
  np.testing.assert_allclose(np.asarray(depth)[:4], [z, -z, 0.0, 5e-4], rtol=1e-6)


def test_project_near_argument():
  points = jnp.array([[0.0, 0.0, 0.5], [0.0, 0.0, 2.0]])
  _, _, valid = project(points, K_HAND, np.eye(4), IMAGE_HW, near=1.0)
  np.testing.assert_array_equal(np.asarray(valid), [False, True])


def test_project_gradient_finite_behind_camera():
  def uv_sum(points):
    uv, _, _ = project(points, jnp.asarray(K_HAND, jnp.float32), jnp.asarray(E_HAND, jnp.float32), IMAGE_HW)
    return jnp.sum(uv)

  # Points behind, at and just in front of the camera centre (camera frame -> world).
  cam_points = np.array([[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.3, -0.2, 1e-6]])
  R, t = E_HAND[:3, :3], E_HAND[:3, 3]
  world = (cam_points - t) @ R  # R^T (p_cam - t)
  grads = jax.jit(jax.grad(uv_sum))(jnp.asarray(world, jnp.float32))
  assert np.all(np.isfinite(np.asarray(grads)))
  values = project(world, K_HAND, E_HAND, IMAGE_HW)[0]
  assert np.all(np.isfinite(np.asarray(values)))


def test_project_rejects_wrong_static_shapes():
  good_points = jnp.zeros((4, 3))
  with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\); got shape \(4, 2\)"):
    project(jnp.zeros((4, 2)), K_HAND, np.eye(4), IMAGE_HW)
  with pytest.raises(ValueError, match=r"intrinsics must have shape \(\.\.\., 3, 3\); got shape \(3, 4\)"):
    project(good_points, np.zeros((3, 4)), np.eye(4), IMAGE_HW)
  with pytest.raises(ValueError, match=r"extrinsics must have shape \(\.\.\., 4, 4\); got shape \(3, 4\)"):
    project(good_points, K_HAND, np.eye(4)[:3], IMAGE_HW)
  with pytest.raises(ValueError, match="do not broadcast"):
    project(good_points, np.stack([K_HAND] * 3), np.eye(4), IMAGE_HW)
  with pytest.raises(ValueError, match=r"image_hw must be two positive integers"):
    project(good_points, K_HAND, np.eye(4), (480,))


# --------------------------------------------------------------------------- check_camera


def test_check_camera_accepts_valid_batched_cameras():
  Ks = np.broadcast_to(K_HAND, (2, 3, 3, 3)).astype(np.float32)
  Es = np.broadcast_to(E_HAND, (2, 3, 4, 4)).astype(np.float32)
  geometry.check_camera(Ks, Es, name="image_front")
  geometry.check_camera(K_HAND, Es)  # one K shared by all frames broadcasts


def _bad(index, value, matrix):
  out = (K_HAND if matrix == "K" else E_HAND).copy()
  out[index] = value
  return out


@pytest.mark.parametrize(
  "K, E, pattern",
  [
    (np.eye(4), E_HAND, r"wrist: intrinsics must have shape \(\.\.\., 3, 3\); got shape \(4, 4\)"),
    (K_HAND, np.eye(4)[:3], r"wrist: extrinsics must have shape \(\.\.\., 4, 4\); got shape \(3, 4\)"),
    (_bad((0, 2), np.nan, "K"), E_HAND, r"wrist: intrinsics has non-finite values"),
    (K_HAND, _bad((1, 3), np.inf, "E"), r"wrist: extrinsics has non-finite values"),
    (K_HAND.T, E_HAND, r"wrist: intrinsics last row must be \(0, 0, 1\)"),
    (_bad((1, 1), -480.0, "K"), E_HAND, r"wrist: intrinsics need fx = K\[0, 0\] > 0 and fy"),
    (K_HAND, _bad((3, 0), 0.5, "E"), r"wrist: extrinsics last row must be \(0, 0, 0, 1\)"),
    (K_HAND, _extrinsics(2.0 * np.eye(3), [0, 0, 1]), r"wrist: extrinsics\[:3, :3\] must be a rotation"),
    (K_HAND, _extrinsics(np.diag([1.0, 1.0, -1.0]), [0, 0, 1]), r"det = -1"),
  ],
)
def test_check_camera_errors_name_camera_and_matrix(K, E, pattern):
  with pytest.raises(ValueError, match=pattern):
    geometry.check_camera(K, E, name="wrist")


def test_check_camera_reports_index_of_bad_matrix():
  Es = np.stack([E_HAND, E_HAND, _extrinsics(np.diag([1.0, 2.0, 1.0]), [0, 0, 1])])
  with pytest.raises(ValueError, match=r"cam: extrinsics\[2\]\[:3, :3\] must be a rotation"):
    geometry.check_camera(K_HAND, Es, name="cam")


# --------------------------------------------------------------------------- resize / crop


@pytest.mark.parametrize("new_hw", [(240, 320), (960, 1280), (120, 320)])
def test_resize_intrinsics_scales_uv_exactly(new_hw):
  point = np.array([[0.05, -0.1, 0.2], [-0.2, 0.15, 0.0]])
  uv, _, _ = project(jnp.asarray(point), K_HAND, E_HAND, IMAGE_HW)
  K_new = geometry.resize_intrinsics(K_HAND, IMAGE_HW, new_hw)
  assert isinstance(K_new, np.ndarray) and K_new.dtype == np.float64
  uv_new, _, _ = project(jnp.asarray(point), K_new, E_HAND, new_hw)
  scale = np.array([new_hw[1] / IMAGE_HW[1], new_hw[0] / IMAGE_HW[0]])
  np.testing.assert_allclose(np.asarray(uv_new), np.asarray(uv) * scale, rtol=1e-6)


def test_pixel_centre_convention_through_resize():
  # A point on the optical axis of an identity camera lands at (cx, cy); choose K so that
  # this is the centre of pixel (i, j) = (3, 5): u = j + 0.5, v = i + 0.5.
  i, j = 3, 5
  K = np.array([[100.0, 0.0, j + 0.5], [0.0, 100.0, i + 0.5], [0.0, 0.0, 1.0]])
  uv, _, _ = project(jnp.array([[0.0, 0.0, 1.0]]), K, np.eye(4), (16, 16))
  np.testing.assert_allclose(np.asarray(uv[0]), [5.5, 3.5])
  # Image pixel (3, 5) lies in the 2x2 block (rows 2-3, cols 4-5) of feature pixel (1, 2)
  # at stride 2; the point where that block's four pixels meet, image (u, v) = (5, 3), is
  # the centre of feature pixel (1, 2), i.e. (2.5, 1.5) at half resolution.
  K[0, 2], K[1, 2] = 5.0, 3.0
  K_half = geometry.resize_intrinsics(K, (16, 16), (8, 8))
  uv_half, _, _ = project(jnp.array([[0.0, 0.0, 1.0]]), K_half, np.eye(4), (8, 8))
  np.testing.assert_allclose(np.asarray(uv_half[0]), [2 + 0.5, 1 + 0.5])


def test_crop_intrinsics_shifts_uv():
  point = jnp.array([[0.05, -0.1, 0.2]])
  uv, _, _ = project(point, K_HAND, E_HAND, IMAGE_HW)
  K_crop = geometry.crop_intrinsics(K_HAND, top=40, left=100)
  np.testing.assert_array_equal(K_crop[:, 2], [220.0, 200.0, 1.0])
  uv_crop, _, _ = project(point, K_crop, E_HAND, (400, 500))
  np.testing.assert_allclose(np.asarray(uv_crop), np.asarray(uv) - np.array([100.0, 40.0]), rtol=1e-6)


def test_resize_and_crop_work_on_jax_arrays_under_jit():
  K = jnp.asarray(np.broadcast_to(K_HAND, (2, 3, 3)), jnp.float32)
  f = jax.jit(lambda K: geometry.crop_intrinsics(geometry.resize_intrinsics(K, IMAGE_HW, (240, 320)), 10, 20))
  out = f(K)
  assert isinstance(out, jax.Array) and out.dtype == jnp.float32 and out.shape == (2, 3, 3)
  expected = np.array([[250.0, 0.0, 140.0], [0.0, 240.0, 110.0], [0.0, 0.0, 1.0]])
  np.testing.assert_allclose(np.asarray(out), np.broadcast_to(expected, (2, 3, 3)))


# --------------------------------------------------------------------------- MuJoCo cameras


def test_fovy_intrinsics_hand_computed():
  # fovy 90 deg: tan(45 deg) = 1, so f = H / 2; principal point at the image centre (W / 2, H / 2).
  np.testing.assert_allclose(
    geometry.fovy_intrinsics(90.0, (4, 6)), [[2.0, 0.0, 3.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]], atol=1e-12
  )
  # fovy 60 deg on 480 rows: f = 240 / tan(30 deg) = 240 sqrt(3), the same on both axes.
  K = geometry.fovy_intrinsics(60.0, (480, 640))
  assert K.dtype == np.float64
  np.testing.assert_allclose(K, [[240 * 3**0.5, 0, 320], [0, 240 * 3**0.5, 240], [0, 0, 1]], rtol=1e-12)


@pytest.mark.parametrize("fovy, image_hw", [(0.0, (4, 4)), (180.0, (4, 4)), (45.0, (0, 4))])
def test_fovy_intrinsics_rejects_bad_input(fovy, image_hw):
  with pytest.raises(ValueError, match="fovy_degrees|image_hw"):
    geometry.fovy_intrinsics(fovy, image_hw)


def test_mujoco_axes_flip_is_y_and_z():
  np.testing.assert_array_equal(geometry.MUJOCO_TO_OPENCV, np.diag([1.0, -1.0, -1.0]))


def test_mujoco_camera_extrinsics_identity_pose():
  # A MuJoCo camera with the identity rotation at p = (1, 2, 3) looks down the world -z with +y up:
  # OpenCV rotation diag(1, -1, -1), translation -diag(1, -1, -1) p = (-1, 2, 3).
  E = geometry.mujoco_camera_extrinsics(np.array([1.0, 2.0, 3.0]), np.eye(3))
  expected = np.array([[1, 0, 0, -1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]], np.float64)
  np.testing.assert_array_equal(E, expected)
  # 3 m straight ahead (below the camera), then 1 m world +x (image right), 1 m world +y (image up).
  for world, camera in (((1, 2, 0), (0, 0, 3)), ((2, 2, 0), (1, 0, 3)), ((1, 3, 0), (0, -1, 3))):
    np.testing.assert_allclose(E[:3, :3] @ np.asarray(world, np.float64) + E[:3, 3], camera, atol=1e-12)


def test_mujoco_camera_extrinsics_looking_along_world_y():
  # Rotation by +90 deg about x: camera axes x = (1, 0, 0), y (up) = (0, 0, 1), and -z (view) = (0, 1, 0).
  rotation = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
  E = geometry.mujoco_camera_extrinsics(np.zeros(3), rotation)
  geometry.check_camera(K_HAND, E)
  # OpenCV rows: x right = world +x, y down = world -z, z forward = world +y.
  np.testing.assert_allclose(E[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
  uv, depth, valid = project(np.array([[0.0, 5.0, 0.0], [0.0, 5.0, 1.0]]), K_HAND, E, image_hw=IMAGE_HW)
  # Straight ahead lands on the principal point; 1 m above it, fy / 5 = 96 rows higher.
  np.testing.assert_allclose(np.asarray(uv), [[320.0, 240.0], [320.0, 144.0]], atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth), [5.0, 5.0], atol=1e-6)
  assert np.all(np.asarray(valid))


def test_mujoco_camera_extrinsics_jax_batched_matches_numpy():
  rotations = np.stack([_rotation([0.3, -1.0, 0.5], 0.4), _rotation([1.0, 0.2, 0.0], -2.1)])
  positions = np.array([[0.1, -0.2, 1.5], [0.7, 0.0, 0.4]])
  reference = np.stack([geometry.mujoco_camera_extrinsics(p, r) for p, r in zip(positions, rotations)])
  # Inverse of the camera -> world pose with the columns of y and z negated, in float64.
  pose = np.tile(np.eye(4), (2, 1, 1))
  pose[:, :3, :3] = rotations @ np.diag([1.0, -1.0, -1.0])
  pose[:, :3, 3] = positions
  np.testing.assert_allclose(reference, np.linalg.inv(pose), atol=1e-12)
  jitted = jax.jit(geometry.mujoco_camera_extrinsics)(
    jnp.asarray(positions, jnp.float32), jnp.asarray(rotations, jnp.float32)
  )
  assert isinstance(jitted, jax.Array) and jitted.shape == (2, 4, 4) and jitted.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(jitted), reference, atol=1e-6)


def test_mujoco_camera_extrinsics_names_bad_shapes():
  with pytest.raises(ValueError, match=r"rotation must have shape \(\.\.\., 3, 3\)"):
    geometry.mujoco_camera_extrinsics(np.zeros(3), np.eye(4))
  with pytest.raises(ValueError, match=r"position must have shape \(\.\.\., 3\)"):
    geometry.mujoco_camera_extrinsics(np.zeros(4), np.eye(3))
