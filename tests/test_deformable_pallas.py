"""deformable_sample_pallas (vdp_jax.ops.deformable_pallas) in interpret mode, against float64 numpy,
the XLA ``deformable_sample_fused`` and ``check_grads``; and its lowering to Triton for an H100."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vdp_jax.ops.deformable_pallas import deformable_sample_pallas
from vdp_jax.ops.sampling import deformable_sample_fused

# B, V, heads, H, W, Ch, N, P: two views and heads, three points, a non-square map, N = 13 queries
# (not a multiple of the query blocks used below, so the padding path runs).
SHAPE = (2, 2, 2, 5, 6, 3, 13, 3)


def _inputs(seed, shape=SHAPE, off_grid=False):
  b, v, heads, h, w, ch, n, p = shape
  rng = np.random.default_rng(seed)
  maps = rng.normal(size=(b, v, heads, h, w, ch))
  if off_grid:
    # Every sample stays within a cell of its reference point, away from the pixel-centre grid
    # lines where bilinear interpolation has kinks, so finite differences are exact to O(eps^2).
    ref = np.floor(rng.uniform(1, [w - 1, h - 1], size=(b, v, n, 2))) + rng.uniform(0.7, 0.8, (b, v, n, 2))
    offsets = rng.uniform(-0.15, 0.15, size=(b, n, heads, p, 2))
  else:
    ref = rng.uniform(-1.5, [w + 1.5, h + 1.5], size=(b, v, n, 2))
    offsets = rng.normal(scale=1.5, size=(b, n, heads, p, 2))
    # Queries 0-3 sample the same points: their corner rows coincide inside one query block, which
    # the maps gradient's scatter-add must accumulate, not overwrite.
    ref[:, :, 1:4] = ref[:, :, :1]
    offsets[:, 1:4] = offsets[:, :1]
    # Edges and outside: the map's corners and borders, a pixel centre, half a pixel out, far out.
    special = np.array(
      [[0.0, 0.0], [w, h], [0.0, h / 2], [w, 0.5], [0.5, 0.5], [-0.5, 1.0], [w + 0.5, 1.0], [1.0, -1.0],
       [-3.0, -3.0], [w + 7.0, h + 7.0], [1e6, -1e6]]
    )  # fmt: skip
    points = (ref[0, 0, 4:, None, :] + offsets[0, 4:, 0]).reshape(-1, 2)
    points[: len(special)] = special
    offsets[0, 4:, 0] = points.reshape(n - 4, p, 2) - ref[0, 0, 4:, None, :]
  attention = rng.uniform(0.1, 1.0, size=(b, n, heads, p))
  view = rng.uniform(0.0, 1.0, size=(b, v, n))
  return maps, ref, offsets, attention, view


def _np_bilinear(feature_map, u, v):
  """grid_sample(align_corners=False, zeros) by its definition: (H, W, C) at one point -> (C,)."""
  height, width, _ = feature_map.shape
  x, y = u - 0.5, v - 0.5
  out = np.zeros(feature_map.shape[-1])
  for i in (int(np.floor(y)), int(np.floor(y)) + 1):
    for j in (int(np.floor(x)), int(np.floor(x)) + 1):
      if 0 <= i < height and 0 <= j < width:
        out += (1 - abs(x - j)) * (1 - abs(y - i)) * feature_map[i, j]
  return out


def _np_deformable(maps, ref, offsets, attention, view):
  b, v, heads = maps.shape[:3]
  n, p = offsets.shape[1], offsets.shape[3]
  out = np.zeros((b, n, heads, maps.shape[-1]))
  for bi, ni, hi, vi, pi in np.ndindex(b, n, heads, v, p):
    u, w = ref[bi, vi, ni] + offsets[bi, ni, hi, pi]
    out[bi, ni, hi] += view[bi, vi, ni] * attention[bi, ni, hi, pi] * _np_bilinear(maps[bi, vi, hi], u, w)
  return out


def _pallas(block_q):
  return jax.jit(lambda *a: deformable_sample_pallas(*a, block_q=block_q, interpret=True))


@pytest.mark.parametrize("block_q", [None, 4])
def test_forward_matches_float64_reference(block_q):
  inputs = _inputs(0)
  got = _pallas(block_q)(*(jnp.asarray(a, jnp.float32) for a in inputs))
  assert got.shape == (2, 13, 2, 3) and got.dtype == jnp.float32
  want = _np_deformable(*inputs)
  assert np.abs(want[0, 4:, 0]).max() > 0  # the special points do not all fall outside
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("block_q", [4, 1])
def test_vjp_matches_fused_xla(block_q):
  # block_q = 4: the interpret-mode scatter adds one row at a time; block_q = 1: the GPU's
  # vectorised atomic add (one row per call, so interpret mode accumulates it exactly too).
  args = tuple(jnp.asarray(a, jnp.float32) for a in _inputs(1))
  g = jnp.asarray(np.random.default_rng(2).normal(size=(2, 13, 2, 3)), jnp.float32)
  want, fused_vjp = jax.vjp(deformable_sample_fused, *args)
  got, pallas_vjp = jax.vjp(lambda *a: deformable_sample_pallas(*a, block_q=block_q, interpret=True), *args)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
  names = ("maps", "reference_uv", "offsets", "attention_weights", "view_weights")
  for name, arg, a, b in zip(names, args, jax.jit(pallas_vjp)(g), fused_vjp(g)):
    assert a.shape == arg.shape and a.dtype == jnp.float32, name
    assert np.abs(np.asarray(b)).max() > 0, name
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5, err_msg=name)


def test_check_grads_float64():
  with jax.enable_x64(True):
    args = tuple(jnp.asarray(a) for a in _inputs(3, off_grid=True))
    fn = lambda *a: deformable_sample_pallas(*a, block_q=8, interpret=True)
    assert fn(*args).dtype == jnp.float64
    check_grads(fn, args, order=1, modes=["rev"], eps=1e-6)


def test_bad_shapes_and_block_sizes_raise():
  maps, ref, offsets, attention, view = (jnp.asarray(a, jnp.float32) for a in _inputs(4))
  with pytest.raises(ValueError, match=r"deformable_sample_pallas: features must have shape \(B, V, heads"):
    deformable_sample_pallas(maps[0], ref, offsets, attention, view)
  with pytest.raises(ValueError, match=r"view_weights must have shape \(2, 2, 13\).*got \(2, 13\)"):
    deformable_sample_pallas(maps, ref, offsets, attention, view[:, 0])
  with pytest.raises(ValueError, match=r"offsets must have shape \(2, 13, 2, 3, 2\)"):
    deformable_sample_pallas(maps, ref, offsets[:, :12], attention, view)
  with pytest.raises(ValueError, match=r"block_q must be a positive integer; got 0"):
    deformable_sample_pallas(maps, ref, offsets, attention, view, block_q=0)
  # The GPU kernels need power-of-two tensor sizes (Triton); interpret mode takes any.
  with pytest.raises(ValueError, match=r"block_q must be a power of two.*got 12"):
    deformable_sample_pallas(maps, ref, offsets, attention, view, block_q=12, interpret=False)
  with pytest.raises(ValueError, match=r"Ch \(maps.shape\[-1\]\) must be a power of two.*got 3"):
    deformable_sample_pallas(maps, ref, offsets, attention, view, block_q=8, interpret=False)


def test_kernels_lower_to_triton_for_an_h100():
  """Pallas -> Triton IR lowering of both kernels at the paper's per-head shapes (Ch = 8, 4 heads,
  4 points, 2 views, 32 x 32 maps; default block_q = 128), for an abstract H100: every primitive
  the kernels use has a Triton lowering and every tensor size is a power of two. Triton's own
  compilation to PTX needs a GPU and is not checked here."""
  b, v, heads, h, w, ch, n, p = 1, 2, 4, 32, 32, 8, 256, 4
  f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
  args = (
    f32(b, v, heads, h, w, ch),
    f32(b, v, n, 2),
    f32(b, n, heads, p, 2),
    f32(b, n, heads, p),
    f32(b, v, n),
  )
  loss = lambda *a: jnp.sum(deformable_sample_pallas(*a, interpret=False) ** 2)
  device = jax.sharding.AbstractDevice(device_kind="NVIDIA H100 80GB HBM3", num_cores=132, platform="gpu")
  mesh = jax.sharding.AbstractMesh((1,), ("x",), abstract_device=device)
  with (
    jax.sharding.use_abstract_mesh(mesh),
    pytest.warns(DeprecationWarning, match="Pallas Triton backend is deprecated"),
  ):
    lowered = jax.jit(jax.grad(loss, argnums=range(5))).trace(*args).lower(lowering_platforms=("cuda",))
  text = lowered.as_text()
  assert text.count("__gpu$xla.gpu.triton") == 2  # the forward and the backward kernel
  assert 'name = "deformable_sample_fwd' in text and 'name = "deformable_sample_bwd' in text
