"""bench/conv3d.py end to end on a small shape: both formulations timed, the JSON written."""

import json

import scripts

conv3d = scripts.load("conv3d", "bench")


def test_both_convolutions_are_timed(tmp_path, capsys):
  out = tmp_path / "conv3d.json"
  conv3d.main(["--batch=2", "--grid=4", "--cin=4", "--cout=3", "--iters=1", "--repeats=1", f"--out={out}"])
  rows = json.loads(out.read_text())
  assert [r["conv"] for r in rows] == ["native", "stacked2d"]
  assert all(r["fwd_ms"] > 0 and r["fwd_bwd_ms"] > 0 and r["shape"] == [2, 4, 4, 4, 4] for r in rows)
  assert "stacked2d" in capsys.readouterr().out
