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


def pick_episodes(success: Sequence[bool], successes: int = 3, failures: int = 3) -> list[int]:
  """Indices of the first ``successes`` successful and the first ``failures`` failed episodes,
  successes first; fewer of a kind when there are not that many."""
  success = [bool(s) for s in success]
  won = [i for i, s in enumerate(success) if s][:successes]
  lost = [i for i, s in enumerate(success) if not s][:failures]
  return won + lost


def _font(size: int):
  from PIL import ImageFont  # pylint: disable=import-outside-toplevel

  try:
    return ImageFont.load_default(size=size)  # scalable with FreeType (Pillow >= 10.1)
  except (TypeError, OSError):
    return ImageFont.load_default()


def labelled_panels(
  frames: np.ndarray,
  episodes: Sequence[int],
  success: Sequence[bool],
  lengths: Sequence[int],
  panel: int = 256,
  columns: int = 3,
) -> np.ndarray:
  """(steps, B, H, W, 3) uint8 frames -> (steps, rows * (panel + band), columns * panel, 3): the
  chosen ``episodes``, each upscaled to ``panel`` x ``panel`` (nearest neighbour, so the pixels are
  the ones the policy saw), under a band that says SUCCESS (green) or FAILURE (red, the time limit
  ran out), names the episode and counts its control steps up to its end, ``lengths[i]`` (a
  finished episode's frames stay as it ended, so the count stops at the step it succeeded)."""
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel

  frames = np.asarray(frames)
  if frames.ndim != 5 or frames.shape[-1] != 3:
    raise ValueError(f"labelled_panels: frames must be (steps, B, H, W, 3), got {frames.shape}")
  if not episodes:
    raise ValueError("labelled_panels: no episodes chosen")
  steps, batch = frames.shape[:2]
  bad = [i for i in episodes if not 0 <= i < batch]
  if bad:
    raise ValueError(f"labelled_panels: episodes {bad} not among the {batch} with frames")
  band = max(18, panel // 9)
  font = _font(int(band * 0.6))
  rows = -(-len(episodes) // columns)
  cols = min(columns, len(episodes))
  out = np.full((steps, rows * (panel + band), cols * panel, 3), 255, np.uint8)
  for slot, i in enumerate(episodes):
    r, c = divmod(slot, columns)
    y0, x0 = r * (panel + band), c * panel
    scale_y, scale_x = -(-panel // frames.shape[2]), -(-panel // frames.shape[3])
    up = frames[:, i].repeat(scale_y, axis=1).repeat(scale_x, axis=2)[:, :panel, :panel]
    out[:, y0 + band : y0 + band + up.shape[1], x0 : x0 + up.shape[2]] = up
    won, length = bool(success[i]), int(lengths[i])
    text = "SUCCESS" if won else "FAILURE"
    colour = (30, 150, 60) if won else (200, 40, 40)
    for t in range(steps):
      img = Image.new("RGB", (panel, band), colour)
      draw = ImageDraw.Draw(img)
      draw.text((4, band * 0.12), text, fill="white", font=font)
      draw.text(
        (panel - 4, band * 0.12),
        f"episode {i}, step {min(t + 1, length)}",
        fill="white",
        font=font,
        anchor="ra",
      )
      out[t, y0 : y0 + band, x0 : x0 + panel] = np.asarray(img)
  return out


def write_rollout_video(
  frames: np.ndarray,
  success: Sequence[bool],
  lengths: Sequence[int],
  path: str | os.PathLike,
  panel: int = 256,
  successes: int = 3,
  failures: int = 3,
  fps: int = 10,
) -> list[int]:
  """A GIF of a few successful and a few failed episodes (``pick_episodes``) as labelled, upscaled
  panels (``labelled_panels``); frames (steps, B, H, W, 3) uint8 of the B episodes whose outcomes
  are ``success`` (B,) and ``lengths`` (B,). Returns the episodes shown."""
  import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel

  frames = np.asarray(frames)
  shown = pick_episodes(success[: frames.shape[1]], successes, failures)
  tiled = labelled_panels(frames, shown, success, lengths, panel)
  # Encoded in memory and written through the path type, so an object-store path works too.
  gif = imageio.mimwrite("<bytes>", list(tiled), format="GIF", duration=1.0 / fps, loop=0)
  as_path(path).write_bytes(gif)
  return shown


# Bar colours of the summary plot: the baselines by name, any other policy (the trained one) blue.
POLICY_COLOURS = {"random": "tab:gray", "expert": "tab:green"}


def write_plot(reports: Sequence[dict[str, Any]], path: str | os.PathLike) -> None:
  """Success rate with its 95% Wilson interval per (task, policy), each bar labelled with its
  successes / episodes, beside the episode-length histograms."""
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  fig, (ax_rate, ax_len) = plt.subplots(1, 2, figsize=(10, 3.8))
  labels = [f"{r['task']}\n{r['policy']}" for r in reports]
  rates = np.array([r["success_rate"] for r in reports])
  ci = np.array([r["success_ci95"] for r in reports])
  colours = [POLICY_COLOURS.get(r["policy"], "tab:blue") for r in reports]
  ax_rate.bar(range(len(reports)), rates, yerr=[rates - ci[:, 0], ci[:, 1] - rates], capsize=4, color=colours)
  for x, r in enumerate(reports):
    won = r.get("successes", round(r["success_rate"] * r["episodes"]))
    trials = r.get("trials", r["episodes"])
    ax_rate.text(x, r["success_ci95"][1] + 0.02, f"{won}/{trials}", ha="center", va="bottom", fontsize=8)
  ax_rate.set_xticks(range(len(reports)), labels, fontsize=8)
  ax_rate.set_ylim(0, 1.12)
  ax_rate.set_ylabel("success rate (95% Wilson CI)")
  lengths = {r.get("episode_length") for r in reports} - {None}
  if len(lengths) == 1:
    ax_rate.set_title(f"{reports[0]['task']}: same resets, {lengths.pop()}-step limit", fontsize=9)
  for r, colour in zip(reports, colours):
    ax_len.hist(r["lengths"], bins=20, alpha=0.6, color=colour, label=f"{r['task']} / {r['policy']}")
  ax_len.set_xlabel("episode length (control steps; the limit where none succeeded)")
  ax_len.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
