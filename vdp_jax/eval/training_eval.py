"""The closed-loop evaluator `vdp_jax.train` runs every config.eval.every steps in an MJX task.

The simulator (vdp_jax.envs, through rollout) is imported when an evaluator is made, so that
training without one (config.eval.every = 0, or LIBERO data) does not need the sim extra.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vdp_jax.paths import as_path


class MJXEvaluator:
  """Periodic batched closed-loop evaluation in an MJX task (vdp_jax.envs / vdp_jax.eval).

  `run(step, params)` rolls out config.eval.episodes environments in one jitted program with
  the EMA parameters, replanning every config.eval.replan_every actions, and returns
  {"eval/<task>/success_rate", ".../mean_length"}; it writes a rollout GIF, the report and the
  token-weight picture of paper Fig. 4 (max over tokens of the spatial weights, projected on
  the table plane) under <workdir>/eval/step_<k>/, and logs the pictures to TensorBoard.
  The instruction embedding is taken from the first training dataset, so it comes from the
  same text encoder as the training data. `writer` logs the pictures: an object with
  `image(step, tag, image)` (vdp_jax.train.MetricWriter).
  """

  def __init__(self, config: ml_collections.ConfigDict, policy, workdir: str, writer):
    from vdp_jax import envs  # pylint: disable=import-outside-toplevel
    from vdp_jax.data import rlds  # pylint: disable=import-outside-toplevel
    from vdp_jax.eval import rollout  # pylint: disable=import-outside-toplevel

    c = config.eval
    self.task = c.task
    self.workdir = workdir
    self.writer = writer
    self.videos = int(c.videos)
    self.env = envs.make(
      c.task,
      image_hw=tuple(config.model.image_hw),
      wrist_camera=config.model.num_cameras > 1,
      episode_length=c.get("episode_length", 0) or None,
      depth=rollout.needs_depth(policy),  # GT-depth ablation: the policy reads observation['depth']
    )
    cameras = tuple(x for x in config.data.cameras if x)
    if tuple(self.env.camera_names) != cameras:
      raise ValueError(
        f"config.eval.task {c.task!r} renders cameras {self.env.camera_names}, but the policy is trained on "
        f"config.data.cameras {cameras}"
      )
    first = rlds.RLDSDataset(next(p for p in config.data.paths if p)).raw(0)
    self.text = jnp.asarray(first["steps"]["language_embedding"][0], jnp.float32)
    self.eval_config = rollout.EvalConfig(
      num_episodes=c.episodes,
      horizon=config.model.action_horizon,
      execute=c.replan_every,
      num_frames=config.model.obs_horizon,
      seed=c.seed,
      video_episodes=max(1, self.videos),
    )
    self.policy = policy
    num_steps, sampler = int(c.num_inference_steps), c.sampler

    self._rollout = rollout
    self._run = rollout.make_evaluator(
      self.env,
      rollout.FixedSampler(policy, num_steps, sampler),
      self.eval_config,
      text_dim=int(self.text.shape[-1]),
    )

  def run(self, step: int, params) -> dict[str, float]:
    from vdp_jax.eval import artifacts  # pylint: disable=import-outside-toplevel

    t0 = time.perf_counter()
    results = self._run(params, self.text)
    report = self._rollout.summarize(self.env, results, self.eval_config, f"volumedp_step{step}")
    out = as_path(self.workdir) / "eval" / f"step_{step}"
    metrics = {
      f"eval/{self.task}/success_rate": float(report["success_rate"]),
      f"eval/{self.task}/mean_length": float(report["mean_length"]),
      f"eval/{self.task}/seconds": time.perf_counter() - t0,
    }
    if jax.process_index() == 0:
      out.mkdir(parents=True, exist_ok=True)
      artifacts.write_report(report, out / f"{self.task}.json")
      frames = np.asarray(jax.device_get(results["frames"]))[:, : max(1, self.videos)]
      if self.videos:
        artifacts.write_video(frames, out / f"{self.task}.gif")
      picture = self.token_picture(params, results)
      if picture is not None:
        from PIL import Image  # pylint: disable=import-outside-toplevel

        with (out / "token_weights.png").open("wb") as f:
          Image.fromarray(picture).save(f, format="PNG")
        self.writer.image(step, f"eval/{self.task}/token_weights", picture)
      self.writer.image(step, f"eval/{self.task}/first_frame", frames[0, 0])
    return metrics

  def token_picture(self, params, results) -> np.ndarray | None:
    """Fig. 4-style picture: the first rendered frame next to the top-down map (max over height
    and tokens) of the spatial-token weights for the first evaluation episode's first observation."""
    from vdp_jax.eval import rollout  # pylint: disable=import-outside-toplevel

    if not self.policy.has_token_weights:  # baselines and ablations without learned weights
      return None
    state = jax.vmap(self.env.reset)(jax.random.split(jax.random.PRNGKey(self.eval_config.seed), 1))
    keys = ["state"] + [
      f"{k}_{c}" for c in self.env.camera_names for k in ("image", "intrinsics", "extrinsics")
    ]
    history = {k: jnp.repeat(state.obs[k][:, None], self.eval_config.num_frames, axis=1) for k in keys}
    # On the host: params may be replicated over a mesh, and host arrays go wherever they are.
    obs = jax.device_get(rollout.policy_observation(self.env, history, self.text[None]))
    weights = np.asarray(jax.device_get(self.policy.token_weights(params, obs)))[0]  # (N, X, Y, Z)
    if weights.ndim != 4:  # image-representation ablation: (N, V, h, w), not a volume
      return None
    top = weights.max(axis=(0, 3))  # (X, Y)
    top = (255 * (top - top.min()) / max(float(np.ptp(top)), 1e-12)).astype(np.uint8)
    frame = np.asarray(jax.device_get(obs["images"]))[0, -1, 0]  # (H, W, 3)
    h = frame.shape[0]
    # x (away from the robot) as image rows, y as columns; nearest-neighbour upscaling to H.
    rows = np.minimum((np.arange(h) * top.shape[0]) // h, top.shape[0] - 1)
    w = frame.shape[1]
    cols = np.minimum((np.arange(w) * top.shape[1]) // w, top.shape[1] - 1)
    heat = top[rows][:, cols]
    heat_rgb = np.stack([heat, np.zeros_like(heat), 255 - heat], -1).astype(np.uint8)
    return np.concatenate([frame.astype(np.uint8), heat_rgb], axis=1)
