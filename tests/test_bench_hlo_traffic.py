"""bench/hlo_traffic.py: per-kernel bytes of a compiled program, checked on hand-counted programs."""

import json
import sys

import jax
import jax.numpy as jnp
import pytest

import scripts
hlo_traffic = scripts.load("hlo_traffic", "bench")


def test_elementwise_kernel_reads_and_writes_its_arrays():
  # sin(x) * 2 + 1 on f32[1000]: one fused kernel, 4000 bytes in and 4000 out.
  text = jax.jit(lambda x: jnp.sin(x) * 2 + 1).lower(jnp.zeros((1000,), jnp.float32)).compile().as_text()
  kernels = hlo_traffic.entry_kernels(text)
  assert [(k.read_bytes, k.write_bytes) for k in kernels] == [(4000, 4000)]


def test_scratch_and_free_ops_are_not_counted():
  text = """HloModule m

ENTRY %main (p: f32[8,16], q: bf16[4]) -> (f32[8,16], f32[8,16]) {
  %p = f32[8,16]{1,0} parameter(0)
  %q = bf16[4]{0} parameter(1)
  %cc = (f32[8,16]{1,0}, s8[4096]{0}) custom-call(%p, %q), custom_call_target="__cublas$gemm"
  %g = f32[8,16]{1,0} get-tuple-element(%cc), index=0
  %b = f32[128]{0} bitcast(%g)
  %f = f32[8,16]{1,0} fusion(%g, %b), kind=kLoop, calls=%fc
  ROOT %t = (f32[8,16]{1,0}, f32[8,16]{1,0}) tuple(%f, %g)
}
"""
  kernels = {k.name: k for k in hlo_traffic.entry_kernels(text)}
  assert set(kernels) == {"cc", "f"}
  assert (kernels["cc"].read_bytes, kernels["cc"].write_bytes) == (512 + 8, 512)  # no s8 workspace
  assert (kernels["f"].read_bytes, kernels["f"].write_bytes, kernels["f"].kind) == (1024, 512, "kLoop")


def test_main_prints_groups_and_writes_json(tmp_path, capsys):
  fn = jax.jit(lambda x, y: (x * 3.0, jnp.sum(y, axis=0)))
  hlo = tmp_path / "hlo.txt"
  hlo.write_text(
    fn.lower(jnp.zeros((256, 64), jnp.float32), jnp.zeros((32, 8), jnp.float32)).compile().as_text()
  )
  out = tmp_path / "traffic.json"
  result = hlo_traffic.main([str(hlo), "--group", "big=256,64", "--bandwidth_gbps=100", f"--out={out}"])
  assert json.loads(out.read_text())["total_bytes"] == result["total_bytes"]
  assert result["groups"]["big"]["bytes"] == 2 * 256 * 64 * 4
  assert result["groups"]["big"]["floor_ms"] == pytest.approx(2 * 256 * 64 * 4 / 100e9 * 1e3)
  assert "big" in capsys.readouterr().out
  with pytest.raises(ValueError, match="expected NAME=REGEX"):
    hlo_traffic.parse_groups(["nolabel"])
  with pytest.raises(ValueError, match="no ENTRY computation"):
    hlo_traffic.entry_kernels("HloModule m\n")
