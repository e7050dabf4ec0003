"""launch/sweep.py and vdp_jax.experiments.sweep: grid expansion, learning-rate scaling, cluster
commands, local runs, summary."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import scripts
import pytest
import test_train_utils as tu

from vdp_jax.eval import report
from vdp_jax.experiments import sweep

sweep_cli = scripts.load("sweep")


def test_grid_is_the_cartesian_product_in_order():
  axes = sweep.parse_sweep(["batch_size=[64, 256]", "config.optim.lr=[1e-4, 3e-4, 1e-3]"])
  assert axes == [("batch_size", [64, 256]), ("optim.lr", [1e-4, 3e-4, 1e-3])]
  points = sweep.grid(axes)
  assert len(points) == 6 and points[0] == {"batch_size": 64, "optim.lr": 1e-4}
  assert points[-1] == {"batch_size": 256, "optim.lr": 1e-3}
  assert sweep.grid([]) == [{}]


@pytest.mark.parametrize("spec", ["batch_size", "batch_size=64", "batch_size=[]", "bad key=[1]", "x=[1,"])
def test_bad_sweep_specs_are_named(spec):
  with pytest.raises(ValueError, match="--sweep"):
    sweep.parse_sweep([spec])


def test_lr_scaling_rules_and_commands():
  axes = sweep.parse_sweep(["batch_size=[64,256,1024,4096]"])
  runs = sweep.build_runs(
    "configs/libero.py:spatial", "/runs/bs", axes, {"total_steps": 10}, "sqrt", 1e-4, 64
  )
  lrs = [r["overrides"]["optim.lr"] for r in runs]
  assert lrs == pytest.approx([1e-4, 2e-4, 4e-4, 8e-4])
  linear = sweep.build_runs("c.py:x", "/r", axes, {}, "linear", 1e-4, 64)
  assert [r["overrides"]["optim.lr"] for r in linear] == pytest.approx([1e-4, 4e-4, 16e-4, 64e-4])
  # A swept learning rate is never rescaled.
  both = sweep.build_runs(
    "c.py:x", "/r", sweep.parse_sweep(["batch_size=[128]", "optim.lr=[0.5]"]), {}, "sqrt", 1e-4, 64
  )
  assert both[0]["overrides"]["optim.lr"] == 0.5
  assert runs[1]["workdir"] == "/runs/bs/batch_size=256"
  assert "--config.batch_size=256" in runs[1]["argv"] and "--config.total_steps=10" in runs[1]["argv"]
  tuples = sweep.build_runs(
    "c.py:x", "/r", sweep.parse_sweep(["data.paths=[('a', 'b')]"]), {}, "none", None, None
  )
  assert "--config.data.paths=('a', 'b')" in tuples[0]["argv"]


def test_print_mode_writes_cluster_commands(capsys):
  code = sweep_cli.main(
    [
      "--config=configs/mjx.py:poke_cube",
      "--workdir=/runs/s",
      "--sweep=seed=[0,1]",
      "--mode=print",
      "--launcher=sbatch launch/slurm.sbatch",
    ]
  )
  lines = capsys.readouterr().out.strip().splitlines()
  assert code == 0 and len(lines) == 2
  assert lines[0].startswith(
    "sbatch launch/slurm.sbatch python -m vdp_jax.train --config=configs/mjx.py:poke_cube"
  )
  assert "--workdir=/runs/s/seed=1" in lines[1] and "--config.seed=1" in lines[1]


@pytest.mark.parametrize("path_type", ["str", "pathlib", "epath"])
def test_summary_table_reads_last_metrics(tmp_path, path_type):
  import pathlib  # pylint: disable=import-outside-toplevel

  from etils import epath  # pylint: disable=import-outside-toplevel

  for name, loss in (("a", 0.5), ("b", 0.25)):
    os.makedirs(tmp_path / name)
    with open(tmp_path / name / "metrics.jsonl", "w") as f:
      f.write(json.dumps({"step": 5, "train/loss": 1.0}) + "\n")
      f.write(json.dumps({"step": 10, "train/loss": loss, "eval/poke_cube/success_rate": 0.75}) + "\n")
      f.write('{"step": 11, "train/lo')  # a line cut by a killed run is ignored
  os.makedirs(tmp_path / "empty")
  workdir = {"str": str, "pathlib": pathlib.Path, "epath": epath.Path}[path_type](tmp_path)
  table = report.sweep_table(sweep.summary_rows(workdir))
  lines = table.splitlines()
  assert lines[0] == "| run | status | step | train/loss | eval/poke_cube/success_rate |"
  assert lines[2] == "| a | done | 10 | 0.5 | 0.75 |" and lines[3] == "| b | done | 10 | 0.25 | 0.75 |"
  assert lines[4] == "| empty | no metrics | - | - | - |"


def test_local_sweep_runs_each_point_and_summarises(tmp_path_factory, tmp_path):
  base = tmp_path_factory.getbasetemp()
  data = tu.write_dataset(str(base))
  config = tu.write_config(str(base), data)
  env = tu.child_env(str(base / "jax_cache"))
  proc = subprocess.run(
    [
      sys.executable,
      os.path.join(tu.ROOT, "launch", "sweep.py"),
      f"--config={config}",
      f"--workdir={tmp_path}",
      "--sweep=seed=[1]",
      "--set=log_every=2",
      "--stop_at_step=1",
    ],
    cwd=tu.ROOT,
    env=env,
    capture_output=True,
    check=False,
    text=True,
    timeout=400,
  )
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  rows = json.loads((tmp_path / "summary.json").read_text())
  assert [r["name"] for r in rows] == ["seed=1"]
  assert rows[0]["status"] == "done" and rows[0]["step"] == 1 and rows[0]["train/loss"] > 0
  assert rows[0]["overrides"] == {"log_every": 2, "seed": 1}
  assert "| seed=1 | done | 1 |" in proc.stdout
  # Each run went through `python -m vdp_jax.train`: config saved, --stop_at_step honoured
  # with a checkpoint, the schedule still spanning total_steps.
  saved = json.loads((tmp_path / "seed=1" / "config.json").read_text())
  assert saved["seed"] == 1 and saved["log_every"] == 2 and saved["total_steps"] == 4
  assert os.listdir(tmp_path / "seed=1" / "checkpoints") == ["1"]
  log = (tmp_path / "seed=1" / "train.log").read_text().splitlines()
  final = json.loads([line for line in log if line.startswith('{"step"')][-1])
  assert final["step"] == 1 and final["stopped"] == "done"


def test_string_overrides_are_passed_bare():
  """config_flags keeps quotes of a str field: --config.eval.sampler='ddpm' would set "'ddpm'"."""
  runs = sweep.build_runs(
    "configs/mjx.py:poke_cube",
    "/tmp/w",
    [("eval.sampler", ["ddpm"])],
    {"data.paths": ("a",)},
    "none",
    None,
    None,
  )
  argv = runs[0]["argv"]
  assert "--config.eval.sampler=ddpm" in argv and "--config.data.paths=('a',)" in argv


def test_slurm_mode_writes_a_job_array_whose_task_index_picks_the_run(tmp_path):
  workdir = tmp_path / "sweep"
  code = sweep_cli.main(
    [
      "--config=configs/mjx.py:poke_cube",
      f"--workdir={workdir}",
      "--sweep=seed=[0,1,2]",
      "--mode=slurm",
      "--sbatch=nodes=2",
      "--sbatch=exclusive",
      "--max_parallel=2",
    ]
  )
  assert code == 0
  script = (workdir / "sweep.sbatch").read_text()
  assert "#SBATCH --array=0-2%2" in script and "#SBATCH --nodes=2" in script
  assert "#SBATCH --exclusive\n" in script and f"#SBATCH --output={workdir}/slurm-%A_%a.out" in script
  # The array task runs with SLURM's variables; srun stands in as a script that prints its argv.
  fake = tmp_path / "bin"
  fake.mkdir()
  (fake / "srun").write_text('#!/usr/bin/env bash\nprintf "%s\\n" "$@"\n')
  (fake / "srun").chmod(0o755)
  env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}
  for task in range(3):
    proc = subprocess.run(
      ["bash", str(workdir / "sweep.sbatch")],
      env={**env, "SLURM_ARRAY_TASK_ID": str(task)},
      capture_output=True,
      text=True,
      check=False,
    )
    assert proc.returncode == 0, proc.stderr
    argv = proc.stdout.splitlines()[1:]  # after "sweep task i: ..."
    assert argv[:4] == ["--kill-on-bad-exit=1", "python", "launch/multihost.py", "--task"], argv
    assert argv[5:8] == ["python", "-m", "vdp_jax.train"], argv
    assert f"--workdir={workdir}/seed={task}" in argv and f"--config.seed={task}" in argv, argv
  beyond = subprocess.run(
    ["bash", str(workdir / "sweep.sbatch")],
    env={**env, "SLURM_ARRAY_TASK_ID": "3"},
    capture_output=True,
    text=True,
    check=False,
  )
  assert beyond.returncode == 2 and "the sweep has 3 runs" in beyond.stderr
  outside = subprocess.run(
    ["bash", str(workdir / "sweep.sbatch")], env=env, capture_output=True, text=True, check=False
  )
  assert outside.returncode != 0 and "not a SLURM array task" in outside.stderr
