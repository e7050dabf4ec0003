"""Evaluate a policy in the MJX tasks: batched closed-loop rollouts with action chunking.

    python -m vdp_jax.evaluate --task=poke_cube --policy=expert --episodes=64 --out=/tmp/eval
    python -m vdp_jax.evaluate --task=poke_cube --policy=random --episodes=64 --out=/tmp/eval
    python -m vdp_jax.evaluate --task=poke_cube --policy=my_pkg.my_mod:load --episodes=64 ...

``--policy=module:function`` imports ``function(env, config) -> (policy, params,
language_embedding (D,))`` for a learned policy (any object with ``sample_actions``). Writes
``<out>/<task>_<policy>.json`` (success rate with a 95% Wilson interval, episode lengths),
``<task>_<policy>.gif`` (a few rollouts) and ``summary.png``. Exit status 2 if any episode
had non-finite physics (reported as an error, not counted as a failure).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from typing import Any

import jax.numpy as jnp

from vdp_jax import envs
from vdp_jax.eval import artifacts, rollout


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


def evaluate(
  task: str,
  policy_spec: str,
  config: rollout.EvalConfig,
  out_dir: str | None,
  image_size: int = 128,
  text_dim: int = 384,
  env_fields: dict | None = None,
) -> dict[str, Any]:
  env = envs.make(task, image_hw=(image_size, image_size), **(env_fields or {}))
  policy, params, text = build_policy(policy_spec, env, config, text_dim)
  text = jnp.asarray(text, jnp.float32)
  run = rollout.make_evaluator(env, policy, config, text_dim=int(text.shape[-1]))
  t0 = time.time()
  results = run(params, text)
  name = policy_spec.replace(":", "_").replace(".", "_")
  report = rollout.summarize(env, results, config, name)
  report["seconds"] = time.time() - t0
  if out_dir:
    os.makedirs(out_dir, exist_ok=True)
    artifacts.write_report(report, os.path.join(out_dir, f"{task}_{name}.json"))
    artifacts.write_video(results["frames"], os.path.join(out_dir, f"{task}_{name}.gif"))
    artifacts.write_plot([report], os.path.join(out_dir, "summary.png"))
  return report


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--task", default="poke_cube", choices=envs.TASKS)
  parser.add_argument("--policy", default="expert")
  parser.add_argument("--episodes", type=int, default=16)
  parser.add_argument("--horizon", type=int, default=16)
  parser.add_argument("--execute", type=int, default=8)
  parser.add_argument("--num_frames", type=int, default=2)
  parser.add_argument("--image_size", type=int, default=128)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", default=None, help="directory for report, GIF and plot")
  args = parser.parse_args(argv)
  config = rollout.EvalConfig(
    num_episodes=args.episodes,
    horizon=args.horizon,
    execute=args.execute,
    num_frames=args.num_frames,
    seed=args.seed,
  )
  report = evaluate(args.task, args.policy, config, args.out, args.image_size)
  lo, hi = report["success_ci95"]
  print(
    f"{report['task']} / {report['policy']}: success {report['success_rate']:.3f} "
    f"[{lo:.3f}, {hi:.3f}] over {report['episodes']} episodes, mean length "
    f"{report['mean_length']:.1f}, {report['seconds']:.1f}s"
  )
  for err in report["errors"]:
    print(f"ERROR: {err}", file=sys.stderr)
  return 2 if report["errors"] else 0


if __name__ == "__main__":
  sys.exit(main())
