"""Training input pipeline: shuffled, weighted mixtures of RLDS datasets, parallel workers,
prefetch, and global batches sharded over the ``data`` axis of a device mesh.

Every host runs the same deterministic sampler over *global* batches (seeded by batch number),
and loads only its own rows ``[p * B / P, (p + 1) * B / P)``, so hosts never read the same
sample and no coordination is needed; ``jax.make_array_from_process_local_data`` then
assembles the global ``jax.Array``. Per-sample augmentation is seeded by (seed, batch, row), so
a batch is identical whatever the number of workers or their kind (threads or processes).

Sampling: each row picks a dataset with the mixture weights, then the next (episode, step) of
that dataset's own shuffled epoch. An epoch visits every step once: episodes are shuffled and
cut into windows of ``shuffle_window_episodes`` episodes, and the steps of each window are
shuffled (a block shuffle, like an interleave + shuffle buffer), so each episode record is
parsed about once per epoch instead of once per sample, while a batch still mixes many
episodes. Work is routed to workers by episode so each worker's LRU of parsed episodes holds
its share of the window. The stream is infinite; memory is bounded by the prefetch depth and
the LRUs.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import multiprocessing
import os
import queue
import tempfile
import threading
import uuid
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from vdp_jax.data import rlds, schema, transforms


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
  """Loader settings.

  Attributes:
    batch_size: global batch size (all hosts together); divisible by the process count.
    sample: what a sample holds (cameras, horizons, frame size, augmentation).
    seed: sampler / augmentation seed.
    num_workers: parallel sample builders (0: build in the calling thread).
    worker_type: "thread" or "process" (spawned; images come back through shared-memory batch
      buffers, not pickles). Threads share one episode cache but stop scaling at about 4
      workers (the per-sample Python work holds the GIL); use processes on many-core hosts
      (BENCHMARKS.md, "Data loader").
    prefetch_batches: batches being built ahead of the consumer.
    shuffle_window_episodes: episodes whose steps are shuffled together (0: shuffle all steps of
      the dataset at once, so nearly every sample parses its episode record).
    episode_cache: parsed episodes kept per worker (LRU); None: enough for a window.
    augment: apply ``sample.frames.augment`` (False for evaluation).
  """

  batch_size: int = 64
  sample: transforms.SampleConfig = transforms.SampleConfig()
  seed: int = 0
  num_workers: int = 4
  worker_type: str = "thread"
  prefetch_batches: int = 2
  shuffle_window_episodes: int = 64
  episode_cache: int | None = None
  augment: bool = True

  def __post_init__(self):
    if self.batch_size < 1:
      raise ValueError(f"LoaderConfig.batch_size must be >= 1; got {self.batch_size}")
    if self.worker_type not in ("thread", "process"):
      raise ValueError(f"LoaderConfig.worker_type must be 'thread' or 'process'; got {self.worker_type!r}")
    if (
      self.num_workers < 0
      or self.prefetch_batches < 1
      or self.shuffle_window_episodes < 0
      or (self.episode_cache is not None and self.episode_cache < 1)
    ):
      raise ValueError(
        "LoaderConfig needs num_workers >= 0, prefetch_batches >= 1, "
        "shuffle_window_episodes >= 0, episode_cache >= 1; got "
        f"{self.num_workers}, {self.prefetch_batches}, {self.shuffle_window_episodes}, "
        f"{self.episode_cache}"
      )

  def cache_size(self, shared: bool) -> int:
    """LRU capacity of one builder: a window (plus the next one's start) over its workers."""
    if self.episode_cache is not None:
      return self.episode_cache
    window = self.shuffle_window_episodes or 32
    share = 1 if shared else max(1, self.num_workers)
    return max(4, -(-2 * window // share))


def episode_lengths(dataset: rlds.RLDSDataset) -> np.ndarray:
  """(num_episodes,) step counts: from the writer's metadata, else by parsing every record."""
  lengths = dataset.metadata.get("episode_lengths")
  if lengths is not None and len(lengths) == len(dataset):
    return np.asarray(lengths, np.int64)
  return np.asarray([len(dataset.raw(i)["steps"]["action"]) for i in range(len(dataset))], np.int64)


class _SampleBuilder:
  """Builds samples from (dataset, episode, step, seed) specs; one per worker process, or one
  shared by worker threads (the LRU is locked; readers are thread-safe)."""

  def __init__(self, paths: Sequence[str], config: LoaderConfig, shared: bool = True):
    self.datasets = [rlds.RLDSDataset(p) for p in paths]
    self.config = config
    self._capacity = config.cache_size(shared)
    self._cache: collections.OrderedDict = collections.OrderedDict()
    self._lock = threading.Lock()

  def _episode(self, d: int, e: int):
    key = (d, e)
    with self._lock:
      if key in self._cache:
        self._cache.move_to_end(key)
        return self._cache[key]
    raw = self.datasets[d].raw(e)
    entry = (
      raw,
      transforms.window_indices(
        len(raw["steps"]["action"]), self.config.sample.obs_horizon, self.config.sample.action_horizon
      ),
      transforms.aux_points(raw["steps"]["observation"]["state"], self.config.sample.max_aux_points),
    )
    with self._lock:
      self._cache[key] = entry
      while len(self._cache) > self._capacity:
        self._cache.popitem(last=False)
    return entry

  def build_into(
    self, specs: np.ndarray, images: np.ndarray, positions: np.ndarray
  ) -> list[dict[str, np.ndarray]]:
    """Like ``build``, but writes each sample's images into ``images[positions[i]]`` (a batch
    buffer shared with the consumer) and returns the samples without them."""
    samples = self.build(specs)
    for position, sample in zip(positions, samples):
      images[position] = sample.pop(schema.IMAGES)
    return samples

  def build(self, specs: np.ndarray) -> list[dict[str, np.ndarray]]:
    """Samples of (dataset, episode, step, batch number, row) rows, in order."""
    out = []
    for d, e, t, s0, s1 in specs.tolist():
      raw, windows, aux = self._episode(d, e)
      rng = np.random.default_rng([self.config.seed, s0, s1]) if self.config.augment else None
      try:
        out.append(transforms.make_sample(raw, t, self.config.sample, rng, windows, aux))
      except (ValueError, KeyError, IndexError) as err:
        raise ValueError(
          f"{self.datasets[d].path}: episode {e} step {t}: {type(err).__name__}: {err}"
        ) from err
    return out


_PROCESS_BUILDER: _SampleBuilder | None = None


def _process_init(paths, config):
  global _PROCESS_BUILDER  # pylint: disable=global-statement
  _PROCESS_BUILDER = _SampleBuilder(paths, config, shared=False)


_PROCESS_SLOTS: dict[str, np.ndarray] = {}


def _process_build(specs, positions, slot_path, slot_shape):
  slot = _PROCESS_SLOTS.get(slot_path)
  if slot is None:
    slot = _PROCESS_SLOTS[slot_path] = np.memmap(slot_path, np.uint8, "r+", shape=slot_shape)
  return _PROCESS_BUILDER.build_into(specs, slot, positions)


def _stack(samples: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
  return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


class Loader:
  """Infinite iterator of training batches from a weighted mixture of RLDS datasets.

  Yields dicts with the sample keys of ``vdp_jax.data.transforms`` batched along axis 0:
  numpy arrays of this host's rows (B / process_count) when ``mesh`` is None, otherwise global
  ``jax.Array``s of batch B sharded over ``mesh``'s ``data_axis``.

  Example:
    loader = Loader(["/data/libero_spatial", "/data/libero_object"], LoaderConfig(batch_size=64),
                    weights=[1, 1], mesh=mesh)
    policy = make_policy(config, norm_stats=loader.norm_stats())  # vdp_jax.models
    for batch in loader: ...

  ``start_batch=k`` starts the stream at global batch k (a resumed run passes its step), so it
  yields exactly what an uninterrupted stream yields from its k-th batch on.
  """

  def __init__(
    self,
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    config: LoaderConfig,
    weights: Sequence[float] | None = None,
    mesh=None,
    data_axis: str = "data",
    process_index: int | None = None,
    process_count: int | None = None,
    start_batch: int = 0,
  ):
    if isinstance(paths, (str, os.PathLike)):
      paths = [paths]
    self.paths = [str(p) for p in paths]
    if not self.paths:
      raise ValueError("Loader needs at least one dataset path")
    weights = np.ones(len(self.paths)) if weights is None else np.asarray(weights, np.float64)
    if weights.shape != (len(self.paths),) or np.any(weights < 0) or weights.sum() <= 0:
      raise ValueError(
        f"weights must be {len(self.paths)} non-negative numbers with a positive sum; got {weights!r}"
      )
    self.weights = weights / weights.sum()
    if int(start_batch) < 0:
      raise ValueError(f"start_batch must be >= 0, got {start_batch}")
    # A resumed run starts its stream at the global batch it stopped at, so it sees exactly the
    # batches an uninterrupted run would: the sampler is deterministic, and skipping replays only
    # the index arithmetic (no image is decoded).
    self.start_batch = int(start_batch)
    self.config = config
    self.mesh = mesh
    self.data_axis = data_axis
    if process_index is None or process_count is None:
      import jax  # pylint: disable=import-outside-toplevel

      process_index, process_count = jax.process_index(), jax.process_count()
    if config.batch_size % process_count:
      raise ValueError(
        f"batch_size {config.batch_size} must be divisible by the process count {process_count}"
      )
    self.process_index, self.process_count = int(process_index), int(process_count)
    self.local_batch_size = config.batch_size // process_count
    self._builder = _SampleBuilder(self.paths, config)
    self._check_datasets()
    self._steps = []  # per dataset: (N, 2) int64 (episode, step) of every step
    for dataset in self._builder.datasets:
      lengths = episode_lengths(dataset)
      episodes = np.repeat(np.arange(len(lengths)), lengths)
      starts = np.repeat(np.cumsum(lengths) - lengths, lengths)
      self._steps.append(np.stack([episodes, np.arange(len(episodes)) - starts], 1))

  def _check_datasets(self) -> None:
    cameras = self.config.sample.cameras
    dims = set()
    first = self._builder.datasets[0]
    for dataset in self._builder.datasets:
      missing = [c for c in (cameras or ()) if c not in dataset.cameras]
      if missing:
        raise ValueError(
          f"{dataset.path}: has cameras {dataset.cameras}, not {missing}; set "
          "SampleConfig.cameras to cameras every dataset has"
        )
      if cameras is None and dataset.cameras != first.cameras:
        raise ValueError(
          f"{dataset.path}: cameras {dataset.cameras} differ from {first.path}'s "
          f"{first.cameras}; set SampleConfig.cameras to cameras every dataset has"
        )
      if self.config.sample.depth:
        observation = dataset.features["steps"]["observation"].keys()
        for cam in cameras or dataset.cameras:
          if f"depth_{cam}" not in observation:
            raise ValueError(
              f"{dataset.path}: no key 'steps/observation/depth_{cam}' (float32 (H, W) metres), which "
              "SampleConfig.depth=True (the GT-depth ablation) needs; collect the data with "
              "`python -m vdp_jax.collect --depth` or convert it with depth"
            )
      dims.add(dataset.features["steps"]["language_embedding"].shape)
    if len(dims) > 1:
      raise ValueError(
        f"datasets have different language_embedding widths {sorted(dims)}; embed all "
        "with the same text encoder"
      )

  def norm_stats(self, cache_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Min/max statistics of the mixture (cached per dataset; see transforms.compute_norm_stats)."""
    return transforms.merge_norm_stats(
      [transforms.compute_norm_stats(d, cache_dir) for d in self._builder.datasets]
    )

  # ------------------------------------------------------------------------- sampling

  def _epoch_order(self, d: int, epoch: int) -> np.ndarray:
    """Indices into self._steps[d] in the visiting order of one epoch (block shuffle)."""
    rng = np.random.default_rng([self.config.seed, d, epoch])
    steps = self._steps[d]
    window = self.config.shuffle_window_episodes
    if window == 0:
      return rng.permutation(len(steps))
    num_episodes = int(steps[-1, 0]) + 1
    starts = np.searchsorted(steps[:, 0], np.arange(num_episodes + 1))  # (E + 1,) first row per episode
    episodes = rng.permutation(num_episodes)
    order = []
    for begin in range(0, num_episodes, window):
      rows = np.concatenate([np.arange(starts[e], starts[e + 1]) for e in episodes[begin : begin + window]])
      order.append(rng.permutation(rows))
    return np.concatenate(order)

  def _global_specs(self) -> Iterator[np.ndarray]:
    """(B, 5) int64 rows (dataset, episode, step, batch number, row) of each global batch."""
    seed = self.config.seed
    pointers = [0] * len(self.paths)
    epochs = [0] * len(self.paths)
    perms = [self._epoch_order(d, 0) for d in range(len(self.paths))]
    batch_number = 0
    while True:
      choice = np.random.default_rng([seed, 1 << 30, batch_number]).choice(
        len(self.paths), size=self.config.batch_size, p=self.weights
      )
      rows = np.empty((self.config.batch_size, 5), np.int64)
      for row, d in enumerate(choice):
        if pointers[d] == len(perms[d]):
          epochs[d] += 1
          perms[d] = self._epoch_order(d, epochs[d])
          pointers[d] = 0
        episode, step = self._steps[d][perms[d][pointers[d]]]
        pointers[d] += 1
        rows[row] = (d, episode, step, batch_number, row)
      if batch_number >= self.start_batch:
        yield rows
      batch_number += 1

  @property
  def local_rows(self) -> tuple[int, int]:
    """[lo, hi): the rows of every global batch this process loads (process p of P: p * B / P on)."""
    lo = self.process_index * self.local_batch_size
    return lo, lo + self.local_batch_size

  def _local_specs(self) -> Iterator[np.ndarray]:
    lo, hi = self.local_rows
    for rows in self._global_specs():
      yield rows[lo:hi]

  def _local_batches(self) -> Iterator[dict[str, np.ndarray]]:
    config = self.config
    specs = self._local_specs()
    if config.num_workers == 0:
      for rows in specs:
        yield _stack(self._builder.build(rows))
      return
    # Images are written by the workers straight into one of num_slots batch buffers (shared
    # files in /dev/shm for processes), so they never go through pickling; the consumer gets a
    # copy, and a slot is reused only after its batch was handed out.
    sample = config.sample
    cameras = sample.cameras or self._builder.datasets[0].cameras
    slot_shape = (
      (self.local_batch_size, sample.obs_horizon, len(cameras)) + tuple(sample.frames.image_hw) + (3,)
    )
    num_slots = config.prefetch_batches + 1
    slot_paths: list[str] = []
    if config.worker_type == "thread":
      executor = concurrent.futures.ThreadPoolExecutor(config.num_workers, thread_name_prefix="vdp_loader")
      slots = [np.empty(slot_shape, np.uint8) for _ in range(num_slots)]
      thread_slots = slots
      submit = lambda rows, positions, k: executor.submit(
        self._builder.build_into, rows, thread_slots[k], positions
      )
    else:
      shm = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
      slot_paths = [
        os.path.join(shm, f"vdp_loader_{os.getpid()}_{uuid.uuid4().hex[:8]}_{k}") for k in range(num_slots)
      ]
      slots = [np.memmap(p, np.uint8, "w+", shape=slot_shape) for p in slot_paths]
      executor = concurrent.futures.ProcessPoolExecutor(
        config.num_workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_process_init,
        initargs=(self.paths, config),
      )
      submit = lambda rows, positions, k: executor.submit(
        _process_build, rows, positions, slot_paths[k], slot_shape
      )
    # Rows go to workers by episode (so each worker's LRU serves its own episodes); the parts
    # come back in row order; prefetch_batches batches are in flight.
    pending: collections.deque = collections.deque()
    submitted = 0
    try:
      while True:
        while len(pending) < config.prefetch_batches:
          rows = next(specs)
          owner = (rows[:, 0] * 7919 + rows[:, 1]) % config.num_workers  # (B,) worker of each row
          parts = [np.nonzero(owner == w)[0] for w in range(config.num_workers)]
          slot = submitted % num_slots
          pending.append((slot, [(part, submit(rows[part], part, slot)) for part in parts if len(part)]))
          submitted += 1
        slot, futures = pending.popleft()
        samples: list = [None] * self.local_batch_size
        for part, future in futures:
          for index, item in zip(part, future.result()):
            samples[index] = item
        batch = _stack(samples)
        batch[schema.IMAGES] = np.array(slots[slot])
        yield {key: batch[key] for key in (schema.IMAGES, *samples[0])}
    finally:
      for _, futures in pending:
        for _, future in futures:
          future.cancel()
      executor.shutdown(wait=True, cancel_futures=True)
      del slots
      for path in slot_paths:
        if os.path.exists(path):
          os.remove(path)

  def shard(self, local_batch: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """This host's rows -> global jax.Arrays sharded along axis 0 over the mesh's data axis."""
    import jax  # pylint: disable=import-outside-toplevel
    from jax.sharding import NamedSharding, PartitionSpec  # pylint: disable=import-outside-toplevel

    if self.config.batch_size % self.mesh.shape[self.data_axis]:
      raise ValueError(
        f"batch_size {self.config.batch_size} must be divisible by the mesh's "
        f"{self.data_axis!r} axis size {self.mesh.shape[self.data_axis]}"
      )
    out = {}
    for key, value in local_batch.items():
      sharding = NamedSharding(self.mesh, PartitionSpec(self.data_axis, *([None] * (value.ndim - 1))))
      out[key] = jax.make_array_from_process_local_data(
        sharding, value, (self.config.batch_size,) + value.shape[1:]
      )
    return out

  def __iter__(self) -> Iterator[dict[str, Any]]:
    batches = self._local_batches()
    if self.mesh is None:
      yield from batches
      return
    # Transfer the next batch while the consumer computes on this one.
    ready: queue.Queue = queue.Queue(maxsize=2)
    stop = threading.Event()
    done = object()

    def produce():
      try:
        for batch in batches:
          if stop.is_set():
            break
          ready.put(self.shard(batch))
      except BaseException as err:  # re-raised in the consumer
        ready.put(err)
      finally:
        ready.put(done)

    thread = threading.Thread(target=produce, daemon=True, name="vdp_loader_device")
    thread.start()
    try:
      while True:
        item = ready.get()
        if item is done:
          return
        if isinstance(item, BaseException):
          raise item
        yield item
    finally:
      stop.set()
      while thread.is_alive():
        try:
          ready.get(timeout=0.1)
        except queue.Empty:
          pass
      batches.close()
