"""Shared helpers of the training-system tests (no tests here).

The heavy tests run `vdp_jax.train` in subprocesses that share one persistent XLA compilation
cache per pytest session, so the tiny model's train step is compiled once (about a minute on a
busy 2-core machine) and every later process only traces it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from data_fixtures import TEXT_DIM, fake_embed, make_episode

MICRO_BOUNDS = ((-0.1, -0.1, 0.0), (0.3, 0.3, 0.4))
# The smallest VolumeDP that runs every code path (16x16 images, a 4^3 volume, one decoder block).
MICRO_CONFIG = """
from vdp_jax import presets

def get_config(arg=None):
  c = presets.train_config("tiny")
  m = c.model
  m.text_dim = {text_dim}
  m.image_hw = (16, 16)
  m.backbone.channels = 8
  m.backbone.width = 16
  m.volume.grid_shape = (4, 4, 4)
  m.volume.bounds = {bounds!r}
  m.tokens.num_tokens = 4
  m.tokens.hidden = 8
  m.tokens.num_conv_layers = 1
  m.tokens.aux_radius = 0.1
  m.decoder.width = 32
  m.decoder.depth = 1
  m.decoder.num_heads = 2
  m.action_horizon = 4
  c.data.paths = ({data!r},)
  c.data.cameras = ("front",)
  c.data.num_workers = 0
  c.data.norm_stats_cache = {cache!r}
  c.batch_size = 2
  c.total_steps = 4
  c.optim.warmup_steps = 2
  c.log_every = 1
  c.checkpoint.every = 2
  c.progress = False
  c.lock()
  return c
"""


def write_dataset(directory: str, num_episodes: int = 3, num_steps: int = 10) -> str:
  """A tiny one-camera RLDS dataset (tests/data/data_fixtures episodes, fake text embedding)."""
  from vdp_jax.data import rlds  # pylint: disable=import-outside-toplevel

  path = os.path.join(directory, "rlds_micro")
  if not os.path.exists(path):
    episodes = [
      make_episode(num_steps=num_steps, hw=(16, 16), cameras=("front",), seed=i) for i in range(num_episodes)
    ]
    for episode in episodes:  # the micro config's volume (training checks the stored bounds)
      episode["episode_metadata"]["volume_bounds"] = np.array(MICRO_BOUNDS, np.float32)
    rlds.write_episodes(episodes, path, "micro_demos", embed_fn=fake_embed)
  return path


def write_config(directory: str, data: str) -> str:
  path = os.path.join(directory, "micro_config.py")
  with open(path, "w", encoding="utf-8") as f:
    f.write(
      MICRO_CONFIG.format(
        text_dim=TEXT_DIM, data=data, cache=os.path.join(directory, "norm_stats"), bounds=MICRO_BOUNDS
      )
    )
  return path


def child_env(jax_cache: str, devices: int | None = None) -> dict[str, str]:
  env = dict(os.environ)
  env.update(
    JAX_PLATFORMS="cpu",
    JAX_COMPILATION_CACHE_DIR=jax_cache,
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests", "data"), env.get("PYTHONPATH", "")]),
  )
  # Halves XLA:CPU compile time of the micro model; the tests need exactness, not speed of code.
  flags = ["--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true"]
  if devices:
    flags.append(f"--xla_force_host_platform_device_count={devices}")
  env["XLA_FLAGS"] = " ".join(flags)
  return env


def run_python(code: str, env: dict[str, str], timeout: float = 300) -> subprocess.CompletedProcess:
  """Runs `code` in a fresh interpreter at the repository root; raises with its output on failure."""
  return run_pythons([(code, env)], timeout)[0]


def run_pythons(jobs, timeout: float = 300) -> list[subprocess.CompletedProcess]:
  """Runs each (code, env) of `jobs` in its own fresh interpreter at the repository root, all at
  once (a run that mostly compiles uses one core, so two at once finish in about the time of one
  on two cores); raises with the output of the first that fails."""
  procs = [
    subprocess.Popen(
      [sys.executable, "-c", textwrap.dedent(code)],
      cwd=ROOT,
      env=env,
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
    )
    for code, env in jobs
  ]
  done = []
  try:
    for proc in procs:
      stdout, stderr = proc.communicate(timeout=timeout)
      done.append(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr))
  finally:
    for proc in procs:
      if proc.poll() is None:
        proc.kill()
        proc.wait()
  for proc in done:
    if proc.returncode != 0:
      raise AssertionError(
        f"child failed (rc {proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
      )
  return done


def train_command(config_path: str, workdir: str, *overrides: str) -> list[str]:
  return [
    sys.executable,
    "-m",
    "vdp_jax.train",
    f"--config={config_path}",
    f"--workdir={workdir}",
    *overrides,
  ]
