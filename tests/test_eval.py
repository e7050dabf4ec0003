"""Closed-loop evaluator: expert near 100%, random near 0% through the same jitted path;
bad policy output stops with a clear message; report, GIF and plot are written."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# The simulation extra (pyproject [sim]: mujoco, mujoco-mjx, brax, imageio, matplotlib).
import mujoco.mjx  # noqa: E402, F401  (sim extra: fail, not skip, when missing)
import brax.envs  # noqa: E402, F401

from vdp_jax import envs, evaluate  # noqa: E402
from vdp_jax.eval import (
  EvalConfig,
  ExpertPolicy,
  PolicyOutputError,  # noqa: E402
  RandomPolicy,
  artifacts,
  make_evaluator,
  summarize,
  wilson_interval,
)

HW = (32, 32)
TEXT_DIM = 4
# Less XLA optimisation: MJX programs compile ~25% faster on CPU, run a little slower.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@pytest.fixture(scope="module")
def env():
  return envs.make("poke_cube", image_hw=HW)


class _ExpertRandomNaN:
  """By the first entry of each episode's language embedding: 0 the scripted expert, 1 random
  actions, 2 random with NaN.

  One compiled evaluator covers the expert (must succeed), the random policy (must fail) and a
  policy emitting NaN (must be flagged, not counted as a failure), all through the same path; and
  since each episode is told its own embedding ((num_episodes, D), as under
  Perturbation.paraphrase), the outcomes also show that episode i reads row i.
  """

  privileged = True

  def __init__(self, env, horizon):
    self.expert = ExpertPolicy(env, horizon)
    self.random = RandomPolicy(env, horizon)

  def sample_actions(self, params, obs, rng, env_state=None):
    expert = self.expert.sample_actions(params, obs, rng, env_state=env_state)
    random = self.random.sample_actions(params, obs, rng)
    told = obs["language_embedding"][:, 0, None, None]  # (B, 1, 1)
    actions = jnp.where(told == 0, expert, random)
    return jnp.where(told == 2, jnp.nan, actions)


def test_expert_random_and_nan_policies_through_one_evaluator(env, tmp_path):
  config = EvalConfig(num_episodes=3, horizon=16, execute=8, seed=5, video_episodes=2)
  run = make_evaluator(
    env, _ExpertRandomNaN(env, config.horizon), config, text_dim=TEXT_DIM, compiler_options=FAST_COMPILE
  )
  told = jnp.broadcast_to(jnp.arange(3.0)[:, None], (3, TEXT_DIM))  # episode i told row i
  results = jax.device_get(run(None, told))
  assert results["success"].tolist()[:2] == [True, False]  # expert solves, random does not
  assert results["bad_action"].tolist() == [False, False, True]
  assert not results["nan"].any()
  # The expert passes every stage of the push; random actions never move the cube 2 cm goalwards.
  assert env.subgoal_names == ("cube_pushed_2cm", "cube_halfway")
  assert results["subgoals"].shape == (3, 2) and results["subgoals"][0].all()
  assert not results["subgoals"][1].any()
  with pytest.raises(PolicyOutputError, match=r"non-finite actions in episodes \[2\]"):
    summarize(env, results, config, "mixed")
  # Without the NaN episode the report is well formed: expert 1 of 2 = 50% with a Wilson CI.
  clean = {k: (v[:2] if k != "frames" and k != "initial_frame" else v) for k, v in results.items()}
  report = summarize(env, clean, dataclasses.replace(config, num_episodes=2), "expert_random")
  assert report["success_rate"] == 0.5 and report["errors"] == []
  assert report["subgoal_rates"] == {"cube_pushed_2cm": 0.5, "cube_halfway": 0.5}
  assert report["subgoals_reached"] == {"cube_pushed_2cm": [True, False], "cube_halfway": [True, False]}
  assert report["lengths"][1] == env.episode_length and 1 <= report["lengths"][0] < env.episode_length
  frames = np.asarray(results["frames"])
  assert frames.shape == (env.episode_length, 2, *HW, 3) and frames.dtype == np.uint8
  artifacts.write_report(report, tmp_path / "r.json")
  artifacts.write_video(frames[:5], tmp_path / "r.gif")
  artifacts.write_plot([report], tmp_path / "r.png")
  assert json.loads((tmp_path / "r.json").read_text())["success_rate"] == 0.5
  assert (tmp_path / "r.gif").stat().st_size > 0 and (tmp_path / "r.png").stat().st_size > 0


def test_nan_physics_is_reported_as_error(env):
  results = {
    "success": np.array([True, False]),
    "first_success": np.array([10, -1]),
    "nan": np.array([False, True]),
    "bad_action": np.array([False, False]),
    "subgoals": np.array([[True, False], [True, True]]),
  }
  report = summarize(env, results, EvalConfig(num_episodes=2), "x")
  assert report["success_rate"] == 1.0  # the blown-up episode is excluded, not a failure
  assert report["subgoal_rates"] == {"cube_pushed_2cm": 1.0, "cube_halfway": 0.0}
  # Per episode every episode is listed, the blown-up one too (its "success" entry is there as well).
  assert report["subgoals_reached"] == {"cube_pushed_2cm": [True, True], "cube_halfway": [False, True]}
  assert "non-finite physics in episodes [1]" in report["errors"][0]


class _WrongShape:
  privileged = False

  def sample_actions(self, params, obs, rng):
    return jnp.zeros((obs["state"].shape[0], 16, 6))


def test_wrong_policy_shape_is_rejected(env):
  config = EvalConfig(num_episodes=2)
  run = make_evaluator(env, _WrongShape(), config, text_dim=TEXT_DIM)
  with pytest.raises(PolicyOutputError, match=r"shape \(2, 16, 6\); expected \(B=2, horizon=16, 7\)"):
    run(None, jnp.zeros(TEXT_DIM))
  with pytest.raises(
    ValueError, match=r"\(4,\) \(every episode\) or \(2, 4\) \(one per episode\), got \(3, 4\)"
  ):
    run(None, jnp.zeros((3, TEXT_DIM)))
  with pytest.raises(ValueError, match="execute <= horizon"):
    make_evaluator(env, _WrongShape(), EvalConfig(horizon=4, execute=8))


def test_policy_observation_layout(env):
  seen = {}

  class Probe:
    privileged = False

    def sample_actions(self, params, obs, rng):
      seen.update({k: (v.shape, v.dtype) for k, v in obs.items()})
      return jnp.zeros((obs["state"].shape[0], 16, 7))

  run = make_evaluator(env, Probe(), EvalConfig(num_episodes=2, num_frames=2), text_dim=TEXT_DIM)
  jax.eval_shape(run, None, jnp.zeros(TEXT_DIM))
  assert seen["images"] == ((2, 2, 1, *HW, 3), jnp.uint8)
  assert seen["intrinsics"][0] == (2, 2, 1, 3, 3) and seen["extrinsics"][0] == (2, 2, 1, 4, 4)
  assert seen["state"][0] == (2, 2, 8) and seen["language_embedding"][0] == (2, TEXT_DIM)


def test_wilson_interval_reference_values():
  # Reference: statsmodels proportion_confint(8, 10, method="wilson") = (0.4902, 0.9433).
  low, high = wilson_interval(8, 10)
  assert abs(low - 0.4902) < 1e-3 and abs(high - 0.9433) < 1e-3
  low, high = wilson_interval(0, 20)
  assert low == 0.0 and abs(high - 0.1611) < 1e-3


def _report(name, wins, trials):
  return {"policy": name, "successes": wins, "trials": trials}


def test_require_better_gate_fails_when_the_intervals_overlap(capsys):
  """The --require_better_than gate on outcome counts: the issue's 4/64 against random's 0/64
  overlaps and exits 1 naming both; 20/64 is clear of it and passes."""
  status = evaluate.require_better(
    [_report("volumedp", 4, 64), _report("random", 0, 64)], "volumedp", "random"
  )
  printed = capsys.readouterr()
  assert status == 1 and printed.out == ""
  assert printed.err.strip() == (
    "FAILED --require_better_than=random: volumedp is not statistically better than random: "
    "4/64 (6.2%, Wilson 95% [2.5%, 15.0%]) against 0/64 (0.0%, [0.0%, 5.7%]): the intervals overlap, "
    "so it is not shown better"
  )
  # A higher rate alone does not pass: 7/64's interval [5.4%, 20.9%] still reaches below 5.7%.
  assert evaluate.require_better([_report("v", 7, 64), _report("random", 0, 64)], "v", "random") == 1
  assert evaluate.require_better([_report("v", 20, 64), _report("random", 0, 64)], "v", "random") == 0
  assert "v is better than random: 20/64 (31.2%" in capsys.readouterr().out


def test_build_policy_rejects_bad_spec(env):
  with pytest.raises(ValueError, match="module:function"):
    evaluate.build_policy("nonsense", env, EvalConfig(), 4)


def test_evaluate_serves_a_checkpoint_beside_the_random_baseline(tmp_path, capsys):
  """`python -m vdp_jax.evaluate --checkpoint=DIR --baselines=random`: the policy class, sizes,
  cameras and normalisation come from the checkpoint alone; both policies run on the same seeds
  and write their reports, GIFs and one plot; --require_better_than gives exit status 1 when the
  (untrained) policy does not beat random."""
  from configs import mjx
  from vdp_jax import checkpoint, sharding, trainer
  from vdp_jax.models import make_policy

  config = mjx.get_config("poke_cube,tiny")
  with config.unlocked():
    config.data.paths = ("",)  # no dataset on disk: the instruction is embedded from the task text
  stats = {
    "action": {"min": [-0.02] * 3 + [0.0, 0.0, -0.15, 1.0], "max": [0.02] * 3 + [0.0, 0.0, 0.15, 1.0]},
    "state": {"min": [0.0] * 8, "max": [1.0] * 8},
  }
  policy = make_policy(config.model, norm_stats=stats)
  tx, _ = trainer.make_optimizer(config)
  state, _ = trainer.init_train_state(
    policy, tx, sharding.make_mesh(jax.local_devices()[:1]), jax.random.key(0), config
  )
  ckpt = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep_best=0, async_save=False)
  ckpt.save(3, state, config, stats, {"train/loss": 1.0})
  ckpt.close()

  out = tmp_path / "eval"
  args = ["--checkpoint", str(tmp_path / "ckpt"), "--baselines=random", "--episodes=2", "--episode_length=6"]
  status = evaluate.main(args + ["--out", str(out), "--require_better_than=random"])
  printed = capsys.readouterr()
  rates = json.loads(printed.out.strip().splitlines()[-1])
  assert set(rates) == {"volumedp", "random"}
  # Two episodes each: whatever the outcomes, the 95% Wilson intervals overlap (2/2 gives
  # [0.34, 1], 0/2 gives [0, 0.66]), so the gate fails and says so with both counts.
  assert status == 1
  won = {name: round(rate * 2) for name, rate in rates.items()}
  assert (
    f"FAILED --require_better_than=random: volumedp is not statistically better than random: "
    f"{won['volumedp']}/2 (" in printed.err
  )
  assert f"against {won['random']}/2 (" in printed.err and "the intervals overlap" in printed.err
  for name in ("volumedp", "random"):
    report = json.loads((out / f"poke_cube_{name}.json").read_text())
    assert (
      report["episodes"] == 2 and report["seed"] == 0 and report["horizon"] == config.model.action_horizon
    )
    assert (out / f"poke_cube_{name}.gif").stat().st_size > 0
    assert report["successes"] == round(2 * report["success_rate"]) and report["trials"] == 2
    assert sorted(report["video"]["episodes"]) == [0, 1]  # both episodes, successes first
  assert (out / "summary.png").stat().st_size > 0
  # --perturb: the same checkpoint and resets seen through a moved camera whose calibration is
  # stale, and told rewrites of the instruction (one compile for both); the report names the
  # perturbation and the rollout frames differ from the nominal ones.
  import imageio.v3 as iio

  perturbed = tmp_path / "eval_camera"
  spec = "camera_rot=0.1,camera_pos=0.03,stale_calibration=true,paraphrase=true"
  assert evaluate.main(
    args[:2] + ["--episodes=2", "--episode_length=6", f"--perturb={spec}", "--out", str(perturbed)]
  ) in (0, 1)
  report = json.loads((perturbed / "poke_cube_volumedp.json").read_text())
  assert report["perturbation"] == {
    "camera_pos": 0.03,
    "camera_rot": 0.1,
    "stale_calibration": True,
    "paraphrase": True,
  }
  assert json.loads((out / "poke_cube_volumedp.json").read_text())["perturbation"] == {}
  # Per episode, the sizes of the camera offsets each reset drew (one camera here), within the
  # bounds of a per-axis draw: rotation up to 0.1 rad per axis, shift up to 3 cm per axis.
  draws = report["perturbation_draws"]
  assert sorted(draws) == ["camera_rot_deg", "camera_shift_cm", "instruction_index"]
  # Episode i was told rewrite i of the task's four, and the report lists them.
  assert draws.pop("instruction_index") == [0, 1] and report["instructions"] == list(
    envs.PARAPHRASES["poke_cube"]
  )
  rot, shift = np.asarray(draws["camera_rot_deg"]), np.asarray(draws["camera_shift_cm"])
  assert rot.shape == shift.shape == (2, 1) and len(set(rot[:, 0])) == 2
  assert (0.5 < rot).all() and (rot <= np.degrees(0.1 * np.sqrt(3)) + 1e-4).all()
  assert (0.1 < shift).all() and (shift <= 3 * np.sqrt(3) + 1e-4).all()
  assert json.loads((out / "poke_cube_volumedp.json").read_text())["perturbation_draws"] == {}
  printed = capsys.readouterr().out
  assert f"camera_rot_deg median {np.median(rot):.3g} (range {rot.min():.3g} to {rot.max():.3g})" in printed
  first, second = envs.PARAPHRASES["poke_cube"][:2]
  cos = report["instruction_cosine"]
  assert len(cos) == 4 and all(0 < c < 1 for c in cos)
  head = "instruction told (episodes, cosine to the trained-with one): "
  assert f"{head}{first!r} (1, {cos[0]:.2f}); {second!r} (1, {cos[1]:.2f});" in printed
  nominal_frames = iio.imread(out / "poke_cube_volumedp.gif", index=None)
  perturbed_frames = iio.imread(perturbed / "poke_cube_volumedp.gif", index=None)
  assert nominal_frames.shape == perturbed_frames.shape
  assert np.abs(nominal_frames[0].astype(int) - perturbed_frames[0].astype(int)).mean() > 5
  with pytest.raises(SystemExit):
    evaluate.main(args[:2] + ["--perturb=camera_tilt=0.1"])
  assert "--perturb: perturbation 'camera_tilt=0.1'" in capsys.readouterr().err
  # --token_focus on the same checkpoint: the real policy's token weights on expert states.
  assert evaluate.main(args + ["--token_focus", "--name=tiny", "--out", str(out)]) == 0
  assert "token weight within 8 cm" in capsys.readouterr().out
  focus = json.loads((out / "poke_cube_tiny_token_focus.json").read_text())
  assert list(focus["points"]) == ["tcp", "peg_tip", "cube", "goal"] and focus["steps"] == [0, 1, 3, 4]
  assert 1 <= focus["effective_voxels"] <= focus["num_voxels"]
  for point in focus["points"].values():
    assert 0 <= point["mass"] <= 1 and 0 < point["uniform"] < 1 and len(point["per_step"]["mass"]) == 4
  with pytest.raises(SystemExit) as exit_info:  # one line naming the directory, no traceback
    evaluate.main(["--checkpoint", str(tmp_path / "missing")])
  err = capsys.readouterr().err
  assert exit_info.value.code == 2 and "Traceback" not in err
  missing = tmp_path / "missing"
  assert err.strip().splitlines()[-1].startswith(f"vdp_jax.evaluate: --checkpoint '{missing}': no such")


def test_evaluate_token_focus_needs_a_checkpoint(capsys):
  with pytest.raises(SystemExit) as exit_info:
    evaluate.main(["--token_focus"])
  assert exit_info.value.code == 2 and "--token_focus measures a trained policy" in capsys.readouterr().err


def test_evaluate_name_needs_a_checkpoint(capsys):
  with pytest.raises(SystemExit) as exit_info:
    evaluate.main(["--name=mine", "--policy=random"])
  assert exit_info.value.code == 2
  assert "--name names a --checkpoint policy" in capsys.readouterr().err


def test_rollout_video_shows_labelled_successes_and_failures(tmp_path):
  """Two successes and two failures of six episodes, upscaled 4x into 256-px panels under a green
  or red band; the GIF has one frame per control step."""
  assert artifacts.pick_episodes([False, True, False, True, True, False], 2, 2) == [1, 3, 0, 2]
  assert artifacts.pick_episodes([False, False], 3, 1) == [0]
  steps, frames = 5, np.zeros((5, 6, 64, 64, 3), np.uint8)
  frames[:, :, 10, 20] = 255  # one white pixel per episode at (row 10, column 20)
  success, lengths = [False, True, False, True, True, False], [5, 3, 5, 2, 4, 5]
  tiled = artifacts.labelled_panels(frames, [1, 3, 0, 2], success, lengths, panel=256, columns=2)
  band = 256 // 9
  assert tiled.shape == (steps, 2 * (256 + band), 2 * 256, 3)
  # The pixel is a 4x4 block in each panel, below its band.
  assert (tiled[0, band + 40 : band + 44, 80:84] == 255).all() and tiled[0, band + 39, 80].max() == 0
  green, red = tiled[0, 2, 2], tiled[0, 256 + band + 2, 2]  # a corner of each row's band
  assert green[1] > 120 > green[0] and red[0] > 150 > red[1]
  with pytest.raises(ValueError, match=r"episodes \[7\] not among the 6"):
    artifacts.labelled_panels(frames, [7], success, lengths)
  shown = artifacts.write_rollout_video(frames, success, lengths, tmp_path / "v.gif", successes=2, failures=1)
  assert shown == [1, 3, 0]
  import imageio.v3 as iio

  gif = iio.imread(tmp_path / "v.gif", index=None)
  assert gif.shape[:3] == (steps, 256 + band, 3 * 256)
