"""Evaluate a policy in the MJX tasks: batched closed-loop rollouts with action chunking.

    python -m vdp_jax.evaluate --checkpoint=runs/quickstart/train/checkpoints --baselines=random
    python -m vdp_jax.evaluate --task=poke_cube --policy=expert --episodes=64 --out=/tmp/eval
    python -m vdp_jax.evaluate --task=poke_cube --policy=my_pkg.my_mod:load --episodes=64 ...

``--checkpoint`` serves a trained policy from its checkpoint directory alone
(`checkpoint.load_policy`: weights, config and normalisation statistics); the task, image size,
cameras, observation history and chunk length come from the saved config unless a flag names
them. ``--policy=module:function`` imports ``function(env, config) -> (policy, params,
language_embedding (D,))`` for any object with ``sample_actions``. ``--baselines=random,expert``
runs those through the same rollout program on the same reset seeds, so the numbers compare.

``--perturb=camera_rot=0.087,image_noise=0.05`` evaluates under a robustness perturbation
(`vdp_jax.envs.Perturbation`, LIBERO-Plus style) drawn per episode on top of the same resets;
``--perturb=paraphrase=true`` tells a checkpoint's policy rewrites of the task's instruction
instead (episode i the task's rewrite i mod K); launch/robustness.py runs a suite of them over
trained runs.

Writes ``<out>/<task>_<policy>.json`` (success rate with a 95% Wilson interval, episode
lengths, the fraction of episodes that reached each of the task's intermediate stages,
``subgoal_rates``; per episode, ``success`` and ``subgoals_reached``; the ``perturbation``'s
changed fields, {} when nominal, and its ``perturbation_draws``, per episode the sizes of what
each reset drew, e.g. ``camera_rot_deg``), ``<task>_<policy>.gif`` (a few rollouts) and ``summary.png``
(all policies). Exit status 2 if any episode had non-finite physics (reported as an error, not
counted as a failure), or with one line naming it if ``--checkpoint`` holds no finished checkpoint;
1 if ``--require_better_than=<baseline>`` and the policy is not statistically better than it (its 95%
Wilson interval does not lie wholly above the baseline's, ``stats.better_by_wilson``; the counts and
intervals go to stderr), or if the disk fills while writing ``--out`` (one line naming the file).
The GIF shows up to three successful and three failed episodes of the first 64, each upscaled to
256 px under a SUCCESS / FAILURE band (``artifacts.write_rollout_video``).

``--token_focus`` (with ``--checkpoint`` of a VolumeDP policy) runs no rollout: it prints where the
spatial tokens look on the scripted expert's states (``vdp_jax.eval.token_focus``) and writes
``<out>/<task>_<name>_token_focus.json``.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import time
import types

import jax.numpy as jnp
import numpy as np
from absl import flags

from vdp_jax import cli
from vdp_jax.paths import as_path

with cli.quiet_missing_warp():  # the first import of mujoco.mjx: see quiet_missing_warp
  from vdp_jax import envs
  from vdp_jax.eval import artifacts, rollout

PROG = "vdp_jax.evaluate"
# Episodes whose frames are kept, for the video to show successes and failures from.
VIDEO_POOL = 64


def build_policy(spec: str, env: envs.TabletopEnv, config: rollout.EvalConfig, text_dim: int):
  """(policy, params, language_embedding) for 'expert', 'random' or 'module:function'."""
  if spec == "expert":
    return rollout.ExpertPolicy(env, config.horizon), None, jnp.zeros(text_dim)
  if spec == "random":
    return rollout.RandomPolicy(env, config.horizon), None, jnp.zeros(text_dim)
  if ":" not in spec:
    raise ValueError(f"--policy: expected 'expert', 'random' or 'module:function', got {spec!r}")
  module, func = spec.split(":", 1)
  return getattr(importlib.import_module(module), func)(env, config)


def instruction_embedding(config, env: envs.TabletopEnv, num_episodes: int) -> tuple[np.ndarray, dict]:
  """The instruction embedding the policy is told, and what a report records of it: (D,), the one
  it was trained with, and {}; or under Perturbation.paraphrase (num_episodes, D), each episode's
  rewrite of the task's instruction (``TabletopEnv.instruction_indices``) embedded with the default
  frozen encoder, and {"instructions": the rewrites, "instruction_cosine": each one's cosine
  similarity to the trained-with embedding (how far from it the encoder puts the rewrite)}.

  The trained-with embedding is taken from the first training dataset when it is still on disk (the
  same text encoder by construction); otherwise the task's instruction is embedded with the default
  frozen encoder. A rewrite is comparable only when the default encoder is the one the dataset was
  embedded with and the dataset's instruction is the task's: both are checked on the dataset, and
  either failing is an error naming it.
  """
  from vdp_jax.data import rlds  # pylint: disable=import-outside-toplevel

  path = next((p for p in config.data.paths if p), "")
  stored = None
  if path and os.path.isdir(path):
    steps = rlds.to_episode(rlds.RLDSDataset(path).raw(0), decode_images=False)["steps"]
    stored = (
      str(steps.get("language_instruction", "")),
      np.asarray(steps["language_embedding"][0], np.float32),
    )
  if not env.config.perturbation.paraphrase:
    return (
      stored[1] if stored else np.asarray(rlds.default_embed_fn()([env.instruction]), np.float32)[0]
    ), {}
  embed = rlds.default_embed_fn()
  if stored is None:
    trained = np.asarray(embed([env.instruction]), np.float32)[0]
  else:
    text, trained = stored
    if text != env.instruction:
      raise ValueError(
        f"paraphrase: the policy was trained on {path} with the instruction {text!r}, not the task's "
        f"{env.instruction!r}, so {type(env).__name__}.paraphrases are not rewrites of what it was told"
      )
    again = np.asarray(embed([text]), np.float32)[0]
    if again.shape != trained.shape or not np.allclose(again, trained, atol=1e-4):
      differs = f"{np.max(np.abs(again - trained)):.3g}" if again.shape == trained.shape else "the shape"
      raise ValueError(
        f"paraphrase: the default text encoder does not reproduce the instruction embedding stored in "
        f"{path} (largest difference {differs}): the dataset was embedded with another encoder, so "
        "rewrites would not be comparable"
      )
  rewrites = np.asarray(embed(list(env.paraphrases)), np.float32)  # (K, D)
  cosine = rewrites @ trained / (np.linalg.norm(rewrites, axis=1) * np.linalg.norm(trained))
  told = {"instructions": list(env.paraphrases), "instruction_cosine": np.round(cosine, 4).tolist()}
  return rewrites[env.instruction_indices(num_episodes)], told


def load_checkpoint_policy(directory: str, args: types.SimpleNamespace):
  """(env, policy with fixed sampler, params, text embedding, EvalConfig, method name, what the
  reports record of the instruction) from a checkpoint dir; the method name is the saved
  config.model.method (``instruction_embedding`` gives the last two of the text)."""
  from vdp_jax import checkpoint  # pylint: disable=import-outside-toplevel

  if not os.path.isdir(directory):
    raise FileNotFoundError(f"--checkpoint {directory!r}: no such directory (expected <workdir>/checkpoints)")
  policy, params, config = checkpoint.load_policy(directory, step=args.step)
  task = args.task or config.eval.task
  if not task:
    raise ValueError(f"--checkpoint {directory!r}: the saved config has no eval.task; pass --task")
  size = args.image_size
  image_hw = (size, size) if size else tuple(config.model.image_hw)
  if tuple(image_hw) != tuple(config.model.image_hw):
    raise ValueError(
      f"--image_size {size}: the policy in {directory} was trained on {tuple(config.model.image_hw)} images"
    )
  env = envs.make(
    task,
    image_hw=image_hw,
    wrist_camera=config.model.num_cameras > 1,
    # The saved config's evaluation limit (config.eval.episode_length; 0: the task's) unless a flag names one.
    episode_length=args.episode_length or config.eval.get("episode_length", 0) or None,
    depth=rollout.needs_depth(policy),  # GT-depth ablation: the policy reads observation['depth']
    perturbation=args.perturbation,
  )
  eval_config = rollout.EvalConfig(
    num_episodes=args.episodes,
    horizon=config.model.action_horizon,
    execute=args.execute or config.eval.replan_every,
    num_frames=config.model.obs_horizon,
    seed=args.seed,
    video_episodes=min(args.episodes, VIDEO_POOL),
  )
  sampler = rollout.FixedSampler(
    policy, args.num_inference_steps or config.eval.num_inference_steps, args.sampler or config.eval.sampler
  )
  text, told = instruction_embedding(config, env, eval_config.num_episodes)
  return env, sampler, params, text, eval_config, str(config.model.method), told


def run_policies(
  env, named_policies, config: rollout.EvalConfig, text, out_dir: str | None, told: dict | None = None
):
  """Rolls out each (name, policy, params) on the same reset seeds; returns their reports, each
  with ``told`` (``instruction_embedding``'s record of the instruction) added."""
  text = jnp.asarray(text, jnp.float32)
  draws = rollout.perturbation_draws(env, config)  # the same resets for every policy
  reports = []
  for name, policy, params in named_policies:
    run = rollout.make_evaluator(env, policy, config, text_dim=int(text.shape[-1]))
    print(
      f"[evaluate] {name}: compiling the rollout of {config.num_episodes} episodes x "
      f"{env.episode_length} steps ...",
      flush=True,
    )
    t0 = time.time()
    compiled = run.lower(params, text).compile()
    t1 = time.time()
    print(f"[evaluate] {name}: compiled in {t1 - t0:.0f}s; rolling out ...", flush=True)
    results = compiled(params, text)
    report = rollout.summarize(env, results, config, name)
    report["perturbation"] = env.config.perturbation.changed()
    report["perturbation_draws"] = draws
    report.update(told or {})  # under paraphrase: what draws["instruction_index"] indexes
    report["seconds"] = time.time() - t0
    report["compile_seconds"] = t1 - t0
    reports.append(report)
    if out_dir:
      out = as_path(out_dir)
      out.mkdir(parents=True, exist_ok=True)
      video = out / f"{env.name}_{name}.gif"
      shown = artifacts.write_rollout_video(results["frames"], report["success"], report["lengths"], video)
      report["video"] = {"path": video.name, "episodes": shown}
      artifacts.write_report(report, out / f"{env.name}_{name}.json")
  if out_dir:
    artifacts.write_plot(reports, as_path(out_dir) / "summary.png")
  return reports


def require_better(reports, name: str, baseline: str) -> int:
  """The --require_better_than gate: 0 when policy ``name``'s success rate is statistically above
  ``baseline``'s (``stats.better_by_wilson``: their 95% Wilson intervals do not overlap), else 1,
  with the counts and intervals of both on stderr."""
  from vdp_jax.eval import stats  # pylint: disable=import-outside-toplevel

  by_name = {r["policy"]: r for r in reports}
  policy, base = by_name[name], by_name[baseline]
  verdict = stats.better_by_wilson(policy["successes"], policy["trials"], base["successes"], base["trials"])
  if verdict["better"]:
    print(f"{name} is better than {baseline}: {verdict['message']}")
    return 0
  print(
    f"FAILED --require_better_than={baseline}: {name} is not statistically better than {baseline}: "
    f"{verdict['message']}",
    file=sys.stderr,
  )
  return 1


def run_token_focus(env, policy, params, text, config: rollout.EvalConfig, args, name: str) -> int:
  """--token_focus: prints the table of ``vdp_jax.eval.token_focus`` and writes
  ``<out>/<task>_<name>_token_focus.json``; 0."""
  import jax  # pylint: disable=import-outside-toplevel

  from vdp_jax.eval import token_focus  # pylint: disable=import-outside-toplevel

  steps = token_focus.default_steps(env.episode_length)
  run = token_focus.make_token_focus(env, policy, config.num_frames, steps, args.focus_radius)
  keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_episodes)
  report = token_focus.summarize(
    env, run(params, jnp.asarray(text, jnp.float32), keys), steps, args.focus_radius
  )
  print(token_focus.format_report(report, name))
  if args.out:
    out = as_path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    artifacts.write_report(report, out / f"{env.name}_{name}_token_focus.json")
  return 0


def define_flags(flag_values: flags.FlagValues) -> flags.FlagValues:
  """Defines the command line's flags on ``flag_values`` (see ``vdp_jax.cli``)."""
  fv = dict(flag_values=flag_values)
  flags.DEFINE_string("checkpoint", None, "<workdir>/checkpoints of a training run", **fv)
  flags.DEFINE_integer("step", None, "checkpoint step (default: the latest)", **fv)
  flags.DEFINE_enum("task", None, envs.TASKS, "default: the checkpoint's, else poke_cube", **fv)
  flags.DEFINE_string("policy", "expert", "without --checkpoint: expert | random | module:function", **fv)
  flags.DEFINE_string("baselines", "", "comma list of expert,random run on the same seeds", **fv)
  flags.DEFINE_integer("episodes", 16, "episodes per policy", **fv)
  flags.DEFINE_integer("horizon", 16, "without --checkpoint (else the model's)", **fv)
  flags.DEFINE_integer("execute", None, "actions run per chunk (default 8 / config)", **fv)
  flags.DEFINE_integer("num_frames", 2, "without --checkpoint (else the model's)", **fv)
  flags.DEFINE_integer("image_size", None, "default 128 / the checkpoint's", **fv)
  flags.DEFINE_integer("num_inference_steps", None, "default: config.eval's", **fv)
  flags.DEFINE_enum("sampler", None, ("ddpm", "ddim"), "default: config.eval's", **fv)
  flags.DEFINE_integer(
    "episode_length",
    None,
    "control steps (default: the checkpoint's config.eval.episode_length, else the task's)",
    **fv,
  )
  flags.DEFINE_integer("seed", 0, "seed of the episodes' resets", **fv)
  flags.DEFINE_string(
    "perturb",
    "",
    "robustness perturbation, field=value,... of vdp_jax.envs.Perturbation (e.g. "
    "camera_rot=0.087,camera_pos=0.02; stale_calibration=true); default: the nominal task",
    **fv,
  )
  flags.DEFINE_string(
    "name",
    None,
    "the checkpoint policy's name in reports and file names (default: its config.model.method)",
    **fv,
  )
  flags.DEFINE_string("out", None, "directory for reports, GIFs and the plot", **fv)
  flags.DEFINE_boolean(
    "token_focus",
    False,
    "instead of rollouts: token-weight mass near the task's objects on expert states "
    "(vdp_jax.eval.token_focus; needs --checkpoint of a VolumeDP policy)",
    **fv,
  )
  flags.DEFINE_float("focus_radius", 0.08, "--token_focus ball radius, metres", **fv)
  flags.DEFINE_string(
    "require_better_than",
    None,
    "exit 1 unless the policy is statistically better than this baseline: its 95% Wilson interval "
    "lies above the baseline's",
    **fv,
  )
  return flag_values


def main(argv: list[str] | None = None) -> int:
  """The command in-process: ``argv`` without the program name (default ``sys.argv[1:]``), parsed
  into a fresh flag set, so it can run repeatedly in one process; returns the exit status."""
  return run(cli.parse(define_flags, argv, prog=PROG, doc=__doc__))


def run(args: types.SimpleNamespace) -> int:
  """Evaluates as the parsed flags ``args`` say; returns the exit status (a bad combination of
  flags exits 2 through ``cli.usage_error``, a missing or unfinished ``--checkpoint`` exits 2 with
  one line through ``cli.fail``)."""
  try:
    args.perturbation = envs.Perturbation.parse(args.perturb)
  except ValueError as err:
    cli.usage_error(PROG, f"--perturb: {err}")
  baselines = [b for b in args.baselines.split(",") if b]
  for b in baselines + ([args.require_better_than] if args.require_better_than else []):
    if b not in ("expert", "random"):
      cli.usage_error(PROG, f"--baselines / --require_better_than: expected expert or random, got {b!r}")
  if args.token_focus and not args.checkpoint:
    cli.usage_error(PROG, "--token_focus measures a trained policy's token weights: pass --checkpoint")
  if args.name and not args.checkpoint:
    cli.usage_error(
      PROG, "--name names a --checkpoint policy; without --checkpoint the name comes from --policy"
    )
  if args.perturbation.paraphrase and (args.token_focus or not args.checkpoint):
    cli.usage_error(
      PROG,
      "--perturb paraphrase=true changes only what a trained policy is told: it needs --checkpoint "
      "(whose training data fixes the text encoder) and no --token_focus",
    )
  if args.require_better_than and args.require_better_than not in baselines:
    baselines.append(args.require_better_than)

  told = {}  # what the reports record of the instruction (instruction_embedding)
  if args.checkpoint:
    try:
      env, policy, params, text, config, method, told = load_checkpoint_policy(args.checkpoint, args)
    except (FileNotFoundError, ValueError) as err:
      # A missing, unfinished or mismatched checkpoint is the input's fault: one line, status 2.
      message = str(err) if args.checkpoint in str(err) else f"--checkpoint {args.checkpoint}: {err}"
      cli.fail(PROG, message, 2, error=err)
    named = [(args.name or method, policy, params)]
    if args.token_focus:
      return run_token_focus(env, policy.policy, params, text, config, args, args.name or method)
  else:
    config = rollout.EvalConfig(
      num_episodes=args.episodes,
      horizon=args.horizon,
      execute=args.execute or 8,
      num_frames=args.num_frames,
      seed=args.seed,
      video_episodes=min(args.episodes, VIDEO_POOL),
    )
    size = args.image_size or 128
    env = envs.make(
      args.task or "poke_cube",
      image_hw=(size, size),
      episode_length=args.episode_length,
      perturbation=args.perturbation,
    )
    policy, params, text = build_policy(args.policy, env, config, 384)
    named = [(args.policy.replace(":", "_").replace(".", "_"), policy, params)]
  named += [(b, build_policy(b, env, config, int(np.shape(text)[-1]))[0], None) for b in baselines]

  reports = run_policies(env, named, config, text, args.out, told)
  for report in reports:
    lo, hi = report["success_ci95"]
    print(
      f"{report['task']} / {report['policy']}: success rate {report['success_rate']:.3f} "
      f"(95% CI [{lo:.3f}, {hi:.3f}]) over {report['episodes']} episodes, mean length "
      f"{report['mean_length']:.1f}, {report['seconds']:.1f}s"
    )
    if report.get("subgoal_rates"):
      stages = ", ".join(f"{k} {v:.3f}" for k, v in report["subgoal_rates"].items())
      print(f"  reached at least once: {stages}")
  draws = dict(reports[0].get("perturbation_draws") or {}) if reports else {}
  told_index = draws.pop("instruction_index", None)
  if draws:  # the same resets, so the same draws, for every policy
    print(
      "perturbation drawn per episode: "
      + ", ".join(
        f"{k} median {np.median(v):.3g} (range {np.min(v):.3g} to {np.max(v):.3g})" for k, v in draws.items()
      )
    )
  if told_index is not None:
    counts = np.bincount(told_index, minlength=len(env.paraphrases))
    cosine = reports[0].get("instruction_cosine") or [float("nan")] * len(counts)
    print(
      "instruction told (episodes, cosine to the trained-with one): "
      + "; ".join(f"{t!r} ({n}, {c:.2f})" for t, n, c in zip(env.paraphrases, counts, cosine))
    )
  print(json.dumps({r["policy"]: r["success_rate"] for r in reports}))
  errors = [e for r in reports for e in r["errors"]]
  for err in errors:
    print(f"ERROR: {err}", file=sys.stderr)
  if errors:
    return 2
  if args.require_better_than:
    return require_better(reports, named[0][0], args.require_better_than)
  return 0


if __name__ == "__main__":
  cli.run_app(define_flags, run, prog=PROG, doc=__doc__)
