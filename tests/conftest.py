"""Test configuration: CPU only, float32 by default, deterministic.

Tests that need several devices run in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=8 (the flag must be set before jax starts).
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# MuJoCo picks its OpenGL backend when `mujoco` is first imported (glfw when MUJOCO_GL is unset),
# and any test module may import it first (vdp_jax.envs does); a glfw context on a machine with no
# display aborts the process inside mujoco.Renderer instead of raising, so choose EGL up front.
os.environ.setdefault("MUJOCO_GL", "egl")
# XLA:CPU at backend optimisation level 0 compiles these tests' programs about twice as fast and
# runs them a little slower; compiles dominate this suite (most programs run once or twice), so
# the whole suite is faster. A long-running loop (test_policy's overfitting) compiles with
# `.lower(...).compile({"xla_backend_optimization_level": 3, ...})`, which overrides these flags
# for that one program. A user's own XLA_FLAGS are kept.
os.environ.setdefault(
  "XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
)


# Files that run for minutes, longest first. With `-n 2 --dist loadfile` the workers take files in
# collection order, so starting these first leaves the short files to fill in at the end instead of
# one long file running alone on one core while the other core idles.
LONG_FILES = (
  "test_eval.py",
  "test_envs.py",
  "test_multi_device.py",
  "test_checkpoint.py",
  "test_multi_process.py",
  "test_maniskill_client.py",
  "test_large_batch.py",
  "test_policy.py",
  "test_ablations.py",
  "test_libero_command.py",
  "test_train.py",
  "test_token_pooling.py",
  "test_libero_client.py",
)


def pytest_collection_modifyitems(session, config, items):
  rank = {name: i for i, name in enumerate(LONG_FILES)}
  items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable: the rest keep their order
