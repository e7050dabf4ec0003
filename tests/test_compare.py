"""launch/compare.py and vdp_jax.experiments.compare: method syntax, exact commands, aggregation
(vdp_jax.eval.stats), Table II text and plots (vdp_jax.eval.report), summary, restartable local
runs with failures (a fake runner stands in for collect / train / evaluate)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

import scripts
import pytest

from vdp_jax.eval import report, stats
from vdp_jax.experiments import compare
from vdp_jax.experiments import runner as runners
from vdp_jax.experiments.compare import Method

ROOT = runners.REPO_ROOT
compare_cli = scripts.load("compare")


# ----------------------------------------------------------------------------- parsing
def test_methods_and_named_variants_parse():
  text = (
    "volumedp,diffusion_policy,no_aux=model.tokens.aux_weight=0.0,"
    "img=model.ablation.representation=image;config.model.tokens.aux_weight=0.0,"
    "dp_small=diffusion_policy;model.unet.down_dims=(8, 16, 32),big-img=model.image_hw=(64,64)"
  )
  assert compare.parse_methods(text) == [
    Method("volumedp", {"model.method": "volumedp"}),
    Method("diffusion_policy", {"model.method": "diffusion_policy"}),
    Method("no_aux", {"model.method": "volumedp", "model.tokens.aux_weight": 0.0}),
    Method(
      "img",
      {"model.method": "volumedp", "model.ablation.representation": "image", "model.tokens.aux_weight": 0.0},
    ),
    Method("dp_small", {"model.method": "diffusion_policy", "model.unet.down_dims": (8, 16, 32)}),
    Method("big-img", {"model.method": "volumedp", "model.image_hw": (64, 64)}),
  ]
  assert [m.label for m in compare.parse_methods("dit_block_policy,bc,x=bc")] == [
    "DiT-Block Policy",
    "BC",
    "x",
  ]


@pytest.mark.parametrize(
  "text, message",
  [
    ("", "empty"),
    ("volumedp,,bc", "empty item"),
    ("volumedp,", "empty item"),
    ("ddpm", "unknown method 'ddpm'"),
    ("model.tokens.aux_weight=0.0", "'model.tokens.aux_weight' is not a variant name"),
    ("1st=model.tokens.aux_weight=0", "not a variant name"),
    ("volumedp=model.tokens.aux_weight=0", "is a method's name"),
    ("a=", "no overrides"),
    ("a=model.method=ddpm", "model.method: unknown method 'ddpm'"),
    ("a=wrong", "base method: unknown method 'wrong'"),
    ("a=seed=3", "seed is set per run"),
    ("a=data.paths=('x',)", "data.paths is set per run"),
    ("a=model.unet.down_dims=(1,2", "unclosed bracket"),
    ("a=model.x=1;;bc", "empty override"),
    ("a=bad key=1", "is not a config field path"),
    ("bc,bc", "more than once"),
  ],
)
def test_bad_methods_are_named(text, message):
  with pytest.raises(ValueError, match="--methods") as err:
    compare.parse_methods(text)
  assert message in str(err.value)


@pytest.mark.parametrize(
  "func, text, message",
  [
    ("parse_tasks", "poke_cube,lift", "--tasks: unknown task 'lift'"),
    ("parse_tasks", "poke_cube,poke_cube", "more than once"),
    ("parse_seeds", "0,x", "--seeds '0,x'"),
    ("parse_seeds", "1,1", "distinct"),
    ("parse_fixed_sets", ["seed=4"], "--set: seed is set per run"),
    ("parse_fixed_sets", ["model.method=bc"], "--set model.method"),
    ("parse_fixed_sets", ["batch_size"], "--set"),
    ("parse_shard", "2/2", "--shard '2/2'"),
    ("parse_shard", "1", "expected k/n"),
  ],
)
def test_bad_tasks_seeds_and_sets_are_named(func, text, message):
  with pytest.raises(ValueError) as err:
    getattr(compare, func)(text)
  assert message in str(err.value)


def test_unknown_fields_and_mismatched_sizes_fail_before_running():
  methods = compare.parse_methods("a=model.tokens.aux_wieght=0.0")
  with pytest.raises(ValueError, match=r"--methods 'a'.*aux_wieght.*did you mean \['aux_weight'\]"):
    compare.build_plan(methods, ["poke_cube"], [0], "/w")
  with pytest.raises(ValueError, match=r"--set: cannot set config.bogus=1"):
    compare.build_plan(compare.parse_methods("bc"), ["poke_cube"], [0], "/w", sets={"bogus": 1})
  with pytest.raises(ValueError, match=r"total_steps=1.5"):
    compare.build_plan(compare.parse_methods("a=total_steps=1.5"), ["poke_cube"], [0], "/w")
  with pytest.raises(ValueError, match=r"--image_size 64: method 'bc' .* \(32, 32\)"):
    compare.build_plan(compare.parse_methods("bc"), ["poke_cube"], [0], "/w", variant="tiny", image_size=64)
  with pytest.raises(ValueError, match="--variant 'huge'"):
    compare.build_plan(compare.parse_methods("bc"), ["poke_cube"], [0], "/w", variant="huge")
  with pytest.raises(ValueError, match="--steps and --set total_steps"):
    compare.build_plan(
      compare.parse_methods("bc"), ["poke_cube"], [0], "/w", steps=5, sets={"total_steps": 6}
    )


# ----------------------------------------------------------------------------- commands
def test_commands_of_one_point_exactly():
  methods = compare.parse_methods("no_aux=model.tokens.aux_weight=0.0")
  plan = compare.build_plan(
    methods,
    ["hook_cube"],
    [1],
    "/w",
    variant="tiny",
    sets={"batch_size": 8, "data.augment": "none"},
    steps=50,
    episodes=20,
    eval_episodes=16,
    collect_batch_size=8,
    python="PY",
  )
  (dataset,) = plan.datasets
  assert dataset["argv"] == [
    "PY",
    "-m",
    "vdp_jax.collect",
    "--task=hook_cube",
    "--episodes=20",
    "--dst=/w/data/hook_cube_32px_20ep",
    "--image_size=32",
    "--batch_size=8",
    "--seed=0",
  ]
  (point,) = plan.points
  assert point["train_argv"] == [
    "PY",
    "-m",
    "vdp_jax.train",
    "--config=configs/mjx.py:hook_cube,tiny",
    "--workdir=/w/runs/no_aux/hook_cube/seed1",
    "--config.seed=1",
    "--config.data.paths=('/w/data/hook_cube_32px_20ep',)",
    "--config.total_steps=50",
    "--config.batch_size=8",
    "--config.data.augment=none",
    "--config.model.method=volumedp",
    "--config.model.tokens.aux_weight=0.0",
  ]
  assert point["eval_argv"] == [
    "PY",
    "-m",
    "vdp_jax.evaluate",
    "--checkpoint=/w/runs/no_aux/hook_cube/seed1/checkpoints",
    "--step=50",
    "--episodes=16",
    "--seed=1001",
    "--name=no_aux",
    "--out=/w/runs/no_aux/hook_cube/seed1/eval_final",
  ]
  assert point["report"] == "/w/runs/no_aux/hook_cube/seed1/eval_final/hook_cube_no_aux.json"


def test_maniskill_backend_commands_exactly():
  """--backend=maniskill: demonstrations and evaluation by vdp_jax.experiments.maniskill, training
  with configs/maniskill.py on the 128 px ManiSkill dataset, the same reset seeds and report path."""
  plan = compare.build_plan(
    [Method("volumedp")],
    ["poke_cube"],
    [1],
    "/w",
    variant="tiny",
    steps=50,
    episodes=20,
    eval_episodes=16,
    python="PY",
    backend="maniskill",
    eval_max_steps=200,
    eval_num_envs=2,
  )
  (dataset,) = plan.datasets
  assert dataset["argv"] == [
    "PY",
    "-m",
    "vdp_jax.experiments.maniskill",
    "demos",
    "--env_id=PokeCube-v1",
    "--num=20",
    "--demos_dir=/w/data/maniskill_poke_cube_128px_20ep_source",
    "--dst=/w/data/maniskill_poke_cube_128px_20ep",
    "--seed=0",
  ]
  (point,) = plan.points
  assert point["train_argv"][:5] == [
    "PY",
    "-m",
    "vdp_jax.train",
    "--config=configs/maniskill.py:poke_cube,tiny",
    "--workdir=/w/runs/volumedp/poke_cube/seed1",
  ]
  assert "--config.data.paths=('/w/data/maniskill_poke_cube_128px_20ep',)" in point["train_argv"]
  assert point["eval_argv"] == [
    "PY",
    "-m",
    "vdp_jax.experiments.maniskill",
    "evaluate",
    "--checkpoint=/w/runs/volumedp/poke_cube/seed1/checkpoints",
    "--step=50",
    "--env_id=PokeCube-v1",
    "--task=poke_cube",
    "--episodes=16",
    "--seed=1001",
    "--name=volumedp",
    "--out=/w/runs/volumedp/poke_cube/seed1/eval_final",
    "--num_envs=2",
    "--max_steps=200",
  ]
  assert point["report"] == "/w/runs/volumedp/poke_cube/seed1/eval_final/poke_cube_volumedp.json"
  assert plan.settings["backend"] == "maniskill"
  with pytest.raises(ValueError, match="apply to --backend=maniskill"):
    compare.build_plan([Method("volumedp")], ["poke_cube"], [1], "/w", eval_max_steps=200)
  with pytest.raises(ValueError, match="--backend 'isaac'"):
    compare.build_plan([Method("volumedp")], ["poke_cube"], [1], "/w", backend="isaac")


def test_train_flags_give_the_intended_config(monkeypatch):
  """The train argv, parsed by config_flags as vdp_jax.train does, sets every field as meant
  (strings without quotes, tuples as tuples)."""
  from absl import flags
  from ml_collections import config_flags

  methods = compare.parse_methods("dp=diffusion_policy;model.unet.down_dims=(8, 16, 32)")
  (point,) = compare.build_plan(
    methods, ["poke_cube"], [2], "/w", variant="tiny", sets={"data.augment": "crop"}, steps=7
  ).points
  monkeypatch.chdir(ROOT)
  argv = ["train", point["train_argv"][3], *point["train_argv"][5:]]  # all but -m and --workdir
  values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True, sys_argv=argv)
  values(argv)
  c = values.config
  assert (c.seed, c.total_steps, c.data.augment, c.model.method) == (2, 7, "crop", "diffusion_policy")
  assert c.data.paths == ("/w/data/poke_cube_32px_100ep",) and c.model.unet.down_dims == (8, 16, 32)


def test_image_size_comes_from_the_config_and_datasets_are_shared():
  methods = compare.parse_methods("volumedp,bc,big=model.image_hw=(48, 48)")
  plan = compare.build_plan(methods, ["poke_cube", "insert_peg"], [0, 1], "/w", variant="quickstart")
  assert [(d["task"], d["image_size"]) for d in plan.datasets] == [
    ("poke_cube", 64),
    ("poke_cube", 48),
    ("insert_peg", 64),
    ("insert_peg", 48),
  ]
  from configs import mjx

  quickstart_steps = mjx.get_config("poke_cube,quickstart").total_steps  # the variant's own
  assert len(plan.points) == 12 and {p["total_steps"] for p in plan.points} == {quickstart_steps}
  big = [p for p in plan.points if p["method"] == "big"]
  assert {p["data_dir"] for p in big} == {"/w/data/poke_cube_48px_100ep", "/w/data/insert_peg_48px_100ep"}


def test_print_mode_writes_the_script(capsys):
  code = compare_cli.main(
    [
      "--workdir=runs/c",
      "--methods=volumedp,bc",
      "--tasks=poke_cube",
      "--seeds=0,1",
      "--variant=tiny",
      "--steps=10",
      "--mode=print",
      "--launcher=sbatch launch/slurm.sbatch",
    ]
  )
  lines = capsys.readouterr().out.strip().splitlines()
  assert code == 0 and len(lines) == 2 + 2 + 1 + 4 + 1 + 4 + 2
  assert lines[1] == "export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-runs/c/jax_cache}"
  assert lines[3].startswith("[ -d runs/c/data/poke_cube_32px_100ep ] || python -m vdp_jax.collect")
  assert lines[5].startswith(
    "sbatch launch/slurm.sbatch python -m vdp_jax.train --config=configs/mjx.py:poke_cube,tiny "
    "--workdir=runs/c/runs/volumedp/poke_cube/seed0"
  )
  assert lines[10].startswith("python -m vdp_jax.evaluate --checkpoint=runs/c/runs/volumedp/poke_cube/seed0/")
  assert lines[-1] == "python launch/compare.py --workdir=runs/c --summary_only"


def test_count_mode_counts_the_runs_with_a_comma_inside_a_method_override(capsys, tmp_path):
  """--mode=count is the n of --shard=k/n that launch/gpu/compare_one_gpu.sh starts, one run each:
  a down_dims tuple's commas must not split the method list, and nothing is written."""
  argv = [
    f"--workdir={tmp_path / 'w'}",
    "--methods=volumedp,dp_small=diffusion_policy;model.unet.down_dims=(64,128,256)",
    "--tasks=poke_cube,insert_peg,hook_cube",
    "--seeds=0,1",
    "--mode=count",
  ]
  assert compare_cli.main(argv) == 0
  assert capsys.readouterr().out.strip() == str(2 * 3 * 2)
  assert not (tmp_path / "w").exists()


# ----------------------------------------------------------------------------- aggregation, table, plot
def _rec(method, task, seed, status="done", rate=None, errors=()):
  r = {"method": method, "task": task, "seed": seed, "status": status, "reason": ""}
  if status == "done":
    r.update(success_rate=rate, episodes=20, errors=list(errors))
  return r


RECORDS = [
  _rec("volumedp", "poke_cube", 0, rate=0.5),
  _rec("volumedp", "poke_cube", 1, rate=0.75),
  _rec("volumedp", "poke_cube", 2, rate=1.0),
  _rec("volumedp", "hook_cube", 0, rate=0.2),
  _rec("volumedp", "hook_cube", 1, rate=0.4),
  _rec("volumedp", "hook_cube", 2, status="failed"),
  _rec("bc", "poke_cube", 0, rate=0.0),
  _rec("bc", "poke_cube", 1, rate=0.0),
  _rec("bc", "poke_cube", 2, rate=0.3),
  *(_rec("bc", "hook_cube", s, status="pending") for s in range(3)),
  _rec("no_aux", "poke_cube", 0, rate=0.6),
  _rec("no_aux", "hook_cube", 0, rate=0.3, errors=["non-finite physics in episodes [3]"]),
]
METHODS = [
  Method("bc", {"model.method": "bc"}),
  Method("volumedp", {"model.method": "volumedp"}),
  Method("no_aux", {"model.method": "volumedp", "model.tokens.aux_weight": 0.0}),
]
TASKS = ["poke_cube", "hook_cube"]


def test_aggregate_mean_std_and_average_by_hand():
  summary = stats.aggregate(RECORDS, [m.name for m in METHODS], TASKS)
  vdp, bc = summary["cells"]["volumedp"], summary["cells"]["bc"]
  # poke: (0.5 + 0.75 + 1.0) / 3 = 0.75; sample var = (0.0625 + 0 + 0.0625) / 2 -> std 0.25.
  assert vdp["poke_cube"]["mean"] == pytest.approx(0.75) and vdp["poke_cube"]["std"] == pytest.approx(0.25)
  # hook: seeds 0, 1 only (seed 2 failed): mean 0.3, std sqrt((0.01 + 0.01) / 1).
  assert vdp["hook_cube"]["mean"] == pytest.approx(0.3) and vdp["hook_cube"]["std"] == pytest.approx(
    0.02**0.5
  )
  assert vdp["hook_cube"]["failed"] == [2] and vdp["hook_cube"]["seeds"] == [0, 1]
  # bc poke: mean 0.1, deviations (-0.1, -0.1, 0.2): var 0.06 / 2 = 0.03.
  assert bc["poke_cube"]["mean"] == pytest.approx(0.1) and bc["poke_cube"]["std"] == pytest.approx(0.03**0.5)
  assert bc["hook_cube"]["mean"] is None and bc["hook_cube"]["pending"] == [0, 1, 2]
  assert summary["cells"]["no_aux"]["poke_cube"]["std"] is None  # one seed: no std
  # Average = mean of the task means; none while a task has no mean.
  assert summary["average"]["volumedp"] == pytest.approx(0.525)
  assert summary["average"]["no_aux"] == pytest.approx(0.45)
  assert summary["average"]["bc"] is None
  # Bold: the best displayed value, ties included, unless every row shows the same.
  assert report.best_shown([0.3, 0.30001, 0.1, None]) == 30.0 and report.best_shown([0.3, 0.3, None]) is None


def test_markdown_table_text():
  summary = stats.aggregate(RECORDS, [m.name for m in METHODS], TASKS)
  text = report.compare_markdown(summary, METHODS, TASKS, [0, 1, 2], [20] * 10)
  assert text == (
    "Success rate (%) on the MJX tasks: mean ± std over seeds 0, 1, 2 (sample std, none with one seed), "
    "20 evaluation episodes per run. Average: the mean of the task means. The best of each column is bold.\n"
    "\n"
    "| Method | Poke Cube | Hook Cube | Average |\n"
    "|---|---:|---:|---:|\n"
    "| BC | 10.0 ± 17.3 | – (3/3 pending) | – |\n"
    "| VolumeDP | **75.0** ± 25.0 | 30.0 ± 14.1 (1/3 failed) | **52.5** |\n"
    "| no_aux | 60.0 | 30.0† | 45.0 |\n"
    "\n"
    "Variants:\n"
    "- `no_aux`: volumedp, model.tokens.aux_weight=0.0\n"
    "\n"
    "† some evaluation episodes had non-finite physics; they are left out of the rate (compare.json).\n"
    "\n"
    "Failed runs: volumedp/hook_cube/seed2 (reasons in compare.json).\n"
  )


def test_stage_tables_average_the_seeds_subgoal_rates_by_hand(tmp_path, capsys):
  records = [
    {
      **_rec("volumedp", "insert_peg", 0, rate=0.0),
      "subgoal_rates": {"peg_lifted": 0.5, "peg_over_hole": 0.1},
    },
    {
      **_rec("volumedp", "insert_peg", 1, rate=0.1),
      "subgoal_rates": {"peg_lifted": 0.75, "peg_over_hole": 0.2},
    },
    {**_rec("bc", "insert_peg", 0, rate=0.0), "subgoal_rates": {"peg_lifted": 0.0, "peg_over_hole": 0.0}},
    _rec("bc", "insert_peg", 1, status="failed"),
    _rec("volumedp", "poke_cube", 0, rate=0.5),  # a report without stages: no stage table
  ]
  summary = stats.aggregate(records, ["bc", "volumedp"], ["poke_cube", "insert_peg"])
  # (0.5 + 0.75) / 2 and (0.1 + 0.2) / 2; the failed seed adds nothing.
  assert summary["cells"]["volumedp"]["insert_peg"]["subgoals"] == pytest.approx(
    {"peg_lifted": 0.625, "peg_over_hole": 0.15}
  )
  assert summary["cells"]["bc"]["insert_peg"]["subgoals"] == {"peg_lifted": 0.0, "peg_over_hole": 0.0}
  assert summary["cells"]["volumedp"]["poke_cube"]["subgoals"] == {}
  methods = [Method("bc", {"model.method": "bc"}), Method("volumedp", {"model.method": "volumedp"})]
  lines = report.format_subgoals(summary, methods, ["poke_cube", "insert_peg"])
  assert "\n".join(lines) == (
    "\nIntermediate stages: % of evaluation episodes that ever reached each, mean over the finished seeds "
    "whose reports have them (the success column: over all finished seeds).\n"
    "\nInsert Peg:\n\n"
    "| Method | peg_lifted | peg_over_hole | success |\n"
    "|---|---:|---:|---:|\n"
    "| BC | 0.0 | 0.0 | 0.0 |\n"
    "| VolumeDP | 62.5 | 15.0 | 5.0 |"
  )
  # From evaluation reports on disk to compare.md: read_run carries subgoal_rates through.
  report_file = tmp_path / "runs/volumedp/insert_peg/seed0/eval_final/insert_peg_volumedp.json"
  _write(
    str(report_file),
    {"success_rate": 0.0, "episodes": 8, "errors": [], "subgoal_rates": {"peg_lifted": 0.25}},
  )
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only"]) == 0
  assert "| VolumeDP | 25.0 | 0.0 |\n" in (tmp_path / "compare.md").read_text()
  assert (tmp_path / "compare_stages.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  capsys.readouterr()


def test_sign_test_p_by_hand():
  # 5 against 15 of 20 discordant: 2 (C(20,0) + ... + C(20,5)) / 2^20 = 2 * 21700 / 1048576.
  assert stats.sign_test_p(5, 15) == pytest.approx(43400 / 1048576, rel=1e-12)
  assert stats.sign_test_p(15, 5) == stats.sign_test_p(5, 15)
  assert stats.sign_test_p(0, 5) == pytest.approx(2 / 32)  # one of 32 outcomes each way
  assert stats.sign_test_p(0, 0) == 1.0 and stats.sign_test_p(1, 0) == 1.0
  assert stats.sign_test_p(3, 3) == 1.0  # the tail passes 1/2: capped
  with pytest.raises(ValueError, match="counts must be >= 0"):
    stats.sign_test_p(-1, 2)


def _paired(method, seed, outcomes, eval_seed):
  rate = sum(outcomes) / len(outcomes)
  return {**_rec(method, "poke_cube", seed, rate=rate), "episode_success": outcomes, "eval_seed": eval_seed}


def test_paired_comparisons_count_episodes_by_hand(tmp_path, capsys):
  T, F = True, False
  records = [
    _paired("volumedp", 0, [T, T, F, F, T], 1000),
    _paired("no_aux", 0, [T, F, T, T, F], 1000),  # only ref: 2 (eps 1, 4); only method: 2; both 1
    _paired("volumedp", 1, [F, F, F, F], 1001),
    _paired("no_aux", 1, [T, T, T, F], 1001),  # only method: 3; neither 1
    _paired("volumedp", 2, [T, T], 1002),
    _paired("no_aux", 2, [F, F], 9999),  # other resets: not paired
    _paired("bc", 0, [F, F, F], 1000),  # other episode count: not paired
    _rec("bc", "poke_cube", 1, status="failed"),
  ]
  pairs = stats.paired_comparisons(records, ["volumedp", "bc", "no_aux"], ["poke_cube", "hook_cube"])
  assert pairs == [
    {
      "reference": "volumedp",
      "method": "no_aux",
      "task": "poke_cube",
      "seeds": [0, 1],
      "only_reference": 2,
      "only_method": 5,
      "both": 1,
      "neither": 1,
      "p": pytest.approx(2 * (1 + 7 + 21) / 2**7),
      "stages": {},  # these reports have no per-episode stages
    }
  ]
  methods = [
    Method("volumedp", {"model.method": "volumedp"}),
    Method("bc", {"model.method": "bc"}),
    METHODS[2],
  ]
  assert report.format_paired(pairs, methods)[-1] == "| no_aux | Poke Cube | 0, 1 | 2 | 5 | 1 | 0.453 |"
  assert stats.paired_comparisons(records, ["volumedp"], ["poke_cube"]) == []
  # From reports on disk (per-episode "success" and the reset "seed") to compare.md and .json.
  for method, outcomes in (("volumedp", [1, 1, 0, 1]), ("no_aux", [0, 0, 0, 1])):
    report_file = tmp_path / f"runs/{method}/poke_cube/seed3/eval_final/poke_cube_{method}.json"
    _write(
      str(report_file),
      {"success_rate": sum(outcomes) / 4, "episodes": 4, "errors": [], "success": outcomes, "seed": 1003},
    )
  assert (
    compare_cli.main(
      [f"--workdir={tmp_path}", "--summary_only", "--methods=volumedp,no_aux=model.tokens.aux_weight=0.0"]
    )
    == 0
  )
  assert "| no_aux | Poke Cube | 3 | 2 | 0 | 1 | 0.5 |\n" in (tmp_path / "compare.md").read_text()
  saved = json.loads((tmp_path / "compare.json").read_text())
  assert saved["paired"][0]["only_reference"] == 2 and saved["runs"][0]["episode_success"] == [T, T, F, T]
  capsys.readouterr()


def test_paired_stages_count_episodes_by_hand(tmp_path, capsys):
  T, F = True, False
  stages0 = {"cube_pushed_2cm": [T, T, F, F], "cube_halfway": [T, F, F, F]}
  stages0_m = {"cube_pushed_2cm": [T, F, T, T], "cube_halfway": [F, F, T, F]}
  records = [
    {**_paired("volumedp", 0, [T, F, F, F], 1000), "episode_subgoals": stages0},
    {**_paired("no_aux", 0, [F, F, F, F], 1000), "episode_subgoals": stages0_m},
    # Seed 1 reports only the first stage for the method: cube_halfway is left out of the pool.
    {
      **_paired("volumedp", 1, [F, F], 1001),
      "episode_subgoals": {"cube_pushed_2cm": [F, F], "cube_halfway": [F, F]},
    },
    {**_paired("no_aux", 1, [F, F], 1001), "episode_subgoals": {"cube_pushed_2cm": [T, F]}},
  ]
  (pair,) = stats.paired_comparisons(records, ["volumedp", "no_aux"], ["poke_cube"])
  assert (pair["only_reference"], pair["only_method"], pair["both"], pair["neither"]) == (1, 0, 0, 5)
  # pushed: seed 0 -> only ref ep 1, only method eps 2, 3, both ep 0; seed 1 -> only method ep 0, neither ep 1.
  assert pair["stages"] == {
    "cube_pushed_2cm": {
      "only_reference": 1,
      "only_method": 3,
      "both": 1,
      "neither": 1,
      "p": pytest.approx(2 * (1 + 4) / 2**4),
    }
  }
  methods = [
    Method("volumedp", {"model.method": "volumedp"}),
    Method("no_aux", {"model.tokens.aux_weight": 0.0}),
  ]
  lines = report.format_paired([pair], methods)
  assert lines[-1] == "| no_aux | Poke Cube | cube_pushed_2cm | 1 | 3 | 1 | 0.625 |"
  # The funnel: volumedp pools both seeds (6 episodes): pushed 2 of 6, halfway 1 of those 2, success 1
  # of that 1. no_aux's seed 1 lacks cube_halfway, so only seed 0: pushed 3/4, halfway 1/3, success 0/1.
  funnel = stats.stage_funnel(records, ["volumedp", "no_aux"], ["poke_cube", "hook_cube"])
  assert list(funnel) == ["poke_cube"]
  assert funnel["poke_cube"]["volumedp"] == {
    "seeds": [0, 1],
    "episodes": 6,
    "stages": ["cube_pushed_2cm", "cube_halfway", "success"],
    "reached": [2, 1, 1],
    "went_on": [2, 1, 1],
    "of": [6, 2, 1],
  }
  no_aux = funnel["poke_cube"]["no_aux"]
  assert no_aux["seeds"] == [0] and no_aux["went_on"] == [3, 1, 0] and no_aux["of"] == [4, 3, 1]
  assert report.format_funnel(funnel, methods)[-2:] == [
    "| VolumeDP | 0, 1 | 2/6 (33%) | 1/2 (50%) | 1/1 (100%) |",
    "| no_aux | 0 | 3/4 (75%) | 1/3 (33%) | 0/1 (0%) |",
  ]
  # From reports on disk (evaluate's "subgoals_reached") through --summary_only to compare.md.
  for method, outcomes, pushed in (("volumedp", [0, 0, 0], [1, 0, 0]), ("no_aux", [0, 1, 0], [1, 1, 1])):
    report_file = tmp_path / f"runs/{method}/poke_cube/seed3/eval_final/poke_cube_{method}.json"
    _write(
      str(report_file),
      {
        "success_rate": sum(outcomes) / 3,
        "episodes": 3,
        "errors": [],
        "success": outcomes,
        "seed": 1003,
        "subgoals_reached": {"cube_pushed_2cm": pushed},
      },
    )
  argv = [f"--workdir={tmp_path}", "--summary_only", "--methods=volumedp,no_aux=model.tokens.aux_weight=0.0"]
  assert compare_cli.main(argv) == 0
  text = (tmp_path / "compare.md").read_text()
  assert "| no_aux | Poke Cube | cube_pushed_2cm | 0 | 2 | 1 | 0.5 |\n" in text
  assert "| no_aux | 3 | 3/3 (100%) | 1/3 (33%) |\n" in text  # pushed in all 3, success in 1 of them
  saved = json.loads((tmp_path / "compare.json").read_text())
  assert saved["stage_funnel"]["poke_cube"]["volumedp"]["reached"] == [1, 0]
  capsys.readouterr()


def test_stage_plot_draws_the_stage_table_numbers():
  import matplotlib.pyplot as plt

  records = [
    {
      **_rec("volumedp", "insert_peg", 0, rate=0.1),
      "subgoal_rates": {"peg_lifted": 0.5, "peg_over_hole": 0.25},
    },
    {**_rec("bc", "insert_peg", 0, rate=0.0), "subgoal_rates": {"peg_lifted": 0.2}},  # no peg_over_hole
    _rec("bc", "hook_cube", 0, rate=0.5),  # no stages: no panel
    {**_rec("volumedp", "poke_cube", 0, rate=0.4), "subgoal_rates": {"cube_pushed_2cm": 0.75}},
    _rec("bc", "poke_cube", 0, status="pending"),  # no finished seed: no bars
  ]
  methods = [Method("bc", {"model.method": "bc"}), Method("volumedp", {"model.method": "volumedp"})]
  tasks = ["poke_cube", "hook_cube", "insert_peg"]
  summary = stats.aggregate(records, [m.name for m in methods], tasks)
  fig = report.stage_figure(summary, methods, tasks)
  poke, peg = fig.axes
  assert len(fig.axes) == 2  # Poke Cube and Insert Peg; Hook Cube reports no stages
  heights = {ax: sorted(round(p.get_height(), 6) for p in ax.patches) for ax in (poke, peg)}
  assert heights[poke] == [40.0, 75.0]  # volumedp: stage, success; bc pending
  assert heights[peg] == [0.0, 10.0, 20.0, 25.0, 50.0]  # bc: lifted, success; volumedp: all three
  assert [t.get_text() for t in peg.get_xticklabels()] == ["peg\nlifted", "peg\nover\nhole", "success"]
  plt.close(fig)
  assert (
    report.stage_figure(stats.aggregate(RECORDS, [m.name for m in METHODS], TASKS), METHODS, TASKS) is None
  )


def test_plot_is_written(tmp_path):
  records = [*RECORDS, *(_rec("dit_block_policy", t, 0, status="failed") for t in TASKS)]
  methods = [*METHODS, Method("dit_block_policy", {"model.method": "dit_block_policy"})]
  summary = stats.aggregate(records, [m.name for m in methods], TASKS)
  path = tmp_path / "plots" / "compare.png"
  report.save_figure(report.compare_figure(summary, methods, TASKS), str(path))
  data = path.read_bytes()
  assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_plot_shows_every_finished_seed_as_a_dot():
  import matplotlib.pyplot as plt

  summary = stats.aggregate(RECORDS, [m.name for m in METHODS], TASKS)
  fig = report.compare_figure(summary, METHODS, TASKS)
  ax = fig.axes[0]
  dots = sorted(
    (round(float(y), 6) for c in ax.collections if c.get_label() == "_seed" for _, y in c.get_offsets())
  )
  plt.close(fig)
  # Cells with two or more finished seeds: volumedp poke (50, 75, 100), volumedp hook (20, 40;
  # seed 2 failed), bc poke (0, 0, 30); one-seed cells (no_aux) are their bar alone.
  assert dots == [0.0, 0.0, 20.0, 30.0, 40.0, 50.0, 75.0, 100.0]
  bar_heights = sorted(round(p.get_height(), 6) for p in ax.patches)
  # Bars: bc poke 10 (bc hook pending, no average); volumedp 75, 30, average 52.5; no_aux 60, 30, 45.
  assert bar_heights == [10.0, 30.0, 30.0, 45.0, 52.5, 60.0, 75.0]


# ----------------------------------------------------------------------------- summary, local runs
def _write(path, data):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(data, f)


def test_summary_only_reads_a_run_tree(tmp_path, capsys):
  runs = tmp_path / "runs"
  for seed, rate in ((0, 0.5), (1, 0.25)):
    report_file = runs / f"volumedp/poke_cube/seed{seed}/eval_final/poke_cube_volumedp.json"
    _write(str(report_file), {"success_rate": rate, "episodes": 8, "errors": []})
  _write(str(runs / "bc/poke_cube/seed0/compare_result.json"), {"status": "failed", "reason": "train: rc 1"})
  os.makedirs(runs / "bc/poke_cube/seed1")  # started, never finished
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only"]) == 0
  table = (tmp_path / "compare.md").read_text()
  assert table == capsys.readouterr().out.rstrip("\n") + "\n"
  assert "| BC | – (1/2 failed, 1/2 pending) | – |\n" in table
  assert "| VolumeDP | 37.5 ± 17.7 | 37.5 |\n" in table  # std of (0.5, 0.25) = 0.1768
  assert "8 evaluation episodes" in table and "Failed runs: bc/poke_cube/seed0" in table
  saved = json.loads((tmp_path / "compare.json").read_text())
  assert [(r["method"], r["seed"], r["status"]) for r in saved["runs"]] == [
    ("bc", 0, "failed"),
    ("bc", 1, "pending"),
    ("volumedp", 0, "done"),
    ("volumedp", 1, "done"),
  ]
  assert saved["runs"][0]["reason"] == "train: rc 1"
  assert (tmp_path / "compare.png").stat().st_size > 0
  # Again, now with compare.json there (its order and definitions): the same table.
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only"]) == 0
  assert (tmp_path / "compare.md").read_text() == table


def test_summary_only_of_gathered_reports_names_the_backend_it_is_given(tmp_path):
  """Run directories gathered from elsewhere (no saved summary) take --backend's caption; a saved
  summary's settings, once written, are what a later call without --backend reads."""
  report_file = tmp_path / "runs/volumedp/place_sphere/seed0/eval_final/place_sphere_volumedp.json"
  _write(str(report_file), {"success_rate": 0.25, "episodes": 4, "errors": []})
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only", "--backend=maniskill"]) == 0
  assert (tmp_path / "compare.md").read_text().startswith("Success rate (%) on the ManiSkill3 tasks:")
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only"]) == 0
  assert (tmp_path / "compare.md").read_text().startswith("Success rate (%) on the ManiSkill3 tasks:")
  (tmp_path / "compare.json").unlink()
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only"]) == 0
  assert (tmp_path / "compare.md").read_text().startswith("Success rate (%) on the MJX tasks:")


class FakeRunner:
  """Stands in for the three CLIs: makes the files each would leave; fails where told."""

  def __init__(self, fail_train=(), no_checkpoint=(), no_report=(), sigterm_in=()):
    self.calls: list[tuple[str, str]] = []
    self.fail_train, self.no_checkpoint, self.no_report = set(fail_train), set(no_checkpoint), set(no_report)
    self.sigterm_in = set(sigterm_in)  # runs whose training receives SIGTERM (saved, not finished)

  def __call__(self, argv, log_path):
    flag = {a.split("=", 1)[0]: a.split("=", 1)[1] for a in argv if a.startswith("--")}
    module = argv[2]
    if module == "vdp_jax.collect":
      self.calls.append(("collect", flag["--task"]))
      os.makedirs(flag["--dst"])
      return 0
    if module == "vdp_jax.train":
      run = os.path.relpath(
        flag["--workdir"], os.path.dirname(os.path.dirname(os.path.dirname(flag["--workdir"])))
      )
      self.calls.append(("train", run))
      if run in self.fail_train:
        return 1
      if run in self.sigterm_in:
        runners.forward_signal(signal.SIGTERM, None)  # what the handler does when SIGTERM arrives
        return 0
      if run not in self.no_checkpoint:
        os.makedirs(os.path.join(flag["--workdir"], "checkpoints", flag["--config.total_steps"]))
      return 0
    directory = os.path.dirname(flag["--checkpoint"])
    run = os.path.relpath(directory, os.path.dirname(os.path.dirname(os.path.dirname(directory))))
    self.calls.append(("evaluate", run))
    if run in self.no_report:
      return 1
    seed = int(directory[-1])
    rate = {"volumedp": 0.5, "bc": 0.25}[run.split("/")[0]] + 0.25 * seed
    _write(
      os.path.join(flag["--out"], f"poke_cube_{flag['--name']}.json"),
      {"success_rate": rate, "episodes": 4, "errors": []},
    )
    return 0


def test_local_runs_record_failures_and_resume(tmp_path):
  plan = compare.build_plan(
    compare.parse_methods("volumedp,bc"), ["poke_cube"], [0, 1], str(tmp_path), variant="tiny", steps=3
  )
  runner = FakeRunner(fail_train={"bc/poke_cube/seed1"}, no_checkpoint={"volumedp/poke_cube/seed1"})
  records = compare.run_local(plan, runner, log=lambda _: None)
  assert runner.calls == [
    ("collect", "poke_cube"),
    ("train", "volumedp/poke_cube/seed0"),
    ("evaluate", "volumedp/poke_cube/seed0"),
    ("train", "volumedp/poke_cube/seed1"),
    ("train", "bc/poke_cube/seed0"),
    ("evaluate", "bc/poke_cube/seed0"),
    ("train", "bc/poke_cube/seed1"),
  ]
  status = {(r["method"], r["seed"]): (r["status"], r["reason"]) for r in records}
  assert status[("volumedp", 0)] == ("done", "") and status[("bc", 0)] == ("done", "")
  assert status[("bc", 1)][0] == "failed" and "exited with status 1" in status[("bc", 1)][1]
  assert (
    status[("volumedp", 1)][0] == "failed" and "without a checkpoint at step 3" in status[("volumedp", 1)][1]
  )
  table = (tmp_path / "compare.md").read_text()
  assert (
    "| VolumeDP | **50.0** (1/2 failed) | **50.0** |" in table
    and "| BC | 25.0 (1/2 failed) | 25.0 |" in table
  )
  assert "Failed runs: volumedp/poke_cube/seed1, bc/poke_cube/seed1" in table
  saved = json.loads((tmp_path / "compare.json").read_text())
  assert {(r["method"], r["seed"], r["status"]) for r in saved["runs"]} >= {("bc", 1, "failed")}

  # Re-run: the dataset and the finished runs are skipped, a finished training is only evaluated,
  # the failures are retried; an evaluation without a report is recorded as failed.
  os.remove(plan.points[0]["report"])
  runner = FakeRunner(no_report={"bc/poke_cube/seed1"})
  records = compare.run_local(plan, runner, log=lambda _: None)
  assert runner.calls == [
    ("evaluate", "volumedp/poke_cube/seed0"),
    ("train", "volumedp/poke_cube/seed1"),
    ("evaluate", "volumedp/poke_cube/seed1"),
    ("train", "bc/poke_cube/seed1"),
    ("evaluate", "bc/poke_cube/seed1"),
  ]
  assert [r["status"] for r in records] == ["done", "done", "done", "failed"]
  assert "wrote no report" in records[3]["reason"]
  table = (tmp_path / "compare.md").read_text()
  assert "| VolumeDP | **62.5** ± 17.7 | **62.5** |" in table and "| BC | 25.0 (1/2 failed) | 25.0 |" in table

  # Asking the same run directories for another budget is refused before anything runs.
  other = compare.build_plan(
    compare.parse_methods("volumedp"), ["poke_cube"], [0], str(tmp_path), variant="tiny", steps=4
  )
  with pytest.raises(ValueError, match="was run with"):
    compare.run_local(other, FakeRunner(), log=lambda _: None)


def test_sigterm_stops_the_loop_without_a_failure_and_the_next_call_resumes(tmp_path):
  plan = compare.build_plan(compare.parse_methods("bc"), ["poke_cube"], [0, 1], str(tmp_path), steps=3)
  try:
    with pytest.raises(runners.Interrupted, match="signal 15"):
      compare.run_local(plan, FakeRunner(sigterm_in={"bc/poke_cube/seed0"}), log=lambda _: None)
  finally:
    runners.clear_stop()
  assert not (tmp_path / "runs/bc/poke_cube/seed0/compare_result.json").exists()  # not "failed"
  runner = FakeRunner()
  records = compare.run_local(plan, runner, log=lambda _: None)
  assert [c[0] for c in runner.calls] == ["train", "evaluate", "train", "evaluate"]
  assert [r["status"] for r in records] == ["done", "done"]


def test_sigterm_is_forwarded_to_the_running_child(tmp_path):
  runner = runners.subprocess_runner()
  child = "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(7)); time.sleep(60)"
  previous = signal.signal(signal.SIGTERM, runners.forward_signal)
  timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))
  try:
    t0 = time.time()
    timer.start()
    rc = runner([sys.executable, "-c", child], str(tmp_path / "child.log"))
    elapsed = time.time() - t0
    assert runners.stop_signal() == signal.SIGTERM
  finally:
    timer.cancel()
    signal.signal(signal.SIGTERM, previous)
    runners.clear_stop()
  # The child got the signal (exit 7 from its handler, or -15 if it came before the handler was set).
  assert rc in (7, -signal.SIGTERM) and elapsed < 30
  assert (tmp_path / "child.log").read_text().startswith("$ ")


def test_shards_split_the_runs_and_each_writes_the_whole_table(tmp_path):
  plan = compare.build_plan(
    compare.parse_methods("volumedp,bc"), ["poke_cube"], [0, 1], str(tmp_path), steps=3
  )
  assert compare.parse_shard("1/2") == (1, 2)
  runner = FakeRunner()
  records = compare.run_local(plan, runner, log=lambda _: None, shard=(1, 2))
  assert runner.calls == [
    ("collect", "poke_cube"),
    ("train", "volumedp/poke_cube/seed1"),
    ("evaluate", "volumedp/poke_cube/seed1"),
    ("train", "bc/poke_cube/seed1"),
    ("evaluate", "bc/poke_cube/seed1"),
  ]
  assert [(r["method"], r["seed"], r["status"]) for r in records] == [
    ("volumedp", 0, "pending"),
    ("volumedp", 1, "done"),
    ("bc", 0, "pending"),
    ("bc", 1, "done"),
  ]
  assert "| VolumeDP | **75.0** (1/2 pending) | **75.0** |" in (tmp_path / "compare.md").read_text()
  runner = FakeRunner()
  compare.run_local(plan, runner, log=lambda _: None, shard=(0, 2))
  assert [c for c in runner.calls if c[0] == "collect"] == []  # the dataset is there
  assert "| VolumeDP | **62.5** ± 17.7 | **62.5** |" in (tmp_path / "compare.md").read_text()


def test_summary_name_keeps_each_calls_table_in_a_shared_workdir(tmp_path, capsys):
  common = [f"--workdir={tmp_path}", "--methods=volumedp,bc", "--tasks=poke_cube", "--steps=3"]
  for seed in (0, 1):
    code = compare_cli.main(
      [*common, f"--seeds={seed}", f"--summary_name=compare_seed{seed}"], runner=FakeRunner()
    )
    assert code == 0
  # FakeRunner's rates: volumedp 0.5 + 0.25 * seed, bc 0.25 + 0.25 * seed.
  seed0 = (tmp_path / "compare_seed0.md").read_text()
  seed1 = (tmp_path / "compare_seed1.md").read_text()
  assert "| VolumeDP | **50.0** | **50.0** |" in seed0 and "| BC | 25.0 | 25.0 |" in seed0
  assert "| VolumeDP | **75.0** | **75.0** |" in seed1 and "| BC | 50.0 | 50.0 |" in seed1
  assert json.loads((tmp_path / "compare_seed1.json").read_text())["seeds"] == [1]
  assert (tmp_path / "compare_seed0.png").stat().st_size > 0 and (tmp_path / "compare_seed1.png").exists()
  assert not (tmp_path / "compare.md").exists()  # the default name is left alone
  capsys.readouterr()
  # Both seeds in one table (no both.json or compare.json: the methods come from the run directories).
  assert compare_cli.main([f"--workdir={tmp_path}", "--summary_only", "--summary_name=both"]) == 0
  both = (tmp_path / "both.md").read_text()
  assert "| VolumeDP | **62.5** ± 17.7 | **62.5** |" in both and "| BC | 37.5 ± 17.7 | 37.5 |" in both
  assert (tmp_path / "compare_seed0.md").read_text() == seed0
  # The printed script's last line rebuilds the same named table.
  assert compare_cli.main([*common, "--seeds=0", "--mode=print", "--summary_name=compare_seed0"]) == 0
  last = capsys.readouterr().out.strip().splitlines()[-1]
  assert last == f"python launch/compare.py --workdir={tmp_path} --summary_only --summary_name=compare_seed0"


@pytest.mark.parametrize("name", ["", "runs/x", "table.md", "../up", "-x"])
def test_bad_summary_names_are_refused(tmp_path, capsys, name):
  with pytest.raises(SystemExit):
    compare_cli.main([f"--workdir={tmp_path}", "--summary_only", f"--summary_name={name}"])
  assert "--summary_name" in capsys.readouterr().err


class CheckpointingRunner(FakeRunner):
  """FakeRunner whose training writes a real checkpoint (a tiny policy, AdamW-like state)."""

  def __call__(self, argv, log_path):
    if argv[2] != "vdp_jax.train":
      return super().__call__(argv, log_path)
    import jax
    import policy_reference

    from vdp_jax import checkpoint, presets
    from vdp_jax.models import make_policy

    flag = {a.split("=", 1)[0]: a.split("=", 1)[1] for a in argv if a.startswith("--")}
    self.calls.append(("train", os.path.relpath(flag["--workdir"], flag["--workdir"].rsplit("/runs/", 1)[0] + "/runs")))
    config = presets.train_config("tiny")
    params = policy_reference.params_for(make_policy(config.model))
    state = {"params": params, "opt_state": [params, params], "ema_params": jax.tree.map(lambda x: 2 * x, params)}
    writer = checkpoint.Checkpointer(os.path.join(flag["--workdir"], "checkpoints"), keep_best=0, async_save=False)
    stats = {"action": {"min": [-1.0] * 7, "max": [1.0] * 7}, "state": {"min": [0.0] * 8, "max": [1.0] * 8}}
    writer.save(int(flag["--config.total_steps"]), state, config, stats)
    writer.close()
    with open(os.path.join(flag["--workdir"], "metrics.jsonl"), "w") as f:
      f.write('{"step": 3, "train/loss": 0.5}\n')
    return 0


def test_train_stage_exports_serving_checkpoints_that_another_workdir_only_evaluates(tmp_path):
  """--stage=train trains and stops; --export_to holds each run's EMA weights under its relative
  path; copied into another workdir, the same plan there evaluates without training."""
  import shutil

  import jax
  import numpy as np

  from vdp_jax import checkpoint

  args = (compare.parse_methods("volumedp,bc"), ["poke_cube"], [0])
  here, there, export = tmp_path / "gpu", tmp_path / "laptop", tmp_path / "export"
  plan = compare.build_plan(*args, str(here), variant="tiny", steps=3)
  runner = CheckpointingRunner()
  records = compare.run_local(plan, runner, log=lambda _: None, stage="train", export_to=str(export))
  assert runner.calls == [("collect", "poke_cube"), ("train", "volumedp/poke_cube/seed0"), ("train", "bc/poke_cube/seed0")]
  assert [r["status"] for r in records] == ["pending", "pending"]
  for point in plan.points:
    result = json.loads((here / os.path.relpath(point["run_dir"], here) / "compare_result.json").read_text())
    assert result["status"] == "trained" and result["train_seconds"] >= 0
  exported = export / "runs/bc/poke_cube/seed0"
  assert sorted(p.name for p in exported.iterdir()) == [
    "checkpoints", "compare_point.json", "compare_result.json", "metrics.jsonl"
  ]
  _, ema, _ = checkpoint.load_policy(here / "runs/bc/poke_cube/seed0/checkpoints")
  _, served, _ = checkpoint.load_policy(exported / "checkpoints", step=3)
  for a, b in zip(jax.tree.leaves(served), jax.tree.leaves(ema)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # A second train-stage call finds the final checkpoints and trains nothing.
  runner = CheckpointingRunner()
  compare.run_local(plan, runner, log=lambda _: None, stage="train")
  assert runner.calls == []

  shutil.copytree(export, there)
  (there / "data" / "poke_cube_32px_100ep").mkdir(parents=True)
  runner = CheckpointingRunner()
  records = compare.run_local(compare.build_plan(*args, str(there), variant="tiny", steps=3), runner, log=lambda _: None)
  assert runner.calls == [("evaluate", "volumedp/poke_cube/seed0"), ("evaluate", "bc/poke_cube/seed0")]
  assert [r["status"] for r in records] == ["done", "done"]
  result = json.loads((there / "runs/bc/poke_cube/seed0/compare_result.json").read_text())
  assert result["status"] == "done" and "train_seconds" in result and "eval_seconds" in result

  with pytest.raises(ValueError, match="export_to applies to stage 'train'"):
    compare.run_local(plan, FakeRunner(), log=lambda _: None, export_to=str(export))
  with pytest.raises(ValueError, match="stage 'eval'"):
    compare.run_local(plan, FakeRunner(), log=lambda _: None, stage="eval")


def test_maniskill_stages_in_task_order_and_the_caption_names_the_backend(tmp_path):
  """The ManiSkill client reports its env's flags alphabetically; tables list the task's declared
  stages in the order an episode reaches them (configs/maniskill.py) and leave out its other flags,
  MJX stage names keep their own order, and the caption names the backend's tasks."""
  flags = ["is_cube_placed", "is_peg_cube_fit", "is_peg_grasped", "other_flag"]
  assert compare.stage_order("poke_cube", flags) == ["is_peg_grasped", "is_peg_cube_fit", "is_cube_placed"]
  sphere = ["is_obj_grasped", "is_obj_on_bin", "is_obj_static"]
  assert compare.stage_order("place_sphere", sphere) == ["is_obj_grasped", "is_obj_on_bin"]
  assert compare.stage_order("poke_cube", ["cube_pushed_2cm", "cube_halfway"]) == ["cube_pushed_2cm", "cube_halfway"]
  run = tmp_path / "runs" / "volumedp" / "poke_cube" / "seed0"
  _write(
    str(run / "eval_final" / "poke_cube_volumedp.json"),
    {
      "success_rate": 0.5, "episodes": 2, "errors": [], "success": [True, False],
      "subgoal_rates": {f: 0.5 for f in flags[:3]},
      "subgoals_reached": {f: [True, False] for f in flags[:3]},
    },
  )
  record = compare.read_run(str(run), "volumedp", "poke_cube", 0)
  assert list(record["subgoal_rates"]) == list(record["episode_subgoals"]) == flags[2::-1]
  methods = compare.parse_methods("volumedp")
  text = report.write_compare_outputs(str(tmp_path), [record], methods, ["poke_cube"], [0], {"backend": "maniskill"})
  assert text.startswith("Success rate (%) on the ManiSkill3 tasks:")
  assert "| Method | is_peg_grasped | is_peg_cube_fit | is_cube_placed | success |" in text
  assert report.write_compare_outputs(str(tmp_path), [record], methods, ["poke_cube"], [0]).startswith(
    "Success rate (%) on the MJX tasks:"
  )
