r"""ManiSkill3 as a backend of the experiments: demonstrations -> RLDS, and a served checkpoint's
evaluation, each one command (ManiSkill runs in its own environment, clients/maniskill).

    python -m vdp_jax.experiments.maniskill demos --env_id=PokeCube-v1 --num=150 \
        --demos_dir=data/maniskill_demos/PokeCube-v1 --dst=data/rlds/poke_cube
    python -m vdp_jax.experiments.maniskill evaluate --checkpoint=runs/x/checkpoints --step=2000 \
        --env_id=PokeCube-v1 --episodes=64 --seed=1000 --name=volumedp --out=runs/x/eval_final \
        [--task=poke_cube] [--max_steps=200] [--num_envs=2]

``demos``: ``python -m vdp_maniskill_client.demos`` in the client environment (motion-planning
demonstrations replayed to rgb + pd_ee_delta_pose; see that module), then
``vdp_jax.convert.maniskill.convert`` with the task's instruction; a finished --demos_dir
(demos.json) is only converted. ``evaluate``: starts ``vdp_jax.serve`` on a free port, runs
``python -m vdp_maniskill_client`` against it, stops it, and writes the client's report as
<out>/<task>_<name>.json (vdp_jax.evaluate's name, so launch/compare.py reads it), with
``task`` the compare task name, ``env_id`` the ManiSkill one and ``policy`` the name.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
INSTALL = os.path.join(REPO_ROOT, "clients", "maniskill", "install.sh")


def client_python() -> str:
  """The ManiSkill client environment's python (made by its install script on first use; its
  messages go to this process's stderr)."""
  proc = subprocess.run(["bash", INSTALL], stdout=subprocess.PIPE, text=True, check=False)
  if proc.returncode != 0:
    raise RuntimeError(f"{INSTALL} failed (exit {proc.returncode}); its messages are above")
  return proc.stdout.strip().splitlines()[-1]


def client_env() -> dict[str, str]:
  """The environment of a client process: none of vdp_jax's Python settings."""
  env = dict(os.environ)
  for key in ("PYTHONPATH", "JAX_PLATFORMS", "VIRTUAL_ENV"):
    env.pop(key, None)
  return env


def demos(
  env_id: str, num: int, demos_dir: str, dst: str, seed: int = 0, num_procs: int = 1, python: str | None = None
) -> dict[str, Any]:
  """Demonstrations of one task in demos_dir, converted to the RLDS dataset dst; returns the
  counts (demos.json plus the dataset's episodes and steps)."""
  from vdp_jax.convert import maniskill  # pylint: disable=import-outside-toplevel

  counts_path = os.path.join(demos_dir, "demos.json")
  if not os.path.exists(counts_path):
    cmd = [
      python or client_python(), "-m", "vdp_maniskill_client.demos", f"--env_id={env_id}", f"--num={num}",
      f"--out={demos_dir}", f"--seed={seed}", f"--num_procs={num_procs}",
    ]
    if subprocess.run(cmd, env=client_env(), check=False).returncode != 0:
      raise RuntimeError(f"{env_id}: {' '.join(cmd)} failed (its messages are above)")
  with open(counts_path, encoding="utf-8") as f:
    counts = json.load(f)
  _, stats = maniskill.convert(demos_dir, dst, progress=True)
  counts.update(rlds=dst, rlds_episodes=stats.episodes_written, rlds_steps=stats.steps_written)
  print(
    f"{env_id}: {counts['generated']} demonstrations ({counts['attempts']} attempts, planner success "
    f"{counts['planner_success_rate']:.3f}), {counts['conversion_failed_dropped']} dropped in the "
    f"replay, {stats.episodes_written} episodes / {stats.steps_written} steps in {dst}",
    flush=True,
  )
  return counts


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def evaluate(
  checkpoint: str,
  env_id: str,
  episodes: int,
  seed: int,
  name: str,
  out: str,
  task: str | None = None,
  step: int | None = None,
  max_steps: int | None = None,
  num_envs: int = 1,
  num_inference_steps: int | None = None,
  python: str | None = None,
) -> str:
  """Evaluates a checkpoint in a ManiSkill3 task through vdp_jax.serve; returns the report path."""
  python = python or client_python()
  port = _free_port()
  server_cmd = [sys.executable, "-m", "vdp_jax.serve", f"--checkpoint={checkpoint}", f"--port={port}",
                f"--max_batch={max(1, num_envs)}"]
  if step is not None:
    server_cmd.append(f"--step={step}")
  if num_inference_steps is not None:
    server_cmd.append(f"--num_inference_steps={num_inference_steps}")
  server = subprocess.Popen(server_cmd, stdout=sys.stderr, stderr=sys.stderr)
  os.makedirs(out, exist_ok=True)
  scratch = tempfile.mkdtemp(prefix="maniskill_eval_", dir=out)
  try:
    cmd = [
      python, "-m", "vdp_maniskill_client", f"--env_id={env_id}", f"--episodes={episodes}",
      f"--seed={seed}", f"--port={port}", f"--out={scratch}", f"--num_envs={num_envs}",
      "--connect_timeout_s=600",
    ]
    if max_steps is not None:
      cmd.append(f"--max_steps={max_steps}")
    t0 = time.monotonic()
    rc = subprocess.run(cmd, env=client_env(), check=False).returncode
    if rc != 0:
      raise RuntimeError(f"{' '.join(cmd)} exited with status {rc}")
    (made,) = [f for f in os.listdir(scratch) if f.endswith(".json")]
    with open(os.path.join(scratch, made), encoding="utf-8") as f:
      report = json.load(f)
    report.update(task=task or env_id, env_id=env_id, policy=name, checkpoint=checkpoint, step=step,
                  eval_seconds=time.monotonic() - t0)
    path = os.path.join(out, f"{task or env_id}_{name}.json")
    if os.path.isdir(os.path.join(scratch, "videos")):
      shutil.copytree(os.path.join(scratch, "videos"), os.path.join(out, "videos"), dirs_exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
      json.dump(report, f, indent=1)
    os.replace(tmp, path)
  finally:
    server.terminate()
    try:
      server.wait(timeout=60)
    except subprocess.TimeoutExpired:
      server.kill()
    shutil.rmtree(scratch, ignore_errors=True)
  lo, hi = report["success_ci95"]
  print(f"{task or env_id} / {name}: success rate {report['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] "
        f"over {report['episodes']} episodes; {path}", flush=True)
  return path


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m vdp_jax.experiments.maniskill", description=__doc__.split("\n")[0],
                                   epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = parser.add_subparsers(dest="command", required=True)
  d = sub.add_parser("demos", help="demonstrations -> RLDS")
  d.add_argument("--env_id", required=True)
  d.add_argument("--num", type=int, required=True)
  d.add_argument("--demos_dir", required=True)
  d.add_argument("--dst", required=True)
  d.add_argument("--seed", type=int, default=0)
  d.add_argument("--num_procs", type=int, default=1)
  e = sub.add_parser("evaluate", help="a checkpoint's closed-loop evaluation")
  e.add_argument("--checkpoint", required=True)
  e.add_argument("--step", type=int, default=None)
  e.add_argument("--env_id", required=True)
  e.add_argument("--task", default=None, help="the report's task name (default: env_id)")
  e.add_argument("--episodes", type=int, default=64)
  e.add_argument("--seed", type=int, default=1000)
  e.add_argument("--name", required=True, help="the report's policy name")
  e.add_argument("--out", required=True)
  e.add_argument("--max_steps", type=int, default=None, help="default: the task's own step limit")
  e.add_argument("--num_envs", type=int, default=1)
  e.add_argument("--num_inference_steps", type=int, default=None)
  args = parser.parse_args(argv)
  try:
    if args.command == "demos":
      demos(args.env_id, args.num, args.demos_dir, args.dst, args.seed, args.num_procs)
    else:
      evaluate(args.checkpoint, args.env_id, args.episodes, args.seed, args.name, args.out, task=args.task,
               step=args.step, max_steps=args.max_steps, num_envs=args.num_envs,
               num_inference_steps=args.num_inference_steps)
  except RuntimeError as err:
    print(f"vdp_jax.experiments.maniskill: {err}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
