"""Tests for vdp_jax.ops.sampling against an independent float64 numpy reference.

The reference follows torch's grid_sample(align_corners=False, padding_mode='zeros')
definition directly: each of the four neighbouring pixel centres contributes
(1 - |x - j|) (1 - |y - i|) f[i, j] when it lies inside the map, nothing otherwise.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vdp_jax.ops.sampling import (
  bilinear_sample,
  bilinear_sample_batched,
  bilinear_sample_batched_stacked,
  corner_stacked_table,
  deformable_sample_fused,
)

# Tests call jitted versions: one compilation per shape instead of one per primitive.
sample = jax.jit(bilinear_sample)
sample_batched = jax.jit(bilinear_sample_batched)


def reference_bilinear(features, uv):
  """Loop-based float64 reference; features (H, W, C), uv (..., 2) -> (..., C)."""
  features = np.asarray(features, np.float64)
  uv = np.asarray(uv, np.float64)
  height, width, channels = features.shape
  out = np.zeros(uv.shape[:-1] + (channels,))
  for n in np.ndindex(uv.shape[:-1]):
    x, y = uv[n][0] - 0.5, uv[n][1] - 0.5  # pixel centres at integer x, y
    j0, i0 = int(np.floor(x)), int(np.floor(y))
    for i in (i0, i0 + 1):
      for j in (j0, j0 + 1):
        if 0 <= i < height and 0 <= j < width:
          out[n] += (1 - abs(x - j)) * (1 - abs(y - i)) * features[i, j]
  return out


def _random_uv(rng, shape, height, width):
  """Random points inside, on the border of and outside an (H, W) map."""
  inside = rng.uniform(-1.5, [width + 1.5, height + 1.5], size=shape + (2,))
  special = np.array(
    [
      [0.0, 0.0],
      [width, height],
      [0.0, height / 2],
      [width, 0.5],
      [0.5, 0.5],
      [width - 0.5, height - 0.5],
      [-0.5, 1.0],
      [width + 0.5, 1.0],
      [1.0, -1.0],
      [2.0, 3.0],
      [1.5, 2.25],
      [-3.0, -3.0],
      [width + 7, height + 7],
    ]
  )
  flat = inside.reshape(-1, 2)
  flat[: len(special)] = special
  return flat.reshape(inside.shape)


@pytest.fixture
def x64():
  with jax.enable_x64(True):
    yield


# --------------------------------------------------------------------------- values


def test_reference_agrees_float64(x64):
  del x64
  rng = np.random.default_rng(0)
  features = rng.normal(size=(5, 7, 3))
  uv = _random_uv(rng, (6, 9), 5, 7)
  out = sample(jnp.asarray(features), jnp.asarray(uv))
  assert out.dtype == jnp.float64 and out.shape == (6, 9, 3)
  np.testing.assert_allclose(np.asarray(out), reference_bilinear(features, uv), atol=1e-12)


def test_reference_agrees_float32():
  rng = np.random.default_rng(1)
  features = rng.normal(size=(4, 6, 5)).astype(np.float32)
  uv = _random_uv(rng, (40,), 4, 6).astype(np.float32)
  out = sample(features, uv)
  assert out.dtype == jnp.float32 and out.shape == (40, 5)
  np.testing.assert_allclose(np.asarray(out), reference_bilinear(features, uv), atol=1e-5)


def test_hand_computed_values():
  # 2 x 3 map, one channel: f[i, j] = 10 i + j + 1, plus a second channel = -f.
  f = np.array([[1.0, 2.0, 3.0], [11.0, 12.0, 13.0]])
  features = jnp.asarray(np.stack([f, -f], -1), jnp.float32)
  cases = {
    (0.5, 0.5): 1.0,  # centre of pixel (0, 0)
    (2.5, 1.5): 13.0,  # centre of pixel (1, 2)
    (1.0, 0.5): 1.5,  # midpoint of pixels (0, 0) and (0, 1): their mean
    (1.5, 1.0): 7.0,  # midpoint of pixels (0, 1) and (1, 1)
    (1.0, 1.0): 6.5,  # where four pixels meet: mean of 1, 2, 11, 12
    (0.0, 0.5): 0.5,  # left image edge: half of the first column (zero padding)
    (0.0, 1.5): 5.5,
    (3.0, 0.5): 1.5,  # right image edge: half of the last column
    (0.0, 0.0): 0.25,  # top-left image corner: a quarter of pixel (0, 0)
    (-0.5, 0.5): 0.0,  # a full pixel outside: only padding
    (-40.0, 1.0): 0.0,  # far outside
    (1.5, 9.0): 0.0,
  }
  uv = jnp.asarray(list(cases), jnp.float32)
  out = np.asarray(sample(features, uv))
  expected = np.asarray(list(cases.values()))
  np.testing.assert_allclose(out[:, 0], expected, rtol=1e-6)
  np.testing.assert_allclose(out[:, 1], -expected, rtol=1e-6)


def test_scalar_and_nd_sample_shapes():
  features = np.ones((3, 4, 2), np.float32)
  assert sample(features, np.array([1.5, 1.5], np.float32)).shape == (2,)
  assert sample(features, np.zeros((2, 3, 5, 2), np.float32)).shape == (2, 3, 5, 2)


def test_no_nan_for_huge_uv_jitted():
  rng = np.random.default_rng(2)
  features = jnp.asarray(rng.normal(size=(4, 5, 3)), jnp.float32)
  huge = jnp.array(
    [[1e9, 1e9], [-1e9, 1.0], [1.0, -1e9], [1e9, -1e9], [3e38, -3e38], [-3e38, 2.0], [2.0, 2.0]], jnp.float32
  )
  out = sample(features, huge)
  assert np.all(np.isfinite(np.asarray(out)))
  np.testing.assert_array_equal(np.asarray(out[:-1]), 0.0)
  grad_f, grad_uv = jax.jit(jax.grad(lambda f, uv: jnp.sum(sample(f, uv) ** 2), argnums=(0, 1)))(
    features, huge
  )
  assert np.all(np.isfinite(np.asarray(grad_f))) and np.all(np.isfinite(np.asarray(grad_uv)))
  np.testing.assert_array_equal(np.asarray(grad_uv[:-1]), 0.0)


def test_bfloat16_features_accumulate_in_float32():
  rng = np.random.default_rng(3)
  features = rng.normal(size=(4, 6, 8)).astype(np.float32)
  uv = _random_uv(rng, (30,), 4, 6).astype(np.float32)
  features_bf16 = jnp.asarray(features, jnp.bfloat16)
  out = sample(features_bf16, uv)
  assert out.dtype == jnp.bfloat16
  # Exact up to the bf16 rounding of the inputs and of the output.
  expected = reference_bilinear(np.asarray(features_bf16.astype(jnp.float32)), uv)
  np.testing.assert_allclose(np.asarray(out.astype(jnp.float32)), expected, rtol=2**-7, atol=1e-2)


# --------------------------------------------------------------------------- gradients


def _off_grid_uv(rng, shape, height, width):
  """Points whose continuous index u - 0.5 is at least 0.1 from an integer (where the
  bilinear interpolant has kinks), inside and up to a pixel outside the map."""
  cells = rng.integers(-1, [width + 1, height + 1], size=shape + (2,))
  return cells + 0.5 + rng.uniform(0.1, 0.9, size=shape + (2,))


def test_gradients_float64(x64):
  del x64
  rng = np.random.default_rng(4)
  features = jnp.asarray(rng.normal(size=(3, 4, 2)))
  uv = jnp.asarray(_off_grid_uv(rng, (2, 5), 3, 4))
  check_grads(lambda f: sample(f, uv), (features,), order=1, modes=["fwd", "rev"])
  check_grads(lambda p: sample(features, p), (uv,), order=1, modes=["fwd", "rev"])
  # Shifting every point by a whole pixel keeps it off the kinks.
  check_grads(
    sample_batched,
    (jnp.stack([features, 2 * features]), jnp.stack([uv, uv[:, ::-1] + 1.0])),
    order=1,
    modes=["fwd", "rev"],
  )


def test_gradient_wrt_uv_matches_finite_slope(x64):
  del x64
  # At (u, v) = (1.2, 0.8): x = 0.7 between columns 0 and 1, y = 0.3 between rows 0 and 1.
  # d/du = (1 - 0.3) (4 - 1) + 0.3 (3 - 3) = 2.1;
  # d/dv = row 1 - row 0 at x = 0.7 = 3 - (1 + 0.7 * 3) = -0.1.
  features = jnp.asarray(np.array([[1.0, 4.0, 2.0], [3.0, 3.0, 3.0]])[..., None])
  grad = jax.grad(lambda p: sample(features, p)[0])(jnp.array([1.2, 0.8]))
  np.testing.assert_allclose(np.asarray(grad), [2.1, -0.1], atol=1e-12)


# --------------------------------------------------------------------------- batched


def test_batched_equals_loop_of_single():
  rng = np.random.default_rng(5)
  features = rng.normal(size=(3, 4, 5, 6)).astype(np.float32)
  uv = np.stack([_random_uv(rng, (2, 7), 4, 5) for _ in range(3)]).astype(np.float32)
  out = sample_batched(features, uv)
  assert out.shape == (3, 2, 7, 6)
  for b in range(3):
    np.testing.assert_allclose(np.asarray(out[b]), np.asarray(sample(features[b], uv[b])), atol=1e-6)
  vmapped = jax.jit(jax.vmap(bilinear_sample))(features, uv)
  np.testing.assert_allclose(np.asarray(out), np.asarray(vmapped), atol=1e-6)
  np.testing.assert_allclose(
    np.asarray(out), np.stack([reference_bilinear(features[b], uv[b]) for b in range(3)]), atol=1e-5
  )


def test_batched_points_never_read_another_map():
  # Points outside map b must not pick up map b +- 1, which sits next to it in the table.
  features = np.stack([np.zeros((2, 3, 1)), np.ones((2, 3, 1)), np.zeros((2, 3, 1))])
  edges = np.array([[0.0, 0.5], [3.25, 1.5], [1.5, -0.5], [1.5, 2.25], [-1e9, 1e9]])
  out = sample_batched(features.astype(np.float32), np.stack([edges] * 3).astype(np.float32))
  np.testing.assert_array_equal(np.asarray(out[0]), 0.0)
  np.testing.assert_array_equal(np.asarray(out[2]), 0.0)
  np.testing.assert_allclose(np.asarray(out[1, :, 0]), [0.5, 0.25, 0.0, 0.25, 0.0])


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
  "fn, features, uv, pattern",
  [
    (
      bilinear_sample,
      jnp.zeros((4, 5)),
      jnp.zeros((3, 2)),
      r"features must have shape \(H, W, C\); got shape \(4, 5\)",
    ),
    (
      bilinear_sample,
      jnp.zeros((4, 5, 2)),
      jnp.zeros((3, 3)),
      r"uv must have shape \(\.\.\., 2\); got shape \(3, 3\)",
    ),
    (
      bilinear_sample,
      jnp.zeros((4, 5, 2), jnp.int32),
      jnp.zeros((3, 2)),
      r"features must be floating point.*int32",
    ),
    (
      bilinear_sample_batched,
      jnp.zeros((4, 5, 2)),
      jnp.zeros((4, 3, 2)),
      r"features must have shape \(B, H, W, C\); got shape \(4, 5, 2\)",
    ),
    (
      bilinear_sample_batched,
      jnp.zeros((2, 4, 5, 2)),
      jnp.zeros((3, 6, 2)),
      r"uv must have shape \(B, \.\.\., 2\) with B = 2.*got shape \(3, 6, 2\)",
    ),
  ],
)
def test_bad_shapes_raise(fn, features, uv, pattern):
  with pytest.raises(ValueError, match=pattern):
    jax.jit(fn)(features, uv)


# --------------------------------------------------------------------------- corner-stacked variant

stacked = jax.jit(bilinear_sample_batched_stacked, static_argnames="custom_gradient")


def test_corner_stacked_table_hand_computed():
  # 2 x 2 map, f[i, j] = 10 i + j + 1; cell (i, j) holds P[i, j], P[i, j+1], P[i+1, j], P[i+1, j+1]
  # of the zero-padded map P, P[i + 1, j + 1] = f[i, j].
  f = jnp.asarray([[[1.0], [2.0]], [[11.0], [12.0]]])[None]
  table = np.asarray(corner_stacked_table(f))
  assert table.shape == (1, 3, 3, 4)
  np.testing.assert_array_equal(table[0, 0, 0], [0, 0, 0, 1])
  np.testing.assert_array_equal(table[0, 1, 1], [1, 2, 11, 12])
  np.testing.assert_array_equal(table[0, 1, 2], [2, 0, 12, 0])
  np.testing.assert_array_equal(table[0, 2, 0], [0, 11, 0, 0])
  np.testing.assert_array_equal(table[0, 2, 2], [12, 0, 0, 0])


@pytest.mark.parametrize("custom_gradient", [True, False])
def test_stacked_agrees_with_reference_float64(x64, custom_gradient):
  del x64
  rng = np.random.default_rng(6)
  features = rng.normal(size=(2, 5, 7, 3))
  uv = np.stack([_random_uv(rng, (4, 9), 5, 7) for _ in range(2)])
  out = stacked(jnp.asarray(features), jnp.asarray(uv), custom_gradient=custom_gradient)
  assert out.dtype == jnp.float64 and out.shape == (2, 4, 9, 3)
  expected = np.stack([reference_bilinear(features[b], uv[b]) for b in range(2)])
  np.testing.assert_allclose(np.asarray(out), expected, atol=1e-12)


def test_stacked_equals_current_float32_and_bfloat16():
  rng = np.random.default_rng(7)
  features = rng.normal(size=(3, 4, 6, 8)).astype(np.float32)
  uv = np.stack([_random_uv(rng, (25,), 4, 6) for _ in range(3)]).astype(np.float32)
  for dtype in (jnp.float32, jnp.bfloat16):
    f = jnp.asarray(features, dtype)
    current = sample_batched(f, uv)
    for custom_gradient in (True, False):
      out = stacked(f, uv, custom_gradient=custom_gradient)
      assert out.dtype == dtype
      # Same corners, weights and float32 summation order: equal up to float32 rounding.
      np.testing.assert_allclose(
        np.asarray(out.astype(jnp.float32)), np.asarray(current.astype(jnp.float32)), rtol=1e-6, atol=1e-6
      )


def test_stacked_gradients_check_grads_float64(x64):
  del x64
  rng = np.random.default_rng(8)
  features = jnp.asarray(rng.normal(size=(2, 3, 4, 2)))
  uv = jnp.asarray(np.stack([_off_grid_uv(rng, (2, 5), 3, 4) for _ in range(2)]))
  custom = lambda f, p: stacked(f, p, custom_gradient=True)
  check_grads(custom, (features, uv), order=1, modes=["rev"])
  autodiff = lambda f, p: stacked(f, p, custom_gradient=False)
  check_grads(autodiff, (features, uv), order=1, modes=["fwd", "rev"])


def test_stacked_custom_vjp_equals_autodiff_of_current():
  # Includes points on pixel centres and edges (floor kinks: both take the one-sided slope of
  # the floor's right piece), far outside and huge.
  rng = np.random.default_rng(9)
  features = rng.normal(size=(2, 4, 5, 6)).astype(np.float32)
  uv = np.stack([_random_uv(rng, (30,), 4, 5) for _ in range(2)]).astype(np.float32)
  uv[1, -3:] = [[1e9, 2.0], [-3e38, 3e38], [2.0, -1e9]]
  cotangent = rng.normal(size=(2, 30, 6)).astype(np.float32)

  def grads(fn, f, g=cotangent):
    return jax.jit(lambda f, p, g: jax.vjp(fn, f, p)[1](g.astype(f.dtype)))(f, uv, jnp.asarray(g))

  want_f, want_uv = grads(bilinear_sample_batched, jnp.asarray(features))
  got_f, got_uv = grads(bilinear_sample_batched_stacked, jnp.asarray(features))
  np.testing.assert_allclose(np.asarray(got_f), np.asarray(want_f), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(got_uv), np.asarray(want_uv), rtol=1e-5, atol=1e-5)
  assert np.all(np.isfinite(np.asarray(got_uv)))
  np.testing.assert_array_equal(np.asarray(got_uv[1, -3:]), 0.0)
  # bfloat16 maps: the feature gradient is accumulated in float32 and rounded once, so it is the
  # float32 gradient of the (exactly representable) bf16 values, within one bf16 rounding.
  bf16 = jnp.asarray(features, jnp.bfloat16)
  g_bf16 = jnp.asarray(cotangent, jnp.bfloat16)
  want_f, want_uv = grads(bilinear_sample_batched, bf16.astype(jnp.float32), g_bf16.astype(jnp.float32))
  got_f, got_uv = grads(bilinear_sample_batched_stacked, bf16, g_bf16)
  assert got_f.dtype == jnp.bfloat16 and got_uv.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got_f.astype(jnp.float32)), np.asarray(want_f), rtol=2**-8, atol=1e-6)
  # Both runs see the same bf16-rounded cotangent; only the summation order differs.
  np.testing.assert_allclose(np.asarray(got_uv), np.asarray(want_uv), rtol=1e-5, atol=1e-4)


def test_stacked_bad_shapes_raise():
  with pytest.raises(ValueError, match=r"features must have shape \(B, H, W, C\); got shape \(4, 5, 2\)"):
    bilinear_sample_batched_stacked(jnp.zeros((4, 5, 2)), jnp.zeros((4, 3, 2)))
  with pytest.raises(
    ValueError, match=r"uv must have shape \(B, \.\.\., 2\) with B = 2.*got shape \(3, 6, 2\)"
  ):
    bilinear_sample_batched_stacked(jnp.zeros((2, 4, 5, 2)), jnp.zeros((3, 6, 2)))


# --------------------------------------------------------------------------- fused deformable sampling


def _fused_inputs(rng, b=2, v=2, heads=2, h=3, w=4, ch=3, n=5, p=2):
  maps = rng.normal(size=(b, v, heads, h, w, ch))
  ref = rng.uniform(0.7, [w - 0.7, h - 0.7], size=(b, v, n, 2))
  offsets = rng.uniform(-0.45, 0.45, size=(b, n, heads, p, 2))  # stays within a cell of ref +- 0.5
  attention = rng.uniform(0.1, 1.0, size=(b, n, heads, p))
  view = rng.uniform(0.0, 1.0, size=(b, v, n))
  return maps, ref, offsets, attention, view


def test_fused_matches_float64_loop_reference(x64):
  del x64
  rng = np.random.default_rng(11)
  maps, ref, offsets, attention, view = _fused_inputs(rng)
  offsets[0, 0, 0, 0] = [30.0, -9.0]  # one point far outside: contributes zero
  got = np.asarray(jax.jit(deformable_sample_fused)(maps, ref, offsets, attention, view))
  b, v, heads = maps.shape[:3]
  n, p = offsets.shape[1], offsets.shape[3]
  want = np.zeros((b, n, heads, maps.shape[-1]))
  for bi, ni, hi, vi, pi in np.ndindex(b, n, heads, v, p):
    sample = reference_bilinear(maps[bi, vi, hi], ref[bi, vi, ni] + offsets[bi, ni, hi, pi])
    want[bi, ni, hi] += view[bi, vi, ni] * attention[bi, ni, hi, pi] * sample
  assert got.dtype == np.float64
  np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_fused_gradients_check_grads_float64(x64):
  # Points kept off the pixel-centre grid lines (bilinear's kinks), so finite differences hold.
  del x64
  rng = np.random.default_rng(12)
  args = tuple(jnp.asarray(a) for a in _fused_inputs(rng))
  check_grads(deformable_sample_fused, args, order=1, modes=["rev"], eps=1e-6)


def test_fused_bad_shapes_raise():
  maps, ref, offsets, attention, view = _fused_inputs(np.random.default_rng(13))
  with pytest.raises(ValueError, match=r"features must have shape \(B, V, heads, H, W, Ch\)"):
    deformable_sample_fused(maps[0], ref, offsets, attention, view)
  with pytest.raises(ValueError, match=r"view_weights must have shape \(2, 2, 5\).*got \(2, 5\)"):
    deformable_sample_fused(maps, ref, offsets, attention, view[:, 0])
  with pytest.raises(ValueError, match=r"attention_weights must have shape \(2, 5, 2, 2\)"):
    deformable_sample_fused(maps, ref, offsets, attention[..., :1], view)
