"""ManiSkill3 (SAPIEN) demonstrations and closed-loop rollouts against a vdp_jax policy server."""
