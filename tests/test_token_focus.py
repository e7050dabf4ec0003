"""vdp_jax.eval.token_focus: token-weight shares near points, by hand and against a float64
loop, and the expert-state pipeline with a stand-in policy whose tokens sit at known voxels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mujoco.mjx  # noqa: F401  (sim extra: fail, not skip, when missing)

from vdp_jax import envs, geometry
from vdp_jax.eval import token_focus


def test_mass_near_by_hand():
  # 2 x 2 x 1 voxels of 1 m: centres (0.5 | 1.5, 0.5 | 1.5, 0.5).
  centers = jnp.asarray(geometry.voxel_centers(((0, 0, 0), (2, 2, 1)), (2, 2, 1)))
  one_hot = jnp.array([1.0, 0.0, 0.0, 0.0])  # voxel (0, 0)
  spread = jnp.array([0.1, 0.2, 0.3, 0.4])  # peaks at voxel (1, 1)
  weights = jnp.stack([one_hot, spread]).reshape(1, 2, 2, 2, 1)
  points = jnp.array([[[0.5, 0.5, 0.5], [1.5, 1.5, 0.5]]])
  out = token_focus.mass_near(weights, centers, points, radius=0.6)  # each ball holds one centre
  np.testing.assert_allclose(out["mass"], [[(1.0 + 0.1) / 2, (0.0 + 0.4) / 2]], rtol=1e-6)
  np.testing.assert_allclose(out["peaked"], [[0.5, 0.5]])
  np.testing.assert_allclose(out["uniform"], [[0.25, 0.25]])
  # Between voxels (0, 0) and (1, 0), 0.5 m from each: both in a 0.55 m ball.
  out = token_focus.mass_near(weights, centers, jnp.array([[[1.0, 0.5, 0.5]]]), radius=0.55)
  np.testing.assert_allclose(out["mass"], [[(1.0 + 0.1 + 0.3) / 2]], rtol=1e-6)
  np.testing.assert_allclose(out["uniform"], [[0.5]])
  # exp(entropy): 1 voxel for a one-hot token, 4 for a uniform one, 2 for two halves.
  halves = jnp.array([[[0.5, 0.5, 0.0, 0.0], [0.25] * 4], [[1.0, 0.0, 0.0, 0.0]] * 2]).reshape(2, 2, 2, 2, 1)
  np.testing.assert_allclose(token_focus.effective_voxels(halves), [(2 + 4) / 2, 1.0], rtol=1e-6)
  with pytest.raises(ValueError, match=r"expected points \(B=1, P, 3\)"):
    token_focus.mass_near(weights, centers, jnp.zeros((2, 1, 3)), 0.1)


def test_mass_near_matches_a_float64_loop():
  rng = np.random.default_rng(0)
  grid, bounds = (4, 3, 5), ((0.0, -0.3, 0.0), (0.8, 0.3, 0.5))
  centers = geometry.voxel_centers(bounds, grid).astype(np.float64)
  logits = rng.normal(size=(2, 3, *grid)) * 3
  weights = np.exp(logits) / np.exp(logits).sum(axis=(2, 3, 4), keepdims=True)
  points = rng.uniform((0.0, -0.3, 0.0), (0.8, 0.3, 0.5), size=(2, 4, 3))
  radius = 0.25
  out = token_focus.mass_near(
    jnp.asarray(weights, jnp.float32), jnp.asarray(centers), jnp.asarray(points), radius
  )
  for b in range(2):
    for p in range(4):
      near = np.linalg.norm(centers - points[b, p], axis=-1) <= radius  # (X, Y, Z)
      mass = np.mean([weights[b, n][near].sum() for n in range(3)])
      peaked = np.mean([near.reshape(-1)[np.argmax(weights[b, n])] for n in range(3)])
      np.testing.assert_allclose(out["mass"][b, p], mass, rtol=1e-5, atol=1e-7)
      np.testing.assert_allclose(out["peaked"][b, p], peaked)
      np.testing.assert_allclose(out["uniform"][b, p], near.mean(), rtol=1e-6)


class _TokenAtTheTcp:
  """Token 0: all weight on the voxel nearest the TCP of the last observed frame; token 1: uniform."""

  has_token_weights = True

  def __init__(self, centers):
    self.token_voxel_centers = self.centers = jnp.asarray(centers)  # (X, Y, Z, 3)

  def token_weights(self, params, obs):
    del params
    tcp = obs["state"][:, -1, :3]  # (B, 3)
    flat = self.centers.reshape(-1, 3)
    nearest = jnp.argmin(jnp.sum((flat[None] - tcp[:, None]) ** 2, axis=-1), axis=-1)  # (B,)
    one_hot = jax.nn.one_hot(nearest, flat.shape[0])
    uniform = jnp.full_like(one_hot, 1.0 / flat.shape[0])
    return jnp.stack([one_hot, uniform], axis=1).reshape((tcp.shape[0], 2) + self.centers.shape[:3])


def test_expert_states_through_a_stand_in_policy():
  env = envs.make("poke_cube", image_hw=(16, 16))
  bounds, grid, radius, steps = ((0.15, -0.35, -0.02), (0.85, 0.35, 0.40)), (10, 10, 10), 0.08, (0, 3, 5)
  centers = geometry.voxel_centers(bounds, grid)
  run = token_focus.make_token_focus(env, _TokenAtTheTcp(centers), 2, steps, radius)
  out = jax.device_get(run(None, jnp.zeros(4), jax.random.split(jax.random.PRNGKey(1), 3)))
  num_points = len(env.focus_point_names)  # tcp, peg_tip, cube, goal
  assert out["mass"].shape == (3, 3, num_points) and out["points"].shape == (3, 3, num_points, 3)
  points = np.asarray(out["points"], np.float64)
  flat = centers.reshape(-1, 3).astype(np.float64)
  assert not np.allclose(points[0, :, 0], points[-1, :, 0])  # the expert moved the TCP
  for s in range(len(steps)):
    for b in range(3):
      tcp_voxel = flat[np.argmin(np.linalg.norm(flat - points[s, b, 0], axis=-1))]
      for p in range(num_points):
        dist = np.linalg.norm(flat - points[s, b, p], axis=-1)
        uniform = np.mean(dist <= radius)
        one_hot_near = float(np.linalg.norm(tcp_voxel - points[s, b, p]) <= radius)
        np.testing.assert_allclose(out["uniform"][s, b, p], uniform, rtol=1e-6)
        np.testing.assert_allclose(out["mass"][s, b, p], 0.5 * one_hot_near + 0.5 * uniform, rtol=1e-5)
  # A 7 x 7 x 4.2 cm voxel's centre is within 8 cm of any point inside it: token 0 is at the TCP.
  assert (out["peaked"][:, :, 0] >= 0.5).all()
  # One one-hot token (1 voxel) and one uniform token (all 1000).
  np.testing.assert_allclose(out["effective_voxels"], np.full((3, 3), (1 + 1000) / 2), rtol=1e-4)
  assert int(out["num_voxels"]) == 1000
  report = token_focus.summarize(env, out, steps, radius)
  assert list(report["points"]) == ["tcp", "peg_tip", "cube", "goal"] and report["episodes"] == 3
  tcp = report["points"]["tcp"]
  assert tcp["mass"] == pytest.approx(float(np.mean(out["mass"][:, :, 0])))
  assert tcp["ratio"] == pytest.approx(tcp["mass"] / tcp["uniform"]) and tcp["ratio"] > 10
  assert report["effective_voxels"] == pytest.approx(500.5, rel=1e-4) and report["num_voxels"] == 1000
  assert "500.5 of 1000 voxels" in token_focus.format_report(report, "stand_in")


def test_bad_policies_and_steps_are_named():
  env = envs.make("poke_cube", image_hw=(16, 16))
  from vdp_jax.models import make_policy
  from vdp_jax.presets import model_config

  baseline = model_config("tiny")
  baseline.method = "dit_block_policy"
  with pytest.raises(ValueError, match="has no learned spatial tokens"):
    token_focus.make_token_focus(env, make_policy(baseline), 2, (0,), 0.1)
  with pytest.raises(ValueError, match=r"expected control steps in \[0, 60\)"):
    token_focus.make_token_focus(env, _TokenAtTheTcp(np.zeros((1, 1, 1, 3))), 2, (60,), 0.1)
  image_ablation = _TokenAtTheTcp(np.zeros((1, 1, 1, 3)))
  image_ablation.token_voxel_centers = None  # as the image representation's policy (Table IV b)
  with pytest.raises(ValueError, match="weigh image pixels"):
    token_focus.make_token_focus(env, image_ablation, 2, (0,), 0.1)
  assert token_focus.default_steps(80) == (0, 20, 40, 60) and token_focus.default_steps(6) == (0, 1, 3, 4)
