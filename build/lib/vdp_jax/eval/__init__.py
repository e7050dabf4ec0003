"""Batched closed-loop evaluation in the MJX tasks (see ``rollout``), its statistics (``stats``),
artifacts, tables and figures (``report``), and the evaluator used during training
(``training_eval``).

The rollout names below are resolved on first use, so that the statistics and tables import
without the simulator (``rollout`` imports the MJX environments).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
  "EvalConfig": "rollout",
  "ExpertPolicy": "rollout",
  "FixedSampler": "rollout",
  "PolicyOutputError": "rollout",
  "RandomPolicy": "rollout",
  "make_evaluator": "rollout",
  "policy_observation": "rollout",
  "summarize": "rollout",
  "wilson_interval": "stats",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
  if name not in _EXPORTS:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
