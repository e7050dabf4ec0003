"""Command line: ``python -m vdp_jax.convert <libero|maniskill|openvla_rlds> --src=... --dst=...``.

Converts, shows a progress bar, prints the counts (episodes kept / dropped, no-op steps
removed) and exits 0; bad input prints the error (naming file, episode and key) and exits 2
without leaving a half-written dataset.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

import numpy as np

from vdp_jax.convert import common


def _bounds(text: str):
  values = [float(v) for v in text.split(",")]
  if len(values) != 6:
    raise argparse.ArgumentTypeError(
      "volume bounds are 6 comma-separated numbers xmin,ymin,zmin,xmax,ymax,zmax"
    )
  return (tuple(values[:3]), tuple(values[3:]))


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m vdp_jax.convert",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  sub = parser.add_subparsers(dest="source", required=True)
  for name, help_text in (
    ("libero", "LIBERO HDF5 file or directory"),
    ("maniskill", "ManiSkill3 trajectory .h5 (+ .json) or directory"),
    ("openvla_rlds", "OpenVLA LIBERO RLDS (TFRecord) dataset directory"),
  ):
    p = sub.add_parser(name, help=help_text)
    p.add_argument("--src", required=True, help=help_text)
    p.add_argument(
      "--dst", required=True, help="output dataset directory (must not exist unless --overwrite)"
    )
    p.add_argument("--dataset_name", default=None, help="TFDS dataset name (default: dst's basename)")
    p.add_argument(
      "--overwrite", action="store_true", help="replace an existing dst once the new one is complete"
    )
    p.add_argument(
      "--text_encoder", default=None, help="text encoder directory (default: the bundled all-MiniLM-L6-v2)"
    )
    p.add_argument(
      "--volume_bounds",
      type=_bounds,
      default=None,
      help="xmin,ymin,zmin,xmax,ymax,zmax stored in the episode metadata (default: the suite's or "
      "task's bounds, vdp_jax.workspaces)",
    )
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    if name == "libero":
      p.add_argument("--keep_noops", action="store_true", help="keep no-op steps (default: removed)")
      p.add_argument("--keep_failed", action="store_true", help="keep demos that do not end in success")
    if name == "maniskill":
      p.add_argument("--instruction", default=None, help="task text (default: known per env_id)")
      p.add_argument("--cameras", default=None, help="comma-separated sensor names (default: all)")
      p.add_argument("--keep_failed", action="store_true", help="keep trajectories that do not succeed")
    if name == "openvla_rlds":
      p.add_argument(
        "--scene",
        default=None,
        choices=["table", "floor", "living_room", "study"],
        help="force the LIBERO scene type (default: from each episode's file name)",
      )
  return parser


def _text_encoder(path: str | None) -> Callable[[list[str]], np.ndarray]:
  from vdp_jax.data import text  # pylint: disable=import-outside-toplevel

  encoder = text.TextEncoder.from_directory(path)
  return lambda texts: np.asarray(encoder.embed(list(texts)), np.float32)


def main(argv: Sequence[str] | None = None, embed_fn: Callable[[list[str]], np.ndarray] | None = None) -> int:
  """Runs the CLI; ``embed_fn`` replaces the text encoder (tests)."""
  from vdp_jax.data import schema  # pylint: disable=import-outside-toplevel

  args = build_parser().parse_args(argv)
  kwargs = dict(dataset_name=args.dataset_name, overwrite=args.overwrite, progress=not args.no_progress)
  if args.volume_bounds is not None:
    kwargs["volume_bounds"] = args.volume_bounds
  try:
    kwargs["embed_fn"] = embed_fn or _text_encoder(args.text_encoder)
    if args.source == "libero":
      from vdp_jax.convert import libero as module  # pylint: disable=import-outside-toplevel

      kwargs.update(remove_noops=not args.keep_noops, drop_failed=not args.keep_failed)
    elif args.source == "maniskill":
      from vdp_jax.convert import maniskill as module  # pylint: disable=import-outside-toplevel

      kwargs.update(
        instruction=args.instruction,
        drop_failed=not args.keep_failed,
        cameras=args.cameras.split(",") if args.cameras else None,
      )
    else:
      from vdp_jax.convert import openvla_rlds as module  # pylint: disable=import-outside-toplevel

      kwargs.update(scene=args.scene)
    summary, stats = module.convert(args.src, args.dst, **kwargs)
  except (common.ConversionError, schema.SchemaError, FileExistsError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"{args.source}: {stats.summary()}")
  print(
    f"wrote {summary.path} ({summary.num_episodes} episodes, {summary.num_steps} steps, cameras "
    f"{summary.cameras})"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
