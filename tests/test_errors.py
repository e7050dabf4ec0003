"""Faults a user meets at run time end in one line naming the file and what to do, and a non-zero
exit, with no traceback (VDP_DEBUG=1 brings it back): a config file that is missing or fails to
load, a config file used from outside the checkout, a missing or unfinished checkpoint in
evaluate, and a full disk while training writes its workdir."""

from __future__ import annotations

import errno
import logging
import os
import re
import subprocess
import sys
import threading

import pytest
import test_train_utils as tu
from absl import flags

from vdp_jax import cli, evaluate, train

ROOT = tu.ROOT
# absl's log line prefix (I1219 21:58:22.852114 ...), which the commands' stderr may carry besides
# their message.
LOG_LINE = re.compile(r"^[IWEF]\d{4} ")


def _message_lines(stderr: str) -> list[str]:
  return [line for line in stderr.strip().splitlines() if not LOG_LINE.match(line)]


def _parse_train_flags(argv: list[str]):
  """The train command line parsed into a fresh flag set, as ``python -m vdp_jax.train`` does."""
  flag_values = train._define_flags(flags.FlagValues())  # pylint: disable=protected-access
  cli.parse_or_exit(
    flag_values, ["vdp_jax.train", *argv], prog="vdp_jax.train", define=None, config_flags=("config",)
  )
  return flag_values


def _exit_line(capsys, call, status: int = 2) -> str:
  with pytest.raises(SystemExit) as exit_info:
    call()
  err = capsys.readouterr().err
  assert exit_info.value.code == status, err
  assert "Traceback" not in err and len(_message_lines(err)) == 1, err
  return _message_lines(err)[0]


# ----------------------------------------------------------------------------- config files
@pytest.fixture
def config_files(tmp_path):
  files = {
    "imports": "import configs.not_a_module\n\ndef get_config(arg=None):\n  return None\n",
    "syntax": "def get_config(arg=None)\n  return None\n",
    "raises": "def get_config(arg=None):\n  raise ValueError(f'variant {arg!r}: expected a or b')\n",
  }
  for name, text in files.items():
    (tmp_path / f"{name}.py").write_text(text)
  return tmp_path


@pytest.mark.parametrize(
  "name,named",
  [
    ("missing.py:x", "missing.py: no such config file; pass a config file's path"),
    ("imports.py", "imports.py: the config file imports a module Python cannot find (No module named"),
    ("syntax.py", "syntax.py: the config file failed to load: SyntaxError: expected ':' (syntax.py, line 1)"),
    ("raises.py:c", "raises.py: get_config(c) failed: ValueError: variant 'c': expected a or b"),
  ],
)
def test_a_config_file_that_does_not_load_is_one_line(name, named, config_files, capsys):
  argv = [f"--config={config_files / name}", "--workdir=/tmp/never"]
  line = _exit_line(capsys, lambda: _parse_train_flags(argv))
  assert line.startswith(f"vdp_jax.train: --config {config_files}/") and named in line, line
  if name != "missing.py:x":
    assert "VDP_DEBUG=1 shows the traceback" in line


def test_a_missing_config_file_with_overrides_names_the_file_and_the_working_directory(capsys):
  argv = ["--config=configs/nowhere.py:poke_cube", "--config.batch_size=2", "--workdir=/tmp/never"]
  line = _exit_line(capsys, lambda: _parse_train_flags(argv))
  assert "--config configs/nowhere.py: no such config file" in line
  assert f"a relative path is looked up from {os.getcwd()}" in line


def test_vdp_debug_raises_the_config_files_error(config_files, monkeypatch):
  monkeypatch.setenv("VDP_DEBUG", "1")
  with pytest.raises(ModuleNotFoundError, match="configs"):
    _parse_train_flags([f"--config={config_files / 'imports.py'}", "--workdir=/tmp/never"])


def test_an_override_typo_is_still_a_bad_command_line(capsys):
  argv = [f"--config={ROOT}/configs/mjx.py:poke_cube", "--config.batchsize=2", "--workdir=/tmp/never"]
  line = _exit_line(capsys, lambda: _parse_train_flags(argv))
  assert line.startswith("vdp_jax.train: bad command line: ") and "batchsize" in line, line


def test_python_m_train_with_the_checkouts_config_from_elsewhere(tmp_path):
  """The package importable (as when installed) but not the checkout: an absolute path to
  configs/mjx.py loads from another working directory (the config imports only vdp_jax), and a
  relative one that is not there is one line naming the working directory."""
  site = tmp_path / "site"
  site.mkdir()
  (site / "vdp_jax").symlink_to(os.path.join(ROOT, "vdp_jax"))
  env = dict(os.environ, PYTHONPATH=str(site), JAX_PLATFORMS="cpu")
  env.pop("VDP_DEBUG", None)

  def train_command(config):
    return subprocess.run(
      [sys.executable, "-m", "vdp_jax.train", f"--config={config}", f"--workdir={tmp_path / 'run'}"],
      cwd=tmp_path,
      env=env,
      capture_output=True,
      text=True,
      timeout=300,
    )

  proc = train_command(os.path.join(ROOT, "configs", "mjx.py") + ":poke_cube,runlocal")
  # Loaded and validated: what stops it is the dataset the config names, not an import.
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert _message_lines(proc.stderr) == [
    "vdp_jax.train: config.data.paths: 'data/rlds/poke_cube' is not a directory"
  ], proc.stderr[-3000:]
  proc = train_command("configs/mjx.py:poke_cube")
  assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
  assert _message_lines(proc.stderr) == [
    f"vdp_jax.train: --config configs/mjx.py: no such config file (a relative path is looked up from "
    f"{tmp_path}); pass a config file's path, e.g. configs/mjx.py:poke_cube from the checkout or that "
    "file's absolute path from anywhere"
  ]


# ----------------------------------------------------------------------------- evaluate checkpoints
def test_evaluate_without_a_finished_checkpoint_is_one_line(tmp_path, capsys, monkeypatch):
  monkeypatch.delenv("VDP_DEBUG", raising=False)
  missing = tmp_path / "missing"
  line = _exit_line(capsys, lambda: evaluate.main(["--checkpoint", str(missing)]))
  assert line == (
    f"vdp_jax.evaluate: --checkpoint '{missing}': no such directory (expected <workdir>/checkpoints)"
  )
  unfinished = tmp_path / "unfinished" / "checkpoints"
  (unfinished / "4.orbax-checkpoint-tmp-1").mkdir(parents=True)  # a run killed while saving
  line = _exit_line(capsys, lambda: evaluate.main([f"--checkpoint={unfinished}"]))
  assert line.startswith(f"vdp_jax.evaluate: no finished checkpoint in {unfinished}: only unfinished saves")
  assert "resume training to write a complete one" in line
  empty = tmp_path / "empty"
  empty.mkdir()
  line = _exit_line(capsys, lambda: evaluate.main([f"--checkpoint={empty}"]))
  assert line.startswith(f"vdp_jax.evaluate: no checkpoint in {empty} (expected step directories")
  monkeypatch.setenv("VDP_DEBUG", "1")
  with pytest.raises(FileNotFoundError, match="no finished checkpoint"):
    evaluate.main([f"--checkpoint={unfinished}"])


# ----------------------------------------------------------------------------- a full disk
def _disk_full(path: str) -> OSError:
  return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)


def test_disk_full_is_found_through_wrapping():
  direct = _disk_full("/w/metrics.jsonl")
  assert cli.disk_full(direct) is direct
  try:
    try:
      raise direct
    except OSError as err:
      raise RuntimeError("save failed") from err
  except RuntimeError as wrapped:
    assert cli.disk_full(wrapped) is direct
  tensorstore = ValueError(
    'RESOURCE_EXHAUSTED: Error writing local file "/w/checkpoints/4.orbax-checkpoint-tmp/state/_sharding": '
    "Failed to write 121064 bytes to file 9: No space left on device [os_error_code='28']"
  )
  assert cli.disk_full(ExceptionGroup("saves", [KeyError("x"), tensorstore])) is tensorstore
  assert cli.disk_full(OSError(errno.EACCES, "Permission denied", "/w")) is None
  assert cli.disk_full(ValueError("bad shape")) is None


def test_exit_on_disk_full_holds_back_background_tracebacks(capsys, monkeypatch):
  """One line, status 1, for the fault raised in the block; the same fault logged with its
  traceback, or raised out of a thread, meanwhile (as orbax's save threads do) is held back."""
  monkeypatch.delenv("VDP_DEBUG", raising=False)
  thread_hook = threading.excepthook
  handler = logging.StreamHandler(sys.stderr)
  logging.getLogger().addHandler(handler)
  try:

    def background():
      try:
        raise _disk_full("/w/checkpoints/4.orbax-checkpoint-tmp/state")
      except OSError:
        logging.getLogger("orbax").error("save thread failed", exc_info=True)
        raise

    def block():
      with cli.exit_on_disk_full("prog", where="/w", advice="then rerun"):
        thread = threading.Thread(target=background)
        thread.start()
        thread.join()
        logging.getLogger("orbax").error("unrelated, kept")
        raise RuntimeError("save failed") from _disk_full("/w/metrics.jsonl")

    with pytest.raises(SystemExit) as exit_info:
      block()
  finally:
    logging.getLogger().removeHandler(handler)
  err = capsys.readouterr().err
  assert exit_info.value.code == 1 and "Traceback" not in err, err
  assert err.strip().splitlines() == [
    "unrelated, kept",
    "prog: the disk holding /w is full (No space left on device writing /w/metrics.jsonl): free space "
    "on it or write elsewhere; then rerun (VDP_DEBUG=1 shows the traceback)",
  ]
  assert threading.excepthook is thread_hook

  def tensorboard_writer():
    raise _disk_full("/w/tb/events")

  # A block that ends although a background write failed: one warning line.
  with cli.exit_on_disk_full("prog"):
    thread = threading.Thread(target=tensorboard_writer)
    thread.start()
    thread.join()
  assert capsys.readouterr().err.strip().splitlines() == [
    "prog: warning: a background write failed, the disk is full (No space left on device writing "
    "/w/tb/events); the output may be incomplete"
  ]
  with pytest.raises(ValueError, match="bad shape"), cli.exit_on_disk_full("prog"):
    raise ValueError("bad shape")
  monkeypatch.setenv("VDP_DEBUG", "1")
  with pytest.raises(OSError, match="No space left"), cli.exit_on_disk_full("prog"):
    raise _disk_full("/w/metrics.jsonl")


# What `python -m vdp_jax.train` runs, with a full disk injected into one of its writes.
TRAIN_WITH_A_FULL_DISK = """
import errno, logging, os, sys, threading
from absl import app
from vdp_jax import checkpoint, train

def full(path):
  return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)

if {where!r} == "metrics":
  def scalars(self, step, values):
    raise full(self.jsonl.name)
  train.MetricWriter.scalars = scalars
else:
  def save(self, step, *args, **kwargs):
    # As orbax's async save: a background thread logs its traceback, then the save raises
    # tensorstore's error, which carries no errno.
    def commit():
      try:
        raise full(os.path.join(self.directory, f"{{step}}.orbax-checkpoint-tmp", "state"))
      except OSError:
        logging.getLogger("absl").error("Failed to run Handler Commit operations", exc_info=True)
    thread = threading.Thread(target=commit)
    thread.start()
    thread.join()
    raise ValueError(
      f'RESOURCE_EXHAUSTED: Error writing local file "{{self.directory}}/{{step}}.orbax-checkpoint-tmp/'
      f'state/_sharding": Failed to write 121064 bytes to file 9: No space left on device [os_error_code=28]'
    )
  checkpoint.Checkpointer.save = save

train._define_flags()
remaining = train.parse_flags_or_exit(sys.argv)
app.run(train.main, flags_parser=lambda _: remaining)
"""


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
  base = tmp_path_factory.getbasetemp()
  data = tu.write_dataset(str(base))
  return {"data": data, "config": tu.write_config(str(base), data), "cache": str(base / "jax_cache")}


@pytest.mark.parametrize(
  "where,written",
  [
    ("metrics", "metrics.jsonl"),
    ("checkpoint", "checkpoints/2.orbax-checkpoint-tmp/state/_sharding"),
  ],
)
def test_train_stops_on_a_full_disk_with_one_line_naming_the_workdir(where, written, micro, tmp_path):
  workdir = tmp_path / "run"
  env = tu.child_env(micro["cache"])
  env.pop("VDP_DEBUG", None)
  proc = subprocess.run(
    [
      sys.executable,
      "-c",
      TRAIN_WITH_A_FULL_DISK.format(where=where),
      f"--config={micro['config']}",
      f"--workdir={workdir}",
    ],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=400,
  )
  assert proc.returncode == 1, proc.stderr[-4000:]
  assert "Traceback" not in proc.stderr, proc.stderr[-4000:]
  assert _message_lines(proc.stderr) == [
    f"vdp_jax.train: the disk holding {workdir} is full (No space left on device writing "
    f"{workdir}/{written}): free space on it or write elsewhere; then rerun the same command: it resumes "
    "from the last finished checkpoint (VDP_DEBUG=1 shows the traceback)"
  ], proc.stderr[-4000:]


def test_run_app_commands_name_their_output_directory_on_a_full_disk(tmp_path):
  """Through ``cli.run_app`` (evaluate, collect, convert): status 1 and one line naming --out."""
  code = """
import errno, os
from absl import flags
from vdp_jax import cli

def define(flag_values):
  flags.DEFINE_string("out", None, "reports", flag_values=flag_values)

def run(args):
  with open(os.path.join(args.out, "report.json"), "w") as f:
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as f.write's, no file name

cli.run_app(define, run, prog="vdp_jax.evaluate")
"""
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  env.pop("VDP_DEBUG", None)
  proc = subprocess.run(
    [sys.executable, "-c", code, f"--out={tmp_path}"], env=env, capture_output=True, text=True, timeout=120
  )
  assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
    f"vdp_jax.evaluate: the disk holding {tmp_path} is full (No space left on device): free space on it or "
    "write elsewhere (VDP_DEBUG=1 shows the traceback)"
  ], proc.stderr[-3000:]
