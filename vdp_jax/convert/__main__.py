"""Command line: ``python -m vdp_jax.convert <libero|maniskill|openvla_rlds> --src=... --dst=...``.

Converts, shows a progress bar, prints the counts (episodes kept / dropped, no-op steps
removed) and exits 0; bad input prints the error (naming file, episode and key) and exits 2
without leaving a half-written dataset.
"""

from __future__ import annotations

import sys
import types
from typing import Callable, Sequence

import numpy as np
from absl import flags

from vdp_jax import cli
from vdp_jax.convert import common

PROG = "vdp_jax.convert"
SOURCES = {
  "libero": "LIBERO HDF5 file or directory",
  "maniskill": "ManiSkill3 trajectory .h5 (+ .json) or directory",
  "openvla_rlds": "OpenVLA LIBERO RLDS (TFRecord) dataset directory",
}
# The flags that only some sources take; any other flag applies to all of them.
SOURCE_FLAGS = {
  "libero": ("keep_noops", "keep_failed"),
  "maniskill": ("instruction", "cameras", "keep_failed"),
  "openvla_rlds": ("scene",),
}


class _BoundsParser(flags.ArgumentParser):
  """``xmin,ymin,zmin,xmax,ymax,zmax`` -> ((xmin, ymin, zmin), (xmax, ymax, zmax))."""

  syntactic_help = "xmin,ymin,zmin,xmax,ymax,zmax"

  def parse(self, argument):
    if not isinstance(argument, str):
      return argument
    values = [float(v) for v in argument.split(",")]
    if len(values) != 6:
      raise ValueError("volume bounds are 6 comma-separated numbers xmin,ymin,zmin,xmax,ymax,zmax")
    return (tuple(values[:3]), tuple(values[3:]))

  def flag_type(self):
    return "volume bounds"


def define_flags(flag_values: flags.FlagValues) -> flags.FlagValues:
  """Defines the command line's flags on ``flag_values`` (see ``vdp_jax.cli``); the source is the
  positional argument."""
  fv = dict(flag_values=flag_values)
  sources = "; ".join(f"{name}: {text}" for name, text in SOURCES.items())
  flags.DEFINE_string("src", None, f"what to convert, per source ({sources})", required=True, **fv)
  flags.DEFINE_string(
    "dst", None, "output dataset directory (must not exist unless --overwrite)", required=True, **fv
  )
  flags.DEFINE_string("dataset_name", None, "TFDS dataset name (default: dst's basename)", **fv)
  flags.DEFINE_boolean("overwrite", False, "replace an existing dst once the new one is complete", **fv)
  flags.DEFINE_string(
    "text_encoder", None, "text encoder directory (default: the bundled all-MiniLM-L6-v2)", **fv
  )
  flags.DEFINE(
    _BoundsParser(),
    "volume_bounds",
    None,
    "xmin,ymin,zmin,xmax,ymax,zmax stored in the episode metadata (default: the suite's or task's "
    "bounds, vdp_jax.workspaces)",
    serializer=flags.ArgumentSerializer(),
    **fv,
  )
  flags.DEFINE_boolean("no_progress", False, "no progress bar", **fv)
  flags.DEFINE_boolean("keep_noops", False, "libero: keep no-op steps (default: removed)", **fv)
  flags.DEFINE_boolean(
    "keep_failed", False, "libero, maniskill: keep demos / trajectories that do not end in success", **fv
  )
  flags.DEFINE_string("instruction", None, "maniskill: task text (default: known per env_id)", **fv)
  flags.DEFINE_string("cameras", None, "maniskill: comma-separated sensor names (default: all)", **fv)
  flags.DEFINE_enum(
    "scene",
    None,
    ["table", "floor", "living_room", "study"],
    "openvla_rlds: force the LIBERO scene type (default: from each episode's file name)",
    **fv,
  )
  return flag_values


def check_source(args: types.SimpleNamespace) -> None:
  """Exits 2 unless ``args.source`` is a known source and no flag of another source is set."""
  if args.source not in SOURCES:
    cli.usage_error(PROG, f"source {args.source!r}: expected one of {', '.join(SOURCES)}")
  others = {name for names in SOURCE_FLAGS.values() for name in names} - set(SOURCE_FLAGS[args.source])
  for name in sorted(others):
    if getattr(args, name) not in (None, False):
      takes = ", ".join(source for source, names in SOURCE_FLAGS.items() if name in names)
      cli.usage_error(PROG, f"--{name} applies to {takes}, not {args.source}")


def _text_encoder(path: str | None) -> Callable[[list[str]], np.ndarray]:
  from vdp_jax.data import text  # pylint: disable=import-outside-toplevel

  encoder = text.TextEncoder.from_directory(path)
  return lambda texts: np.asarray(encoder.embed(list(texts)), np.float32)


def main(argv: Sequence[str] | None = None, embed_fn: Callable[[list[str]], np.ndarray] | None = None) -> int:
  """The command in-process: ``argv`` without the program name (default ``sys.argv[1:]``), parsed
  into a fresh flag set, so it can run repeatedly in one process; ``embed_fn`` replaces the text
  encoder (tests). Returns the exit status."""
  return run(cli.parse(define_flags, argv, prog=PROG, doc=__doc__, positionals=("source",)), embed_fn)


def run(args: types.SimpleNamespace, embed_fn: Callable[[list[str]], np.ndarray] | None = None) -> int:
  """Converts as the parsed command line ``args`` says; 0, or 2 on bad input (printed)."""
  from vdp_jax.data import schema  # pylint: disable=import-outside-toplevel

  check_source(args)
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
  cli.run_app(define_flags, run, prog=PROG, doc=__doc__, positionals=("source",))
