"""bench/sampling.py and bench/inference.py run end to end on CPU at their smallest sizes.

The scripts' own checks run too: every sampling formulation must agree with the float32
reference (main() exits otherwise) and the inference split must reproduce the chunk.
"""

import json
import math
import sys

import scripts

inference = scripts.load("inference", "bench")
sampling_bench = scripts.load("sampling", "bench")


def _finite_positive(row, keys):
  for key in keys:
    assert math.isfinite(row[key]) and row[key] > 0, (key, row)


def test_sampling_bench_small(tmp_path, capsys):
  # Every formulation, both modes, on the raw sampler in float32; then the bfloat16 path (a float32
  # check plus the timed bf16 run) and the attention level with two formulations: a subset of the
  # full matrix, which compiles 20+ programs, to keep the test's time small.
  out = tmp_path / "sampler.json"
  sampling_bench.main(["--sizes=small", "--iters=1", "--levels=sampler", f"--out={out}"])
  result = json.loads(out.read_text())
  assert result["measured_hbm_gbps"] > 0 and result["peak_source"] == "measured"
  assert result["shapes"]["samples"] == 2 * 2 * 2 * 6**3 * 2 and result["mismatches"] == []
  rows = result["rows"]
  assert {(r["mode"], r["formulation"]) for r in rows} == {
    (mode, name)
    for mode in ("fwd", "fwd+bwd")
    for name in sampling_bench.FORMULATIONS
    if name not in ("fused", "pallas")
  }  # the fused op and its Pallas kernels have no sampler-level form
  for row in rows:
    assert row["agrees"] and "error" not in row, row
    _finite_positive(row, ["time_ms", "bytes", "min_hbm_bytes", "gbps", "fraction_of_peak", "compile_s"])
    assert row["max_rel_err"] == row["float32_max_rel_err"] < 1e-4

  out = tmp_path / "bf16.json"
  small_fwd_bwd = ["--sizes=small", "--iters=1", "--modes=fwd+bwd", "--formulations=current,stacked"]
  sampling_bench.main(small_fwd_bwd + ["--levels=sampler", "--dtype=bfloat16", f"--out={out}"])
  rows = {r["formulation"]: r for r in json.loads(out.read_text())["rows"]}
  for row in rows.values():
    assert row["agrees"] and row["float32_max_rel_err"] < 1e-4, row
    _finite_positive(row, ["time_ms", "gbps", "min_hbm_gbps"])
  # bf16 maps: the stacked custom VJP accumulates the feature gradient in float32, so its error is
  # bf16 rounding; the autodiff scatter-add of `current` sums in bf16 (several times larger).
  assert rows["stacked"]["max_rel_err"] < 2**-7
  assert rows["current"]["max_rel_err"] < 0.05

  # The attention level swaps the sampler inside volume.multiview_deformable_attention.
  out = tmp_path / "attention.json"
  sampling_bench.main(
    small_fwd_bwd[:-1] + ["--formulations=current,stacked,fused,pallas", "--levels=attention", f"--out={out}"]
  )
  rows = json.loads(out.read_text())["rows"]
  assert [(r["level"], r["formulation"]) for r in rows] == [
    ("attention", "current"),
    ("attention", "stacked"),
    ("attention", "fused"),
    ("attention", "pallas"),
  ]
  for row in rows:
    assert row["agrees"] and row["max_rel_err"] < 1e-4, row
    _finite_positive(row, ["time_ms", "gbps", "min_hbm_gbps"])
  assert "measured HBM GB/s" in capsys.readouterr().out


def test_bytes_model_paper_sizes():
  # The module docstring's figures (float32 features, paper sizes).
  shapes = dict(
    batch=64, views=2, h=32, w=32, channels=32, heads=4, head_dim=8, points=4, voxels=64000, maps=512
  )
  shapes["samples"] = 512 * 64000 * 4
  sampler = sampling_bench.bytes_model("sampler", shapes, 4)
  assert round(sampler["fwd"] / 1e9, 1) == 22.0 and round((sampler["fwd"] + sampler["bwd"]) / 1e9, 1) == 61.9
  attention = sampling_bench.bytes_model("attention", shapes, 4)
  assert round(attention["fwd"] / 1e9, 1) == 18.2
  # Corner reads: 4 corners x samples x 8 channels x 4 bytes, the bulk of every pass.
  assert attention["fwd"] - attention["fwd_min_hbm"] == 4 * shapes["samples"] * 8 * 4


def test_inference_bench_tiny(tmp_path):
  out = tmp_path / "inference.json"
  inference.main(
    ["--size=tiny", "--dtype=float32", "--batch=2", "--samplers=ddim:2", "--iters=1", f"--out={out}"]
  )
  result = json.loads(out.read_text())
  assert result["config"]["grid_shape"] == [6, 6, 6] and result["iters"] == 1
  (row,) = result["rows"]
  assert (row["dtype"], row["batch"], row["sampler"], row["num_steps"]) == ("float32", 2, "ddim", 2)
  _finite_positive(
    row,
    [
      "chunk_ms",
      "chunks_per_s",
      "encoder_ms",
      "loop_ms",
      "loop_ms_per_step",
      "compile_s",
      "encoder_fraction",
    ],
  )
  assert row["encoder_fraction"] < 1
  assert math.isclose(row["chunks_per_s"], 2 / (row["chunk_ms"] * 1e-3))
  # The split programs compute the chunk the policy returns.
  assert row["split_max_abs_diff"] < 1e-5
