"""Write and read RLDS datasets in the vdp_jax schema with TFDS, without TensorFlow.

Files on disk are a standard TFDS dataset directory (``dataset_info.json``, ``features.json``,
``metadata.json`` and ``<name>-train.array_record-0000i-of-0000n`` shards, one record per
episode) that ``tfds.builder_from_directory(path).as_data_source()`` reads. TFDS's own
writer needs TensorFlow only to encode images, so the writer here encodes JPEGs with PIL,
serializes with TFDS's ``ExampleSerializer`` (protobuf only), writes with ``array_record`` and
lets ``tfds.folder_dataset.write_metadata`` produce the metadata. Reading parses records with
TFDS's numpy ``ExampleParserNp``; datasets built elsewhere in TFRecord format (e.g. OpenVLA's
RLDS) are read through a plain TFRecord framing reader.

Writing is atomic: everything goes to a hidden staging directory next to ``dst``
(``.<name>.incomplete-<token>``) that is renamed to ``dst`` only when complete, so a crash or a bad
episode leaves no half-written dataset. A writer that is killed (SIGKILL, power loss) leaves its
staging directory behind; the next write to the same ``dst`` removes it (``remove_stale_staging``).

Reading checks what the writer checks on the way in: every float per-step array is finite (a
dataset written elsewhere or by an older writer may hold NaN), and a damaged or truncated shard is
reported with the dataset directory and the shard file (``DatasetError``).
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import io
import json
import logging
import os
import re
import shutil
import struct
import threading
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from vdp_jax import geometry
from vdp_jax.data import schema

EmbedFn = Callable[[list[str]], np.ndarray]

VERSION = "1.0.0"
SPLIT = "train"
_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_INDEX}-of-{NUM_SHARDS}"
_METADATA_FILE = "metadata.json"
# metadata.json key: the distinct episode_metadata/volume_bounds of the dataset's episodes.
_BOUNDS_KEY = "volume_bounds"
# Stored bounds are float32; a configured box matches them to this absolute tolerance (metres).
_BOUNDS_ATOL = 1e-6
# What to do about a dataset whose files are damaged, and about one that holds non-finite values.
_REDO = "convert or collect the dataset again (or restore its files from a copy)"
_REDO_NON_FINITE = "fix the source data and convert or collect the dataset again"
# Bytes of the start and of the end of each file that ``RLDSDataset.fingerprint`` hashes.
_FINGERPRINT_BLOCK = 1 << 16

log = logging.getLogger(__name__)


class DatasetError(ValueError):
  """A dataset directory cannot be read (a shard missing, damaged or truncated); the message names
  the directory, the file and what to do."""


def default_embed_fn() -> EmbedFn:
  """The frozen text encoder of vdp_jax.data.text with its default local weights."""
  from vdp_jax.data import text  # pylint: disable=import-outside-toplevel

  encoder = text.TextEncoder.from_directory(None)
  return lambda texts: np.asarray(encoder.embed(list(texts)), dtype=np.float32)


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
  """JPEG bytes of an (H, W, 3) uint8 image (PIL, 4:4:4 chroma so small markers keep colour)."""
  from PIL import Image  # pylint: disable=import-outside-toplevel

  buffer = io.BytesIO()
  Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="JPEG", quality=quality, subsampling=0)
  return buffer.getvalue()


def decode_image(data: bytes, channels: int = 3) -> np.ndarray:
  """(H, W, channels) uint8 array of JPEG / PNG bytes."""
  from PIL import Image  # pylint: disable=import-outside-toplevel

  with Image.open(io.BytesIO(data)) as image:
    return np.asarray(image.convert("RGB" if channels == 3 else "L"))


@dataclasses.dataclass(frozen=True)
class WriteSummary:
  """What ``write_episodes`` wrote."""

  path: str
  num_episodes: int
  num_steps: int
  cameras: dict[str, tuple[int, int]]
  dataset_hash: str


class _EmbeddingCache:
  """Computes each distinct instruction's embedding once (the encoder is frozen)."""

  def __init__(self, embed_fn: EmbedFn | None):
    self._embed_fn = embed_fn
    self._cache: dict[str, np.ndarray] = {}

  def __call__(self, instruction: str, where: str) -> np.ndarray:
    if instruction not in self._cache:
      if self._embed_fn is None:
        self._embed_fn = default_embed_fn()
      vector = np.asarray(self._embed_fn([instruction]), dtype=np.float32)
      if vector.ndim != 2 or vector.shape[0] != 1 or not np.all(np.isfinite(vector)):
        raise schema.SchemaError(
          f"{where}: embed_fn([instruction]) must return a finite (1, D) array; got shape {vector.shape}"
        )
      self._cache[instruction] = vector[0]
    return self._cache[instruction]


def _prepare(episode: Mapping[str, Any], where: str, embed: _EmbeddingCache) -> dict[str, Any]:
  episode = schema.validate_episode(episode, where=where)
  steps = episode["steps"]
  if "language_embedding" not in steps:
    vector = embed(steps["language_instruction"], where)
    steps["language_embedding"] = np.broadcast_to(vector, (steps["action"].shape[0], vector.shape[0]))
  return episode


def _to_tfds_example(episode: dict[str, Any], jpeg_quality: int) -> dict[str, Any]:
  steps = episode["steps"]
  num_steps = steps["action"].shape[0]
  obs = {}
  for key, value in steps["observation"].items():
    obs[key] = [encode_jpeg(frame, jpeg_quality) for frame in value] if key.startswith("image_") else value
  out_steps = dict(steps, observation=obs, language_instruction=[steps["language_instruction"]] * num_steps)
  return {"steps": out_steps, "episode_metadata": episode["episode_metadata"]}


def _remove_tree(path: Path) -> None:
  shutil.rmtree(path, ignore_errors=True)


def _staging_pattern(dst: Path) -> re.Pattern:
  """Names the writer gives its files beside ``dst``: the staging directory (``incomplete``), the
  replaced dataset while it is deleted (``old``) and the lock a live writer holds (``writer``)."""
  return re.compile(rf"\.{re.escape(dst.name)}\.(incomplete|old|writer)-([0-9a-f]+)(\.lock)?")


def _lock_is_free(lock: Path) -> bool:
  """Whether no process holds the writer lock ``lock`` (the kernel drops it when its holder dies,
  SIGKILL included, so a free lock means its writer has stopped)."""
  try:
    fd = os.open(lock, os.O_RDWR)
  except FileNotFoundError:
    return True
  except PermissionError:
    return False  # another user's writer: never removed from here
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    return False
  finally:
    os.close(fd)  # also releases a lock taken here
  return True


def remove_stale_staging(dst: str | os.PathLike, log_fn: Callable[[str], None] | None = None) -> list[str]:
  """Removes what writers of ``dst`` that stopped without cleaning up left beside it.

  A writer holds ``.<name>.writer-<token>.lock`` while it stages ``.<name>.incomplete-<token>``, so
  a staging directory whose lock is free (or that has none: older writers took no lock) belongs to
  no running writer and is removed. A ``.<name>.old-<token>`` directory (the dataset an
  overwrite replaced, renamed away just before the new one is renamed in) is removed when ``dst``
  exists; without ``dst`` it is the only copy of the previous dataset and is kept, and the message
  says so.

  Args:
    dst: the dataset directory a writer is about to create.
    log_fn: called with one line saying what was removed (or kept); default: a logging warning.

  Returns:
    The removed paths.
  """
  dst = Path(dst).absolute()
  if not dst.parent.is_dir():
    return []
  pattern = _staging_pattern(dst)
  tokens: dict[str, set[str]] = {}
  for name in os.listdir(dst.parent):
    match = pattern.fullmatch(name)
    if match and (match.group(1) == "writer") == bool(match.group(3)):
      tokens.setdefault(match.group(2), set()).add(match.group(1))
  removed, kept = [], []
  for token, kinds in sorted(tokens.items()):
    lock = dst.parent / f".{dst.name}.writer-{token}.lock"
    if not _lock_is_free(lock):
      continue  # a writer of this dst is running now
    stale = [dst.parent / f".{dst.name}.incomplete-{token}"] if "incomplete" in kinds else []
    if "old" in kinds:
      (stale if dst.exists() else kept).append(dst.parent / f".{dst.name}.old-{token}")
    for path in stale:
      _remove_tree(path)
    removed += stale
    lock.unlink(missing_ok=True)
  if removed or kept:
    plural = "y" if len(removed) == 1 else "ies"
    message = f"{dst}: removed {len(removed)} staging director{plural} left by a writer that stopped"
    if removed:
      message += f" ({', '.join(p.name for p in removed)})"
    if kept:
      message += (
        f"; kept {', '.join(str(p) for p in kept)}: the previous dataset, renamed away by an overwrite that "
        f"stopped before the new one was in place (rename it back to {dst.name} or delete it)"
      )
    (log_fn or log.warning)(message)
  return [str(p) for p in removed]


def write_episodes(
  episodes: Iterable[Mapping[str, Any]],
  dst: str | os.PathLike,
  dataset_name: str,
  *,
  embed_fn: EmbedFn | None = None,
  episodes_per_shard: int = 16,
  jpeg_quality: int = 95,
  overwrite: bool = False,
  description: str = "",
  extra_info: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None,
  progress: bool = False,
  log_fn: Callable[[str], None] | None = None,
) -> WriteSummary:
  """Validates and writes episodes as a TFDS RLDS dataset directory ``dst`` (atomically).

  Args:
    episodes: iterable of in-memory episodes (``vdp_jax.data.schema``); consumed once, so a
      generator streaming from a converter keeps memory at one episode.
    dst: the dataset directory to create (it will hold dataset_info.json and the shards).
    dataset_name: TFDS dataset name (lower-case letters, digits, underscores).
    embed_fn: texts -> (len(texts), D) float32, used for episodes without
      ``language_embedding``; default: the frozen encoder of ``vdp_jax.data.text``.
    episodes_per_shard: records per array_record file.
    jpeg_quality: PIL JPEG quality for the images.
    overwrite: replace an existing ``dst`` (the old one is removed only after the new one is
      complete).
    description: dataset description stored in dataset_info.json.
    extra_info: JSON-able facts stored in metadata.json, or a function returning them that is
      called after the last episode (e.g. a converter's counts, final only then).
    progress: show a tqdm bar over episodes.
    log_fn: called with the one line saying which staging directories of an earlier writer of
      ``dst`` that stopped were removed (``remove_stale_staging``); default: a logging warning.

  Returns:
    A ``WriteSummary``.

  Raises:
    schema.SchemaError: an episode does not match the schema (a non-finite state, action,
      camera matrix, depth, embedding, reward or discount included), or its layout (cameras,
      image sizes, depth, text width, metadata keys) differs from the first episode's; the
      message names ``dst``, the episode, the file it came from, the key and the step.
    FileExistsError: ``dst`` exists and ``overwrite`` is False.
    ValueError: no episodes.
  """
  import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
  from array_record.python import array_record_module  # pylint: disable=import-outside-toplevel
  from tensorflow_datasets.core import example_serializer, naming  # pylint: disable=import-outside-toplevel
  from tensorflow_datasets.core import splits as splits_lib  # pylint: disable=import-outside-toplevel

  if not re.fullmatch(r"[a-z][a-z0-9_]*", dataset_name):
    raise ValueError(
      f"dataset_name must be lower-case letters, digits and underscores, starting "
      f"with a letter; got {dataset_name!r}"
    )
  if episodes_per_shard < 1:
    raise ValueError(f"episodes_per_shard must be >= 1; got {episodes_per_shard}")
  dst = Path(dst).absolute()
  if dst.exists() and not overwrite:
    raise FileExistsError(
      f"dst {dst} exists; pass overwrite=True (--overwrite on a command line) to replace it"
    )
  dst.parent.mkdir(parents=True, exist_ok=True)
  remove_stale_staging(dst, log_fn)
  token = uuid.uuid4().hex[:8]
  # The lock is taken before the staging directory exists, so no other writer's
  # remove_stale_staging ever sees this one's staging directory without a held lock.
  lock = dst.parent / f".{dst.name}.writer-{token}.lock"
  lock_fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
  fcntl.flock(lock_fd, fcntl.LOCK_EX)
  tmp = dst.parent / f".{dst.name}.incomplete-{token}"
  embed = _EmbeddingCache(embed_fn)
  try:
    tmp.mkdir()
    iterator: Iterable = episodes
    if progress:
      from tqdm import tqdm  # pylint: disable=import-outside-toplevel

      iterator = tqdm(episodes, desc=f"writing {dataset_name}", unit="episode")
    signature = None
    features = serializer = writer = None
    shard_files: list[Path] = []
    shard_lengths: list[int] = []
    digest = hashlib.sha256()
    num_steps = 0
    lengths: list[int] = []
    bounds: list[list[list[float]]] = []  # distinct episode_metadata/volume_bounds, first seen first
    for index, raw in enumerate(iterator):
      where = f"writing {dst}: episode {index}"
      episode = _prepare(raw, where, embed)
      if signature is None:
        signature = schema.episode_signature(episode)
        features = schema.tfds_features(signature)
        serializer = example_serializer.ExampleSerializer(features.get_serialized_info())
      else:
        this = schema.episode_signature(episode)
        if this != signature:
          raise schema.SchemaError(
            f"{where} ({episode['episode_metadata']['file_path']}): layout differs from episode 0: "
            + schema.signature_difference(signature, this)
          )
      example = features.encode_example(_to_tfds_example(episode, jpeg_quality))
      record = serializer.serialize_example(example)
      if writer is None or shard_lengths[-1] == episodes_per_shard:
        if writer is not None:
          writer.close()
        shard_files.append(tmp / f"shard-{len(shard_files):05d}.partial")
        shard_lengths.append(0)
        writer = array_record_module.ArrayRecordWriter(str(shard_files[-1]), "group_size:1")
      writer.write(record)
      digest.update(hashlib.sha256(record).digest())
      shard_lengths[-1] += 1
      lengths.append(int(episode["steps"]["action"].shape[0]))
      episode_bounds = episode["episode_metadata"]["volume_bounds"].tolist()
      if episode_bounds not in bounds:
        bounds.append(episode_bounds)
      num_steps += lengths[-1]
    if writer is not None:
      writer.close()
    if signature is None:
      raise ValueError(f"write_episodes({dataset_name!r}): no episodes to write")

    template = naming.ShardedFileTemplate(
      data_dir=tmp, template=_TEMPLATE, dataset_name=dataset_name, split=SPLIT, filetype_suffix="array_record"
    )
    final_paths = template.sharded_filepaths(len(shard_files))
    for partial, final in zip(shard_files, final_paths):
      os.rename(partial, final)
    split = splits_lib.SplitInfo(
      name=SPLIT,
      shard_lengths=shard_lengths,
      num_bytes=sum(os.path.getsize(p) for p in final_paths),
      filename_template=template,
    )
    dataset_hash = digest.hexdigest()
    info = {
      "dataset_hash": dataset_hash,
      "num_steps": num_steps,
      "cameras": {c: list(hw) for c, hw in signature["cameras"].items()},
      "depth_cameras": signature["depth_cameras"],
      "text_dim": signature["text_dim"],
      "schema": "vdp_jax rlds v1",
      "episode_lengths": lengths,
      _BOUNDS_KEY: bounds,
      **((extra_info() if callable(extra_info) else extra_info) or {}),
    }
    tfds.folder_dataset.write_metadata(
      data_dir=tmp,
      features=features,
      split_infos=[split],
      filename_template=template,
      version=VERSION,
      check_data=False,
      description=description,
      metadata=tfds.core.MetadataDict(info),
    )
    if dst.exists():
      trash = dst.parent / f".{dst.name}.old-{token}"
      os.rename(dst, trash)
      os.rename(tmp, dst)
      _remove_tree(trash)
    else:
      os.rename(tmp, dst)
  except BaseException:
    _remove_tree(tmp)
    raise
  finally:
    lock.unlink(missing_ok=True)
    os.close(lock_fd)
  return WriteSummary(
    path=str(dst),
    num_episodes=sum(shard_lengths),
    num_steps=num_steps,
    cameras=dict(signature["cameras"]),
    dataset_hash=dataset_hash,
  )


# --------------------------------------------------------------------------- reading


def _masked_crc32c(data: bytes) -> int:
  crc = _crc32c(data)
  return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _make_crc_table() -> list[int]:
  table = []
  for n in range(256):
    c = n
    for _ in range(8):
      c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
    table.append(c)
  return table


_CRC_TABLE = _make_crc_table()


def _crc32c(data: bytes) -> int:
  """CRC-32C (Castagnoli), pure python: used on TFRecord length headers (8 bytes) and in tests."""
  crc = 0xFFFFFFFF
  table = _CRC_TABLE
  for byte in data:
    crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
  return crc ^ 0xFFFFFFFF


def write_tfrecord(path: str | os.PathLike, records: Iterable[bytes]) -> None:
  """Writes records with TFRecord framing (length, masked CRC-32C of length, data, masked
  CRC-32C of data), as tf.io.TFRecordWriter does; used to make TFRecord fixtures without TF."""
  with open(path, "wb") as f:
    for record in records:
      header = struct.pack("<Q", len(record))
      f.write(header + struct.pack("<I", _masked_crc32c(header)))
      f.write(record + struct.pack("<I", _masked_crc32c(record)))


class TFRecordFile:
  """Random access to the records of one TFRecord file (index built by one scan of headers)."""

  def __init__(self, path: str | os.PathLike):
    self.path = str(path)
    self._offsets: list[tuple[int, int]] = []
    size = os.path.getsize(self.path)
    with open(self.path, "rb") as f:
      offset = 0
      while offset < size:
        header = f.read(12)
        if len(header) < 12:
          raise ValueError(f"{self.path}: truncated TFRecord header at byte {offset}")
        (length,) = struct.unpack("<Q", header[:8])
        if struct.unpack("<I", header[8:])[0] != _masked_crc32c(header[:8]):
          raise ValueError(f"{self.path}: corrupt TFRecord length header at byte {offset}")
        if offset + 16 + length > size:
          raise ValueError(
            f"{self.path}: truncated TFRecord record at byte {offset} "
            f"(needs {length} bytes, file has {size - offset - 16})"
          )
        self._offsets.append((offset + 12, length))
        offset += 16 + length
        f.seek(offset)
    self._local = threading.local()

  def __len__(self) -> int:
    return len(self._offsets)

  def __getitem__(self, index: int) -> bytes:
    handle = getattr(self._local, "handle", None)
    if handle is None:
      handle = self._local.handle = open(self.path, "rb")  # pylint: disable=consider-using-with
    start, length = self._offsets[index]
    handle.seek(start)
    return handle.read(length)


class _ConcatSource:
  """Global record index over several per-file random-access sources."""

  def __init__(self, sources: Sequence[Any]):
    self._sources = list(sources)
    self._starts = np.cumsum([0] + [len(s) for s in self._sources])

  def __len__(self) -> int:
    return int(self._starts[-1])

  def __getitem__(self, index: int) -> bytes:
    file_index = int(np.searchsorted(self._starts, index, side="right") - 1)
    return self._sources[file_index][index - int(self._starts[file_index])]


class RLDSDataset:
  """Random access to the episodes of one RLDS dataset directory (array_record or TFRecord).

  ``raw(i)`` returns the parsed record: numpy arrays stacked over steps, images still as
  encoded bytes (object arrays), strings as bytes, so a loader decodes only the frames it uses.
  ``episode(i)`` returns the full in-memory schema dict with decoded images.

  Raises (at opening, or in ``raw`` for damage inside a file):
    DatasetError: a shard file is missing, damaged or truncated; naming the directory and the file.
  """

  def __init__(self, path: str | os.PathLike, split: str = SPLIT):
    import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
    from tensorflow_datasets.core import example_parser  # pylint: disable=import-outside-toplevel

    self.path = str(path)
    if not os.path.exists(os.path.join(self.path, "dataset_info.json")):
      raise FileNotFoundError(f"{self.path}: not a TFDS dataset directory (no dataset_info.json)")
    builder = tfds.builder_from_directory(self.path)
    self.name = builder.info.name
    self.features = builder.info.features
    if split not in builder.info.splits:
      raise ValueError(f"{self.path}: no split {split!r}; has {list(builder.info.splits)}")
    self.files = [str(p) for p in builder.info.splits[split].filepaths]
    lengths = list(builder.info.splits[split].shard_lengths)
    # First episode index of each file; None where dataset_info.json does not say (datasets built
    # elsewhere), and an error names all the files.
    self._shard_starts = np.cumsum([0] + lengths) if len(lengths) == len(self.files) else None
    self.file_format = builder.info.file_format.value if builder.info.file_format else "tfrecord"
    if self.file_format not in ("array_record", "tfrecord"):
      raise ValueError(f"{self.path}: unsupported file format {self.file_format!r}")
    for file in self.files:
      if not os.path.exists(file):
        raise DatasetError(f"{self.path}: shard file {os.path.basename(file)} is missing; {_REDO}")
    if self.file_format == "array_record":
      from array_record.python import array_record_data_source  # pylint: disable=import-outside-toplevel

      try:
        self._source = array_record_data_source.ArrayRecordDataSource(self.files)
      except Exception as e:  # Riegeli raises RuntimeError or ValueError on a damaged file
        # Opening every file alone finds the damaged one (the error does not name it).
        for file in self.files:
          try:
            array_record_data_source.ArrayRecordDataSource([file])
          except Exception as file_error:  # pylint: disable=broad-exception-caught
            raise self._shard_error(file, file_error) from e
        raise DatasetError(f"{self.path}: cannot open the shard files: {e}; {_REDO}") from e
    else:
      sources = []
      for file in self.files:
        try:
          sources.append(TFRecordFile(file))
        except ValueError as e:
          raise self._shard_error(file, e) from e
      self._source = _ConcatSource(sources)
    self._parser = example_parser.ExampleParserNp(self.features.get_serialized_info())
    metadata_path = os.path.join(self.path, _METADATA_FILE)
    self.metadata: dict[str, Any] = {}
    if os.path.exists(metadata_path):
      with open(metadata_path, encoding="utf-8") as f:
        self.metadata = json.load(f)
    steps = self.features["steps"].feature
    self.cameras = schema.camera_names(steps["observation"].keys())

  def __len__(self) -> int:
    return len(self._source)

  def _shard_error(self, file: str | None, error: Exception) -> DatasetError:
    detail = f" ({str(error).strip()})" if str(error).strip() else ""  # Riegeli's is empty at times
    if file is None:
      names = ", ".join(os.path.basename(f) for f in self.files)
      return DatasetError(
        f"{self.path}: one of the shard files {names} is damaged or truncated{detail}; {_REDO}"
      )
    size = os.path.getsize(file) if os.path.exists(file) else 0
    return DatasetError(
      f"{self.path}: shard file {os.path.basename(file)} ({size} bytes) is damaged or truncated"
      f"{detail}; {_REDO}"
    )

  def shard_of(self, index: int) -> str | None:
    """The shard file that holds episode ``index``; None where dataset_info.json does not say."""
    if self._shard_starts is None:
      return None
    return self.files[int(np.searchsorted(self._shard_starts, index, side="right") - 1)]

  @property
  def dataset_hash(self) -> str:
    """What the dataset holds: the writer's hash of its records, or, for datasets written
    elsewhere, a hash of dataset_info.json and the file names and sizes. Identifies the data
    (stored with statistics and checkpoints); it does not change when a file is damaged later,
    for which see ``fingerprint``."""
    if "dataset_hash" in self.metadata:
      return self.metadata["dataset_hash"]
    digest = hashlib.sha256()
    with open(os.path.join(self.path, "dataset_info.json"), "rb") as f:
      digest.update(f.read())
    for name in sorted(os.listdir(self.path)):
      digest.update(f"{name}:{os.path.getsize(os.path.join(self.path, name))}".encode())
    return digest.hexdigest()

  def fingerprint(self) -> str:
    """A hash that changes whenever a file of the dataset changes: the key of cached statistics.

    Hashes ``dataset_hash`` and, for every file in the directory, its name, size, mtime and ctime
    (ns) and the first and last 64 KiB of its bytes. A truncated file changes its size; any write
    to a file, even one that keeps its size and sets its mtime back (``touch -r``, ``cp -p``,
    ``rsync -t``), changes its ctime, which no file call can set back; the content blocks cover
    file systems whose timestamps are coarse. A copy of the dataset elsewhere has new ctimes,
    so its statistics are computed once more (a miss, never a stale hit). Not covered: bytes
    that change with no write at all (bit rot inside a file); reading such a record fails with
    the shard's ``DatasetError``.

    Cost, measured on a 2-core box (page cache warm): 0.2 ms for a 0.7 MB, 4-file dataset and
    0.5 ms for a 260 MB, 6-file one, against 190 ms for a full sha256 of the latter (1.4 GB/s)
    and 660 ms for its statistics. A full content hash would cost about a third of the
    computation the cache saves, and on a cold disk or a network file system a full read of
    the dataset each time it is opened, so it is not used.
    """
    digest = hashlib.sha256(self.dataset_hash.encode())
    for name in sorted(os.listdir(self.path)):
      file = os.path.join(self.path, name)
      if not os.path.isfile(file):
        continue
      stat = os.stat(file)
      digest.update(f"\0{name}:{stat.st_size}:{stat.st_mtime_ns}:{stat.st_ctime_ns}".encode())
      with open(file, "rb") as f:
        digest.update(f.read(_FINGERPRINT_BLOCK))
        if stat.st_size > _FINGERPRINT_BLOCK:
          f.seek(max(_FINGERPRINT_BLOCK, stat.st_size - _FINGERPRINT_BLOCK))
          digest.update(f.read(_FINGERPRINT_BLOCK))
    return digest.hexdigest()

  def volume_bounds(self) -> list[tuple[np.ndarray, int]]:
    """Distinct ``episode_metadata/volume_bounds`` of the dataset, each with the first episode
    index that has it: (float64 (2, 3) bounds, episode) pairs.

    Read from metadata.json when the writer recorded them there (cheap); otherwise (datasets
    written elsewhere or before the writer recorded them) from every episode's record.
    """
    if _BOUNDS_KEY in self.metadata:
      return [(np.asarray(b, np.float64), -1) for b in self.metadata[_BOUNDS_KEY]]
    found: list[tuple[np.ndarray, int]] = []
    for index in range(len(self)):
      meta = self.raw(index).get("episode_metadata", {})
      if _BOUNDS_KEY not in meta:
        raise schema.SchemaError(
          f"{self.path}: episode {index}: missing key 'episode_metadata/{_BOUNDS_KEY}'"
        )
      value = np.asarray(meta[_BOUNDS_KEY], np.float64)
      if not any(np.array_equal(value, b) for b, _ in found):
        found.append((value, index))
    return found

  def raw(self, index: int) -> dict[str, Any]:
    """Parsed record ``index`` (see class docstring).

    Raises:
      DatasetError: the record's shard is damaged (naming the shard file).
      schema.SchemaError: a float per-step array (state, action, camera matrices, depth,
        embedding, reward, discount) holds a non-finite value; naming the dataset, episode, key
        and step. Training on it would give NaN statistics and a policy that outputs NaN.
    """
    if not 0 <= index < len(self):
      raise IndexError(f"{self.path}: episode index {index} out of range [0, {len(self)})")
    try:
      record = self._source[index]
    except Exception as e:  # Riegeli raises RuntimeError or ValueError inside a damaged file
      raise self._shard_error(self.shard_of(index), e) from e
    try:
      parsed = self._parser.parse_example(record)
    except Exception as e:  # the parser raises several types for corrupt records
      shard = self.shard_of(index)
      where = f" (shard file {os.path.basename(shard)})" if shard else ""
      raise DatasetError(f"{self.path}: episode {index}{where}: cannot parse record: {e}; {_REDO}") from e
    file_path = _as_str(parsed.get("episode_metadata", {}).get("file_path", b""))
    schema.check_finite_steps(
      parsed["steps"],
      f"{self.path}: episode {index}" + (f" ({file_path})" if file_path else ""),
      hint=f"; {_REDO_NON_FINITE}",
    )
    return parsed

  def episode(self, index: int, decode_images: bool = True) -> dict[str, Any]:
    """Episode ``index`` in the in-memory schema (images decoded unless decode_images=False)."""
    return to_episode(self.raw(index), decode_images=decode_images)


def _as_str(value: Any) -> Any:
  return value.decode("utf-8") if isinstance(value, bytes) else value


def to_episode(raw: Mapping[str, Any], decode_images: bool = True) -> dict[str, Any]:
  """Turns a parsed record (``RLDSDataset.raw``) into the in-memory schema dict."""
  steps = raw["steps"]
  obs = {}
  for key, value in steps["observation"].items():
    if key.startswith("image_") and decode_images and value.dtype == object:
      obs[key] = np.stack([decode_image(b) for b in value]) if len(value) else value
    else:
      obs[key] = value
  out_steps = {k: v for k, v in steps.items() if k != "observation"}
  out_steps["observation"] = obs
  if "language_instruction" in out_steps:
    texts = out_steps["language_instruction"]
    out_steps["language_instruction"] = _as_str(texts[0]) if len(texts) else ""
  meta = {k: _as_str(v) for k, v in raw.get("episode_metadata", {}).items()}
  return {"steps": out_steps, "episode_metadata": meta}


def read_episodes(path: str | os.PathLike, decode_images: bool = True) -> Iterator[dict[str, Any]]:
  """Yields the episodes of the dataset at ``path`` in the in-memory schema, in order."""
  dataset = RLDSDataset(path)
  for index in range(len(dataset)):
    yield dataset.episode(index, decode_images=decode_images)


def _format_bounds(bounds: np.ndarray) -> str:
  return str(tuple(tuple(round(float(v), 6) for v in row) for row in bounds))


def check_dataset_bounds(
  datasets: Sequence[str | os.PathLike | RLDSDataset], bounds: Any, *, atol: float = _BOUNDS_ATOL
) -> None:
  """Checks that every dataset's stored volume bounds equal the model's (paper Sec. III-A).

  Each episode stores the box its converter or collector meant the voxel volume to cover
  (``episode_metadata/volume_bounds``); a model trained with another box lifts the images into
  a volume that misses part of the scene, silently. Call once before training with
  ``config.model.volume.bounds``.

  Args:
    datasets: RLDS dataset directories (or opened ``RLDSDataset``s).
    bounds: the configured ((xmin, ymin, zmin), (xmax, ymax, zmax)), metres.
    atol: absolute tolerance in metres (the stored bounds are float32).

  Raises:
    ValueError: naming the dataset path (and the first episode with the differing bounds when
      read from the records), the stored and the configured bounds, and which coordinates
      differ.
  """
  want = geometry.check_bounds(bounds)
  for item in datasets:
    dataset = item if isinstance(item, RLDSDataset) else RLDSDataset(item)
    for stored, episode in dataset.volume_bounds():
      if stored.shape != (2, 3):
        raise ValueError(
          f"{dataset.path}: key 'episode_metadata/{_BOUNDS_KEY}': expected shape (2, 3), got {stored.shape}"
        )
      differ = np.abs(stored - want) > atol
      if not differ.any():
        continue
      names = [
        f"{axis}{side} {stored[row, col]:.6g} vs {want[row, col]:.6g}"
        for row, side in enumerate(("min", "max"))
        for col, axis in enumerate("xyz")
        if differ[row, col]
      ]
      where = f"{dataset.path}" + (f" episode {episode}" if episode >= 0 else "")
      raise ValueError(
        f"{where}: stored episode_metadata/{_BOUNDS_KEY} {_format_bounds(stored)} differ from "
        f"config.model.volume.bounds {_format_bounds(want)} at {', '.join(names)} (stored vs "
        "configured); train with the bounds the data was made for, or convert / collect it "
        "again with these bounds (--volume_bounds)"
      )
