"""One path type for run directories, datasets, statistics and reports: etils `epath.Path`.

`epath` (the path library of orbax and TFDS) gives local files and object stores (`gs://`,
`s3://`) one pathlib-like interface, so a workdir such as `gs://bucket/runs/spatial` is written
through the same calls as `runs/spatial`. `as_path` is where user input becomes a path: a str,
`os.PathLike` or `epath.Path`; a local path is made absolute (orbax needs that), a URI is kept
as it is (`os.path.abspath` would turn `gs://b/run` into `<cwd>/gs:/b/run`).
"""

from __future__ import annotations

import os

from etils import epath

PathLike = str | os.PathLike


def is_uri(path: PathLike) -> bool:
  """True for an object-store path such as gs://bucket/key."""
  return "://" in os.fspath(path)


def as_path(path: PathLike) -> epath.Path:
  """`path` as an epath.Path: a URI unchanged, a local path absolute with ~ expanded."""
  if isinstance(path, epath.Path) and is_uri(path):
    return path
  if is_uri(path):
    return epath.Path(os.fspath(path))
  return epath.Path(os.path.expanduser(os.fspath(path))).absolute()
