"""Evaluation artifacts: JSON files, GIF of rollouts (imageio), summary plot (matplotlib Agg)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from vdp_jax.paths import as_path


def write_report(report: dict[str, Any], path: str | os.PathLike) -> None:
  as_path(path).write_text(json.dumps(report, indent=2))


def read_json(path: str | os.PathLike) -> Any:
  """The JSON value in `path`, or None when the file is missing or unreadable."""
  try:
    with open(path, encoding="utf-8") as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError):
    return None


def write_json(path: str | os.PathLike, data: Any) -> None:
  """Written to a temporary file and renamed, so a crash leaves the old or the new file; the
  folder is made when missing, and values JSON does not know are written as their str()."""
  path = as_path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.parent / f"{path.name}.tmp"
  tmp.write_text(json.dumps(data, indent=1, default=str), encoding="utf-8")
  tmp.replace(path)


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: int = 20) -> None:
  """frames (steps, V, H, W, 3) uint8 -> one GIF animation with the V episodes side by side."""
  import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel

  frames = np.asarray(frames)
  if frames.ndim != 5 or frames.shape[-1] != 3:
    raise ValueError(f"write_video: frames must be (steps, V, H, W, 3), got {frames.shape}")
  tiled = np.concatenate(list(np.moveaxis(frames, 1, 0)), axis=2)  # (steps, H, V*W, 3)
  path = as_path(path)
  with path.open("wb") as f:  # through epath, so a workdir on an object store works too
    imageio.mimsave(f, list(tiled.astype(np.uint8)), format="GIF", duration=1.0 / fps, loop=0)


def write_plot(reports: Sequence[dict[str, Any]], path: str | os.PathLike) -> None:
  """Success rate with 95% CI per (task, policy), and episode-length histograms."""
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  fig, (ax_rate, ax_len) = plt.subplots(1, 2, figsize=(9, 3.5))
  labels = [f"{r['task']}\n{r['policy']}" for r in reports]
  rates = np.array([r["success_rate"] for r in reports])
  ci = np.array([r["success_ci95"] for r in reports])
  ax_rate.bar(
    range(len(reports)), rates, yerr=[rates - ci[:, 0], ci[:, 1] - rates], capsize=4, color="tab:blue"
  )
  ax_rate.set_xticks(range(len(reports)), labels, fontsize=8)
  ax_rate.set_ylim(0, 1.05)
  ax_rate.set_ylabel("success rate (95% Wilson CI)")
  for r in reports:
    ax_len.hist(r["lengths"], bins=20, alpha=0.6, label=f"{r['task']} / {r['policy']}")
  ax_len.set_xlabel("episode length (control steps)")
  ax_len.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
