#!/usr/bin/env bash
# The README's first command: from a fresh clone to a trained, evaluated VolumeDP on CPU.
#
#   bash launch/quickstart.sh                 # everything under runs/quickstart
#   OUT=/tmp/qs STEPS=1000 bash launch/quickstart.sh
#
# 1. installs vdp_jax with the text, data and sim extras into ./.venv (launch/install.sh);
# 2. collects EPISODES scripted-expert demonstrations of the MJX task poke_cube at 64x64
#    (python -m vdp_jax.collect; batched rollouts in one jitted scan);
# 3. trains a small VolumeDP (configs/mjx.py:poke_cube,quickstart) for STEPS steps on CPU, with
#    TensorBoard logs, checkpoints and periodic closed-loop evaluation under $OUT/train;
# 4. evaluates the final EMA policy and the random policy on the same EVAL_EPISODES reset seeds
#    in batched closed loop, prints both success rates, and writes $OUT/eval/summary.png (plot),
#    $OUT/eval/poke_cube_volumedp.gif (rollouts) and the JSON reports.
# Re-running resumes: the dataset is kept and training continues from its last checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/quickstart}"
TASK="${TASK:-poke_cube}"
EPISODES="${EPISODES:-100}"
STEPS="${STEPS:-2000}"
EVAL_EPISODES="${EVAL_EPISODES:-32}"
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
start=$(date +%s)
stamp() { echo "[quickstart +$(( $(date +%s) - start ))s] $*"; }

stamp "installing (launch/install.sh text,data,sim)"
bash launch/install.sh "text,data,sim"
PY=.venv/bin/python

if [ ! -d "$OUT/data/$TASK" ]; then
  stamp "collecting $EPISODES expert demonstrations of $TASK"
  "$PY" -m vdp_jax.collect --task="$TASK" --episodes="$EPISODES" --dst="$OUT/data/$TASK" --image_size=64 --batch_size=16
fi

stamp "training configs/mjx.py:$TASK,quickstart for $STEPS steps (TensorBoard: $OUT/train/tb)"
"$PY" -m vdp_jax.train --config="configs/mjx.py:$TASK,quickstart" --workdir="$OUT/train" \
  --config.data.paths="('$OUT/data/$TASK',)" --config.total_steps="$STEPS"

stamp "evaluating the trained policy and the random policy on $EVAL_EPISODES episodes"
"$PY" - "$OUT" "$TASK" "$EVAL_EPISODES" <<'PYEOF'
import json, os, sys

import jax

from vdp_jax import checkpoint, envs
from vdp_jax.data import rlds
from vdp_jax.eval import artifacts, rollout

out, task, episodes = sys.argv[1], sys.argv[2], int(sys.argv[3])
policy, params, config = checkpoint.load_policy(os.path.join(out, "train", "checkpoints"))
env = envs.make(task, image_hw=tuple(config.model.image_hw), wrist_camera=config.model.num_cameras > 1)
eval_config = rollout.EvalConfig(num_episodes=episodes, horizon=config.model.action_horizon,
                                 execute=config.eval.replan_every, num_frames=config.model.obs_horizon,
                                 seed=1000, video_episodes=4)
# The instruction's embedding as stored with the demonstrations (same frozen text encoder).
text = rlds.RLDSDataset(config.data.paths[0]).raw(0)["steps"]["language_embedding"][0]


class Learned:
  def sample_actions(self, p, obs, rng):
    return policy.sample_actions(p, obs, rng, num_steps=config.eval.num_inference_steps, sampler=config.eval.sampler)


reports = []
os.makedirs(os.path.join(out, "eval"), exist_ok=True)
for name, agent, agent_params in (("volumedp", Learned(), params),
                                  ("random", rollout.RandomPolicy(env, eval_config.horizon), None)):
  results = rollout.make_evaluator(env, agent, eval_config, text_dim=len(text))(agent_params, jax.numpy.asarray(text))
  report = rollout.summarize(env, results, eval_config, name)
  reports.append(report)
  artifacts.write_report(report, os.path.join(out, "eval", f"{task}_{name}.json"))
  if name == "volumedp":
    artifacts.write_video(results["frames"], os.path.join(out, "eval", f"{task}_{name}.gif"))
  lo, hi = report["success_ci95"]
  print(f"{task} / {name}: success rate {report['success_rate']:.3f} (95% CI [{lo:.3f}, {hi:.3f}]) "
        f"over {report['episodes']} episodes")
artifacts.write_plot(reports, os.path.join(out, "eval", "summary.png"))
learned, random_ = reports[0]["success_rate"], reports[1]["success_rate"]
print(json.dumps({"volumedp": learned, "random": random_, "plot": os.path.join(out, "eval", "summary.png"),
                  "video": os.path.join(out, "eval", f"{task}_volumedp.gif")}))
if not learned > random_:
  print("quickstart: the trained policy did not beat the random policy", file=sys.stderr)
  sys.exit(1)
PYEOF
stamp "done"
