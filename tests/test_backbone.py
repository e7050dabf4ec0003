"""Tests for the shared ResNet-18-GN image backbone (paper Sec. III-A)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vdp_jax.models.backbone import ResNet18GN


def _param_count(tree):
  return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(tree))


def _abstract_params(model, images):
  variables = jax.eval_shape(model.init, jax.random.key(0), images)
  return variables["params"]


def torchvision_resnet18_trunk_params():
  """Parameters of torchvision resnet18 minus fc, counted layer by layer.

  Convs have no bias; every norm (BN there, GN here) has a scale and a bias per channel.
  """
  conv = lambda cin, cout, k: cin * cout * k * k  # noqa: E731
  norm = lambda c: 2 * c  # noqa: E731
  total = conv(3, 64, 7) + norm(64)  # stem
  cin = 64
  for width, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
    for block in range(2):
      first = block == 0
      total += conv(cin, width, 3) + norm(width) + conv(width, width, 3) + norm(width)
      if first and (stride != 1 or cin != width):
        total += conv(cin, width, 1) + norm(width)
      cin = width
  return total


def test_full_depth_param_count_matches_resnet18():
  # torchvision: resnet18 has 11,689,512 params, fc has 512 * 1000 + 1000 = 513,000.
  expected = 11_689_512 - 513_000
  assert torchvision_resnet18_trunk_params() == expected
  model = ResNet18GN(out_channels=32, output_stride=32)
  params = _abstract_params(model, jnp.zeros((1, 64, 64, 3)))
  trunk = {k: v for k, v in params.items() if k != "proj"}
  assert abs(_param_count(trunk) - expected) / expected < 0.01
  assert _param_count(trunk) == expected
  assert _param_count(params["proj"]) == 512 * 32 + 32


@pytest.mark.parametrize(
  "stride, leading",
  [(4, (2,)), (8, (2, 3)), (16, (1, 2, 2)), (32, ())],
)
def test_output_shapes(stride, leading):
  model = ResNet18GN(out_channels=32, output_stride=stride)
  images = jax.ShapeDtypeStruct(leading + (64, 32, 3), jnp.float32)
  variables = jax.eval_shape(model.init, jax.random.key(0), images)
  out = jax.eval_shape(model.apply, variables, images)
  assert out.shape == leading + (64 // stride, 32 // stride, 32)
  assert out.dtype == jnp.float32


def test_shared_across_leading_positions_and_finite():
  # Small width keeps the compile short; the architecture is the same.
  model = ResNet18GN(out_channels=8, output_stride=8, width=16)
  rng = np.random.default_rng(0)
  image_a = rng.uniform(size=(32, 32, 3)).astype(np.float32)
  image_b = rng.uniform(size=(32, 32, 3)).astype(np.float32)
  # (B=2, Ncam=2): image_a at [0, 1] and [1, 0], image_b at [0, 0] and [1, 1].
  images = jnp.asarray(np.stack([np.stack([image_b, image_a]), np.stack([image_a, image_b])]))
  # An 'rbg' key compiles its draws about twice as fast as threefry on CPU.
  params = jax.jit(model.init)(jax.random.key(0, impl="rbg"), images)
  out = np.asarray(jax.jit(model.apply)(params, images))
  assert out.shape == (2, 2, 4, 4, 8)
  assert np.all(np.isfinite(out))
  np.testing.assert_allclose(out[0, 1], out[1, 0], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(out[0, 0], out[1, 1], rtol=1e-5, atol=1e-5)
  assert not np.allclose(out[0, 0], out[0, 1], atol=1e-3)


def test_uint8_input_and_zero_init_residual():
  model = ResNet18GN(out_channels=4, output_stride=4, width=16, zero_init_residual=True)
  images_uint8 = np.random.default_rng(1).integers(0, 256, size=(2, 16, 16, 3), dtype=np.uint8)
  variables = model.init(jax.random.key(0, impl="rbg"), jnp.asarray(images_uint8))
  params = variables["params"]
  # Stride 4 stops after layer1: later stages are not built.
  assert {"stem_conv", "layer1_block0", "layer1_block1", "proj"} <= set(params)
  assert not any(name.startswith("layer2") for name in params)
  np.testing.assert_array_equal(np.asarray(params["layer1_block0"]["norm2"]["scale"]), 0.0)
  np.testing.assert_array_equal(np.asarray(params["layer1_block0"]["norm1"]["scale"]), 1.0)
  # uint8 is converted to [0, 1] before the ImageNet normalisation.
  both = jnp.asarray(np.stack([images_uint8.astype(np.float32) / 255.0]))
  out_float = np.asarray(model.apply(variables, both))[0]
  out_uint8 = np.asarray(model.apply(variables, jnp.asarray(images_uint8)))
  assert out_uint8.shape == (2, 4, 4, 4)
  np.testing.assert_allclose(out_uint8, out_float, rtol=1e-5, atol=1e-5)


def test_rejects_bad_inputs():
  model = ResNet18GN(output_stride=8)
  with pytest.raises(ValueError, match="multiples of output_stride"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 30, 32, 3)))
  with pytest.raises(ValueError, match=r"\[\.\.\., H, W, 3\]"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 32, 32, 4)))
  with pytest.raises(ValueError, match="output_stride must be one of"):
    jax.eval_shape(ResNet18GN(output_stride=2).init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))
