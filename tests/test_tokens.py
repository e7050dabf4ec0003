"""Tests for vdp_jax.models.tokens (Sec. III-B): spatial tokens and the auxiliary mask/loss.

References: numpy float64 einsum / MLP / naive-product BCE, and hand-computed masks.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vdp_jax.data import transforms
from vdp_jax.models import tokens as tokens_lib

# A non-cubic grid so that a mix-up of the X, Y, Z axes cannot go unnoticed.
GRID = (4, 3, 2)
CHANNELS = 8
NUM_TOKENS = 5
OUT_DIM = 16
TEXT_DIM = 12


def np_gelu(x):
  """tanh approximation, as flax.linen.gelu's default."""
  return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def test_tokens_shapes_weights_and_pooling_match_numpy():
  rng = np.random.default_rng(0)
  f3d = rng.normal(size=(2,) + GRID + (CHANNELS,)).astype(np.float32)
  text = rng.normal(size=(2, TEXT_DIM)).astype(np.float32)
  learner = tokens_lib.SpatialTokenLearner(num_tokens=NUM_TOKENS, out_dim=OUT_DIM, hidden=8, norm_groups=4)
  # Random parameters of the module's structure (eval_shape: no compile of the initialisers,
  # which dominates XLA:CPU compile time here).
  shapes = jax.eval_shape(lambda: learner.init(jax.random.PRNGKey(0), f3d, text))
  params = jax.tree.map(lambda s: rng.normal(scale=0.2, size=s.shape).astype(s.dtype), shapes)
  apply = jax.jit(lambda p, f, t: learner.apply(p, f, t, mutable=["intermediates"]))
  (tokens, weights, log_not_picked), variables = apply(params, f3d, text)
  assert log_not_picked is None  # the XLA pooling returns the weights themselves
  assert tokens.shape == (2, NUM_TOKENS, OUT_DIM)
  assert weights.shape == (2, NUM_TOKENS) + GRID
  assert weights.dtype == jnp.float32
  weights = np.asarray(weights, np.float64)
  assert np.all(weights >= 0)
  np.testing.assert_allclose(weights.reshape(2, NUM_TOKENS, -1).sum(-1), 1.0, atol=1e-5)
  # The maps are not uniform: the convolutions do select voxels.
  assert weights.max() > 1.5 / np.prod(GRID)

  # Pooled tokens = W . F3d (independent einsum over the returned (B, N, X, Y, Z) weights).
  pooled = np.einsum("bnxyz,bxyzc->bnc", weights, f3d.astype(np.float64))
  got_pooled = np.asarray(variables["intermediates"]["pooled_tokens"][0])
  np.testing.assert_allclose(got_pooled, pooled, rtol=1e-5, atol=1e-5)
  # Output tokens = MLP(pooled).
  p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
  hidden = np_gelu(pooled @ p["mlp_in"]["kernel"] + p["mlp_in"]["bias"])
  expected = hidden @ p["mlp_out"]["kernel"] + p["mlp_out"]["bias"]
  np.testing.assert_allclose(np.asarray(tokens), expected, rtol=1e-4, atol=1e-4)

  # Text of another width is projected to C; text of width C is concatenated as is.
  assert p["text_proj"]["kernel"].shape == (TEXT_DIM, CHANNELS)
  assert p["conv_0"]["kernel"].shape == (3, 3, 3, 2 * CHANNELS, 8)
  assert p["conv_1"]["kernel"].shape == (3, 3, 3, 8, NUM_TOKENS)
  same_width = jax.eval_shape(lambda: learner.init(jax.random.PRNGKey(0), f3d, f3d[:, 0, 0, 0]))
  assert "text_proj" not in same_width["params"]

  # Goal-aware: another instruction changes where the tokens look.
  (_, other_weights, _), _ = apply(params, f3d, text[::-1])
  assert np.abs(np.asarray(other_weights) - weights[::-1]).max() > 1e-4


def test_token_learner_pointwise_logit_head_matches_numpy():
  """logit_kernel = 1 (a 1^3 last convolution): with one layer, each voxel's N logits are a
  linear map of [F3d, text] at that voxel alone, so the weights are a float64 softmax of it."""
  rng = np.random.default_rng(1)
  f3d = rng.normal(size=(2,) + GRID + (CHANNELS,)).astype(np.float32)
  text = rng.normal(size=(2, CHANNELS)).astype(np.float32)  # width C: concatenated as is
  learner = tokens_lib.SpatialTokenLearner(
    num_tokens=NUM_TOKENS, out_dim=OUT_DIM, num_conv_layers=1, logit_kernel=1
  )
  shapes = jax.eval_shape(lambda: learner.init(jax.random.PRNGKey(0), f3d, text))
  params = jax.tree.map(lambda s: rng.normal(scale=0.5, size=s.shape).astype(s.dtype), shapes)
  _, weights, _ = jax.jit(learner.apply)(params, f3d, text)
  kernel = np.asarray(params["params"]["conv_0"]["kernel"], np.float64)
  assert kernel.shape == (1, 1, 1, 2 * CHANNELS, NUM_TOKENS)
  x = np.concatenate([f3d, np.broadcast_to(text[:, None, None, None], f3d.shape)], -1).astype(np.float64)
  logits = x.reshape(2, -1, 2 * CHANNELS) @ kernel[0, 0, 0] + np.asarray(params["params"]["conv_0"]["bias"])
  expected = np.exp(logits - logits.max(1, keepdims=True))
  expected = (expected / expected.sum(1, keepdims=True)).transpose(0, 2, 1).reshape((2, NUM_TOKENS) + GRID)
  np.testing.assert_allclose(np.asarray(weights), expected, rtol=1e-4, atol=1e-6)


def test_token_learner_bad_shapes():
  learner = tokens_lib.SpatialTokenLearner(num_tokens=NUM_TOKENS, out_dim=OUT_DIM)
  f3d = jnp.zeros((2,) + GRID + (CHANNELS,))
  with pytest.raises(ValueError, match=r"f3d: expected \(B, X, Y, Z, C\)"):
    learner.init(jax.random.PRNGKey(0), f3d[0], jnp.zeros((2, CHANNELS)))
  with pytest.raises(ValueError, match=r"text: expected \(B, C_text\) with B = 2"):
    learner.init(jax.random.PRNGKey(0), f3d, jnp.zeros((3, CHANNELS)))


# ------------------------------------------------------------------------- proprio mask

SPACING = 0.1
# Grid (4, 4, 4) over [0, 0.4]^3: centres at 0.05, 0.15, 0.25, 0.35 on every axis.
CENTERS = np.stack(np.meshgrid(*[np.array([0.05, 0.15, 0.25, 0.35])] * 3, indexing="ij"), -1)


def voxel_set(mask):
  return {tuple(int(i) for i in idx) for idx in np.argwhere(np.asarray(mask) > 0.5)}


def test_proprio_mask_hand_computed():
  eef = np.array(
    [
      [0.15, 0.15, 0.15],  # the centre of voxel (1, 1, 1)
      [0.35, 0.35, 0.35],
    ],
    np.float32,
  )  # the centre of corner voxel (3, 3, 3)
  events = np.array(
    [
      [
        [0.30, 0.25, 0.25],  # midway between centres (2, 2, 2) and (3, 2, 2)
        [0.05, 0.05, 0.05],
      ],  # padding: ignored
      [[0.05, 0.35, 0.05], [0.0, 0.0, 0.0]],
    ],
    np.float32,
  )
  valid = np.array([[True, False], [True, False]])
  mask_fn = jax.jit(tokens_lib.proprio_mask, static_argnums=4)

  # Radius just above half the spacing: a point at a centre marks only its voxel, a point
  # midway between two centres marks both.
  mask = mask_fn(CENTERS, eef, events, valid, 0.5 * SPACING + 1e-3)
  assert mask.shape == (2, 4, 4, 4) and mask.dtype == jnp.float32
  assert set(np.unique(np.asarray(mask))) <= {0.0, 1.0}
  assert voxel_set(mask[0]) == {(1, 1, 1), (2, 2, 2), (3, 2, 2)}
  assert voxel_set(mask[1]) == {(3, 3, 3), (0, 3, 0)}

  # Radius just above the spacing: the 6-neighbourhood (clipped at the grid's corner),
  # not the diagonals at sqrt(2) * spacing.
  mask = tokens_lib.proprio_mask(CENTERS, eef, None, None, SPACING + 1e-3)
  assert voxel_set(mask[0]) == {(1, 1, 1), (0, 1, 1), (2, 1, 1), (1, 0, 1), (1, 2, 1), (1, 1, 0), (1, 1, 2)}
  assert voxel_set(mask[1]) == {(3, 3, 3), (2, 3, 3), (3, 2, 3), (3, 3, 2)}

  # Event points without a validity mask are all used.
  mask = tokens_lib.proprio_mask(CENTERS, eef, events, None, 0.5 * SPACING + 1e-3)
  assert (0, 0, 0) in voxel_set(mask[0])


def test_proprio_mask_bad_shapes():
  eef = np.zeros((2, 3), np.float32)
  with pytest.raises(ValueError, match=r"voxel_centers: expected \(X, Y, Z, 3\)"):
    tokens_lib.proprio_mask(CENTERS.reshape(-1, 3), eef, None, None, 0.1)
  with pytest.raises(ValueError, match=r"event_points: expected \(B, K, 3\) with B = 2"):
    tokens_lib.proprio_mask(CENTERS, eef, np.zeros((3, 1, 3)), None, 0.1)
  with pytest.raises(ValueError, match=r"event_valid: expected \(B, K\) = \(2, 4\)"):
    tokens_lib.proprio_mask(CENTERS, eef, np.zeros((2, 4, 3)), np.ones((2, 3), bool), 0.1)


# ---------------------------------------------------------------- gripper change points


def episode(widths, sign=-1.0, noise=0.0, seed=0):
  """States (T, 8) with eef position (0.01 t, 0.02 t, 0.03 t) and a symmetric gripper whose
  total opening is widths[t]; sign=-1 is robosuite's (+q, -q), +1 ManiSkill's (+q, +q)."""
  t = len(widths)
  rng = np.random.default_rng(seed)
  states = np.zeros((t, 8), np.float32)
  states[:, :3] = np.arange(t)[:, None] * np.array([0.01, 0.02, 0.03])
  states[:, 3:6] = rng.normal(size=(t, 3))
  finger = np.asarray(widths) / 2 + noise * rng.normal(size=t)
  states[:, 6] = finger
  states[:, 7] = sign * finger
  return states


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_gripper_change_points_open_close_open(sign):
  widths = np.full(20, 0.08)  # open
  widths[5:12] = 0.03  # closed on an object from step 5, open again at step 12
  states = episode(widths, sign=sign, noise=2e-4)
  points = transforms.gripper_change_points(states)
  assert points.shape == (2, 3) and points.dtype == np.float32
  np.testing.assert_allclose(points, states[[5, 12], :3])


def test_gripper_change_points_none():
  for states in (
    episode(np.full(15, 0.08)),
    episode(np.full(15, 0.08), noise=1e-3),
    episode(np.full(1, 0.08)),
  ):
    points = transforms.gripper_change_points(states)
    assert points.shape == (0, 3)
  # A real but small change is below the default minimum range of 0.01.
  widths = np.full(10, 0.08)
  widths[4:] = 0.075
  assert transforms.gripper_change_points(episode(widths)).shape == (0, 3)
  assert transforms.gripper_change_points(episode(widths), min_width_range=0.001).shape == (1, 3)
  with pytest.raises(ValueError, match=r"states: expected \(T, 8\)"):
    transforms.gripper_change_points(np.zeros((10, 7)))


def test_pad_points():
  points, valid = transforms.pad_points(np.array([[1, 2, 3], [4, 5, 6]]), 4)
  np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6], [0, 0, 0], [0, 0, 0]])
  np.testing.assert_array_equal(valid, [True, True, False, False])
  assert points.dtype == np.float32 and valid.dtype == bool
  points, valid = transforms.pad_points(np.zeros((0, 3)), 3)
  assert points.shape == (3, 3) and not valid.any()
  with pytest.raises(ValueError, match="more than num_points = 1"):
    transforms.pad_points(np.zeros((2, 3)), 1)


# ----------------------------------------------------------------------- aux BCE loss


def np_aux_bce(weights, mask):
  """The documented formula in float64 with the naive product."""
  w = np.asarray(weights, np.float64)
  m = np.asarray(mask, np.float64)
  p = 1.0 - np.prod(1.0 - w, axis=1)  # (B, X, Y, Z)
  losses = []
  for pb, mb in zip(p, m):
    terms = []
    if mb.sum() > 0:
      terms.append(-(mb * np.log(pb)).sum() / mb.sum())
    if (1 - mb).sum() > 0:
      terms.append(-((1 - mb) * np.log(1 - pb)).sum() / (1 - mb).sum())
    losses.append(np.mean(terms))
  return np.mean(losses)


def softmax_over_voxels(logits):
  b, n = logits.shape[:2]
  return jax.nn.softmax(logits.reshape(b, n, -1), axis=-1).reshape(logits.shape)


def loss_from_logits(logits, mask):
  return tokens_lib.aux_bce_loss(softmax_over_voxels(logits), mask)


def aux_inputs(seed=0):
  rng = np.random.default_rng(seed)
  logits = rng.normal(scale=2.0, size=(3, 4) + GRID).astype(np.float32)
  mask = (rng.uniform(size=(3,) + GRID) < 0.3).astype(np.float32)
  mask[0, 0, 0, 0] = 1.0
  mask[1] = 0.0  # no positives
  mask[2] = 1.0  # no negatives
  return logits, mask


def test_aux_bce_loss_matches_float64_formula():
  logits, mask = aux_inputs()
  weights = np.asarray(softmax_over_voxels(jnp.asarray(logits)))
  got = float(jax.jit(tokens_lib.aux_bce_loss)(weights, mask))
  np.testing.assert_allclose(got, np_aux_bce(weights, mask), rtol=1e-5)
  # The class balance: a soft mask of 0.5 everywhere weights both terms equally.
  half = np.full_like(mask, 0.5)
  np.testing.assert_allclose(
    float(jax.jit(tokens_lib.aux_bce_loss)(weights, half)), np_aux_bce(weights, half), rtol=1e-5
  )
  with pytest.raises(ValueError, match=r"mask: expected \(B, X, Y, Z\) = \(3, 4, 3, 2\)"):
    tokens_lib.aux_bce_loss(weights, mask[:, :3])


def test_aux_bce_loss_gradient_finite_when_saturated():
  logits, mask = aux_inputs(1)
  # Token 0 of sample 0 puts all its mass on voxel (0, 0, 0): W = 1 there and ~1e-40 (or
  # exactly 0) elsewhere; sample 1's token logits make every other weight tiny as well.
  logits[0, 0] = -60.0
  logits[0, 0, 0, 0, 0] = 60.0
  logits[1, :, 0, 0, 0] = 90.0
  mask[0, 0, 0, 0] = 0.0  # a negative voxel that is picked for sure
  mask[0, 1, 1, 1] = 1.0  # a positive voxel
  weights = softmax_over_voxels(jnp.asarray(logits))
  assert float(weights.max()) == 1.0 and float(weights.min()) < 1e-30

  loss, grad_logits = jax.jit(jax.value_and_grad(loss_from_logits))(logits, mask)
  grad_weights = jax.jit(jax.grad(tokens_lib.aux_bce_loss))(weights, mask)
  assert np.isfinite(float(loss))
  assert np.all(np.isfinite(np.asarray(grad_logits)))
  assert np.all(np.isfinite(np.asarray(grad_weights)))
  # The saturated negative voxel still pushes its weight down.
  assert float(grad_weights[0, 0, 0, 0, 0]) > 0


def test_aux_bce_loss_decreases_when_mass_moves_into_mask():
  logits, mask = aux_inputs(2)
  loss = jax.jit(loss_from_logits)
  before = float(loss(logits, mask))
  after = float(loss(logits + 3.0 * mask[:, None], mask))
  assert after < before
  # And a gradient step on the logits lowers it too.
  grad = jax.jit(jax.grad(loss_from_logits))(logits, mask)
  assert float(loss(logits - 0.5 * np.asarray(grad), mask)) < before


# ----------------------------------------------------------------------------- tool point (our extension)
def test_tool_point_rotates_the_offset_into_the_world():
  # By hand: a quarter turn about z takes hand x to world y; angle 0 leaves the offset as it is.
  states = np.zeros((3, 8), np.float32)
  states[:, :3] = [[0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [0.5, 0.0, 0.1]]
  states[0, 3:6] = [0.0, 0.0, math.pi / 2]
  states[2, 3:6] = [math.pi, 0.0, 0.0]  # half turn about x: y -> -y, z -> -z
  out = np.asarray(tokens_lib.tool_point(jnp.asarray(states), (0.2, 0.04, 0.01)))
  np.testing.assert_allclose(out[0], [0.1 - 0.04, 0.2 + 0.2, 0.3 + 0.01], atol=1e-6)
  np.testing.assert_allclose(out[1], [0.2, 0.04, 0.01], atol=1e-7)
  np.testing.assert_allclose(out[2], [0.7, -0.04, 0.09], atol=1e-6)
  # Random rotations against the matrix exponential of the skew matrix (float64 series).
  rng = np.random.default_rng(0)
  states = np.concatenate([rng.normal(size=(5, 3)), rng.normal(size=(5, 3)) * 1.5, np.zeros((5, 2))], -1)
  offset = np.array([0.12, -0.03, 0.05])
  out = np.asarray(tokens_lib.tool_point(jnp.asarray(states, jnp.float32), offset), np.float64)
  for b in range(5):
    x, y, z = states[b, 3:6]
    skew = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    rot, term = np.eye(3), np.eye(3)
    for k in range(1, 40):
      term = term @ skew / k
      rot = rot + term
    np.testing.assert_allclose(out[b], states[b, :3] + rot @ offset, atol=1e-5)
  with pytest.raises(ValueError, match="expected \\(x, y, z\\) metres"):
    tokens_lib.tool_point(jnp.zeros((1, 8)), (0.1, 0.0))


def test_with_tool_point_appends_one_valid_point():
  states = jnp.zeros((2, 8)).at[:, :3].set(jnp.array([[0.1, 0.0, 0.0], [0.2, 0.0, 0.0]]))
  points, valid = tokens_lib.with_tool_point(states, (0.1, 0.0, 0.0), None, None)
  np.testing.assert_allclose(points, [[[0.2, 0.0, 0.0]], [[0.3, 0.0, 0.0]]], atol=1e-7)
  assert valid.shape == (2, 1) and bool(valid.all())
  events = jnp.ones((2, 3, 3))
  points, valid = tokens_lib.with_tool_point(
    states, (0.1, 0.0, 0.0), events, jnp.array([[1, 0, 0], [1, 1, 0]], bool)
  )
  assert points.shape == (2, 4, 3) and valid.tolist() == [
    [True, False, False, True],
    [True, True, False, True],
  ]
  np.testing.assert_allclose(points[:, :3], 1.0)


# ------------------------------------------------------------- the 3D convolution as one 2D one
def np_conv3d_same(x, kernel, bias):
  """Stride-1 SAME 3D convolution in float64 loops: x (B, X, Y, Z, Cin), kernel (k, k, k, Cin, Cout)."""
  k = kernel.shape[0]
  before = (k - 1) // 2
  pad = [(0, 0)] + [(before, k - 1 - before)] * 3 + [(0, 0)]
  xp = np.pad(x.astype(np.float64), pad)
  b, gx, gy, gz, _ = x.shape
  out = np.zeros((b, gx, gy, gz, kernel.shape[-1]))
  for i in range(k):
    for j in range(k):
      for m in range(k):
        out += xp[:, i : i + gx, j : j + gy, m : m + gz] @ kernel[i, j, m].astype(np.float64)
  return out + bias


@pytest.mark.parametrize("kernel_size", [3, 2, 1])
def test_stacked_conv3d_matches_float64_loops_and_nn_conv(kernel_size):
  """Values against float64 loops (an even kernel checks SAME's uneven padding), the parameter tree
  and init against nn.Conv's, and every gradient against nn.Conv's native 3D convolution."""
  import flax.linen as nn

  rng = np.random.default_rng(3)
  x = rng.normal(size=(2,) + GRID + (5,)).astype(np.float32)
  stacked = tokens_lib.StackedConv3D(features=6, kernel_size=kernel_size)
  native = nn.Conv(6, (kernel_size,) * 3, padding="SAME")
  params = stacked.init(jax.random.key(1), x)
  native_params = native.init(jax.random.key(1), x)
  assert jax.tree.map(np.shape, params) == jax.tree.map(np.shape, native_params)
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(native_params)):
    np.testing.assert_array_equal(a, b)  # same names, shapes and initialisers: same draws
  params = jax.tree.map(lambda p: p + rng.normal(scale=0.1, size=p.shape).astype(p.dtype), params)
  kernel, bias = (np.asarray(params["params"][n]) for n in ("kernel", "bias"))
  out = np.asarray(jax.jit(stacked.apply)(params, x))
  np.testing.assert_allclose(out, np_conv3d_same(x, kernel, bias), rtol=1e-5, atol=1e-5)

  cotangent = rng.normal(size=out.shape).astype(np.float32)
  grad = lambda module: jax.jit(jax.grad(lambda p, v: jnp.sum(module.apply(p, v) * cotangent), argnums=(0, 1)))
  (g_params, g_x), (n_params, n_x) = grad(stacked)(params, x), grad(native)(params, x)
  np.testing.assert_allclose(g_x, n_x, rtol=1e-4, atol=1e-5)
  for name in ("kernel", "bias"):
    np.testing.assert_allclose(g_params["params"][name], n_params["params"][name], rtol=1e-4, atol=1e-4)


def test_token_learner_conv3d_choice_keeps_parameters_and_values():
  rng = np.random.default_rng(4)
  f3d = rng.normal(size=(2,) + GRID + (CHANNELS,)).astype(np.float32)
  text = rng.normal(size=(2, TEXT_DIM)).astype(np.float32)
  learners = {
    impl: tokens_lib.SpatialTokenLearner(num_tokens=NUM_TOKENS, out_dim=OUT_DIM, hidden=8, norm_groups=4, conv3d=impl)
    for impl in tokens_lib.CONV3D_IMPLS
  }
  params = learners["xla"].init(jax.random.key(0), f3d, text)
  assert jax.tree.map(np.shape, learners["stacked2d"].init(jax.random.key(0), f3d, text)) == jax.tree.map(
    np.shape, params
  )
  (want, want_weights, _), (got, got_weights, _) = (learners[i].apply(params, f3d, text) for i in ("xla", "stacked2d"))
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(got_weights, want_weights, rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match=r"conv3d: expected one of \('xla', 'stacked2d'\), got 'cudnn'"):
    tokens_lib.SpatialTokenLearner(num_tokens=2, out_dim=4, hidden=8, norm_groups=4, conv3d="cudnn").init(
      jax.random.key(0), f3d, text
    )
