"""The README's "Using the model" example runs from a wheel of the package, outside the checkout.

The wheel is built from this checkout and unpacked into a temporary directory that comes first on
the import path of a child process whose working directory is elsewhere, so neither the checkout
nor its configs/ can be imported by accident; the example is read from README.md itself.
"""

from __future__ import annotations

import os
import pathlib
import re
import shutil
import subprocess
import sys
import zipfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def readme_model_example() -> str:
  blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
  examples = [b for b in blocks if "make_policy" in b]
  assert examples, "README.md: no python block using make_policy"
  return examples[0]


def test_readme_model_example_runs_from_a_wheel(tmp_path):
  # Built from a copy, so that the build's own build/ directory stays out of the checkout.
  source = tmp_path / "source"
  shutil.copytree(ROOT / "vdp_jax", source / "vdp_jax", ignore=shutil.ignore_patterns("__pycache__"))
  for name in ("pyproject.toml", "README.md"):
    shutil.copy(ROOT / name, source / name)
  wheels = tmp_path / "wheels"
  build = subprocess.run(
    [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(source)],
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert build.returncode == 0, build.stderr[-3000:]
  (wheel,) = wheels.glob("vdp_jax-*.whl")
  site = tmp_path / "site"
  with zipfile.ZipFile(wheel) as archive:
    names = archive.namelist()
    assert not any(n.startswith(("configs/", "tests/", "launch/")) for n in names), names
    archive.extractall(site)
  code = (
    "import vdp_jax, pathlib\n"
    f"assert pathlib.Path(vdp_jax.__file__).is_relative_to({str(site)!r}), vdp_jax.__file__\n"
    + readme_model_example()
    + "\nassert actions.shape == (1, policy.config.action_horizon, 7), actions.shape\nprint('ok')\n"
  )
  env = {**os.environ, "PYTHONPATH": str(site), "JAX_PLATFORMS": "cpu"}
  run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
  assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr[-3000:]
