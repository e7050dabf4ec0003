"""python -m vdp_maniskill_client.renderer: which Vulkan device SAPIEN renders with, and whether it
can render here.

SAPIEN 3 renders through Vulkan only. Without a GPU the device is Mesa's lavapipe (named
"llvmpipe (...)"), which SAPIEN's camera shaders need at Mesa 24.3 or newer. The check renders a
small scene with one camera and fails (exit 1, one line saying what to install) when no device is
found, when lavapipe is older than that, or when the picture comes back blank.
"""

from __future__ import annotations

import glob
import json
import os
import re
import sys

MIN_MESA = (24, 3)
INSTALL_HINT = (
  "install mesa-vulkan-drivers >= 24.3 (Debian bookworm: apt-get install -t bookworm-backports "
  "mesa-vulkan-drivers libvulkan1, with bookworm-backports in the apt sources), or run on a GPU"
)


class RendererError(RuntimeError):
  """SAPIEN has no usable Vulkan renderer here; the message says what to install."""


def icd_files() -> list[str]:
  """The Vulkan ICD manifests the loader reads: VK_DRIVER_FILES / VK_ICD_FILENAMES if set, else
  the system directories."""
  listed = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
  if listed:
    return [p for p in listed.split(os.pathsep) if p]
  found = []
  for directory in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d"):
    found += sorted(glob.glob(os.path.join(directory, "*.json")))
  return found


def lavapipe_mesa_version() -> tuple[int, ...] | None:
  """The Mesa version compiled into lavapipe's library (its ICD manifest's library_path), or None
  when no lavapipe manifest is installed."""
  for manifest in icd_files():
    if "lvp" not in os.path.basename(manifest):
      continue
    try:
      with open(manifest, encoding="utf-8") as f:
        library = json.load(f)["ICD"]["library_path"]
    except (OSError, ValueError, KeyError):
      continue
    candidates = [library] if os.path.isabs(library) else [
      os.path.join(os.path.dirname(manifest), library),
      *(os.path.join(d, library) for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib")),
    ]
    for path in candidates:
      if os.path.isfile(path):
        with open(path, "rb") as f:
          match = re.search(rb"Mesa (\d+)\.(\d+)(?:\.(\d+))?", f.read())
        if match:
          return tuple(int(g) for g in match.groups() if g is not None)
  return None


def render_probe() -> dict:
  """Renders a lit box with one SAPIEN camera; returns the device name and the picture's spread
  (0-255 scale)."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  import sapien  # pylint: disable=import-outside-toplevel

  try:
    system = sapien.render.RenderSystem()
  except RuntimeError as e:  # "failed to find a rendering device"
    raise RendererError(f"SAPIEN found no Vulkan rendering device ({e}); {INSTALL_HINT}") from e
  device = system.device.name
  scene = sapien.Scene([sapien.physx.PhysxCpuSystem(), system])
  scene.set_ambient_light([0.3, 0.3, 0.3])
  scene.add_directional_light([0.0, 0.5, -1.0], [1.0, 1.0, 1.0])
  builder = scene.create_actor_builder()
  builder.add_box_visual(half_size=[0.1, 0.1, 0.1], material=[0.9, 0.2, 0.2])
  builder.build_kinematic(name="box")
  camera = scene.add_camera("probe", 64, 64, 1.0, 0.01, 10.0)
  camera.set_local_pose(sapien.Pose([-0.6, 0.0, 0.2], [0.9914449, 0.0, 0.1305262, 0.0]))
  scene.update_render()
  camera.take_picture()
  rgb = np.asarray(camera.get_picture("Color"), np.float64)[..., :3]  # floats in [0, 1]
  rgb = rgb * 255.0 if rgb.max() <= 1.0 else rgb
  return {"device": device, "std": float(rgb.std()), "mean": float(rgb.mean())}


def check() -> dict:
  """Device name, whether it is lavapipe, Mesa's version; raises RendererError when unusable."""
  probe = render_probe()
  software = "llvmpipe" in probe["device"].lower() or "lavapipe" in probe["device"].lower()
  result = {**probe, "software": software, "mesa": None}
  if software:
    version = lavapipe_mesa_version()
    result["mesa"] = ".".join(map(str, version)) if version else None
    if version is None or version[:2] < MIN_MESA:
      raise RendererError(
        f"SAPIEN picked lavapipe ({probe['device']}) of Mesa {result['mesa'] or 'unknown version'}; "
        f"it needs Mesa >= {MIN_MESA[0]}.{MIN_MESA[1]}: {INSTALL_HINT}"
      )
  if probe["std"] < 1.0:
    raise RendererError(
      f"SAPIEN's renderer {probe['device']} returned a blank picture (pixel std {probe['std']:.2f}); "
      + INSTALL_HINT
    )
  return result


def main() -> int:
  try:
    result = check()
  except RendererError as e:
    print(f"vdp_maniskill_client.renderer: {e}", file=sys.stderr)
    return 1
  kind = f"lavapipe, Mesa {result['mesa']}" if result["software"] else "GPU"
  print(f"vdp_maniskill_client.renderer: SAPIEN renders with {result['device']} ({kind})", file=sys.stderr)
  return 0


if __name__ == "__main__":
  sys.exit(main())
