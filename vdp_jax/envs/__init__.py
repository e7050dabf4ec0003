"""MJX tabletop tasks: registry and ``make``.

``make(name, **config_fields)`` builds a task with an ``EnvConfig``; ``TASKS`` lists the
registered names.
"""

from __future__ import annotations

import dataclasses

from vdp_jax.envs.base import EnvConfig, State, TabletopEnv, WORKSPACE
from vdp_jax.envs.perturb import Perturbation
from vdp_jax.envs.hook_cube import HookCube
from vdp_jax.envs.insert_peg import InsertPeg
from vdp_jax.envs.place_sphere import PlaceSphere
from vdp_jax.envs.poke_cube import PokeCube
from vdp_jax.envs.stack_pyramid import StackPyramid

_REGISTRY: dict[str, type[TabletopEnv]] = {}


def register(cls: type[TabletopEnv]) -> type[TabletopEnv]:
  _REGISTRY[cls.name] = cls
  return cls


for _cls in (PokeCube, PlaceSphere, HookCube, StackPyramid, InsertPeg):
  register(_cls)

TASKS = tuple(_REGISTRY)
# Each task's language instruction (a class attribute: no model is built to read it).
INSTRUCTIONS = {name: cls.instruction for name, cls in _REGISTRY.items()}
# And its rewrites for the language perturbation (Perturbation.paraphrase).
PARAPHRASES = {name: cls.paraphrases for name, cls in _REGISTRY.items()}


def make(name: str, config: EnvConfig | None = None, **fields) -> TabletopEnv:
  """Builds task ``name``; keyword ``fields`` override ``EnvConfig`` fields."""
  if name not in _REGISTRY:
    raise ValueError(f"unknown task {name!r}; registered tasks: {sorted(_REGISTRY)}")
  config = config or EnvConfig()
  if isinstance(fields.get("perturbation"), dict):
    fields["perturbation"] = Perturbation.from_dict(fields["perturbation"])
  return _REGISTRY[name](dataclasses.replace(config, **fields))


__all__ = [
  "EnvConfig",
  "State",
  "TabletopEnv",
  "Perturbation",
  "INSTRUCTIONS",
  "TASKS",
  "make",
  "register",
  "WORKSPACE",
  "PokeCube",
  "PlaceSphere",
  "HookCube",
  "StackPyramid",
  "InsertPeg",
]
