"""The command-line scripts of launch/ and bench/ as modules, for tests that call their functions
or `main(argv)` (the scripts are files, not part of the installed package)."""

from __future__ import annotations

import importlib.util
import os
import sys
from types import ModuleType

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(name: str, directory: str = "launch") -> ModuleType:
  """<directory>/<name>.py (launch/ or bench/), executed as the module `<directory>_<name>`
  (its __main__ block not run)."""
  spec = importlib.util.spec_from_file_location(f"{directory}_{name}", os.path.join(ROOT, directory, f"{name}.py"))
  module = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = module  # dataclasses resolve their module's globals through sys.modules
  spec.loader.exec_module(module)
  return module
