"""vdp_jax.eval.stats: intervals, tests and paired counts against values computed by hand.

The sign test, the method x task aggregate, the paired comparisons and the stage funnel are
counted by hand in test_compare; the dose and instruction summaries in test_robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vdp_jax.eval import stats


def test_wilson_interval_by_hand():
  # 8 of 10, z = 1.96: centre (0.8 + 0.19208) / 1.38416 = 0.71675, half 0.22657.
  low, high = stats.wilson_interval(8, 10)
  assert (low, high) == pytest.approx((0.4902, 0.9433), abs=1e-4)
  # No success: the lower end is 0, the upper z^2 / (n + z^2) = 3.8416 / 23.8416.
  assert stats.wilson_interval(0, 20) == pytest.approx((0.0, 3.8416 / 23.8416))
  assert stats.wilson_interval(0, 0) == (0.0, 1.0)


def test_permutation_p_of_three_values_by_hand():
  # Pooled {1, 2, 3}, one value labelled "larger": the observed 3 against {1, 2} is the largest
  # of the three equally likely labellings' mean gaps (1.5, 0, -1.5): p = 1/3.
  p = stats.permutation_p_larger(np.array([3.0]), np.array([1.0, 2.0]))
  assert p == pytest.approx(1 / 3, abs=0.015)
  assert stats.permutation_p_larger(np.array([]), np.array([1.0])) is None
  assert stats.permutation_p_larger(np.array([3.0]), np.array([1.0, 2.0])) == p  # a fixed rng


def test_pair_counts_and_mean_and_std():
  T, F = True, False
  assert stats.pair_counts([T, T, F, F], [T, F, T, F]) == [1, 1, 1, 1]  # only ref, only method, both, neither
  assert stats.pair_counts([T, F], [F, F], (1, 0, 0, 0)) == [2, 0, 0, 1]
  fields = stats.paired_fields([2, 5, 1, 1])
  assert fields == {"only_reference": 2, "only_method": 5, "both": 1, "neither": 1, "p": fields["p"]}
  assert fields["p"] == pytest.approx(2 * (1 + 7 + 21) / 2**7)
  assert stats.mean_and_std([]) == (None, None) and stats.mean_and_std([0.5]) == (0.5, None)
  mean, std = stats.mean_and_std([0.5, 0.25])
  assert mean == pytest.approx(0.375) and std == pytest.approx(math.sqrt(0.03125))


def _record(seed, level, outcomes, status="done"):
  return {
    "method": "m",
    "task": "t",
    "seed": seed,
    "level": level,
    "status": status,
    "success_rate": sum(outcomes) / len(outcomes),
    "episode_success": outcomes,
  }


def test_level_summary_pairs_each_level_with_nominal_by_hand():
  T, F = True, False
  records = [
    _record(0, "nominal", [T, T, F]),
    _record(0, "shift", [T, F, T]),  # lost episode 1, gained episode 2, both episode 0
    _record(1, "nominal", [T, F, F]),
    _record(1, "shift", [F, F, F]),  # lost episode 0
    _record(2, "shift", [T, T, T], status="failed"),
  ]
  summary = stats.level_summary(records, ["m"], ["t"], ["nominal", "shift"])
  row = summary["cells"]["t"]["m"]
  assert summary["seeds"] == [0, 1, 2]
  assert row["nominal"]["mean"] == pytest.approx(0.5) and row["shift"]["mean"] == pytest.approx(1 / 3)
  assert row["shift"]["failed"] == 1 and row["perturbed_mean"] == pytest.approx(1 / 3)
  # Pooled: lost 2, gained 1, both 1, neither 2; kept (1 + 1) / (1 + 2) of the nominal successes.
  assert row["shift"]["paired"] == {
    "lost": 2,
    "gained": 1,
    "both": 1,
    "neither": 2,
    "p": 1.0,
    "retained": pytest.approx(2 / 3),
  }


def test_better_by_wilson_needs_intervals_apart():
  # The run: 4/64 (Wilson [2.5%, 15.0%]) against random's 0/64 ([0, 5.7%]) overlap.
  verdict = stats.better_by_wilson(4, 64, 0, 64)
  assert not verdict["better"]
  assert verdict["interval"] == pytest.approx([0.0245, 0.1500], abs=5e-4)
  assert verdict["baseline_interval"] == pytest.approx([0.0, 3.8416 / 67.8416])
  assert "4/64 (6.2%" in verdict["message"] and "0/64 (0.0%" in verdict["message"]
  assert "overlap" in verdict["message"]
  # 8/64: centre (0.125 + 0.0300) / 1.0600 = 0.1462, half 1.96 * 0.04408 / 1.0600 = 0.0815, so the
  # lower end 0.0647 is above random's upper end 3.8416 / 67.8416 = 0.0566: apart.
  apart = stats.better_by_wilson(8, 64, 0, 64)
  assert apart["better"] and apart["interval"][0] == pytest.approx(0.0647, abs=5e-4)
  assert not stats.better_by_wilson(7, 64, 0, 64)["better"]  # lower end 0.0540 < 0.0566
  assert not stats.better_by_wilson(30, 64, 30, 64)["better"]
  assert not stats.better_by_wilson(0, 0, 0, 64)["better"]
  with pytest.raises(ValueError, match="policy successes must be in"):
    stats.better_by_wilson(65, 64, 0, 64)
