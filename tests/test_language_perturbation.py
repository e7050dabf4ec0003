"""The language perturbation (Perturbation.paraphrase, the paper's Table III "Language"): which
rewrite each episode is told, how the evaluator embeds them, and the checks that a rewrite lives
in the same embedding space as what the policy was trained with."""

from __future__ import annotations


import ml_collections
import numpy as np
import pytest

import mujoco.mjx  # noqa: F401  (sim extra: fail, not skip, when missing)

from vdp_jax import envs, evaluate
from vdp_jax.data import rlds
from vdp_jax.envs import perturb
from vdp_jax.envs.poke_cube import PokeCube
from vdp_jax.eval import rollout

from data_fixtures import fake_embed, make_episode

PARAPHRASE = perturb.Perturbation(paraphrase=True)


def test_every_task_has_four_distinct_rewrites_of_its_instruction():
  assert sorted(envs.PARAPHRASES) == sorted(envs.TASKS)
  for name, rewrites in envs.PARAPHRASES.items():
    assert len(rewrites) == 4 and len(set(rewrites)) == 4, name
    assert envs.INSTRUCTIONS[name] not in rewrites and all(r.strip() == r and r for r in rewrites), name


def test_episode_i_is_told_rewrite_i_mod_k_and_the_draws_record_it():
  env = envs.make("hook_cube", render=False, perturbation=PARAPHRASE)
  assert env.instruction_indices(6).tolist() == [0, 1, 2, 3, 0, 1]
  assert perturb.Perturbation.parse("paraphrase=true") == PARAPHRASE
  assert PARAPHRASE.changed() == {"paraphrase": True}
  # Nothing is drawn per reset for a rewrite: the draws are the indices alone (no compile).
  assert rollout.perturbation_draws(env, rollout.EvalConfig(num_episodes=5)) == {
    "instruction_index": [0, 1, 2, 3, 0]
  }
  # With a camera move as well, both are recorded.
  both = envs.make(
    "hook_cube", render=False, perturbation=perturb.Perturbation(paraphrase=True, camera_rot=0.1)
  )
  draws = rollout.perturbation_draws(both, rollout.EvalConfig(num_episodes=3))
  assert sorted(draws) == ["camera_rot_deg", "instruction_index"] and draws["instruction_index"] == [0, 1, 2]
  # The nominal task: every episode the task's own instruction (index -1).
  nominal = envs.make("hook_cube", render=False)
  assert nominal.instruction_indices(3).tolist() == [-1, -1, -1]


def test_a_task_without_rewrites_refuses_the_paraphrase_level():
  class Unworded(PokeCube):
    paraphrases = ()

  with pytest.raises(ValueError, match=r"Unworded\.paraphrases is empty"):
    Unworded(envs.EnvConfig(render=False, perturbation=PARAPHRASE))


def _config(path: str) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict({"data": {"paths": (path,)}})


def _dataset(directory, instruction: str, embed_fn=None) -> str:
  episode = make_episode(num_steps=4, hw=(8, 8), cameras=("front",), instruction=instruction)
  rlds.write_episodes([episode], directory, "one_demo", embed_fn=embed_fn)
  return str(directory)


def test_rewrites_are_embedded_by_the_encoder_the_training_data_was(tmp_path):
  """With the default frozen encoder (MiniLM, the `text` extra): the nominal embedding is the
  dataset's stored one; under paraphrase each episode gets its rewrite's embedding, the same as
  embedding the rewrite directly, and different from the trained-with one. A dataset embedded by
  another encoder, or trained with another instruction, is refused with its path."""
  env = envs.make("hook_cube", render=False, perturbation=PARAPHRASE)
  trained = _dataset(tmp_path / "minilm", env.instruction)  # embed_fn None: the default encoder
  stored = np.asarray(rlds.RLDSDataset(trained).raw(0)["steps"]["language_embedding"][0])
  nominal_env = envs.make("hook_cube", render=False)
  vector, record = evaluate.instruction_embedding(_config(trained), nominal_env, 5)
  np.testing.assert_array_equal(vector, stored)
  assert record == {}

  told, record = evaluate.instruction_embedding(_config(trained), env, 6)
  direct = rlds.default_embed_fn()(list(env.paraphrases))
  assert told.shape == (6, stored.shape[0]) and told.dtype == np.float32
  np.testing.assert_allclose(told, direct[[0, 1, 2, 3, 0, 1]], atol=1e-5)
  # The report's record: the rewrites and each one's cosine to the trained-with embedding, in
  # float64 from the stored vector; near the original in the encoder's space, not equal to it.
  assert record["instructions"] == list(env.paraphrases)
  d64, s64 = direct.astype(np.float64), stored.astype(np.float64)
  cosine = d64 @ s64 / (np.linalg.norm(d64, axis=1) * np.linalg.norm(s64))
  np.testing.assert_allclose(record["instruction_cosine"], cosine, atol=2e-4)
  assert (cosine > 0.3).all() and (cosine < 0.999).all()
  # Without the dataset on disk the rewrites are embedded the same way.
  again, record_again = evaluate.instruction_embedding(_config(""), env, 6)
  np.testing.assert_allclose(again, told, atol=1e-5)
  np.testing.assert_allclose(record_again["instruction_cosine"], record["instruction_cosine"], atol=2e-4)

  other_encoder = _dataset(tmp_path / "fake", env.instruction, embed_fn=fake_embed)
  with pytest.raises(
    ValueError, match=f"does not reproduce the instruction embedding stored in {other_encoder}"
  ):
    evaluate.instruction_embedding(_config(other_encoder), env, 4)
  other_task = _dataset(tmp_path / "other", "pick up the red block", embed_fn=fake_embed)
  with pytest.raises(ValueError, match="with the instruction 'pick up the red block', not the task's"):
    evaluate.instruction_embedding(_config(other_task), env, 4)


def test_evaluate_refuses_a_paraphrase_without_a_checkpoint(capsys):
  with pytest.raises(SystemExit) as exit_info:
    evaluate.main(["--policy=expert", "--perturb=paraphrase=true"])
  assert exit_info.value.code == 2 and "changes only what a trained policy is told" in capsys.readouterr().err
