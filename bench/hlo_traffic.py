"""Bytes each kernel of a compiled XLA program reads and writes: where a memory-bound step goes.

    python bench/hlo_traffic.py runs/prof/paper_b64_bfloat16/hlo.txt --top=30 --out=traffic.json
    python bench/hlo_traffic.py hlo.txt --bandwidth_gbps=3350      # H100 SXM HBM3 peak

Reads the text of a compiled, scheduled module (``jax.jit(f).lower(...).compile().as_text()``,
which ``bench/train_step.py --profile_dir`` writes as hlo.txt) and, for every instruction of its
ENTRY computation that launches work (fusions, custom calls such as cuDNN convolutions and
cuBLAS GEMMs, scatters, copies), adds the bytes of its operands and of its result. That is the
DRAM traffic the kernel would cause if nothing stayed in cache: an upper-bound model for
streaming kernels, a lower bound for gathers and scatters (which touch rows many times). Free
instructions (parameters, tuples, get-tuple-element, bitcasts, constants) are not counted, nor
the u8/s8 scratch buffers of custom calls. Dividing by the HBM bandwidth gives each kernel's
time floor if it is memory-bound; comparing that with a profile's measured time shows which
kernels run far from the floor.

Why a text parser: GPU profiles with CUDA command buffers (XLA's default) report whole command
buffers, not kernels, and the GPU backend's cost analysis reports no bytes; the compiled HLO
names every kernel with its shapes.

Prints the top kernels and a breakdown by --group patterns (NAME=REGEX on the result shape),
and writes JSON (--out).
"""

from __future__ import annotations

import argparse
import collections
import json
import re
from dataclasses import asdict, dataclass

DTYPE_BYTES = {
  "pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2,
  "s32": 4, "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16,
}  # fmt: skip
FREE_OPS = {"parameter", "tuple", "get-tuple-element", "bitcast", "constant", "after-all", "partition-id"}
_SHAPE = re.compile(r"\b(" + "|".join(DTYPE_BYTES) + r")\[([\d,]*)\]")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_OPCODE = re.compile(r"^(.*?)\s+([a-z][\w\-]*)\((.*)$")


@dataclass
class Kernel:
  name: str
  opcode: str
  kind: str  # fusion kind (kLoop, kInput, kCustom, ...) or ""
  result: str  # result shape text
  read_bytes: int
  write_bytes: int

  @property
  def bytes(self) -> int:
    return self.read_bytes + self.write_bytes


def shape_bytes(text: str, skip_scratch: bool = False) -> int:
  """Bytes of every array shape in ``text`` (a shape or tuple of shapes)."""
  total = 0
  for dtype, dims in _SHAPE.findall(text):
    if skip_scratch and dtype in ("u8", "s8"):
      continue
    n = 1
    for d in dims.split(","):
      if d:
        n *= int(d)
    total += n * DTYPE_BYTES[dtype]
  return total


def _split_top_level(args: str) -> list[str]:
  """Splits an operand list 'a, f(b, c), d' at top-level commas; stops at the closing paren."""
  out, depth, current = [], 0, []
  for ch in args:
    if ch in "([{":
      depth += 1
    elif ch in ")]}":
      if depth == 0:
        break
      depth -= 1
    if ch == "," and depth == 0:
      out.append("".join(current))
      current = []
    else:
      current.append(ch)
  if current:
    out.append("".join(current))
  return [a.strip() for a in out if a.strip()]


def entry_kernels(hlo_text: str) -> list[Kernel]:
  """The work-launching instructions of the ENTRY computation, with their byte counts."""
  start = hlo_text.find("\nENTRY ")
  if start < 0:
    if hlo_text.startswith("ENTRY "):
      start = 0
    else:
      raise ValueError("no ENTRY computation in the HLO text (expected compiled.as_text() output)")
  body = hlo_text[start:].lstrip("\n")
  end = body.find("\n}")
  lines = body[: end if end >= 0 else len(body)].split("\n")[1:]
  result_bytes: dict[str, int] = {}
  kernels = []
  for line in lines:
    m = _INSTR.match(line)
    if not m:
      continue
    name, rest = m.groups()
    om = _OPCODE.match(rest)
    if not om:
      continue
    result, opcode, args = om.groups()
    # Scratch buffers are the u8/s8 tuple members of custom calls (cuDNN/cuBLAS workspaces).
    write = shape_bytes(result, skip_scratch=opcode == "custom-call")
    result_bytes[name] = write
    if opcode in FREE_OPS:
      continue
    operands = [re.match(r"(?:.*\s)?%?([\w.\-]+)$", a) for a in _split_top_level(args)]
    read = sum(result_bytes.get(o.group(1), 0) for o in operands if o)
    kind = re.search(r"\bkind=(\w+)", rest)
    kernels.append(Kernel(name, opcode, kind.group(1) if kind else "", result.strip(), read, write))
  return kernels


def group_of(kernel: Kernel, groups: list[tuple[str, re.Pattern]]) -> str:
  for label, pattern in groups:
    if pattern.search(kernel.result):
      return label
  return "other"


def summarize(kernels: list[Kernel], groups: list[tuple[str, re.Pattern]], bandwidth_gbps: float) -> dict:
  total = sum(k.bytes for k in kernels)
  by_group = collections.defaultdict(lambda: [0, 0])
  for k in kernels:
    g = by_group[group_of(k, groups)]
    g[0] += k.bytes
    g[1] += 1
  ms = lambda b: b / (bandwidth_gbps * 1e9) * 1e3
  return {
    "bandwidth_gbps": bandwidth_gbps,
    "kernels": len(kernels),
    "total_bytes": total,
    "total_floor_ms": ms(total),
    "groups": {
      label: {"bytes": b, "kernels": n, "floor_ms": ms(b)}
      for label, (b, n) in sorted(by_group.items(), key=lambda kv: -kv[1][0])
    },
  }


def parse_groups(items: list[str]) -> list[tuple[str, re.Pattern]]:
  groups = []
  for item in items:
    label, sep, pattern = item.partition("=")
    if not sep or not label:
      raise ValueError(f"--group {item!r}: expected NAME=REGEX")
    groups.append((label, re.compile(pattern)))
  return groups


# The paper configuration's big tensor families (batch 64, 40^3 voxels, N = 200 tokens, 512 head maps).
PAPER_GROUPS = [
  "token_weights=64,64000,200\\]|64,200,40,40,40\\]|64,200,64000\\]",
  "deformable_samples=512,64000|64,2,4,64000|64,64000,4,2,4|64,64000,4,4|524288,|557568,",
  "volume_features=64,64000,|64,40,40,40|64,64,40,40,40",
]


def main(argv=None) -> dict:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("hlo", help="compiled HLO text (hlo.txt of bench/train_step.py --profile_dir)")
  p.add_argument("--top", type=int, default=25)
  p.add_argument("--bandwidth_gbps", type=float, default=3350.0, help="HBM bandwidth (H100 SXM: 3350)")
  p.add_argument(
    "--group",
    action="append",
    default=None,
    help="NAME=REGEX on the result shape (repeatable; default: the paper config's tensor families)",
  )
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  with open(a.hlo) as f:
    kernels = entry_kernels(f.read())
  groups = parse_groups(a.group if a.group is not None else PAPER_GROUPS)
  result = summarize(kernels, groups, a.bandwidth_gbps)
  print(
    f"{a.hlo}: {result['kernels']} kernels, {result['total_bytes'] / 1e9:.1f} GB read + written "
    f"-> {result['total_floor_ms']:.1f} ms at {a.bandwidth_gbps:.0f} GB/s"
  )
  print(f"{'group':<22}{'GB':>9}{'floor ms':>10}{'kernels':>9}")
  for label, g in result["groups"].items():
    print(f"{label:<22}{g['bytes'] / 1e9:>9.2f}{g['floor_ms']:>10.2f}{g['kernels']:>9}")
  top = sorted(kernels, key=lambda k: -k.bytes)[: a.top]
  print(f"\n{'GB':>7}  {'kernel':<36}{'op':<13}{'kind':<8}result")
  for k in top:
    print(f"{k.bytes / 1e9:>7.2f}  {k.name:<36}{k.opcode:<13}{k.kind:<8}{k.result[:90]}")
  result["top"] = [dict(asdict(k), bytes=k.bytes, group=group_of(k, groups)) for k in top]
  if a.out:
    with open(a.out, "w") as f:
      json.dump(result, f, indent=2)
    print(f"wrote {a.out}")
  return result


if __name__ == "__main__":
  main()
