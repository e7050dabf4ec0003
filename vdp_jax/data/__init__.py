"""RLDS data for vdp_jax: one trajectory schema, TFDS files without TensorFlow, transforms and
the training loader.

    from vdp_jax.data import rlds, loader
    rlds.write_episodes(episodes, "data/my_task", "my_task")          # atomic, validated
    for episode in rlds.read_episodes("data/my_task"): ...
    batches = loader.Loader(["data/libero_spatial"], loader.LoaderConfig(batch_size=64), mesh=mesh)
"""

from vdp_jax.data.loader import Loader, LoaderConfig
from vdp_jax.data.rlds import RLDSDataset, WriteSummary, read_episodes, write_episodes
from vdp_jax.data.schema import SchemaError, validate_episode
from vdp_jax.data.transforms import FrameConfig, SampleConfig, compute_norm_stats

__all__ = [
  "FrameConfig",
  "Loader",
  "LoaderConfig",
  "RLDSDataset",
  "SampleConfig",
  "SchemaError",
  "WriteSummary",
  "compute_norm_stats",
  "read_episodes",
  "validate_episode",
  "write_episodes",
]
