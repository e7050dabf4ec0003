"""Batched closed-loop evaluation in the MJX tasks (see ``rollout``) and its artifacts."""

from vdp_jax.eval.rollout import (
  EvalConfig,
  ExpertPolicy,
  FixedSampler,
  PolicyOutputError,
  RandomPolicy,
  make_evaluator,
  policy_observation,
  summarize,
  wilson_interval,
)

__all__ = [
  "EvalConfig",
  "ExpertPolicy",
  "FixedSampler",
  "PolicyOutputError",
  "RandomPolicy",
  "make_evaluator",
  "policy_observation",
  "summarize",
  "wilson_interval",
]
