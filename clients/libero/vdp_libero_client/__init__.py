"""robosuite / LIBERO rollouts against a vdp_jax policy server (openpi-client's protocol)."""
