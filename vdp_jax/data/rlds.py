"""Write and read RLDS datasets in the vdp_jax schema with TFDS, without TensorFlow.

Files on disk are a standard TFDS dataset directory (``dataset_info.json``, ``features.json``,
``metadata.json`` and ``<name>-train.array_record-0000i-of-0000n`` shards, one record per
episode) that ``tfds.builder_from_directory(path).as_data_source()`` reads. TFDS's own
writer needs TensorFlow only to encode images, so the writer here encodes JPEGs with PIL,
serializes with TFDS's ``ExampleSerializer`` (protobuf only), writes with ``array_record`` and
lets ``tfds.folder_dataset.write_metadata`` produce the metadata. Reading parses records with
TFDS's numpy ``ExampleParserNp``; datasets built elsewhere in TFRecord format (e.g. OpenVLA's
RLDS) are read through a plain TFRecord framing reader.

Writing is atomic: everything goes to a hidden temporary directory next to ``dst`` that is
renamed to ``dst`` only when complete, so a crash or a bad episode leaves no half-written
dataset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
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

  Returns:
    A ``WriteSummary``.

  Raises:
    schema.SchemaError: an episode does not match the schema, or its layout (cameras, image
      sizes, depth, text width, metadata keys) differs from the first episode's; the message
      names the episode, the file it came from and the key.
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
    raise FileExistsError(f"dst {dst} exists; pass overwrite=True to replace it")
  dst.parent.mkdir(parents=True, exist_ok=True)
  tmp = dst.parent / f".{dst.name}.incomplete-{uuid.uuid4().hex[:8]}"
  tmp.mkdir()
  embed = _EmbeddingCache(embed_fn)
  try:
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
      where = f"{dataset_name} episode {index}"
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
      trash = dst.parent / f".{dst.name}.old-{uuid.uuid4().hex[:8]}"
      os.rename(dst, trash)
      os.rename(tmp, dst)
      _remove_tree(trash)
    else:
      os.rename(tmp, dst)
  except BaseException:
    _remove_tree(tmp)
    raise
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
    files = [str(p) for p in builder.info.splits[split].filepaths]
    self.file_format = builder.info.file_format.value if builder.info.file_format else "tfrecord"
    if self.file_format == "array_record":
      from array_record.python import array_record_data_source  # pylint: disable=import-outside-toplevel

      self._source = array_record_data_source.ArrayRecordDataSource(files)
    elif self.file_format == "tfrecord":
      self._source = _ConcatSource([TFRecordFile(f) for f in files])
    else:
      raise ValueError(f"{self.path}: unsupported file format {self.file_format!r}")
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

  @property
  def dataset_hash(self) -> str:
    """Content hash (from the writer) or, for foreign datasets, a hash of info + file sizes."""
    if "dataset_hash" in self.metadata:
      return self.metadata["dataset_hash"]
    digest = hashlib.sha256()
    with open(os.path.join(self.path, "dataset_info.json"), "rb") as f:
      digest.update(f.read())
    for name in sorted(os.listdir(self.path)):
      digest.update(f"{name}:{os.path.getsize(os.path.join(self.path, name))}".encode())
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
    """Parsed record ``index`` (see class docstring)."""
    if not 0 <= index < len(self):
      raise IndexError(f"{self.path}: episode index {index} out of range [0, {len(self)})")
    try:
      return self._parser.parse_example(self._source[index])
    except Exception as e:  # the parser raises several types for corrupt records
      raise ValueError(f"{self.path}: episode {index}: cannot parse record: {e}") from e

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
