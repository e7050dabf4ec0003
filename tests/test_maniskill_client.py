"""The ManiSkill3 client (clients/maniskill) in its own environment, made by its install script:
a PokeCube-v1 demonstration from its motion planner, replayed to rgb + pd_ee_delta_pose and
converted by `vdp_jax.convert maniskill`, re-executes to success through the client's action
mapping; the client's first observation equals the dataset's first step; a checkpoint trained on
that dataset serves two episodes and the report is complete."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vdp_jax.convert import __main__ as convert_cli
from vdp_jax.convert import maniskill
from vdp_jax.data import rlds

REPO = pathlib.Path(__file__).resolve().parents[1]
INSTALL = REPO / "clients" / "maniskill" / "install.sh"
sys.path.insert(0, str(REPO / "clients" / "maniskill"))
from vdp_maniskill_client import renderer, rollout, tasks  # noqa: E402  (pure Python at import)

ENV_ID = "PokeCube-v1"


def test_instructions_match_the_converter():
  """The client prompts with the instruction the converter stores for each of the paper's tasks."""
  for env_id, task in tasks.TASKS.items():
    assert maniskill.INSTRUCTIONS[env_id] == task.instruction, env_id


def test_videos_kept_are_the_first_successes_and_failures(tmp_path):
  """Every episode records a video; the first two successes and the first two failures by episode
  index are kept whatever order the env processes finished in, and the others are deleted."""
  outcomes = {0: False, 1: False, 2: True, 3: False, 4: True, 5: True, 6: False, 7: True}
  (tmp_path / "videos").mkdir()
  results = []
  for episode in (5, 3, 7, 0, 6, 2, 1, 4):  # the order imap_unordered returned them in
    video = f"videos/ep{episode:03d}.gif"
    (tmp_path / video).write_bytes(b"GIF89a")
    results.append({"episode": episode, "success": outcomes[episode], "video": video})
  settings = rollout.Settings(host="-", port=0, max_steps=1, out=str(tmp_path), videos_per_outcome=2)
  rollout.prune_videos(results, settings)
  assert sorted(r["episode"] for r in results if r["video"]) == [0, 1, 2, 4]
  assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == [f"ep{k:03d}.gif" for k in (0, 1, 2, 4)]
  assert rollout.keep_videos(results, 0) == set()


def test_lavapipe_version_is_read_from_its_icd(tmp_path, monkeypatch):
  """The renderer check reads lavapipe's Mesa version from the library its ICD manifest names."""
  library = tmp_path / "libvulkan_lvp.so"
  library.write_bytes(b"\x00ELF junk\x00Mesa 22.3.6-1+deb12u2\x00more")
  manifest = tmp_path / "lvp_icd.x86_64.json"
  manifest.write_text(json.dumps({"ICD": {"library_path": str(library), "api_version": "1.1.230"}}))
  monkeypatch.setenv("VK_ICD_FILENAMES", str(manifest))
  monkeypatch.delenv("VK_DRIVER_FILES", raising=False)
  assert renderer.lavapipe_mesa_version() == (22, 3, 6)
  assert renderer.lavapipe_mesa_version() < renderer.MIN_MESA
  library.write_bytes(b"Mesa 25.0.7-2~bpo12+1")
  assert renderer.lavapipe_mesa_version() == (25, 0, 7)
  monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "intel_icd.json"))
  assert renderer.lavapipe_mesa_version() is None


@pytest.fixture(scope="module")
def client_python() -> str:
  """The client environment's python; the test fails (never skips) when it cannot be made."""
  proc = subprocess.run(["bash", str(INSTALL)], capture_output=True, text=True, timeout=3600, check=False)
  if proc.returncode != 0:
    pytest.fail(f"{INSTALL} failed (exit {proc.returncode}); its stderr ends:\n{proc.stderr[-3000:]}")
  return proc.stdout.strip().splitlines()[-1]


def client_env() -> dict[str, str]:
  env = dict(os.environ)
  for key in ("PYTHONPATH", "JAX_PLATFORMS", "VIRTUAL_ENV"):
    env.pop(key, None)
  return env


def run_client(python: str, code: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
  return subprocess.run(
    [python, "-c", textwrap.dedent(code), *args],
    capture_output=True,
    text=True,
    timeout=timeout,
    env=client_env(),
    check=False,
  )


def ok(proc: subprocess.CompletedProcess) -> str:
  assert proc.returncode == 0, f"client process failed (exit {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
  return proc.stdout


@pytest.fixture(scope="module")
def demo(client_python, tmp_path_factory):
  """One PokeCube-v1 demonstration (vdp_maniskill_client.demos) converted to RLDS; returns
  (counts of demos.json, the dataset's one episode, the dataset directory)."""
  root = tmp_path_factory.mktemp("maniskill")
  out = root / "demos"
  proc = subprocess.run(
    [client_python, "-m", "vdp_maniskill_client.demos", f"--env_id={ENV_ID}", "--num=1", f"--out={out}"],
    capture_output=True,
    text=True,
    timeout=900,
    env=client_env(),
    check=False,
  )
  ok(proc)
  counts = json.loads((out / "demos.json").read_text())
  dataset = root / "rlds"
  assert convert_cli.main(["maniskill", f"--src={out}", f"--dst={dataset}", "--no_progress"]) == 0
  episodes = list(rlds.read_episodes(dataset))
  return counts, episodes, dataset


def test_demonstration_counts(demo):
  """demos.json counts the attempts, the kept demonstration and its replay; the dataset holds it
  with the task's instruction and its camera."""
  counts, episodes, _ = demo
  assert counts["generated"] == 1 and counts["converted"] == 1 and counts["conversion_failed_dropped"] == 0
  assert counts["attempts"] >= 1 and counts["planner_success_rate"] == 1 / counts["attempts"]
  assert counts["task_max_steps"] == 50
  (episode,) = episodes
  assert episode["steps"]["language_instruction"] == tasks.task(ENV_ID).instruction
  assert len(episode["steps"]["action"]) == counts["converted_lengths"][0]
  assert {k for k in episode["steps"]["observation"] if k.startswith("image_")} == {"image_base_camera"}


FIRST_FRAME = """
import sys
import numpy as np
from vdp_maniskill_client import envs, observation
seed, out = int(sys.argv[1]), sys.argv[2]
env = envs.make("PokeCube-v1")
frames = {}
for name, s in (("same", seed), ("other", seed + 1)):
  obs, _ = env.reset(seed=s)
  frame = observation.build_frame(obs, ["base_camera"], (128, 128))
  frames.update({f"{name}/{k}": v for k, v in frame.items()})
  small = observation.build_frame(obs, ["base_camera"], (64, 64))
  frames.update({f"{name}_small/{k}": v for k, v in small.items()})
np.savez(out, **frames)
"""


def test_first_observation_matches_the_dataset(client_python, demo, tmp_path):
  """The client's frame after a reset from the demonstration's seed equals the dataset's first
  step: image within JPEG error, K and E exact, state within 1e-3; a reset from another seed does
  not; the 64 x 64 frame's K is the 128 x 128 K scaled by 1/2."""
  counts, (episode,), _ = demo
  out = tmp_path / "frames.npz"
  ok(run_client(client_python, FIRST_FRAME, str(counts["converted_seeds"][0]), str(out)))
  frames = np.load(out)
  obs = {k: np.asarray(v)[0] for k, v in episode["steps"]["observation"].items()}
  image = frames["same/image_base_camera"]
  stored = obs["image_base_camera"].astype(np.float64)
  diff = np.abs(image.astype(np.float64) - stored)
  assert image.shape == (128, 128, 3) and diff.mean() < 4.0 and diff.max() <= 48, (diff.mean(), diff.max())
  # JPEG error: the client's image through the dataset's encoder gives the stored one.
  encoded = rlds.decode_image(rlds.encode_jpeg(image)).astype(np.float64)
  assert np.abs(encoded - stored).mean() < 0.25 * diff.mean(), (np.abs(encoded - stored).mean(), diff.mean())
  np.testing.assert_allclose(frames["same/intrinsics_base_camera"], obs["intrinsics_base_camera"], rtol=1e-6)
  np.testing.assert_allclose(frames["same/extrinsics_base_camera"], obs["extrinsics_base_camera"], atol=1e-6)
  np.testing.assert_allclose(frames["same/state"], obs["state"], atol=1e-3)
  other = np.abs(frames["other/image_base_camera"].astype(np.float64) - obs["image_base_camera"])
  assert other.mean() > 2 * diff.mean() + 0.5  # the scene moved: the comparison can fail
  assert np.abs(frames["other/state"] - obs["state"]).max() > 1e-3  # the arm's reset noise differs
  K = np.asarray(obs["intrinsics_base_camera"], np.float64)
  np.testing.assert_allclose(frames["same_small/intrinsics_base_camera"], K * [[0.5], [0.5], [1.0]], rtol=1e-6)
  assert frames["same_small/image_base_camera"].shape == (64, 64, 3)


REPLAY = """
import json, sys
import numpy as np
from vdp_maniskill_client import envs, observation
seed, actions_path, flip = int(sys.argv[1]), sys.argv[2], sys.argv[3] == "flip"
actions = np.load(actions_path)
env = envs.make("PokeCube-v1", obs_mode="state_dict", max_episode_steps=len(actions) + 1)
env.reset(seed=seed)
success, grasped = False, False
for a in actions:
  a = np.array(a)
  if flip:
    a[-1] = -a[-1]
  _, _, _, _, info = env.step(observation.to_env_action(a)[None])
  grasped = grasped or bool(info["is_peg_grasped"][0])
  success = success or bool(info["success"][0])
print(json.dumps({"success": success, "grasped": grasped}))
"""


def test_converted_actions_reach_success(client_python, demo, tmp_path):
  """The dataset's actions (schema units: -1 open / +1 close), mapped by the client back to
  ManiSkill's and executed from the demonstration's seed, succeed; with the gripper's sign
  flipped the peg is never grasped and the episode fails."""
  counts, (episode,), _ = demo
  actions = tmp_path / "actions.npy"
  np.save(actions, np.asarray(episode["steps"]["action"], np.float64))
  seed = str(counts["converted_seeds"][0])
  result = json.loads(ok(run_client(client_python, REPLAY, seed, str(actions), "keep")).strip().splitlines()[-1])
  assert result == {"success": True, "grasped": True}
  flipped = json.loads(ok(run_client(client_python, REPLAY, seed, str(actions), "flip")).strip().splitlines()[-1])
  assert flipped == {"success": False, "grasped": False}


def test_two_episodes_through_the_server(client_python, demo, tmp_path):
  """A checkpoint trained for two steps on the converted dataset serves two PokeCube-v1 episodes
  in two env processes through one vdp_jax.serve, started by launch/compare.py's ManiSkill
  evaluation command; the report is complete and compare reads it as a finished run."""
  from vdp_jax.experiments import compare  # pylint: disable=import-outside-toplevel

  _, _, dataset = demo
  workdir = tmp_path / "run"
  train = subprocess.run(
    [
      sys.executable,
      "-m",
      "vdp_jax.train",
      f"--config={REPO / 'configs' / 'maniskill.py'}:poke_cube,runlocal",
      f"--workdir={workdir}",
      f"--config.data.paths=('{dataset}',)",
      "--config.total_steps=2",
      "--config.checkpoint.every=2",
      "--config.data.num_workers=0",
    ],
    capture_output=True,
    text=True,
    timeout=600,
    check=False,
    env={**os.environ, "JAX_PLATFORMS": "cpu"},
  )
  assert train.returncode == 0, train.stderr[-4000:]
  out = workdir / "eval_final"
  proc = subprocess.run(
    [
      sys.executable,
      "-m",
      "vdp_jax.experiments.maniskill",
      "evaluate",
      f"--checkpoint={workdir / 'checkpoints'}",
      "--step=2",
      f"--env_id={ENV_ID}",
      "--task=poke_cube",
      "--episodes=2",
      "--seed=500",
      "--name=volumedp",
      f"--out={out}",
      "--num_envs=2",
      "--max_steps=6",
      "--num_inference_steps=2",
    ],
    capture_output=True,
    text=True,
    timeout=900,
    check=False,
    env={**os.environ, "JAX_PLATFORMS": "cpu"},
  )
  assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
  report = json.loads((out / "poke_cube_volumedp.json").read_text())
  assert report["task"] == "poke_cube" and report["env_id"] == ENV_ID and report["policy"] == "volumedp"
  assert report["episodes"] == 2 and len(report["success"]) == 2 and report["seeds"] == [500, 501]
  lo, hi = report["success_ci95"]
  assert 0.0 <= lo <= report["success_rate"] <= hi <= 1.0 and report["ci_method"] == "wilson"
  assert report["server"]["cameras"] == ["base_camera"] and report["server"]["num_inference_steps"] == 2
  assert report["episode_length"] == 6 and report["lengths"] == [6, 6]  # six steps cannot succeed
  assert set(report["subgoals_reached"]) == {"is_cube_placed", "is_peg_cube_fit", "is_peg_grasped"}
  assert all(len(v) == 2 for v in report["subgoals_reached"].values())
  for episode in report["episode_results"]:
    assert episode["chunks"] >= 1 and episode["server_ms_mean"] > 0 and episode["length"] == 6
  videos = [e["video"] for e in report["episode_results"] if e["video"]]
  assert len(videos) == 2 and all((out / v).stat().st_size > 0 for v in videos)
  assert not list(out.rglob("*.tmp*")) and not list(out.glob("maniskill_eval_*"))
  record = compare.read_run(str(workdir), "volumedp", "poke_cube", 0)
  assert record["status"] == "done" and record["episode_success"] == report["success"]
  assert record["eval_seed"] == 500 and set(record["episode_subgoals"]) == set(report["subgoals_reached"])


# Resets every Table II task in the client environment and reports each actor's centre range.
ACTOR_RANGES = """
import json, sys
import gymnasium as gym, mani_skill.envs  # noqa: F401
out = {}
for env_id in sys.argv[1].split(","):
  env = gym.make(env_id, obs_mode="state", control_mode="pd_ee_delta_pose")
  ranges = {}
  for seed in range(int(sys.argv[2])):
    env.reset(seed=seed)
    for name, actor in env.unwrapped.scene.actors.items():
      if "table" in name or name == "ground":
        continue
      p = actor.pose.p.cpu().numpy().reshape(-1, 3)[0].tolist()
      lo, hi = ranges.get(name, (p, p))
      ranges[name] = ([min(a, b) for a, b in zip(lo, p)], [max(a, b) for a, b in zip(hi, p)])
  out[env_id] = ranges
  env.close()
print(json.dumps(out))
"""


def test_volume_bounds_hold_every_object_over_resets(client_python):
  """vdp_jax.workspaces.MANISKILL_TASKS: over 20 reset seeds, the centre of every object, goal and
  tool of the five tasks lies at least 3 cm inside the task's volume box (in z: above its floor,
  which is 2 cm below the table surface, and 3 cm below its top)."""
  from vdp_jax import workspaces

  env_ids = list(tasks.TASKS)
  ranges = json.loads(ok(run_client(client_python, ACTOR_RANGES, ",".join(env_ids), "20")).splitlines()[-1])
  assert set(ranges) == set(env_ids)
  for env_id, actors in ranges.items():
    lo, hi = (np.asarray(b) for b in workspaces.MANISKILL_TASKS[env_id])
    assert actors, env_id
    for name, (a_lo, a_hi) in actors.items():
      below = np.array([0.03, 0.03, 0.0])
      assert np.all(np.asarray(a_lo) >= lo + below) and np.all(np.asarray(a_hi) <= hi - 0.03), (
        f"{env_id} {name}: centres in {a_lo} .. {a_hi}, box {lo.tolist()} .. {hi.tolist()}"
      )
