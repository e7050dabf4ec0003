"""The entry points' absl command lines (vdp_jax.cli): fresh flags per in-process call, both value
spellings, --flag / --noflag, positionals, help, and a bad command line exiting 2 with one line."""

import os
import re
import subprocess
import sys

import pytest

from vdp_jax import cli, collect, evaluate
from vdp_jax.convert import __main__ as convert_cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _exit_message(capsys, call) -> str:
  """Runs ``call``, which must exit 2, and returns its one line of stderr."""
  with pytest.raises(SystemExit) as exit_info:
    call()
  assert exit_info.value.code == 2
  err = capsys.readouterr().err
  assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
  return err


def test_each_parse_starts_from_the_defaults():
  first = cli.parse(evaluate.define_flags, ["--episodes", "3", "--seed=-1", "--token_focus"], prog="x")
  again = cli.parse(evaluate.define_flags, ["--task", "hook_cube", "--notoken_focus"], prog="x")
  assert (first.episodes, first.seed, first.token_focus, first.task) == (3, -1, True, None)
  assert (again.episodes, again.seed, again.token_focus, again.task) == (16, 0, False, "hook_cube")
  assert again.perturb == "" and again.baselines == "" and again.focus_radius == 0.08


def test_collect_flags():
  args = cli.parse(collect.define_flags, ["--dst", "/tmp/d", "--depth", "--wrist_camera=off"], prog="x")
  assert (args.dst, args.depth, args.wrist_camera, args.overwrite) == ("/tmp/d", True, "off", False)
  assert (args.episodes, args.task, args.image_size, args.dataset_name) == (50, "poke_cube", 96, None)
  assert not cli.parse(collect.define_flags, ["--dst=/tmp/d", "--nodepth"], prog="x").depth


def test_main_runs_repeatedly_in_one_process(capsys):
  """Two in-process calls with different flags: no flag is defined twice or carried over."""
  assert "--token_focus measures" in _exit_message(capsys, lambda: evaluate.main(["--token_focus"]))
  assert "--name names" in _exit_message(capsys, lambda: evaluate.main(["--name=mine", "--policy=random"]))
  assert "--episodes must be >= 1, got 0" in _exit_message(
    capsys, lambda: collect.main(["--episodes=0", "--dst=/tmp/never"])
  )
  assert "got -2" in _exit_message(capsys, lambda: collect.main(["--episodes", "-2", "--dst", "/tmp/never"]))


@pytest.mark.parametrize(
  "argv,named",
  [
    (["--episodes=abc"], "flag --episodes=abc"),
    (["--task=moon"], "flag --task=moon"),
    (["--bogus"], "Unknown command line flag 'bogus'"),
    (["stray"], "unexpected argument(s) stray"),
    (["--baselines=expert,nobody"], "got 'nobody'"),
    (["--perturb=camera_tilt=0.1"], "--perturb: perturbation 'camera_tilt=0.1'"),
  ],
)
def test_evaluate_bad_command_line(argv, named, capsys):
  err = _exit_message(capsys, lambda: evaluate.main(argv))
  assert err.startswith("vdp_jax.evaluate: bad command line: ") and named in err


def test_collect_needs_dst(capsys):
  assert "--dst" in _exit_message(capsys, lambda: collect.main(["--episodes=3"]))


def test_convert_source_is_positional(capsys):
  def parse(argv):
    return cli.parse(convert_cli.define_flags, argv, prog="x", positionals=("source",))

  args = parse(["libero", "--src", "a", "--dst=b", "--volume_bounds=-1,-1,0,1,1,1", "--keep_noops"])
  assert (args.source, args.src, args.dst, args.keep_noops) == ("libero", "a", "b", True)
  assert args.volume_bounds == ((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0))
  args = parse(["--src=c", "maniskill", "--dst", "d", "--cameras=base"])
  assert (args.source, args.src, args.cameras, args.volume_bounds, args.no_progress) == (
    "maniskill",
    "c",
    "base",
    None,
    False,
  )


@pytest.mark.parametrize(
  "argv,named",
  [
    (["--src=a", "--dst=b"], "missing the <source> argument"),
    (["foo", "--src=a", "--dst=b"], "source 'foo': expected one of libero, maniskill, openvla_rlds"),
    (["maniskill", "--src=a", "--dst=b", "--keep_noops"], "--keep_noops applies to libero, not maniskill"),
    (["libero", "--src=a", "--dst=b", "--scene=study"], "--scene applies to openvla_rlds, not libero"),
    (["libero", "--src=a", "--dst=b", "--volume_bounds=1,2"], "6 comma-separated numbers"),
    (["libero", "--src=a"], "--dst"),
    (["libero", "--src=a", "--dst=b", "more"], "unexpected argument(s) more"),
  ],
)
def test_convert_bad_command_line(argv, named, capsys):
  err = _exit_message(capsys, lambda: convert_cli.main(argv, embed_fn=lambda texts: None))
  assert err.startswith("vdp_jax.convert: bad command line: ") and named in err


def test_help_lists_the_flags_and_exits_0(capsys):
  with pytest.raises(SystemExit) as exit_info:
    evaluate.main(["--help"])
  assert exit_info.value.code == 0
  out = capsys.readouterr().out
  assert out.startswith("Evaluate a policy") and "--checkpoint" in out and "--[no]token_focus" in out


def test_quiet_missing_warp_holds_back_only_that_notice(capsys):
  with cli.quiet_missing_warp():
    print("Failed to import warp: No module named 'warp'")
    print("Failed to import mujoco_warp: No module named 'warp'")
    print("Failed to import warp: libcuda.so: cannot open shared object file")
    print("something else")
  assert capsys.readouterr().out.splitlines() == [
    "Failed to import warp: libcuda.so: cannot open shared object file",
    "something else",
  ]


@pytest.mark.parametrize(
  "module,argv,named",
  [
    ("vdp_jax.collect", ["--episodes=0", "--dst=/tmp/never"], "--episodes must be >= 1"),
    ("vdp_jax.convert", ["openvla_rlds", "--src=a", "--dst=b", "--keep_failed"], "--keep_failed applies"),
    ("vdp_jax.train", ["--config=configs/nowhere.py:x", "--workdir=/tmp/never"], "no such config file"),
    ("vdp_jax.evaluate", ["--checkpoint=/tmp/never/checkpoints"], "no such directory"),
  ],
)
def test_python_m_exits_2_with_one_line(module, argv, named):
  """Through absl.app.run: status 2, one line on stderr, nothing from MJX's optional Warp backend."""
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  proc = subprocess.run(
    [sys.executable, "-m", module, *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
  )
  assert proc.returncode == 2, proc.stderr[-2000:]
  assert named in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr[-2000:]
  assert "warp" not in proc.stdout + proc.stderr


_CACHED_PROGRAM = """
import jax, jax.numpy as jnp
from vdp_jax import cli
with cli.compilation_cache("prog"):
  jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).block_until_ready()
"""


def test_compilation_cache_reports_what_a_second_run_loads(tmp_path):
  """JAX_COMPILATION_CACHE_DIR on: the first process compiles and adds the program, a second one
  loads it, and each says so in one line; without the variable nothing is said."""
  env = dict(
    os.environ,
    PYTHONPATH=ROOT,
    JAX_PLATFORMS="cpu",
    JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"),
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",  # this tiny program compiles in milliseconds
  )
  lines = []
  for _ in range(2):
    proc = subprocess.run(
      [sys.executable, "-c", _CACHED_PROGRAM], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines.append(proc.stdout.strip().splitlines()[-1])
  where = re.escape(f"prog: compilation cache {tmp_path / 'cache'}: ")
  first = re.fullmatch(where + r"0 program\(s\) loaded from it, (\d+) compiled and added", lines[0])
  assert first and int(first[1]) >= 1, lines[0]  # the matmul, and ones / sin as their own programs
  second = re.fullmatch(
    where + r"(\d+) program\(s\) loaded from it \(saving about \d+s of compiling\), 0 compiled and added",
    lines[1],
  )
  assert second and second[1] == first[1], lines[1]
  del env["JAX_COMPILATION_CACHE_DIR"]
  proc = subprocess.run([sys.executable, "-c", _CACHED_PROGRAM], env=env, capture_output=True, text=True)
  assert proc.returncode == 0 and proc.stdout == ""
