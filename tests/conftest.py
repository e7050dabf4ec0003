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
