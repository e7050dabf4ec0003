"""Test configuration: CPU only, float32 by default, deterministic.

Tests that need several devices run in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=8 (the flag must be set before jax starts).
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
