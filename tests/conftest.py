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
