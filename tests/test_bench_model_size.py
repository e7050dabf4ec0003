"""bench/model_size.py: the hand FLOP count agrees with XLA's cost analysis (tiny config)."""

import json
import sys

import scripts

model_size = scripts.load("model_size", "bench")


def test_hand_count_matches_xla_cost_analysis(tmp_path, capsys):
  out = tmp_path / "model_size.json"
  model_size.main(["--size=tiny", "--cameras=2", f"--out={out}"])
  result = json.loads(out.read_text())
  hand = result["hand_forward_gflop_per_sample"]["total"]
  xla = result["xla_forward_gflop_per_sample"]
  assert xla is not None and xla > 0
  # Norms, activations and softmax are not hand-counted; everything else must agree.
  assert abs(hand - xla) / xla < 0.25, (hand, xla)
  assert result["params"]["total"] == sum(v for k, v in result["params"].items() if k != "total")
  assert "token_learner" in capsys.readouterr().out
