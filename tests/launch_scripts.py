"""The command-line scripts of launch/ as modules, for tests that call their `main(argv)` with a
stand-in runner (the scripts are files, not part of the installed package)."""

from __future__ import annotations

import importlib.util
import os
from types import ModuleType

LAUNCH_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "launch")


def load(name: str) -> ModuleType:
  """launch/<name>.py, executed as the module `launch_<name>` (its __main__ block not run)."""
  spec = importlib.util.spec_from_file_location(f"launch_{name}", os.path.join(LAUNCH_DIR, f"{name}.py"))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module
