"""launch/gpu/: the instruction-embedding table used to collect on hosts without the text encoder, and
train_for_eval.sh (train a compare plan on a GPU host, bring the runs back for evaluation)."""

import importlib.util
import json
import pathlib

import numpy as np
import pytest

from vdp_jax import envs

GPU_DIR = pathlib.Path(__file__).resolve().parents[1] / "launch" / "gpu"


def load_collector():
  spec = importlib.util.spec_from_file_location(
    "collect_with_embeddings", GPU_DIR / "collect_with_embeddings.py"
  )
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_committed_table_covers_every_task_instruction():
  table = json.loads((GPU_DIR / "instruction_embeddings.json").read_text())
  assert set(envs.INSTRUCTIONS.values()) == set(table)
  for vector in table.values():
    assert len(vector) == 384 and np.isfinite(vector).all() and np.linalg.norm(vector) > 0.1


def test_table_embed_fn_looks_up_and_names_a_missing_instruction(tmp_path):
  path = tmp_path / "emb.json"
  path.write_text(json.dumps({"a": [1.0, 2.0], "b": [3.0, 4.0]}))
  embed = load_collector().table_embed_fn(str(path))
  np.testing.assert_array_equal(embed(["b", "a"]), np.array([[3, 4], [1, 2]], np.float32))
  with pytest.raises(KeyError, match="'c'"):
    embed(["a", "c"])


def test_train_for_eval_runs_every_shard_and_packs_the_exports_in_parts(tmp_path):
  """launch/gpu/train_for_eval.sh: one `--stage=train --shard=k/n` process per run of the plan, the
  plan's datasets copied in first, and the exports back as parts that reassemble into them."""
  import os
  import subprocess
  import tarfile

  fake = tmp_path / "fake_python"
  # Stands in for `python3 launch/compare.py ...`: counts 3 runs; a train shard writes its export.
  fake.write_text(
    "#!/usr/bin/env bash\n"
    'args="$*"\n'
    'case "$args" in *--mode=count*) echo 3; exit 0;; esac\n'
    'shard=$(echo "$args" | sed -E "s/.*--shard=([0-9]+)\\/.*/\\1/")\n'
    'export=$(echo "$args" | sed -E "s/.*--export_to=([^ ]+).*/\\1/")\n'
    'test -d "$W/data/ds" || exit 3\n'
    'mkdir -p "$export/runs/m/t/seed$shard/checkpoints"\n'
    'head -c 1100000 /dev/urandom > "$export/runs/m/t/seed$shard/checkpoints/weights"\n'
    'echo "[1/1] m / t / seed $shard: pending"; echo "  exported to $export/runs/m/t/seed$shard"\n'
    'echo "$args" > "$W/args$shard"\n'
  )
  fake.chmod(0o755)
  (tmp_path / "data" / "ds").mkdir(parents=True)
  env = {
    **os.environ,
    "PY": str(fake),
    "DATA": str(tmp_path / "data"),
    "W": str(tmp_path / "w"),
    "OUT": str(tmp_path / "out"),
    "METHODS": "volumedp,dit_block_policy",
    "ARGS": "--backend=maniskill --tasks=poke_cube --steps=3",
    "PART_MB": "1",
  }
  done = subprocess.run(
    ["bash", str(GPU_DIR / "train_for_eval.sh")], env=env, cwd=GPU_DIR.parents[1], capture_output=True, text=True
  )
  assert done.returncode == 0, done.stderr
  for k in range(3):
    argv = (tmp_path / "w" / f"args{k}").read_text().split()
    assert argv[:2] == ["launch/compare.py", f"--workdir={tmp_path / 'w'}"]
    assert {"--backend=maniskill", "--tasks=poke_cube", "--steps=3", "--methods=volumedp,dit_block_policy",
            "--stage=train", f"--shard={k}/3", f"--export_to={tmp_path / 'w' / 'export'}"} <= set(argv)
  parts = sorted((tmp_path / "out").glob("export.tgz.part-*"))
  assert len(parts) >= 4 and all(p.stat().st_size <= 2**20 for p in parts)
  (tmp_path / "whole.tgz").write_bytes(b"".join(p.read_bytes() for p in parts))
  with tarfile.open(tmp_path / "whole.tgz") as tar:
    names = {n.lstrip("./") for n in tar.getnames()}
  assert {f"runs/m/t/seed{k}/checkpoints/weights" for k in range(3)} <= names
  log = (tmp_path / "out" / "log.txt").read_text()
  assert "training 3 runs" in log and log.count("exported to") == 3
