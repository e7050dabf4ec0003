"""Batched closed-loop evaluation with action chunking in one jitted ``lax.scan``.

The policy of Sec. III predicts a chunk of ``horizon`` actions from the last ``num_frames``
observations; the evaluator executes the first ``execute`` of them (predict 16, execute 8 by
default), then re-plans. B episodes run in parallel (vmap over the env); an outer ``lax.scan``
over chunks and an inner one over executed steps make the whole evaluation one XLA program.

A policy is any object with ``sample_actions(params, obs, rng) -> actions (B, horizon, 7)``
taking the observation dict of the shared conventions:
    images uint8 (B, T, Ncam, H, W, 3), intrinsics (B, T, Ncam, 3, 3), extrinsics
    (B, T, Ncam, 4, 4), state (B, T, 8), language_embedding (B, D).
A policy whose ``obs_keys`` (the keys it reads, as ``Policy.obs_keys``) include ``depth``
(the GT-depth ablation, Table IV e) also gets depth float32 (B, T, Ncam, H, W), the renderer's
camera z in metres (0 = no hit); the env must then be built with ``EnvConfig.depth=True``.
Wrappers around such a policy forward its ``obs_keys``.
Privileged policies (the scripted expert) set ``privileged = True`` and also receive the
batched env ``State`` as ``env_state=``. Episodes stop changing after their first success.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax import envs
from vdp_jax.data import schema
from vdp_jax.envs import perturb
from vdp_jax.eval.stats import wilson_interval


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """Evaluation options.

  Attributes:
    num_episodes: B parallel episodes (one seed each).
    horizon: actions the policy predicts per call.
    execute: actions executed per call (<= horizon).
    num_frames: observation history T given to the policy (oldest first).
    seed: base PRNG seed (episode resets and policy sampling).
    video_episodes: how many episodes' front-camera frames to keep for a video.
  """

  num_episodes: int = 16
  horizon: int = 16
  execute: int = 8
  num_frames: int = 2
  seed: int = 0
  video_episodes: int = 4

  def check(self):
    if not 1 <= self.execute <= self.horizon:
      raise ValueError(
        f"EvalConfig: need 1 <= execute <= horizon, got execute={self.execute}, horizon={self.horizon}"
      )
    if self.num_episodes < 1 or self.num_frames < 1:
      raise ValueError(
        f"EvalConfig: num_episodes and num_frames must be >= 1, got {self.num_episodes}, {self.num_frames}"
      )


class FixedSampler:
  """A trained policy with its sampler and step count fixed, as the rollout calls it:
  ``sample_actions(params, obs, rng)``. Forwards ``obs_keys`` so the evaluator also feeds depth
  to a policy that reads it (the GT-depth ablation)."""

  def __init__(self, policy, num_steps: int, sampler: str):
    self.policy, self.num_steps, self.sampler = policy, num_steps, sampler
    self.obs_keys = tuple(getattr(policy, "obs_keys", ()))

  def sample_actions(self, params, obs, rng):
    return self.policy.sample_actions(params, obs, rng, num_steps=self.num_steps, sampler=self.sampler)


class PolicyOutputError(ValueError):
  """The policy returned actions of the wrong shape or non-finite values."""


class ExpertPolicy:
  """The task's scripted expert as a (privileged) chunking policy."""

  privileged = True

  def __init__(self, env: envs.TabletopEnv, horizon: int):
    self.env, self.horizon = env, horizon

  def sample_actions(self, params, obs, rng, env_state=None):
    del params, obs, rng
    return jax.vmap(lambda s: self.env.expert_chunk(s, self.horizon))(env_state)


class RandomPolicy:
  """Uniform random actions within the env's action bounds (a lower bound on success)."""

  privileged = False

  def __init__(self, env: envs.TabletopEnv, horizon: int):
    self.env, self.horizon = env, horizon

  def sample_actions(self, params, obs, rng):
    del params
    batch = obs["state"].shape[0]
    cfg = self.env.config
    scale = jnp.array([cfg.max_pos_step] * 3 + [cfg.max_rot_step / math.sqrt(3)] * 3 + [1.0])
    return jax.random.uniform(rng, (batch, self.horizon, 7), minval=-1.0, maxval=1.0) * scale


def needs_depth(policy: Any) -> bool:
  """Whether ``policy`` reads observation['depth'] (its ``obs_keys`` name it)."""
  return schema.DEPTH in tuple(getattr(policy, "obs_keys", ()))


def history_keys(env: envs.TabletopEnv, depth: bool = False) -> list[str]:
  """Per-step env observation keys the evaluator keeps a T-frame history of."""
  keys = ["state"] + [f"{k}_{c}" for c in env.camera_names for k in ("image", "intrinsics", "extrinsics")]
  return keys + ([f"depth_{c}" for c in env.camera_names] if depth else [])


def policy_observation(
  env: envs.TabletopEnv, history: dict[str, jax.Array], language_embedding: jax.Array, depth: bool = False
) -> dict[str, jax.Array]:
  """Stacks per-camera history (B, T, ...) into the policy observation dict.

  With ``depth``, also ``depth`` (B, T, Ncam, H, W) from the history's ``depth_<cam>`` (B, T, H, W).
  """
  cams = env.camera_names
  obs = {
    schema.IMAGES: jnp.stack([history[f"image_{c}"] for c in cams], axis=2),
    schema.INTRINSICS: jnp.stack([history[f"intrinsics_{c}"] for c in cams], axis=2),
    schema.EXTRINSICS: jnp.stack([history[f"extrinsics_{c}"] for c in cams], axis=2),
    schema.STATE: history["state"],
    schema.LANGUAGE_EMBEDDING: language_embedding,
  }
  if depth:
    missing = [f"depth_{c}" for c in cams if f"depth_{c}" not in history]
    if missing:
      raise ValueError(
        f"policy_observation: depth=True needs history keys {missing} (B, T, H, W); build the env "
        f"with EnvConfig.depth=True (envs.make(..., depth=True)); got keys {sorted(history)}"
      )
    obs[schema.DEPTH] = jnp.stack([history[f"depth_{c}"] for c in cams], axis=2).astype(jnp.float32)
  return obs


def reset_keys(config: EvalConfig) -> jax.Array:
  """(num_episodes,) reset keys of an evaluation: episode i of every evaluation with the same seed
  and episode count starts from the same key (the same layout, the same perturbation draws)."""
  return jax.random.split(jax.random.split(jax.random.PRNGKey(config.seed))[0], config.num_episodes)


def perturbation_draws(env: envs.TabletopEnv, config: EvalConfig) -> dict[str, list]:
  """The report's ``perturbation_draws``: per episode, the sizes of what the resets of this
  evaluation draw for the fields the env's perturbation changes (``envs.perturb.recorded_draws``),
  and under Perturbation.paraphrase ``instruction_index``, the rewrite each episode is told
  (``TabletopEnv.instruction_indices``)."""
  p = env.config.perturbation
  out = {}
  if any(field in perturb.DRAW_OF_FIELD for field in p.changed()):  # else nothing to compile
    draws = jax.jit(jax.vmap(env.perturbation_draws))(reset_keys(config))
    out = perturb.recorded_draws(p, jax.device_get(draws))
  if p.paraphrase:
    out["instruction_index"] = env.instruction_indices(config.num_episodes).tolist()
  return out


def make_evaluator(
  env: envs.TabletopEnv,
  policy: Any,
  config: EvalConfig = EvalConfig(),
  text_dim: int = 384,
  compiler_options: dict | None = None,
):
  """Returns jitted ``run(params, language_embedding) -> results dict of arrays``.

  ``language_embedding``: (D,), the one instruction every episode is told, or (num_episodes, D),
  one per episode (Perturbation.paraphrase: ``TabletopEnv.instruction_indices``).

  ``compiler_options`` go to ``jax.jit`` (tests use a low XLA optimisation level to compile
  faster on CPU).

  The observations carry ``depth`` when the policy's ``obs_keys`` name it (``needs_depth``).

  Results: success (B,) bool, first_success (B,) int (-1 if never), nan (B,) bool,
  bad_action (B,) bool (policy produced non-finite actions), subgoals (B, K) bool (the env's
  ``subgoal_names`` each episode ever reached), frames (steps, V, H, W, 3) uint8.
  """
  config.check()
  if not env.config.render:
    raise ValueError("make_evaluator: the env must render (EnvConfig.render=True) for policies")
  depth = needs_depth(policy)
  if depth and not env.config.depth:
    raise ValueError(
      f"make_evaluator: the policy reads observation['depth'] (obs_keys {tuple(policy.obs_keys)}), but "
      f"env {env.name!r} does not render depth; build it with envs.make(..., depth=True)"
    )
  batch, horizon, execute = config.num_episodes, config.horizon, config.execute
  num_chunks = -(-env.episode_length // execute)
  privileged = getattr(policy, "privileged", False)
  vstep = jax.vmap(env.step)
  video = min(config.video_episodes, batch)
  cam0 = f"image_{env.camera_names[0]}"
  obs_keys = history_keys(env, depth)

  def run(params, language_embedding):
    if language_embedding.shape not in ((text_dim,), (batch, text_dim)):
      raise ValueError(
        f"evaluate: language_embedding must have shape ({text_dim},) (every episode) or "
        f"({batch}, {text_dim}) (one per episode), got {language_embedding.shape}"
      )
    k_policy = jax.random.split(jax.random.PRNGKey(config.seed))[1]
    state = jax.vmap(env.reset)(reset_keys(config))
    # The first observation fills the whole history (no earlier frame exists yet).
    history = {k: jnp.repeat(state.obs[k][:, None], config.num_frames, axis=1) for k in obs_keys}
    text = jnp.broadcast_to(language_embedding, (batch, text_dim))
    zeros_b = jnp.zeros(batch, bool)
    carry0 = (
      state,
      history,
      state.info["subgoals"],
      zeros_b,
      jnp.full(batch, -1, jnp.int32),
      zeros_b,
      zeros_b,
      jnp.zeros((), jnp.int32),
    )

    def chunk(carry, k_chunk):
      state, history, reached, success, first, nan, bad, t = carry
      obs = policy_observation(env, history, text, depth=depth)
      if privileged:
        actions = policy.sample_actions(params, obs, k_chunk, env_state=state)
      else:
        actions = policy.sample_actions(params, obs, k_chunk)
      if actions.shape != (batch, horizon, 7):
        raise PolicyOutputError(
          f"policy.sample_actions returned actions of shape {actions.shape}; expected "
          f"(B={batch}, horizon={horizon}, 7) for the 7-D action (delta pos, delta "
          f"axis-angle, gripper)"
        )
      finite = jnp.all(jnp.isfinite(actions), axis=(1, 2))
      bad = bad | ~finite
      actions = jnp.where(finite[:, None, None], actions, 0.0).astype(jnp.float32)

      def act(inner, a):
        state, history, reached, success, first, nan, t = inner
        nxt = vstep(state, a)
        # Finished episodes (success or blow-up) are frozen; the past stays the record.
        frozen = success | nan | (t >= env.episode_length)
        nxt = jax.tree.map(
          lambda new, old: jnp.where(frozen.reshape((-1,) + (1,) * (new.ndim - 1)), old, new), nxt, state
        )
        now = nxt.info["success"] & ~frozen
        first = jnp.where(now & (first < 0), t, first)
        success = success | now
        reached = reached | (nxt.info["subgoals"] & ~frozen[:, None])
        nan = nan | nxt.info["nan"]
        history = {k: jnp.concatenate([history[k][:, 1:], nxt.obs[k][:, None]], axis=1) for k in obs_keys}
        return (nxt, history, reached, success, first, nan, t + 1), nxt.obs[cam0][:video]

      inner0 = (state, history, reached, success, first, nan, t)
      (state, history, reached, success, first, nan, t), frames = jax.lax.scan(
        act, inner0, jnp.swapaxes(actions[:, :execute], 0, 1)
      )
      return (state, history, reached, success, first, nan, bad, t), frames

    carry, frames = jax.lax.scan(chunk, carry0, jax.random.split(k_policy, num_chunks))
    _, _, reached, success, first, nan, bad, _ = carry
    frames = frames.reshape((-1,) + frames.shape[2:])[: env.episode_length]
    return {
      "success": success,
      "first_success": first,
      "nan": nan,
      "bad_action": bad,
      "subgoals": reached,
      "frames": frames,
      "initial_frame": state.obs[cam0][:video],
    }

  return jax.jit(run, compiler_options=compiler_options)


def summarize(
  env: envs.TabletopEnv, results: dict[str, Any], config: EvalConfig, policy_name: str
) -> dict[str, Any]:
  """JSON-able report; raises on bad policy output, reports NaN physics as an error."""
  results = jax.device_get(results)
  bad = np.asarray(results["bad_action"])
  if bad.any():
    raise PolicyOutputError(
      f"policy {policy_name!r} produced non-finite actions in episodes "
      f"{np.nonzero(bad)[0].tolist()} of {env.name}"
    )
  success = np.asarray(results["success"])
  first = np.asarray(results["first_success"])
  nan = np.asarray(results["nan"])
  lengths = np.where(success, first + 1, env.episode_length)
  reached = np.asarray(results["subgoals"], bool).reshape(len(success), len(env.subgoal_names))
  valid = ~nan
  wins, trials = int(success[valid].sum()), int(valid.sum())
  low, high = wilson_interval(wins, trials)
  report = {
    "task": env.name,
    "policy": policy_name,
    "episodes": int(len(success)),
    "success_rate": wins / trials if trials else float("nan"),
    "successes": wins,  # of the "trials" episodes with finite physics
    "trials": trials,
    "success_ci95": [low, high],
    "ci_method": "wilson",
    "mean_length": float(lengths[valid].mean()) if trials else float("nan"),
    "lengths": lengths.tolist(),
    "success": success.tolist(),
    # Fraction of the valid episodes that ever reached each intermediate stage (env.subgoals).
    "subgoal_rates": {
      name: float(reached[valid, k].mean()) if trials else float("nan")
      for k, name in enumerate(env.subgoal_names)
    },
    # Per episode, whether it ever reached each stage (all episodes, in the order of "success"), so
    # two policies evaluated on the same resets can be compared stage by stage, episode by episode.
    "subgoals_reached": {name: reached[:, k].tolist() for k, name in enumerate(env.subgoal_names)},
    "horizon": config.horizon,
    "execute": config.execute,
    "seed": config.seed,
    "episode_length": env.episode_length,
    "errors": [],
  }
  if nan.any():
    report["errors"].append(
      f"non-finite physics in episodes {np.nonzero(nan)[0].tolist()}: excluded from the "
      f"success rate, reported as errors"
    )
  return report
