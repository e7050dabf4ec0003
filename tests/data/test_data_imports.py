"""vdp_jax.data stands alone: no submodule imports vdp_jax.models (the model imports the data
side, never the reverse), and vdp_jax.workspaces needs neither numpy, MuJoCo nor TensorFlow."""

import json
import pkgutil
import subprocess
import sys

import pytest

import vdp_jax.data

SUBMODULES = sorted(f"vdp_jax.data.{m.name}" for m in pkgutil.iter_modules(vdp_jax.data.__path__))


def _modules_after_import(module: str) -> list[str]:
  code = f"import json, sys, {module}; print(json.dumps(sorted(sys.modules)))"
  result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
  assert result.returncode == 0, f"import {module} failed:\n{result.stderr}"
  return json.loads(result.stdout.strip().splitlines()[-1])


def test_data_has_the_expected_submodules():
  assert {"vdp_jax.data.rlds", "vdp_jax.data.schema", "vdp_jax.data.text"} <= set(SUBMODULES)


@pytest.mark.parametrize("module", ["vdp_jax.data", *SUBMODULES])
def test_data_imports_no_model_module(module):
  loaded = _modules_after_import(module)
  models = [m for m in loaded if m == "vdp_jax.models" or m.startswith("vdp_jax.models.")]
  assert not models, f"import {module} imports {models}"


def test_workspaces_import_without_numpy_mujoco_or_tensorflow():
  heavy = set(_modules_after_import("vdp_jax.workspaces")) & {"numpy", "mujoco", "tensorflow", "jax"}
  assert not heavy, f"import vdp_jax.workspaces imports {sorted(heavy)}"
