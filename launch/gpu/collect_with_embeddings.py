"""`python -m vdp_jax.collect` on a host without the text encoder's weights (a GPU box, say).

The instruction embeddings come from a JSON table {instruction: [D floats]} made where the
weights are installed (launch/gpu/make_instruction_embeddings.py), so the datasets are the same
as a normal collect's. An instruction missing from the table is an error that names it.

    python launch/gpu/collect_with_embeddings.py --embeddings=launch/gpu/instruction_embeddings.json \
        --task=poke_cube --episodes=100 --dst=data/poke_cube_64px_100ep --image_size=64
"""

import argparse
import json

import numpy as np

from vdp_jax import collect
from vdp_jax.data import rlds


def table_embed_fn(path):
  with open(path) as f:
    table = json.load(f)

  def embed(texts):
    missing = [t for t in texts if t not in table]
    if missing:
      raise KeyError(f"{path}: no embedding for instruction(s) {missing}; have {sorted(table)}")
    return np.asarray([table[t] for t in texts], np.float32)

  return embed


if __name__ == "__main__":
  parser = argparse.ArgumentParser(add_help=False)
  parser.add_argument("--embeddings", required=True, help="JSON {instruction: embedding}")
  args, rest = parser.parse_known_args()
  embed = table_embed_fn(args.embeddings)
  rlds.default_embed_fn = lambda: embed  # rlds's embedding cache asks for the encoder here
  collect.main(rest)
