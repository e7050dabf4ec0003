"""vdp_jax.paths (one path type for local and object-store paths), vdp_jax.distributed's reading
of the launcher's variables, and launch/multihost.py's per-process commands and environments."""

from __future__ import annotations

import json
import os
import pathlib

import pytest
import scripts
from etils import epath

from vdp_jax import distributed, paths, train

multihost = scripts.load("multihost")


def test_as_path_keeps_uris_and_makes_local_paths_absolute(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  assert os.fspath(paths.as_path("gs://bucket/runs/a")) == "gs://bucket/runs/a"
  assert (
    os.fspath(paths.as_path(epath.Path("gs://bucket/runs/a")) / "checkpoints")
    == "gs://bucket/runs/a/checkpoints"
  )
  assert paths.as_path("runs/a") == epath.Path(tmp_path / "runs" / "a")
  assert paths.as_path(pathlib.Path("runs/a")) == epath.Path(tmp_path / "runs" / "a")
  assert paths.is_uri("s3://b/k") and not paths.is_uri(tmp_path)


@pytest.mark.parametrize("kind", [pathlib.Path, epath.Path])
def test_metrics_writer_and_resume_cleanup_take_path_objects(tmp_path, kind):
  workdir = kind(tmp_path)
  writer = train.MetricWriter(workdir)
  for step in (1, 2, 3):
    writer.scalars(step, {"train/loss": 1.0 / step})
  writer.close()
  train._drop_rows_after(workdir / "metrics.jsonl", 2)  # pylint: disable=protected-access
  rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [1, 2]


def test_explicit_cluster_needs_all_three_variables():
  assert distributed.explicit_cluster({}) == {}
  env = {"VDP_COORDINATOR_ADDRESS": "127.0.0.1:1234", "VDP_NUM_PROCESSES": "2", "VDP_PROCESS_ID": "1"}
  assert distributed.explicit_cluster(env) == {
    "coordinator_address": "127.0.0.1:1234",
    "num_processes": 2,
    "process_id": 1,
  }
  with pytest.raises(ValueError, match="VDP_NUM_PROCESSES, VDP_PROCESS_ID"):
    distributed.explicit_cluster({"VDP_COORDINATOR_ADDRESS": "h:1"})
  with pytest.raises(ValueError, match=r"VDP_PROCESS_ID=2 is not in \[0, VDP_NUM_PROCESSES=2\)"):
    distributed.explicit_cluster({**env, "VDP_PROCESS_ID": "2"})


def test_launcher_adds_the_distributed_flag_once_and_sets_each_process_place():
  command = ["python", "-m", "vdp_jax.train", "--workdir=w"]
  assert multihost.task_command(command) == command + ["--config.distributed=True"]
  assert multihost.task_command(command + ["--config.distributed=True"]) == command + [
    "--config.distributed=True"
  ]
  env = multihost.process_env(
    {"XLA_FLAGS": "--xla_foo=1 --xla_force_host_platform_device_count=8"}, 1, 2, 4321, 2, "none"
  )
  assert env["VDP_COORDINATOR_ADDRESS"] == "127.0.0.1:4321" and env["VDP_PROCESS_ID"] == "1"
  assert env["XLA_FLAGS"] == "--xla_foo=1 --xla_force_host_platform_device_count=2"
  slurm = multihost.process_env({}, 0, 2, 4321, 2, "slurm")
  assert "VDP_COORDINATOR_ADDRESS" not in slurm
  assert (slurm["SLURM_PROCID"], slurm["SLURM_NTASKS"], slurm["JAX_COORDINATOR_PORT"]) == ("0", "2", "4321")
  assert slurm["JAX_LOCAL_DEVICE_IDS"] == "0,1"
  assert (
    multihost.describe_exit(-9) == "was killed by SIGKILL"
    and multihost.describe_exit(3) == "exited with status 3"
  )
