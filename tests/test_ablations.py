"""Ablations of the paper's Table IV (b)-(h) as configurations of the VolumeDP code path.

Per ablation: init, a finite loss and finite gradients, and sample_actions' shape (DDIM, 2 steps),
in one jitted program per ablation. Numerics against numpy: coarse pooling (block means), depth
unprojection (float64, from a synthetic depth map of known points), point counts and the top-k
voxel choice, the projected aux mask, and the fixed random voxel set.

Compile time is nearly all of this file's time (XLA:CPU spends ~10 ms per fusion, ~8 s per
full-model gradient program), so: the model is the tiny config with one decoder block and a
stride-4 backbone; the programs use backend optimisation level 0 (same results for these checks);
init is traced abstractly (jax.eval_shape: its structure is what an ablation changes) with the
values drawn in numpy, because compiling threefry for rank-5 conv kernels alone takes seconds;
and the seven programs compile two at a time in threads (XLA compiles without the GIL) while
the next one is traced.
"""

import concurrent.futures

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vdp_jax.presets import model_config
from vdp_jax.models import tokens as tokens_lib
from vdp_jax.models import volume as volume_lib
from vdp_jax.models import make_policy

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def tiny_config(**ablation):
  c = model_config("tiny")  # 32x32 images, 6^3 voxels, N = 8
  c.backbone.output_stride = 4  # fewer backbone stages to compile; 8x8 feature maps
  c.decoder.depth = 1
  c.ablation.coarse_grid = (3, 3, 3)  # divides the 6^3 grid
  aux_weight = ablation.pop("aux_weight", None)
  if aux_weight is not None:
    c.tokens.aux_weight = aux_weight
  for key, value in ablation.items():
    c.ablation[key] = value
  return c


ABLATIONS = {
  "b_image": dict(representation="image"),
  "c_random": dict(token_selection="random"),
  "d_coarse": dict(token_selection="coarse"),
  "e_depth": dict(token_selection="depth"),
  "f_no_aux": dict(aux_weight=0.0),
  "g_concat": dict(conditioning="concat"),
  "h_conv": dict(conditioning="conv"),
}


def _lower(name):
  """(policy, abstract params, lowered program, its arguments) of one ablation."""
  policy = make_policy(tiny_config(**ABLATIONS[name]))
  batch = jax.tree.map(jnp.asarray, policy.fake_batch(batch_size=2))
  policy.check_obs({k: batch[k] for k in policy.obs_keys})
  shapes = jax.eval_shape(policy.init, jax.random.key(0))
  rng = np.random.default_rng(0)
  params = jax.tree.map(lambda s: jnp.asarray(rng.normal(scale=0.1, size=s.shape), s.dtype), shapes)

  def loss_fn(p, batch, key):
    if name != "b_image":
      # The backbone is upstream of every change but (b)'s; its backward pass (test_policy
      # covers it) is left out of the other six programs.
      p = {**p, "backbone": jax.lax.stop_gradient(p["backbone"])}
    return policy.compute_loss(p, batch, key)

  def run(params, key, batch):
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
      params, batch, jax.random.fold_in(key, 1)
    )
    actions = policy.sample_actions(params, batch, jax.random.fold_in(key, 2), num_steps=2, sampler="ddim")
    weights = policy.token_weights(params, batch) if name == "b_image" else None
    return loss, metrics, grads, actions, weights

  args = (params, jax.random.key(0), batch)
  return policy, shapes, jax.jit(run, compiler_options=FAST_COMPILE).lower(*args), args


@pytest.fixture(scope="module")
def ablation_runs():
  """name -> (policy, params shapes, (loss, metrics, grads, actions, weights) on the host)."""
  lowered, compiled = {}, {}
  with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
    for name in ABLATIONS:
      lowered[name] = _lower(name)
      compiled[name] = pool.submit(lowered[name][2].compile)
    runs = {}
    for name, (policy, shapes, _, args) in lowered.items():
      runs[name] = (policy, shapes, jax.device_get(compiled[name].result()(*args)))
  return runs


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_init_loss_grads_and_sampling(ablation_runs, name):
  policy, params, (loss, metrics, grads, actions, weights) = ablation_runs[name]
  c = policy.config
  assert np.isfinite(float(loss)), name
  leaves = jax.tree.leaves(grads)
  assert all(np.all(np.isfinite(g)) for g in leaves), name
  assert sum(float(np.abs(g).sum()) for g in leaves) > 0
  assert actions.shape == (2, c.action_horizon, c.action_dim)
  assert np.all(np.isfinite(actions))

  d = c.decoder.width
  n = c.tokens.num_tokens
  if name == "b_image":
    assert "volume" not in params  # the feature maps replace the volume
    assert params["token_learner"]["conv_0"]["kernel"].shape[:2] == (3, 3)  # 2D convolutions
    views = c.obs_horizon * c.num_cameras
    assert weights.shape == (2, n, views, 8, 8)
    np.testing.assert_allclose(weights.reshape(2, n, -1).sum(-1), 1.0, rtol=1e-4)
    # The projected mask marks the end effector's pixels: the BCE is on and positive.
    assert 0 < float(metrics["aux_mask_fraction"]) < 1 and float(metrics["aux_loss"]) > 0
  elif name == "f_no_aux":
    assert float(loss) == float(metrics["diffusion_loss"])
    assert set(metrics) == {"diffusion_loss"}
  elif name in ("c_random", "d_coarse", "e_depth", "h_conv"):
    # No learned weights: no aux BCE and no Fig. 4 weights.
    assert set(metrics) == {"diffusion_loss"}
    assert not policy.has_token_weights and policy.token_voxel_centers is None
    with pytest.raises(ValueError, match="no learned token weights"):
      policy.token_weights(None, policy.fake_obs(1))
  if name == "g_concat":
    assert params["single_token"]["kernel"].shape == ((n + 2) * d, d)
    assert "aux_loss" in metrics
  if name == "h_conv":
    assert "token_learner" not in params and params["single_token"]["kernel"].shape == (3 * d, d)
  if name == "e_depth":
    assert policy.obs_spec(2)["depth"].shape == (2, c.obs_horizon, c.num_cameras) + tuple(c.image_hw)


# ------------------------------------------------------------------------ configuration


@pytest.mark.parametrize(
  "field, value, options",
  [
    ("representation", "pointcloud", "volume"),
    ("token_selection", "topk", "learned"),
    ("conditioning", "film", "multi_token"),
  ],
)
def test_unknown_ablation_value_names_field_and_options(field, value, options):
  with pytest.raises(ValueError, match=rf"config\.ablation\.{field}: unknown value '{value}'.*{options}"):
    make_policy(tiny_config(**{field: value}))


def test_incompatible_ablations_are_rejected():
  with pytest.raises(ValueError, match=r"coarse_grid.*dividing grid_shape \(6, 6, 6\)"):
    make_policy(tiny_config(token_selection="coarse", coarse_grid=(4, 4, 4)))
  with pytest.raises(ValueError, match=r"token_selection='random'.*representation 'volume'"):
    make_policy(tiny_config(representation="image", token_selection="random"))
  with pytest.raises(ValueError, match=r"conditioning='conv'"):
    make_policy(tiny_config(conditioning="conv", token_selection="depth"))


def test_depth_ablation_needs_the_depth_key():
  policy = make_policy(tiny_config(token_selection="depth"))
  obs = policy.fake_obs(batch_size=1)
  assert "depth" in obs and obs["depth"].dtype == np.float32
  del obs["depth"]
  with pytest.raises(ValueError, match="depth"):
    policy.check_obs(obs)
  with pytest.raises(ValueError, match="depth"):
    policy.sample_actions(None, obs, jax.random.key(0))
  assert "depth" not in make_policy(tiny_config()).obs_spec()


# ------------------------------------------------------------------------------ numerics


def test_coarse_pool_equals_numpy_block_mean():
  rng = np.random.default_rng(0)
  f3d = rng.normal(size=(2, 4, 6, 2, 5)).astype(np.float32)  # non-cubic grid, C = 5
  got = np.asarray(jax.jit(tokens_lib.coarse_pool, static_argnums=1)(f3d, (2, 3, 1)))
  f = f3d.astype(np.float64)
  expected = np.zeros((2, 2, 3, 1, 5))
  for i in range(2):
    for j in range(3):
      expected[:, i, j, 0] = f[:, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2, :].mean(axis=(1, 2, 3))
  np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)

  # The selector's tokens are these means in raster order, before the token MLP.
  selector = tokens_lib.VoxelTokenSelector(mode="coarse", num_tokens=0, out_dim=4, coarse_grid=(2, 3, 1))
  tokens, state = _init_apply(selector, f3d)
  assert tokens.shape == (2, 6, 4)
  pooled = np.asarray(state["intermediates"]["pooled_tokens"][0])
  np.testing.assert_allclose(pooled, expected.reshape(2, 6, 5), rtol=1e-6, atol=1e-6)


def _init_apply(module, *args):
  """Jitted init then apply of a small module: (output, intermediates)."""
  params = jax.jit(module.init, compiler_options=FAST_COMPILE)(jax.random.key(0), *args)
  apply = jax.jit(lambda p, *a: module.apply(p, *a, mutable=["intermediates"]), compiler_options=FAST_COMPILE)
  return apply(params, *args)


unproject_depth = jax.jit(volume_lib.unproject_depth)
proprio_mask_image = jax.jit(tokens_lib.proprio_mask_image, static_argnums=(5, 6))


def _look_at(eye, target):
  """World -> camera extrinsics (OpenCV axes) of a camera at eye looking at target, float64."""
  fwd = (target - eye) / np.linalg.norm(target - eye)
  right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
  right /= np.linalg.norm(right)
  rot = np.stack([right, np.cross(fwd, right), fwd])
  extr = np.eye(4)
  extr[:3, :3] = rot
  extr[:3, 3] = -rot @ eye
  return extr


def _synthetic_depth(seed=0):
  """A 12x16 depth map of known world points (float64), with a skewed K and some pixels empty."""
  rng = np.random.default_rng(seed)
  h, w = 12, 16
  intr = np.array([[14.0, 0.3, 7.6], [0.0, 13.0, 6.2], [0.0, 0.0, 1.0]])
  extr = _look_at(np.array([0.1, -1.2, 1.6]), np.array([0.0, 0.0, 1.0]))
  u = np.arange(w)[None, :] + 0.5
  v = np.arange(h)[:, None] + 0.5
  depth = rng.uniform(0.9, 1.8, (h, w))
  depth[rng.random((h, w)) < 0.2] = 0.0  # no hit
  pix = np.stack(np.broadcast_arrays(u * depth, v * depth, depth), axis=-1)  # [u z, v z, z]
  cam = pix @ np.linalg.inv(intr).T
  world = (np.concatenate([cam, np.ones((h, w, 1))], -1) @ np.linalg.inv(extr).T)[..., :3]
  # The reference itself: projecting the points by Eq. 2 gives back the pixel centres and depths.
  back = (intr @ (extr[:3, :3] @ world.reshape(-1, 3).T + extr[:3, 3:])).T.reshape(h, w, 3)
  hit = depth > 0
  np.testing.assert_allclose(
    back[hit][:, :2] / back[hit][:, 2:], np.stack(np.broadcast_arrays(u, v), -1)[hit]
  )
  return depth, intr, extr, world, hit


def test_unproject_depth_recovers_known_points_float64():
  depth, intr, extr, world, hit = _synthetic_depth()
  points, valid = unproject_depth(
    depth[None].astype(np.float32), intr[None].astype(np.float32), extr[None].astype(np.float32)
  )
  assert points.shape == (1,) + depth.shape + (3,) and valid.shape == (1,) + depth.shape
  np.testing.assert_array_equal(np.asarray(valid[0]), hit)
  np.testing.assert_allclose(np.asarray(points[0])[hit], world[hit], atol=1e-5)
  assert np.all(np.asarray(points[0])[~hit] == 0)
  # Non-finite depths are "no hit" too.
  bad = depth.copy()
  bad[0, 0] = np.nan
  _, valid = unproject_depth(
    bad[None].astype(np.float32), intr[None].astype(np.float32), extr[None].astype(np.float32)
  )
  assert not bool(valid[0, 0, 0])


def test_point_counts_and_top_k_pick_the_voxels_holding_the_points():
  depth, intr, extr, world, hit = _synthetic_depth(seed=1)
  bounds = np.array([[-0.4, -0.5, 0.6], [0.4, 0.3, 1.4]])
  grid = (4, 5, 3)
  # Reference counts in float64; pixels whose point lies within 1e-4 voxel of a face are emptied
  # so that float32 rounding cannot move a point into the neighbouring voxel.
  coords = (world - bounds[0]) / ((bounds[1] - bounds[0]) / np.array(grid))
  frac = coords - np.floor(coords)
  keep = hit & np.all(np.minimum(frac, 1 - frac) > 1e-4, axis=-1)
  depth = np.where(keep, depth, 0.0)
  index = np.floor(coords).astype(int)
  inside = keep & np.all((index >= 0) & (index < np.array(grid)), axis=-1)
  expected = np.zeros(grid)
  for i, j, k in index[inside]:
    expected[i, j, k] += 1
  assert expected.sum() > 20 and (expected > 0).sum() >= 4  # the scene fills several voxels

  @jax.jit
  def counts_of(depth, intr, extr):
    points, valid = volume_lib.unproject_depth(depth, intr, extr)
    return volume_lib.voxel_point_counts(points.reshape(1, -1, 3), valid.reshape(1, -1), bounds, grid)

  counts = counts_of(*(np.asarray(a, np.float32)[None] for a in (depth, intr, extr)))
  np.testing.assert_array_equal(np.asarray(counts[0]), expected)

  # top-k: the voxels with the most points, most first; N where the counts have a strict gap.
  flat = expected.reshape(-1)
  order = np.argsort(-flat, kind="stable")
  n = next(k for k in range(3, flat.size) if flat[order[k - 1]] > flat[order[k]])
  got = np.asarray(jax.jit(tokens_lib.top_count_indices, static_argnums=1)(counts, n))[0]
  assert set(got.tolist()) == set(order[:n].tolist())
  assert np.all(np.diff(flat[got]) <= 0) and np.all(flat[got] > 0)

  # The depth selector's tokens are the volume features of exactly those voxels.
  rng = np.random.default_rng(2)
  f3d = rng.normal(size=(1,) + grid + (3,)).astype(np.float32)
  selector = tokens_lib.VoxelTokenSelector(mode="depth", num_tokens=n, out_dim=4)
  _, state = _init_apply(selector, f3d, counts)
  np.testing.assert_array_equal(np.asarray(state["intermediates"]["voxel_indices"][0])[0], got)
  np.testing.assert_array_equal(
    np.asarray(state["intermediates"]["pooled_tokens"][0])[0], f3d.reshape(-1, 3)[got]
  )


def test_random_selection_is_fixed_by_the_seed():
  first = tokens_lib.random_voxel_indices(216, 8, seed=0)
  np.testing.assert_array_equal(first, tokens_lib.random_voxel_indices(216, 8, seed=0))
  assert (
    len(set(first.tolist())) == 8 and np.all(np.diff(first) > 0) and 0 <= first.min() and first.max() < 216
  )
  assert not np.array_equal(first, tokens_lib.random_voxel_indices(216, 8, seed=1))
  with pytest.raises(ValueError, match="num_tokens"):
    tokens_lib.random_voxel_indices(8, 9, seed=0)

  rng = np.random.default_rng(3)
  f3d = rng.normal(size=(2, 6, 6, 6, 4)).astype(np.float32)
  pooled = []
  for _ in range(2):  # two module instances, two calls: the same voxels
    selector = tokens_lib.VoxelTokenSelector(mode="random", num_tokens=8, out_dim=4, seed=0)
    _, state = _init_apply(selector, f3d)
    pooled.append(np.asarray(state["intermediates"]["pooled_tokens"][0]))
  np.testing.assert_array_equal(pooled[0], pooled[1])
  np.testing.assert_array_equal(pooled[0], f3d.reshape(2, -1, 4)[:, first])


def _np_image_mask(points, valid, intr, extr, hw, radius):
  """float64 reference of proprio_mask_image for one sample and one view."""
  h, w = hw
  mask = np.zeros((h, w), bool)
  rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  for p, ok in zip(points, valid):
    cam = extr[:3, :3] @ p + extr[:3, 3]
    if not ok or cam[2] <= 1e-3:
      continue
    u, v = (intr @ cam)[:2] / cam[2]
    a, b = intr[0, 0] * radius / cam[2], intr[1, 1] * radius / cam[2]
    ellipse = ((cols + 0.5 - u) / a) ** 2 + ((rows + 0.5 - v) / b) ** 2 <= 1
    mask |= ellipse | ((cols == np.floor(u)) & (rows == np.floor(v)))
  return mask


def test_image_mask_projects_the_proprio_points():
  intr = np.array([[10.0, 0.0, 4.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]])
  extr = np.eye(4)
  # A point on the optical axis 1 m away, radius 0.15 m: 1.5 px around (4, 4), the four
  # pixels whose centres are 0.71 px away (the next ring is at 1.58 px).
  eef = np.array([[0.0, 0.0, 1.0]], np.float32)
  mask = proprio_mask_image(eef, None, None, intr[None, None], extr[None, None], (8, 8), 0.15)
  assert mask.shape == (1, 1, 8, 8)
  assert {tuple(i) for i in np.argwhere(np.asarray(mask[0, 0]) > 0)} == {(3, 3), (3, 4), (4, 3), (4, 4)}
  # A tiny radius still marks the pixel that contains the projection; a point behind the
  # camera marks nothing.
  mask = proprio_mask_image(
    np.array([[0.05, -0.02, 1.0]], np.float32), None, None, intr[None, None], extr[None, None], (8, 8), 1e-4
  )
  assert {tuple(i) for i in np.argwhere(np.asarray(mask[0, 0]) > 0)} == {(3, 4)}
  mask = proprio_mask_image(-eef, None, None, intr[None, None], extr[None, None], (8, 8), 0.5)
  assert float(mask.sum()) == 0

  # Random points and two views against the float64 reference.
  rng = np.random.default_rng(4)
  views = [
    _look_at(np.array([0.0, -1.0, 1.0]), np.zeros(3)),
    _look_at(np.array([1.2, 0.3, 0.8]), np.zeros(3)),
  ]
  extrs = np.stack(views)[None]
  intrs = np.broadcast_to(intr, (1, 2, 3, 3))
  eef = rng.uniform(-0.2, 0.2, (1, 3))
  events = rng.uniform(-0.3, 0.3, (1, 3, 3))
  event_valid = np.array([[True, False, True]])
  got = np.asarray(
    proprio_mask_image(
      eef.astype(np.float32), events.astype(np.float32), event_valid, intrs, extrs, (8, 8), 0.05
    )
  )
  points = np.concatenate([eef, events[0]])
  valid = np.concatenate([[True], event_valid[0]])
  for view in range(2):
    expected = _np_image_mask(points, valid, intr, views[view], (8, 8), 0.05)
    np.testing.assert_array_equal(got[0, view] > 0, expected)
  assert got.sum() > 0
