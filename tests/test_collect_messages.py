"""``vdp_jax.collect`` into an existing --dst: exit 2 with one line naming the flag, before any
rollout; and the line saying which staging directories of a killed earlier run it removed."""

import os
import subprocess
import sys
import types

import pytest

from vdp_jax import collect
from vdp_jax.data import rlds

from data_fixtures import fake_embed, make_episode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_existing_dst_names_the_overwrite_flag(tmp_path, capsys, monkeypatch):
  (tmp_path / "demos").mkdir()
  monkeypatch.setattr(collect.envs, "make", lambda *a, **k: pytest.fail("an env was built"))
  with pytest.raises(SystemExit) as exit_info:
    collect.main([f"--dst={tmp_path / 'demos'}", "--episodes=2"])
  assert exit_info.value.code == 2
  assert capsys.readouterr().err == (
    f"vdp_jax.collect: bad command line: --dst {tmp_path / 'demos'} exists; pass --overwrite to replace it\n"
  )


def test_python_m_existing_dst_exits_2_with_one_line(tmp_path):
  (tmp_path / "demos").mkdir()
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  proc = subprocess.run(
    [sys.executable, "-m", "vdp_jax.collect", f"--dst={tmp_path / 'demos'}", "--episodes=2"],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert proc.returncode == 2, proc.stderr[-2000:]
  assert proc.stderr.strip().splitlines() == [
    f"vdp_jax.collect: bad command line: --dst {tmp_path / 'demos'} exists; pass --overwrite to replace it"
  ]
  assert "overwrite=True" not in proc.stderr


def test_collect_removes_a_killed_runs_staging_directory(tmp_path, capsys, monkeypatch):
  """The scripted expert and text encoder are stood in for (MJX compiles are slow on CPU); the
  writer and its cleanup are the real code."""
  stale = tmp_path / ".demos.incomplete-0badc0de"
  stale.mkdir()
  (stale / "shard-00000.partial").write_bytes(b"\0" * 64)
  (tmp_path / ".demos.writer-0badc0de.lock").touch()  # free: its writer was SIGKILLed
  env = types.SimpleNamespace(instruction="poke the cube")
  monkeypatch.setattr(collect.envs, "make", lambda *a, **k: env)
  monkeypatch.setattr(collect, "collect", lambda *a, **k: iter([make_episode(seed=0), make_episode(seed=1)]))
  monkeypatch.setattr(rlds, "default_embed_fn", lambda: fake_embed)
  collect.main([f"--dst={tmp_path / 'demos'}", "--episodes=2"])
  out = capsys.readouterr().out.splitlines()
  assert out[0] == (
    f"{tmp_path / 'demos'}: removed 1 staging directory left by a writer that stopped "
    "(.demos.incomplete-0badc0de)"
  )
  assert sorted(os.listdir(tmp_path)) == ["demos"] and len(rlds.RLDSDataset(tmp_path / "demos")) == 2


def test_reuse_keeps_a_collection_made_with_the_same_arguments(tmp_path, capsys, monkeypatch):
  """--reuse: the same arguments keep the dataset without a rollout; other ones are an error naming
  what differs, or with --overwrite a new collection."""
  env = types.SimpleNamespace(instruction="poke the cube")
  monkeypatch.setattr(collect.envs, "make", lambda *a, **k: env)
  monkeypatch.setattr(collect, "collect", lambda *a, **k: iter([make_episode(seed=0), make_episode(seed=1)]))
  monkeypatch.setattr(rlds, "default_embed_fn", lambda: fake_embed)
  dst = tmp_path / "demos"
  first = collect.main([f"--dst={dst}", "--episodes=2", "--reuse"])  # nothing there yet: collects
  assert first["reused"] is False
  stored = collect.stored_collect_arguments(str(dst))
  assert stored["episodes"] == 2 and stored["image_size"] == 96 and stored["task"] == "poke_cube"
  capsys.readouterr()

  monkeypatch.setattr(collect, "collect", lambda *a, **k: pytest.fail("collected again"))
  again = collect.main([f"--dst={dst}", "--episodes=2", "--reuse"])
  assert again["reused"] is True
  assert capsys.readouterr().out.startswith(f"{dst}: reusing the demonstrations collected there")

  with pytest.raises(SystemExit) as exit_info:
    collect.main([f"--dst={dst}", "--episodes=2", "--image_size=64", "--reuse"])
  assert exit_info.value.code == 2
  assert capsys.readouterr().err.strip() == (
    f"vdp_jax.collect: bad command line: --dst {dst} was collected otherwise (image_size 96 there, "
    "64 now); pass --overwrite to replace it"
  )
  monkeypatch.setattr(collect, "collect", lambda *a, **k: iter([make_episode(seed=2), make_episode(seed=3)]))
  redone = collect.main([f"--dst={dst}", "--episodes=2", "--image_size=64", "--reuse", "--overwrite"])
  assert redone["reused"] is False and collect.stored_collect_arguments(str(dst))["image_size"] == 64
  assert "collected otherwise (image_size 96 there, 64 now); collecting again" in capsys.readouterr().out
