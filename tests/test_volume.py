"""Tests for vdp_jax.models.volume (Sec. III-A): voxel queries + deformable cross-attention.

References are independent numpy float64 code: pinhole projection, a grid_sample-style
bilinear sampler (align_corners=False, zeros outside) and the view-averaged attention sum.
"""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vdp_jax.models import volume

BOUNDS = ((-0.2, -0.2, 0.0), (0.2, 0.2, 0.4))
GRID = (4, 4, 4)
IMAGE_HW = (64, 64)
FEATURE_HW = (8, 8)  # stride 8
CHANNELS = 8


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
  """World -> camera (OpenCV: x right, y down, z forward) for a camera at eye."""
  eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
  forward = target - eye
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, up)
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  rotation = np.stack([right, down, forward])
  extrinsics = np.eye(4)
  extrinsics[:3, :3] = rotation
  extrinsics[:3, 3] = -rotation @ eye
  return extrinsics


def intrinsics(f=64.0, cx=32.0, cy=32.0):
  return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


# View 0 sees the whole volume; view 1 (principal point at the left edge) sees only the
# voxels that project right of its optical axis: 28 of 64, none within 0.9 px of u = 0
# (a voxel exactly on the image border would make the float32/float64 comparison flaky).
CAMERAS = [
  (intrinsics(), look_at((0.0, -1.0, 0.25), (0.0, 0.0, 0.2))),
  (intrinsics(cx=0.0), look_at((0.9, 0.3, 0.6), (0.013, 0.021, 0.21))),
]
# A camera looking away from the volume: sees no voxel.
BLIND_CAMERA = (intrinsics(), look_at((0.0, -1.0, 0.2), (0.0, -2.0, 0.2)))


def np_voxel_centers():
  lo, hi = np.asarray(BOUNDS, np.float64)
  size = (hi - lo) / np.asarray(GRID)
  axes = [lo[a] + (np.arange(GRID[a]) + 0.5) * size[a] for a in range(3)]
  return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def np_project(points, K, E, image_hw):
  cam = points @ E[:3, :3].T + E[:3, 3]
  pix = cam @ K.T
  uv = pix[:, :2] / pix[:, 2:3]
  h, w = image_hw
  valid = (cam[:, 2] > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
  return uv, valid


def np_bilinear(fmap, uv):
  """grid_sample(align_corners=False, padding_mode='zeros') at pixel coords, float64."""
  h, w, c = fmap.shape
  out = np.zeros((len(uv), c))
  for m, (u, v) in enumerate(uv):
    x, y = u - 0.5, v - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    for xi in (x0, x0 + 1):
      for yi in (y0, y0 + 1):
        if 0 <= xi < w and 0 <= yi < h:
          out[m] += (1 - abs(x - xi)) * (1 - abs(y - yi)) * fmap[yi, xi]
  return out


def make_encoder(**kw):
  args = dict(grid_shape=GRID, bounds=BOUNDS, channels=CHANNELS, num_heads=2, num_points=2)
  args.update(kw)
  return volume.VolumeEncoder(**args)


# 2 heads x 2 points, 1 layer. Tests share its jitted init/apply (XLA CPU compiles
# dominate the runtime), so the shapes below repeat on purpose.
ENCODER = make_encoder()
BATCH = 2
# Batch element 1 pairs the partial view with the blind one, so some of its voxels are seen
# by no view at all.
MAIN_CAMERAS = [[CAMERAS[0], CAMERAS[1]], [CAMERAS[1], BLIND_CAMERA]]


def camera_batch(rows):
  """rows[b][v] = (K, E) -> float32 K (B, V, 3, 3), E (B, V, 4, 4)."""
  K = np.array([[c[0] for c in row] for row in rows], np.float32)
  E = np.array([[c[1] for c in row] for row in rows], np.float32)
  return K, E


def random_features(seed, batch, views, channels=CHANNELS):
  rng = np.random.default_rng(seed)
  return rng.normal(size=(batch, views) + FEATURE_HW + (channels,)).astype(np.float32)


def random_params(encoder, features, K, E, seed):
  """Parameters with the encoder's structure, filled with N(0, 0.5^2) (eval_shape: no
  compile)."""
  shapes = jax.eval_shape(lambda: encoder.init(jax.random.PRNGKey(0), features, K, E, image_hw=IMAGE_HW))
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(rng.normal(scale=0.5, size=s.shape), s.dtype), shapes)


def replace_leaf(tree, path, value):
  if not path:
    return value
  return {**tree, path[0]: replace_leaf(tree[path[0]], path[1:], value)}


@functools.lru_cache(maxsize=None)
def encoder_params():
  K, E = camera_batch(MAIN_CAMERAS)
  features = random_features(0, BATCH, 2)
  return jax.jit(lambda key: ENCODER.init(key, features, K, E, image_hw=IMAGE_HW))(jax.random.PRNGKey(0))


@functools.partial(jax.jit, static_argnums=0)
def apply_with_attention(encoder, params, features, K, E):
  """-> F3d (B, X, Y, Z, C) and layer 0's cross-attention output (B, N, C)."""
  out, state = encoder.apply(
    params, features, K, E, image_hw=IMAGE_HW, capture_intermediates=True, mutable=["intermediates"]
  )
  return out, state["intermediates"]["layer_0"]["cross_attention"]["__call__"][0]


def np_cross_attention(attn_params, features, K, E, heads, points):
  """float64 reference of layer 0's cross-attention with the offsets and weights it has
  when their kernels are zero: offsets = bias, weights uniform over points."""
  p = jax.tree.map(lambda a: np.asarray(a, np.float64), attn_params)
  assert not p["sampling_offsets"]["kernel"].any() and not p["attention_weights"]["kernel"].any()
  offsets = p["sampling_offsets"]["bias"].reshape(heads, points, 2)
  centers = np_voxel_centers()
  head_dim = CHANNELS // heads
  scale = np.array([FEATURE_HW[1] / IMAGE_HW[1], FEATURE_HW[0] / IMAGE_HW[0]])
  batch, views = features.shape[:2]
  out = np.zeros((batch, len(centers), CHANNELS))
  counts = np.zeros((batch, len(centers)))
  for b in range(batch):
    total = np.zeros((len(centers), CHANNELS))
    for v in range(views):
      uv, valid = np_project(centers, K[b, v].astype(np.float64), E[b, v].astype(np.float64), IMAGE_HW)
      value = features[b, v].astype(np.float64) @ p["value_proj"]["kernel"] + p["value_proj"]["bias"]
      sample = np.zeros((len(centers), CHANNELS))
      for h in range(heads):
        part = slice(h * head_dim, (h + 1) * head_dim)
        for q in range(points):
          sample[:, part] += np_bilinear(value[..., part], uv * scale + offsets[h, q]) / points
      total += valid[:, None] * sample
      counts[b] += valid
    mean = total / np.maximum(counts[b], 1)[:, None]
    out[b] = (mean @ p["output_proj"]["kernel"] + p["output_proj"]["bias"]) * (counts[b] > 0)[:, None]
  return out, counts


def test_ring_offset_init_matches_deformable_detr():
  bias = np.asarray(volume.ring_offset_init(8, 2)(None, (8 * 2 * 2,))).reshape(8, 2, 2)
  # Directions at 0, 45, ..., 315 degrees scaled so that max(|dx|, |dy|) = 1.
  unit = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]])
  np.testing.assert_allclose(bias[:, 0], unit, atol=1e-6)
  np.testing.assert_allclose(bias[:, 1], 2 * unit, atol=1e-6)


def test_init_shapes_jit_and_finite():
  params = encoder_params()["params"]
  assert params["voxel_queries"].shape == (64, CHANNELS)
  attn = params["layer_0"]["cross_attention"]
  np.testing.assert_array_equal(attn["sampling_offsets"]["kernel"], 0.0)
  np.testing.assert_allclose(attn["sampling_offsets"]["bias"], [1, 0, 2, 0, -1, 0, -2, 0], atol=1e-6)
  np.testing.assert_array_equal(attn["attention_weights"]["kernel"], 0.0)
  np.testing.assert_array_equal(attn["attention_weights"]["bias"], 0.0)

  K, E = camera_batch(MAIN_CAMERAS)
  out, _ = apply_with_attention(ENCODER, encoder_params(), random_features(1, BATCH, 2), K, E)
  assert out.shape == (BATCH,) + GRID + (CHANNELS,)
  assert out.dtype == jnp.float32
  assert np.all(np.isfinite(np.asarray(out)))


def attention_inputs(b=3, v=3, n=5, heads=2, points=3, head_dim=4, seed=0):
  rng = np.random.default_rng(seed)
  value = rng.normal(size=(b, v) + FEATURE_HW + (heads, head_dim))
  ref = rng.uniform(-1.0, 9.0, size=(b, v, n, 2))
  valid = rng.uniform(size=(b, v, n)) < 0.6
  valid[0, :, 0] = False  # seen by no view
  valid[1, :, 1] = True  # seen by all views
  offsets = rng.normal(scale=1.5, size=(b, n, heads, points, 2))
  logits = rng.normal(size=(b, n, heads, points))
  weights = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
  return value, ref, valid, offsets, weights


def as_jax(value, ref, valid, offsets, weights):
  f32 = lambda a: jnp.asarray(a, jnp.float32)
  return f32(value), f32(ref), jnp.asarray(valid), f32(offsets), f32(weights)


@pytest.mark.parametrize(
  "batch_chunk,sampler",
  [(None, "gather"), (2, "gather"), (2, "stacked"), (None, "fused"), (2, "fused"), (2, "pallas")],
)
def test_attention_matches_numpy_bruteforce(batch_chunk, sampler):
  """The pure function with random offsets/weights, several heads and points, partial
  visibility; a query seen by no view gets exactly zero. batch_chunk=2 on a batch of 3
  runs one lax.map chunk plus the remainder; both sampler formulations."""
  value, ref, valid, offsets, weights = inputs = attention_inputs()
  b, v, n = valid.shape
  heads, head_dim = value.shape[-2:]
  attend = jax.jit(
    functools.partial(volume.multiview_deformable_attention, batch_chunk=batch_chunk, sampler=sampler)
  )
  out, seen = attend(*as_jax(*inputs))

  expected = np.zeros((b, n, heads, head_dim))
  for bi in range(b):
    for ni in range(n):
      views = [vi for vi in range(v) if valid[bi, vi, ni]]
      for vi in views:
        for h in range(heads):
          samples = np_bilinear(value[bi, vi, :, :, h], ref[bi, vi, ni] + offsets[bi, ni, h])
          expected[bi, ni, h] += weights[bi, ni, h] @ samples / len(views)
  np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(seen), valid.any(axis=1))
  np.testing.assert_array_equal(np.asarray(out)[0, 0], 0.0)


def test_batch_chunked_attention_gradient_matches_unchunked():
  value, ref, valid, offsets, weights = as_jax(*attention_inputs(seed=1))
  cotangent = jnp.asarray(np.random.default_rng(2).normal(size=(3, 5, 2, 4)), jnp.float32)

  def loss(chunk):
    def f(value, offsets, weights):
      out, _ = volume.multiview_deformable_attention(value, ref, valid, offsets, weights, batch_chunk=chunk)
      return jnp.sum(out * cotangent)

    return jax.jit(jax.grad(f, argnums=(0, 1, 2)))

  for g, g_chunked in zip(loss(None)(value, offsets, weights), loss(2)(value, offsets, weights)):
    assert np.abs(np.asarray(g)).max() > 0
    np.testing.assert_allclose(np.asarray(g_chunked), np.asarray(g), rtol=1e-5, atol=1e-5)

  # The corner-stacked sampler's and the fused op's hand-written backward passes give the same
  # gradients (the fused one also chunked).
  def sampler_grads(sampler, chunk=None):
    def f(value, offsets, weights):
      out, _ = volume.multiview_deformable_attention(
        value, ref, valid, offsets, weights, sampler=sampler, batch_chunk=chunk
      )
      return jnp.sum(out * cotangent)

    return jax.jit(jax.grad(f, argnums=(0, 1, 2)))(value, offsets, weights)

  for sampler, chunk in (("stacked", None), ("fused", None), ("fused", 2)):
    for g, g_other in zip(loss(None)(value, offsets, weights), sampler_grads(sampler, chunk)):
      np.testing.assert_allclose(np.asarray(g_other), np.asarray(g), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="batch_chunk must be a positive integer"):
    volume.multiview_deformable_attention(value, ref, valid, offsets, weights, batch_chunk=0)
  with pytest.raises(ValueError, match="sampler: expected one of"):
    volume.multiview_deformable_attention(value, ref, valid, offsets, weights, sampler="triton")


@pytest.mark.parametrize("heads,points", [(1, 1), (2, 2)])
def test_cross_attention_equals_numpy_sample_at_projection(heads, points):
  """Whole path against float64 numpy: Eq. 2 projection, stride conversion, value
  projection, per-head sampling, average over the views that see the voxel, output
  projection, and exact zeros for voxels no view sees.

  (1, 1) with zero offsets: the bilinear sample of the value-projected features at the
  voxel's projection. (2, 2): Deformable DETR's initial ring, uniform over points.
  """
  K, E = camera_batch(MAIN_CAMERAS)
  features = random_features(2, BATCH, 2)
  path = ("params", "layer_0", "cross_attention")
  if (heads, points) == (2, 2):
    encoder, params = ENCODER, encoder_params()
  else:
    encoder = make_encoder(num_heads=heads, num_points=points)
    params = random_params(encoder, features, K, E, seed=3)
    for leaf in ("kernel", "bias"):
      for name in ("sampling_offsets", "attention_weights"):
        shape = params["params"]["layer_0"]["cross_attention"][name][leaf].shape
        params = replace_leaf(params, path + (name, leaf), jnp.zeros(shape))
  rng = np.random.default_rng(4)
  for name in ("value_proj", "output_proj"):  # non-zero biases: where they enter matters
    params = replace_leaf(params, path + (name, "bias"), jnp.asarray(rng.normal(size=CHANNELS), jnp.float32))

  _, got = apply_with_attention(encoder, params, features, K, E)
  attn_params = params["params"]["layer_0"]["cross_attention"]
  expected, counts = np_cross_attention(attn_params, features, K, E, heads, points)
  # The setup exercises voxels seen by 2, 1 and 0 views.
  assert {0, 1, 2} <= set(counts.ravel().astype(int))
  np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-4)
  np.testing.assert_array_equal(np.asarray(got)[counts == 0], 0.0)


def test_duplicated_view_equals_single_view():
  K1, E1 = camera_batch([[CAMERAS[0]], [CAMERAS[1]]])
  features1 = random_features(3, BATCH, 1)
  params = encoder_params()
  single, _ = apply_with_attention(ENCODER, params, features1, K1, E1)
  double, _ = apply_with_attention(
    ENCODER,
    params,
    np.concatenate([features1] * 2, 1),
    np.concatenate([K1] * 2, 1),
    np.concatenate([E1] * 2, 1),
  )
  np.testing.assert_allclose(np.asarray(double), np.asarray(single), rtol=1e-5, atol=1e-5)


def test_view_that_misses_a_voxel_is_excluded_from_its_average():
  params = encoder_params()
  K1, E1 = camera_batch([[CAMERAS[0]], [CAMERAS[0]]])
  features1 = random_features(4, BATCH, 1)
  single, _ = apply_with_attention(ENCODER, params, features1, K1, E1)
  single = np.asarray(single).reshape(BATCH, -1, CHANNELS)
  # Same first view plus a second one with other features: blind (batch 0), partial (1).
  K2, E2 = camera_batch([[CAMERAS[0], BLIND_CAMERA], [CAMERAS[0], CAMERAS[1]]])
  features2 = np.concatenate([features1, 3.0 * random_features(5, BATCH, 1)], axis=1)
  both, _ = apply_with_attention(ENCODER, params, features2, K2, E2)
  both = np.asarray(both).reshape(BATCH, -1, CHANNELS)

  np.testing.assert_allclose(both[0], single[0], rtol=1e-5, atol=1e-5)
  _, seen = np_project(np_voxel_centers(), CAMERAS[1][0], CAMERAS[1][1], IMAGE_HW)
  assert 0 < seen.sum() < len(seen)
  np.testing.assert_allclose(both[1][~seen], single[1][~seen], rtol=1e-5, atol=1e-5)
  assert np.all(np.abs(both[1][seen] - single[1][seen]).max(-1) > 1e-3)


def test_gradient_wrt_features_finite_and_nonzero_two_layers_remat():
  """Two stacked layers under nn.remat, random (non-initial) parameters."""
  encoder = make_encoder(num_layers=2, remat=True)
  K, E = camera_batch(MAIN_CAMERAS)
  features = random_features(6, BATCH, 2)
  params = random_params(encoder, features, K, E, seed=7)
  target = np.random.default_rng(8).normal(size=(BATCH,) + GRID + (CHANNELS,))

  def loss(p, f):
    out = encoder.apply(p, f, K, E, image_hw=IMAGE_HW)
    return jnp.sum(out * target), out

  (value, out), (param_grads, feature_grads) = jax.jit(
    jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)
  )(params, features)
  assert out.shape == (BATCH,) + GRID + (CHANNELS,)
  assert np.isfinite(float(value))
  feature_grads = np.asarray(feature_grads)
  assert np.all(np.isfinite(feature_grads))
  # Every view that sees something gets gradient; the blind view (batch 1, view 1) none.
  per_view = np.abs(feature_grads).reshape(BATCH, 2, -1).max(-1)
  assert per_view[0, 0] > 0 and per_view[0, 1] > 0 and per_view[1, 0] > 0
  assert per_view[1, 1] == 0
  for name, g in jax.tree_util.tree_leaves_with_path(param_grads):
    assert np.all(np.isfinite(np.asarray(g))), name
  assert (
    np.abs(
      np.asarray(param_grads["params"]["layer_1"]["cross_attention"]["sampling_offsets"]["kernel"])
    ).max()
    > 0
  )


def test_pallas_sampler_encoder_matches_fused():
  """The whole encoder (random parameters, partial and blind views) with volume.sampler="pallas"
  (Pallas kernels, interpret mode on CPU) against "fused": same output and parameter and feature
  gradients."""
  K, E = camera_batch(MAIN_CAMERAS)
  features = random_features(9, BATCH, 2)
  target = np.random.default_rng(10).normal(size=(BATCH,) + GRID + (CHANNELS,))
  params = None
  results = {}
  for sampler in ("fused", "pallas"):
    encoder = make_encoder(sampler=sampler)
    params = params or random_params(encoder, features, K, E, seed=11)

    def loss(p, f, encoder=encoder):
      out = encoder.apply(p, f, K, E, image_hw=IMAGE_HW)
      return jnp.sum(out * target), out

    results[sampler] = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(params, features)
  (_, fused_out), fused_grads = results["fused"]
  (_, pallas_out), pallas_grads = results["pallas"]
  np.testing.assert_allclose(np.asarray(pallas_out), np.asarray(fused_out), rtol=1e-5, atol=1e-5)
  offsets_grad = fused_grads[0]["params"]["layer_0"]["cross_attention"]["sampling_offsets"]["kernel"]
  assert np.abs(np.asarray(offsets_grad)).max() > 0
  for (path, got), want in zip(
    jax.tree_util.tree_leaves_with_path(pallas_grads), jax.tree.leaves(fused_grads)
  ):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-5, err_msg=str(path))


def test_bad_shapes_raise_with_expected_shape():
  K, E = camera_batch(MAIN_CAMERAS)
  features = random_features(7, BATCH, 2)
  init = lambda enc, f, k, e: enc.init(jax.random.PRNGKey(0), f, k, e, image_hw=IMAGE_HW)
  with pytest.raises(ValueError, match=re.escape("features: expected (B, V, h, w, C)")):
    init(ENCODER, features[0], K, E)
  with pytest.raises(
    ValueError, match=re.escape("intrinsics: expected (B, V, 3, 3) = (2, 2, 3, 3), got (2, 3, 3)")
  ):
    init(ENCODER, features, K[:, 0], E)
  with pytest.raises(
    ValueError, match=re.escape("extrinsics: expected (B, V, 4, 4) = (2, 2, 4, 4), got (2, 2, 3, 4)")
  ):
    init(ENCODER, features, K, E[:, :, :3])
  with pytest.raises(ValueError, match=re.escape("image_hw: expected two positive integers")):
    ENCODER.init(jax.random.PRNGKey(0), features, K, E, image_hw=(64,))
  with pytest.raises(ValueError, match="divisible by num_heads"):
    init(make_encoder(num_heads=3), features, K, E)


def test_bfloat16_compute_tracks_float32():
  K, E = camera_batch(MAIN_CAMERAS)
  features = random_features(8, BATCH, 2)
  params = encoder_params()
  out32, _ = apply_with_attention(ENCODER, params, features, K, E)
  out16, _ = apply_with_attention(make_encoder(dtype=jnp.bfloat16), params, features, K, E)
  assert out16.dtype == jnp.bfloat16
  out16 = np.asarray(out16.astype(jnp.float32))
  assert np.all(np.isfinite(out16))
  # Post-norm outputs are O(1); bf16 keeps ~3 significant digits through two matmuls.
  np.testing.assert_allclose(out16, np.asarray(out32), atol=0.1)
