"""LIBERO: whether it is usable in this environment (package, config, assets, suite files), its task
lists and envs. LIBERO is not on PyPI with its assets, so a run checks all of it first and names
what is missing before anything is written."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
INSTALL = (
  "git clone https://github.com/Lifelong-Robot-Learning/LIBERO && {python} -m pip install -e LIBERO "
  "(its scene assets, BDDL files and initial states come with the clone, not from PyPI)"
)

# Runs in a child process: LIBERO's first import asks for its config on stdin, which is closed
# there, so a missing config is reported instead of waiting for an answer.
_PROBE = r"""
import json, os, sys
out = {}
try:
  from libero.libero import benchmark, get_libero_path
except EOFError:
  print(json.dumps({"error": "config"})); sys.exit(0)
except ImportError as e:
  print(json.dumps({"error": "import", "module": getattr(e, "name", None), "message": str(e)})); sys.exit(0)
try:
  import libero.libero.envs  # noqa: F401
  import torch  # noqa: F401  (LIBERO reads its initial states with torch.load)
except ImportError as e:
  print(json.dumps({"error": "import", "module": getattr(e, "name", None), "message": str(e)})); sys.exit(0)
paths = {k: get_libero_path(k) for k in ("bddl_files", "init_states", "assets")}
suites = {}
for name in json.loads(sys.argv[1]):
  try:
    suite = benchmark.get_benchmark_dict()[name]()
  except KeyError:
    suites[name] = {"error": "unknown suite"}; continue
  missing = []
  for i in range(suite.n_tasks):
    task = suite.get_task(i)
    for p in (os.path.join(paths["bddl_files"], task.problem_folder, task.bddl_file),
              os.path.join(paths["init_states"], task.problem_folder, task.init_states_file)):
      if not os.path.exists(p):
        missing.append(p)
  suites[name] = {"n_tasks": suite.n_tasks, "missing": missing[:3], "num_missing": len(missing)}
print(json.dumps({"paths": paths, "suites": suites}))
"""


def missing(suites: Sequence[str]) -> str | None:
  """None when the suites can run here, else one line naming what is missing and what to do."""
  python = sys.executable
  install = INSTALL.format(python=python)
  unknown = [s for s in suites if s not in SUITES]
  if unknown:
    return f"--suite: unknown LIBERO suite(s) {unknown}; expected some of {list(SUITES)}"
  if importlib.util.find_spec("libero") is None:
    return (
      f"LIBERO is not installed: no package `libero` in {python}'s environment; install it with: {install}"
    )
  try:
    probe = subprocess.run(
      [python, "-c", _PROBE, json.dumps(list(suites))],
      stdin=subprocess.DEVNULL,
      capture_output=True,
      text=True,
      timeout=300,
      check=False,
    )
  except subprocess.TimeoutExpired:
    return f"LIBERO: `import libero.libero` in {python} did not finish in 300 s"
  lines = probe.stdout.strip().splitlines()
  if probe.returncode != 0 or not lines:
    tail = (probe.stderr.strip().splitlines() or ["no output"])[-1]
    return f"LIBERO: importing it in {python} fails: {tail}"
  found = json.loads(lines[-1])
  if found.get("error") == "config":
    config = os.path.join(
      os.environ.get("LIBERO_CONFIG_PATH", os.path.expanduser("~/.libero")), "config.yaml"
    )
    return (
      f"LIBERO has no config {config}: run `{python} -c 'import libero.libero'` once and answer its "
      "question (N keeps the paths of the clone), then run this again"
    )
  if found.get("error") == "import":
    return (
      f"LIBERO is installed but its import needs the module {found.get('module')!r} ({found.get('message')}); "
      f"install it into this environment: {python} -m pip install <the package of {found.get('module')!r}>"
    )
  assets = found["paths"]["assets"]
  if not os.path.isdir(os.path.join(assets, "scenes")):
    return f"LIBERO's scene assets are missing: no {os.path.join(assets, 'scenes')}; get them with: {install}"
  for name, info in found["suites"].items():
    if info.get("num_missing"):
      return (
        f"LIBERO suite {name}: {info['num_missing']} BDDL / initial-state files are missing "
        f"(e.g. {info['missing'][0]}); get them with: {install}"
      )
  return None


def tasks(suite_name: str) -> list[dict[str, Any]]:
  """[{task_id, name, instruction, num_init_states}] of a LIBERO suite, in its benchmark order."""
  from libero.libero import benchmark  # pylint: disable=import-outside-toplevel

  suite = benchmark.get_benchmark_dict()[suite_name]()
  return [
    {
      "task_id": i,
      "name": suite.get_task(i).name,
      "instruction": suite.get_task(i).language,
      "num_init_states": len(suite.get_task_init_states(i)),
    }
    for i in range(suite.n_tasks)
  ]


def make_env(suite_name: str, task_id: int, render_hw: Sequence[int], cameras: Sequence[str]):
  """(LIBERO OffScreenRenderEnv of the task, its fixed initial states)."""
  from libero.libero import benchmark, get_libero_path  # pylint: disable=import-outside-toplevel
  from libero.libero.envs import OffScreenRenderEnv  # pylint: disable=import-outside-toplevel

  suite = benchmark.get_benchmark_dict()[suite_name]()
  task = suite.get_task(task_id)
  bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
  env = OffScreenRenderEnv(
    bddl_file_name=bddl,
    camera_heights=int(render_hw[0]),
    camera_widths=int(render_hw[1]),
    camera_names=list(cameras),
  )
  return env, suite.get_task_init_states(task_id)
