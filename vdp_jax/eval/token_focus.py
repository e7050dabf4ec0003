"""Where the spatial tokens look: token-weight mass near the task's objects (a diagnostic).

The paper shows where the learned tokens attend as pictures (Fig. 4); this puts a number on it.
For the states of scripted-expert episodes (the same states for every checkpoint, so policies
compare on equal footing, covering every phase of the task) it computes the policy's token
weights W (B, N, X, Y, Z) (Sec. III-B: each token's weights sum to 1 over the voxels) and, for
each of the env's ``focus_point_names`` (the TCP, the objects, the targets):

* ``mass``: the share of the token-averaged weight (1/N) sum_n W_n within ``radius`` of the point;
* ``peaked``: the fraction of tokens whose highest-weight voxel lies within ``radius``;
* ``uniform``: the share of voxels within ``radius`` (``mass`` for uniform weights), the chance level.

``mass / uniform`` is how many times more weight lies near the point than chance, and
``effective_voxels`` (exp of each token's weight entropy, averaged over tokens) how many voxels a
token spreads over: 1 for a one-hot token, X*Y*Z for a uniform one. The auxiliary supervision
(``tokens.aux_bce_loss``) marks the TCP and the gripper-change points only, so on tasks whose
tool never changes grip (Poke Cube, Hook Cube) nothing tells the tokens where the objects are;
this measures whether they find them anyway (RESULTS.md, "Where the tokens look").

    python -m vdp_jax.evaluate --checkpoint=runs/x/checkpoints --token_focus --episodes=16
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax import envs
from vdp_jax.eval import rollout


def mass_near(
  weights: jax.Array, centers: jax.Array, points: jax.Array, radius: float
) -> dict[str, jax.Array]:
  """Token-weight shares within ``radius`` of each point.

  Args:
    weights: (B, N, X, Y, Z) token weights, each token summing to 1 over the voxels.
    centers: (X, Y, Z, 3) world voxel centres (``geometry.voxel_centers``).
    points: (B, P, 3) world points.
    radius: metres (a voxel counts when its centre is within it).

  Returns:
    "mass", "peaked", "uniform": (B, P) float32 (module docstring).
  """
  b, n = weights.shape[:2]
  if weights.ndim != 5 or centers.shape != weights.shape[2:] + (3,):
    raise ValueError(
      f"mass_near: expected weights (B, N, X, Y, Z) and centers (X, Y, Z, 3), got {tuple(weights.shape)} "
      f"and {tuple(centers.shape)}"
    )
  if points.ndim != 3 or points.shape[0] != b or points.shape[-1] != 3:
    raise ValueError(f"mass_near: expected points (B={b}, P, 3), got {tuple(points.shape)}")
  flat_w = weights.reshape(b, n, -1).astype(jnp.float32)  # (B, N, V)
  flat_c = jnp.asarray(centers, jnp.float32).reshape(-1, 3)  # (V, 3)
  dist2 = jnp.sum((flat_c[None, :, None, :] - points[:, None, :, :]) ** 2, axis=-1)  # (B, V, P)
  near = (dist2 <= radius * radius).astype(jnp.float32)
  mass = jnp.einsum("bnv,bvp->bp", flat_w, near) / n
  peak = jnp.argmax(flat_w, axis=-1)  # (B, N)
  peaked = jnp.mean(jnp.take_along_axis(near, peak[:, :, None], axis=1), axis=1)  # (B, P)
  return {"mass": mass, "peaked": peaked, "uniform": jnp.mean(near, axis=1)}


def effective_voxels(weights: jax.Array) -> jax.Array:
  """(B, N, X, Y, Z) token weights -> (B,) the mean over tokens of exp(-sum_v W log W)."""
  flat = weights.reshape(weights.shape[0], weights.shape[1], -1).astype(jnp.float32)
  entropy = -jnp.sum(jnp.where(flat > 0, flat * jnp.log(jnp.where(flat > 0, flat, 1.0)), 0.0), axis=-1)
  return jnp.mean(jnp.exp(entropy), axis=-1)


def make_token_focus(
  env: envs.TabletopEnv,
  policy: Any,
  num_frames: int,
  steps: Sequence[int],
  radius: float,
) -> Callable[[Any, jax.Array, jax.Array], dict[str, jax.Array]]:
  """Jitted ``(params, language_embedding (D,), keys (B, 2)) -> {"mass", "peaked", "uniform": (S, B, P),
  "points": (S, B, P, 3) (the focus points' world positions at each step), "effective_voxels": (S, B),
  "num_voxels": () X*Y*Z}``.

  Rolls out the env's scripted expert from the reset of each key, and at each control step t in
  `steps` (S of them) feeds the policy the observation history it would have seen there (the
  last `num_frames` observations, the first one repeated before the episode's start, as the
  evaluator does) and measures its token weights near ``env.focus_points`` of step t.

  Args:
    policy: a `vdp_jax.models.Policy` (or an object like it) with ``has_token_weights``,
      ``token_weights(params, obs) -> (B, N, X, Y, Z)`` and the world centres of those voxels
      ``token_voxel_centers`` (X, Y, Z, 3): VolumeDP and its learned-token ablations.
    steps: control steps, each in [0, env.episode_length).
  """
  if not policy.has_token_weights:
    raise ValueError(
      f"token focus: {policy!r} has no learned spatial tokens (a 2D baseline or a token-selection "
      "ablation); it needs a VolumeDP policy with learned token weights"
    )
  if policy.token_voxel_centers is None:
    raise ValueError(
      "token focus: this policy's tokens weigh image pixels (the image-representation ablation, Table IV "
      "b), not voxels; there is no volume to measure"
    )
  centers = jnp.asarray(policy.token_voxel_centers, jnp.float32)  # (X, Y, Z, 3)
  steps = tuple(int(t) for t in steps)
  if not steps or min(steps) < 0 or max(steps) >= env.episode_length:
    raise ValueError(f"token focus steps: expected control steps in [0, {env.episode_length}), got {steps}")
  keys_obs = ["state"] + [f"{k}_{c}" for c in env.camera_names for k in ("image", "intrinsics", "extrinsics")]
  horizon = max(steps) + 1

  def run(params, language_embedding, keys):
    state = jax.vmap(env.reset)(keys)

    def body(s, _):
      nxt = jax.vmap(env.step)(s, jax.vmap(env.expert_policy)(s))
      return nxt, ({k: s.obs[k] for k in keys_obs}, jax.vmap(env.focus_points)(s.pipeline_state, s.info))

    _, (obs, points) = jax.lax.scan(body, state, None, length=horizon)  # (T, B, ...), (T, B, P, 3)
    text = jnp.broadcast_to(language_embedding, (keys.shape[0],) + language_embedding.shape)
    out = []
    for t in steps:
      frames = jnp.clip(jnp.arange(t - num_frames + 1, t + 1), 0)  # (num_frames,)
      history = {k: jnp.swapaxes(v[frames], 0, 1) for k, v in obs.items()}  # (B, num_frames, ...)
      weights = policy.token_weights(params, rollout.policy_observation(env, history, text))
      if weights.ndim != 5 or weights.shape[2:] != centers.shape[:3]:
        raise ValueError(
          f"token focus: the policy's token weights are {tuple(weights.shape)}, expected (B, N) + the "
          f"grid of its voxel_centers {tuple(centers.shape[:3])}"
        )
      out.append(
        {
          **mass_near(weights, centers, points[t], radius),
          "points": points[t],
          "effective_voxels": effective_voxels(weights),
        }
      )
    num_voxels = jnp.asarray(math.prod(weights.shape[2:]), jnp.int32)  # the same for every step
    return {**{k: jnp.stack([o[k] for o in out]) for k in out[0]}, "num_voxels": num_voxels}

  return jax.jit(run)


def default_steps(episode_length: int, count: int = 4) -> tuple[int, ...]:
  """`count` control steps spread over an episode: 0, L/count, ... (the reset and the phases after)."""
  return tuple(sorted({int(i * episode_length / count) for i in range(count)}))


def summarize(env: envs.TabletopEnv, results: dict[str, Any], steps: Sequence[int], radius: float) -> dict:
  """Host-side report: per focus point the means over episodes and steps, and per step."""
  arrays = {k: np.asarray(jax.device_get(results[k]), np.float64) for k in ("mass", "peaked", "uniform")}
  report: dict[str, Any] = {
    "task": env.name,
    "radius": float(radius),
    "steps": [int(t) for t in steps],
    "episodes": int(arrays["mass"].shape[1]),
    "effective_voxels": float(np.mean(jax.device_get(results["effective_voxels"]))),
    "num_voxels": int(results["num_voxels"]),
    "points": {},
  }
  for p, name in enumerate(env.focus_point_names):
    entry = {k: float(v[:, :, p].mean()) for k, v in arrays.items()}
    entry["ratio"] = entry["mass"] / entry["uniform"] if entry["uniform"] > 0 else float("nan")
    entry["per_step"] = {k: [float(x) for x in v[:, :, p].mean(axis=1)] for k, v in arrays.items()}
    report["points"][name] = entry
  return report


def format_report(report: dict[str, Any], name: str) -> str:
  """The report as a small text table (one row per focus point)."""
  lines = [
    f"{report['task']} / {name}: token weight within {100 * report['radius']:.0f} cm, expert states at "
    f"steps {report['steps']}, {report['episodes']} episodes; a token spreads over "
    f"{report['effective_voxels']:.1f} of {report['num_voxels']} voxels (exp entropy)",
    f"  {'point':<10} {'mass %':>8} {'chance %':>9} {'x chance':>9} {'peaked %':>9}",
  ]
  for point, e in report["points"].items():
    lines.append(
      f"  {point:<10} {100 * e['mass']:8.1f} {100 * e['uniform']:9.1f} {e['ratio']:9.1f} {100 * e['peaked']:9.1f}"
    )
  return "\n".join(lines)
