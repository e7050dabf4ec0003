"""Write {instruction: embedding} of every MJX task with the default frozen text encoder, for
launch/gpu/collect_with_embeddings.py on hosts without the encoder's weights.

    python launch/gpu/make_instruction_embeddings.py --out=launch/gpu/instruction_embeddings.json
"""

import argparse
import json

import numpy as np

from vdp_jax import envs
from vdp_jax.data import rlds

if __name__ == "__main__":
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default="launch/gpu/instruction_embeddings.json")
  args = parser.parse_args()
  instructions = sorted(set(envs.INSTRUCTIONS.values()))
  vectors = np.asarray(rlds.default_embed_fn()(instructions), np.float32)
  with open(args.out, "w") as f:
    json.dump({text: vec.tolist() for text, vec in zip(instructions, vectors)}, f)
  print(f"wrote {len(instructions)} embeddings of width {vectors.shape[1]} to {args.out}")
