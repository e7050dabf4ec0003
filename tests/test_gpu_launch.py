"""launch/gpu/: the instruction-embedding table used to collect on hosts without the text encoder."""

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
