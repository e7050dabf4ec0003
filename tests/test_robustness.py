"""launch/robustness.py and vdp_jax.experiments.robustness: the plan of evaluations per run and
level, reuse of the nominal report, resuming, refusing reports made otherwise, and the tables
(vdp_jax.eval.stats, vdp_jax.eval.report) counted by hand. The evaluations are played by a
stand-in runner that writes the reports vdp_jax.evaluate would (the real evaluate --perturb path
is tested in test_eval on a real checkpoint)."""

from __future__ import annotations

import json
import os

import imageio.v3 as iio
import scripts
import numpy as np
import pytest

from vdp_jax.envs.perturb import Perturbation
from vdp_jax.eval import report, stats
from vdp_jax.eval.artifacts import read_json, write_json
from vdp_jax.experiments import compare, robustness

robustness_cli = scripts.load("robustness")

TASK = "poke_cube"
METHODS = ("dp", "vdp")
EPISODES = 4
LEVELS = ["--level=camera=camera_rot=0.087,camera_pos=0.02", "--level=noise=image_noise=0.05"]
# Per-episode outcomes by (method, seed, level): what the stand-in evaluate reports.
OUTCOMES = {
  ("dp", 0, "nominal"): [1, 1, 1, 0],
  ("dp", 1, "nominal"): [1, 0, 1, 0],
  ("dp", 0, "camera"): [0, 0, 1, 0],  # loses episodes 0, 1
  ("dp", 1, "camera"): [0, 0, 0, 0],  # loses 0, 2
  ("dp", 0, "noise"): [1, 1, 1, 1],  # gains episode 3
  ("dp", 1, "noise"): [1, 0, 1, 0],
  ("vdp", 0, "nominal"): [1, 0, 0, 0],
  ("vdp", 1, "nominal"): [1, 1, 0, 0],
  ("vdp", 0, "camera"): [1, 0, 0, 1],  # gains episode 3
  ("vdp", 1, "camera"): [1, 1, 0, 0],
  ("vdp", 0, "noise"): [0, 0, 0, 0],  # loses episode 0
  ("vdp", 1, "noise"): [1, 1, 0, 0],
}


def _flag(argv, name):
  return next((a.split("=", 1)[1] for a in argv if a.startswith(f"--{name}=")), None)


def _report(method, seed, level, perturbation):
  success = [bool(x) for x in OUTCOMES[(method, seed, level)]]
  return {
    "task": TASK,
    "policy": method,
    "episodes": len(success),
    "success_rate": sum(success) / len(success),
    "success": success,
    "subgoal_rates": {},
    "errors": [],
    "seed": 1000 + seed,
    "perturbation": perturbation,
  }


def _make_runs(workdir, seeds=(0, 1), with_eval_final=((0, "dp"), (0, "vdp"))):
  """compare.py's run directories: compare_point.json, the final checkpoint, and eval_final
  reports (old format, no "perturbation" key) for the (seed, method) pairs given."""
  for method in METHODS:
    for seed in seeds:
      directory = compare.run_dir(str(workdir), method, TASK, seed)
      os.makedirs(os.path.join(directory, "checkpoints", "10"))
      eval_argv = [
        "python",
        "-m",
        "vdp_jax.evaluate",
        f"--checkpoint={directory}/checkpoints",
        "--step=10",
        f"--episodes={EPISODES}",
        f"--seed={1000 + seed}",
        f"--name={method}",
        f"--out={directory}/eval_final",
      ]
      write_json(
        os.path.join(directory, "compare_point.json"),
        {
          "method": method,
          "task": TASK,
          "seed": seed,
          "run_dir": directory,
          "total_steps": 10,
          "eval_argv": eval_argv,
        },
      )
      if (seed, method) in with_eval_final:
        report_json = _report(method, seed, "nominal", {})
        del report_json["perturbation"]
        write_json(compare.report_path(directory, TASK, method), report_json)


class StandIn:
  """Plays vdp_jax.evaluate: writes <out>/<task>_<name>.json from OUTCOMES and the --perturb."""

  def __init__(self, fail=()):
    self.calls, self.fail = [], set(fail)

  def __call__(self, argv, log_path):
    self.calls.append(list(argv))
    out, name, seed = _flag(argv, "out"), _flag(argv, "name"), int(_flag(argv, "seed")) - 1000
    level = os.path.basename(out)
    assert os.path.dirname(log_path) == out
    if (name, seed, level) in self.fail:
      return 1
    spec = _flag(argv, "perturb") or ""
    perturbation = Perturbation.parse(spec).changed()
    assert int(_flag(argv, "episodes")) == EPISODES
    write_json(os.path.join(out, f"{TASK}_{name}.json"), _report(name, seed, level, perturbation))
    frames = np.full((2, 8, 16, 3), 40 * len(spec) % 255, np.uint8)  # a level's own grey
    iio.imwrite(os.path.join(out, f"{TASK}_{name}.gif"), frames)
    return 0


def _main(workdir, runner=None, *extra):
  args = [f"--workdir={workdir}", "--methods=dp,vdp", f"--tasks={TASK}", "--seeds=0,1", *LEVELS, *extra]
  return robustness_cli.main(args, runner=runner)


def test_runs_every_level_reuses_nominal_and_counts_by_hand(tmp_path, capsys):
  _make_runs(tmp_path)
  runner = StandIn()
  assert _main(tmp_path, runner) == 0
  # 2 methods x 2 seeds x 3 levels, less the two nominal seed-0 reports taken from eval_final.
  assert len(runner.calls) == 10
  evaluated = {(_flag(a, "name"), _flag(a, "seed"), os.path.basename(_flag(a, "out"))) for a in runner.calls}
  assert ("dp", "1000", "nominal") not in evaluated and ("dp", "1001", "nominal") in evaluated
  for argv in runner.calls:
    level = os.path.basename(_flag(argv, "out"))
    assert (
      _flag(argv, "perturb")
      == {"nominal": None, "camera": "camera_rot=0.087,camera_pos=0.02", "noise": "image_noise=0.05"}[level]
    )
    assert _flag(argv, "checkpoint").endswith("checkpoints") and _flag(argv, "step") == "10"
    assert sum(a.startswith("--out=") for a in argv) == 1  # eval_final's --out replaced, not kept

  saved = json.loads((tmp_path / "robustness.json").read_text())
  cells = saved["summary"]["cells"][TASK]
  # dp: nominal 3/4, 2/4 -> 62.5; camera 1/4, 0/4 -> 12.5; noise 4/4, 2/4 -> 75.
  assert cells["dp"]["nominal"]["rates"] == [0.75, 0.5] and cells["dp"]["camera"]["mean"] == pytest.approx(
    0.125
  )
  assert cells["dp"]["perturbed_mean"] == pytest.approx((0.125 + 0.75) / 2)
  # Successes kept: dp camera 1 of 5, noise 6 of 5; vdp camera 4 of 3, noise 2 of 3.
  assert cells["dp"]["camera"]["paired"] == {
    "lost": 4,
    "gained": 0,
    "both": 1,
    "neither": 3,
    "p": 0.125,
    "retained": pytest.approx(0.2),
  }
  assert cells["dp"]["noise"]["paired"] == {
    "lost": 0,
    "gained": 1,
    "both": 5,
    "neither": 2,
    "p": 1.0,
    "retained": pytest.approx(1.2),
  }
  assert cells["vdp"]["camera"]["paired"]["retained"] == pytest.approx(4 / 3)
  assert cells["vdp"]["noise"]["paired"]["retained"] == pytest.approx(2 / 3)
  assert cells["vdp"]["camera"]["paired"]["lost"] == 0 and cells["vdp"]["camera"]["paired"]["gained"] == 1
  assert cells["vdp"]["noise"]["paired"]["lost"] == 1
  assert [lv["name"] for lv in saved["levels"]] == ["nominal", "camera", "noise"]
  assert saved["levels"][1]["perturbation"] == {"camera_rot": 0.087, "camera_pos": 0.02}

  table = (tmp_path / "robustness.md").read_text()
  assert "| dp | **62.5** ± 17.7 | 12.5 ± 17.7 | **75.0** ± 35.4 | **43.8** |" in table
  assert "| vdp | 37.5 ± 17.7 | **50.0** ± 0.0 | 25.0 ± 35.4 | 37.5 |" in table
  assert "| dp | 4 / 0, p=0.12; kept 20% | 0 / 1, p=1; kept 120% |" in table
  assert (tmp_path / "robustness.png").stat().st_size > 0
  # The levels figure: nominal dp seed 0 has no GIF (its report is eval_final's, written without
  # one), so the rows come from dp seed 1, the first run with every level.
  assert (tmp_path / "robustness_levels.png").stat().st_size > 0
  fig = report.levels_figure(
    saved["records"], [TASK], robustness.parse_levels([lv.split("=", 1)[1] for lv in LEVELS])
  )
  assert [ax.get_title(loc="left") for ax in fig.axes] == [
    f"Poke Cube: {level} (dp, seed 1)" for level in ("nominal", "camera", "noise")
  ]
  assert table in capsys.readouterr().out

  # A re-run evaluates nothing; --summary_only writes the same table.
  again = StandIn()
  assert _main(tmp_path, again) == 0 and again.calls == []
  (tmp_path / "robustness.md").unlink()
  assert _main(tmp_path, None, "--summary_only") == 0
  assert (tmp_path / "robustness.md").read_text() == table


def test_failed_evaluation_is_reported_then_retried(tmp_path, capsys):
  _make_runs(tmp_path, seeds=(0,))
  args = [f"--workdir={tmp_path}", "--methods=dp,vdp", f"--tasks={TASK}", "--seeds=0", *LEVELS]
  assert robustness_cli.main(args, runner=StandIn(fail={("vdp", 0, "camera")})) == 1
  err = capsys.readouterr().err
  assert "FAILED vdp / poke_cube / seed 0 / camera: vdp_jax.evaluate exited with status 1" in err
  failed_marker = os.path.join(
    compare.run_dir(str(tmp_path), "vdp", TASK, 0), "robustness", "camera", f"{TASK}_vdp.json.failed"
  )
  assert os.path.exists(failed_marker)
  retry = StandIn()
  assert robustness_cli.main(args, runner=retry) == 0
  assert len(retry.calls) == 1 and not os.path.exists(failed_marker)


def test_reports_made_otherwise_are_refused_before_anything_runs(tmp_path, capsys):
  _make_runs(tmp_path, seeds=(0,))
  directory = compare.run_dir(str(tmp_path), "dp", TASK, 0)
  write_json(
    os.path.join(directory, "robustness", "camera", f"{TASK}_dp.json"),
    _report("dp", 0, "camera", {"camera_rot": 0.2}),
  )
  runner = StandIn()
  args = [f"--workdir={tmp_path}", "--methods=dp,vdp", f"--tasks={TASK}", "--seeds=0", *LEVELS]
  with pytest.raises(SystemExit):
    robustness_cli.main(args, runner=runner)
  err = capsys.readouterr().err
  assert "made with perturbation {'camera_rot': 0.2}" in err and "level 'camera' asks for" in err
  assert runner.calls == []
  # eval_final with another episode count is not reused: the nominal level is evaluated anew.
  os.remove(os.path.join(directory, "robustness", "camera", f"{TASK}_dp.json"))
  assert robustness_cli.main([*args, "--episodes=4"], runner=runner) == 0
  short = compare.report_path(directory, TASK, "dp")
  report_json = read_json(short)
  report_json["success"] = report_json["success"][:2]
  write_json(short, report_json)
  rerun = StandIn()
  assert robustness_cli.main(args, runner=rerun) == 0
  assert [os.path.basename(_flag(a, "out")) for a in rerun.calls] == ["nominal"]


def test_bad_arguments_name_what_is_wrong(tmp_path, capsys):
  for level, message in (
    ("camera", "expected NAME=SPEC"),
    ("9cam=camera_rot=0.1", "expected NAME=SPEC"),
    ("cam=camera_tilt=0.1", "camera_tilt"),
    ("cam=camera_rot=0", "SPEC changes nothing"),
    ("nominal=image_noise=0.1", "'nominal' is the unperturbed level"),
  ):
    with pytest.raises(SystemExit):
      robustness_cli.main(
        [f"--workdir={tmp_path}", "--methods=dp", f"--tasks={TASK}", "--seeds=0", f"--level={level}"]
      )
    assert message in capsys.readouterr().err, level
  with pytest.raises(SystemExit):
    robustness_cli.main(
      [
        f"--workdir={tmp_path}",
        "--methods=dp",
        f"--tasks={TASK}",
        "--seeds=0",
        "--level=a=image_noise=0.1",
        "--level=a=image_noise=0.2",
      ]
    )
  assert "names ['a'] given more than once" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    robustness_cli.main([f"--workdir={tmp_path}", "--methods=dp", f"--tasks={TASK}", "--seeds=0"])
  assert (
    "no compare_point.json; train and evaluate it with launch/compare.py first" in capsys.readouterr().err
  )


def test_untrained_run_is_skipped_not_evaluated(tmp_path, capsys):
  _make_runs(tmp_path, seeds=(0,), with_eval_final=())
  os.rmdir(os.path.join(compare.run_dir(str(tmp_path), "vdp", TASK, 0), "checkpoints", "10"))
  runner = StandIn()
  args = [f"--workdir={tmp_path}", "--methods=dp,vdp", f"--tasks={TASK}", "--seeds=0", *LEVELS]
  assert robustness_cli.main(args, runner=runner) == 0
  assert {_flag(a, "name") for a in runner.calls} == {"dp"} and len(runner.calls) == 3
  out = capsys.readouterr().out
  assert "vdp / poke_cube / seed 0 / camera: skipped, no checkpoint" in out
  assert "| vdp | – | – | – | – |" in out


# Per-episode camera rotations the stand-in reports for the camera level, by seed (degrees); with
# two bins of the pooled eight, episodes 0 and 2 of each seed fall in the small bin (1-4 degrees).
CAMERA_DOSES = {0: [1.0, 5.0, 2.0, 6.0], 1: [3.0, 7.0, 4.0, 8.0]}


class StandInWithDraws(StandIn):
  """The stand-in of a vdp_jax.evaluate that writes ``perturbation_draws`` (the camera level's
  rotations of CAMERA_DOSES; image noise draws nothing per reset)."""

  def __call__(self, argv, log_path):
    rc = super().__call__(argv, log_path)
    out, name, seed = _flag(argv, "out"), _flag(argv, "name"), int(_flag(argv, "seed")) - 1000
    path = os.path.join(out, f"{TASK}_{name}.json")
    report_json = read_json(path)
    report_json["perturbation_draws"] = (
      {"camera_rot_deg": [[d] for d in CAMERA_DOSES[seed]], "camera_shift_cm": [[0.5]] * EPISODES}
      if os.path.basename(out) == "camera"
      else {}
    )
    write_json(path, report_json)
    return rc


def test_dose_bins_count_by_hand(tmp_path):
  """Episodes binned by the camera rotation their reset drew, counted by hand from OUTCOMES.
  dp, small bin (s0 e0, s0 e2, s1 e0, s1 e2): nominal 4, perturbed 1 (lost 3); large bin: nominal 1
  (s0 e1), lost. vdp: small 2 -> 2; large 1 -> 2 (s0 e3 gained). dp's permutation p: lost doses
  {1, 3, 4, 5}, kept {2}; of the 5 ways to keep one, those with a mean gap >= the observed keep 1
  or 2: p = 2/5."""
  _make_runs(tmp_path)
  assert _main(tmp_path, StandInWithDraws()) == 0
  saved = json.loads((tmp_path / "robustness.json").read_text())
  assert "noise" not in saved["summary"]["dose"][TASK]  # image noise: no per-reset draw
  levels = [lv.name for lv in robustness.parse_levels([lv.split("=", 1)[1] for lv in LEVELS])]
  dose = stats.dose_summary(saved["records"], METHODS, [TASK], levels, bins=2)[TASK]["camera"]
  assert dose["draw"] == "camera_rot_deg" and dose["edges"] == [1.0, 4.5, 8.0]
  dp, vdp = dose["methods"]["dp"], dose["methods"]["vdp"]
  strip = lambda bins: [{k: v for k, v in b.items() if k != "median_dose"} for b in bins]
  assert strip(dp["bins"]) == [
    {"episodes": 4, "nominal": 4, "perturbed": 1, "lost": 3, "gained": 0},
    {"episodes": 4, "nominal": 1, "perturbed": 0, "lost": 1, "gained": 0},
  ]
  assert strip(vdp["bins"]) == [
    {"episodes": 4, "nominal": 2, "perturbed": 2, "lost": 0, "gained": 0},
    {"episodes": 4, "nominal": 1, "perturbed": 2, "lost": 0, "gained": 1},
  ]
  assert [b["median_dose"] for b in dp["bins"]] == [2.5, 6.5]
  assert dp["p_lost_larger"] == pytest.approx(0.4, abs=0.015) and vdp["p_lost_larger"] is None
  table = (tmp_path / "robustness.md").read_text()
  assert "## Poke Cube: by perturbation size" in table
  assert "| camera | front camera rotation (deg): 1 / 3.33 / 5.67 / 8 | dp |" in table
  assert (tmp_path / "robustness_dose.png").stat().st_size > 0
  # --dose_bins=2 writes the two bins counted above; fewer than two is refused.
  assert _main(tmp_path, None, "--summary_only", "--dose_bins=2") == 0
  assert (
    "| camera | front camera rotation (deg): 1 / 4.5 / 8 | dp | 25% (4), 0% (1) | 0.4 |"
    in (tmp_path / "robustness.md").read_text()
  )
  with pytest.raises(SystemExit):
    _main(tmp_path, None, "--summary_only", "--dose_bins=1")


def test_reports_without_draws_get_them_from_their_reset_seed(tmp_path):
  """A report written before vdp_jax.evaluate recorded draws: read_point recomputes them from the
  report's seed, episode count and the run's cameras (config.json) and saves them into it; without
  config.json it reports none."""
  from vdp_jax import envs
  from vdp_jax.eval import rollout

  _make_runs(tmp_path, seeds=(0,))
  levels = robustness.parse_levels([lv.split("=", 1)[1] for lv in LEVELS])
  points = robustness.build_points(str(tmp_path), ["dp"], [TASK], [0], levels)
  robustness.run_points(points, StandIn(), log=lambda *_: None)
  camera = next(p for p in points if p["level"] == "camera")
  assert robustness.read_point(camera)["draws"] == {}  # no config.json: no cameras to count
  write_json(os.path.join(camera["run_dir"], "config.json"), {"model": {"num_cameras": 1}})
  record = robustness.read_point(camera)
  env = envs.make(
    TASK,
    render=False,
    wrist_camera=False,
    perturbation=Perturbation.parse(LEVELS[0].split("=", 2)[2]),
  )
  expected = rollout.perturbation_draws(env, rollout.EvalConfig(num_episodes=EPISODES, seed=1000))
  assert record["draws"] == expected and np.asarray(expected["camera_rot_deg"]).shape == (EPISODES, 1)
  saved = read_json(camera["report"])
  assert saved["perturbation_draws"] == expected and saved["perturbation_draws_recomputed"] is True


# The language level (paraphrase=true): two rewrites, episode i told rewrite i mod 2.
OUTCOMES.update(
  {
    ("dp", 0, "language"): [1, 0, 1, 1],  # loses episode 1 (rewrite b), gains 3 (b)
    ("dp", 1, "language"): [0, 0, 1, 0],  # loses episode 0 (rewrite a)
    ("vdp", 0, "language"): [1, 0, 0, 0],
    ("vdp", 1, "language"): [1, 1, 0, 0],
  }
)


class StandInWithRewrites(StandIn):
  """The stand-in of a vdp_jax.evaluate that records, under paraphrase=true, which rewrite each
  episode was told (``perturbation_draws.instruction_index``) and the rewrites (``instructions``)."""

  def __call__(self, argv, log_path):
    rc = super().__call__(argv, log_path)
    out, name = _flag(argv, "out"), _flag(argv, "name")
    path = os.path.join(out, f"{TASK}_{name}.json")
    report_json = read_json(path)
    report_json["perturbation_draws"] = {}
    if os.path.basename(out) == "language":
      report_json["perturbation_draws"] = {"instruction_index": [0, 1, 0, 1]}
      report_json["instructions"] = ["push it there", "move the block"]
      report_json["instruction_cosine"] = [0.9, 0.45]
    write_json(path, report_json)
    return rc


def test_language_level_counts_each_rewrite_by_hand(tmp_path):
  """Rewrite 'push it there' (episodes 0, 2 of both seeds): dp nominal 4 (s0 e0, e2, s1 e0, e2),
  told it 3 (s1 e0 lost); 'move the block' (episodes 1, 3): nominal 1 (s0 e1), perturbed 1 (s0 e1
  lost, s0 e3 gained). vdp plays every episode as nominally: 2 -> 2 and 1 -> 1."""
  _make_runs(tmp_path)
  runner = StandInWithRewrites()
  args = [f"--workdir={tmp_path}", "--methods=dp,vdp", f"--tasks={TASK}", "--seeds=0,1"]
  assert robustness_cli.main(args + ["--level=language=paraphrase=true"], runner=runner) == 0
  assert all(
    _flag(c, "perturb") == "paraphrase=true"
    for c in runner.calls
    if os.path.basename(_flag(c, "out")) == "language"
  )
  saved = json.loads((tmp_path / "robustness.json").read_text())
  told = saved["summary"]["by_instruction"][TASK]["language"]
  assert told["instructions"] == ["push it there", "move the block"] and told["cosine"] == [0.9, 0.45]
  assert told["methods"]["dp"] == [
    {"episodes": 4, "nominal": 4, "perturbed": 3, "lost": 1, "gained": 0, "p": 1.0},
    {"episodes": 4, "nominal": 1, "perturbed": 1, "lost": 1, "gained": 1, "p": 1.0},
  ]
  assert [(b["nominal"], b["perturbed"], b["lost"]) for b in told["methods"]["vdp"]] == [(2, 2, 0), (1, 1, 0)]
  table = (tmp_path / "robustness.md").read_text()
  assert "## Poke Cube: by instruction (language)" in table
  assert "| push it there | 0.90 | 75% (4); 1 / 0, p = 1 | 100% (2); 0 / 0, p = 1 |" in table
  assert "| move the block | 0.45 | 100% (1); 1 / 1, p = 1 | 100% (1); 0 / 0, p = 1 |" in table
  assert "by perturbation size" not in table  # a rewrite is no size: no dose table
  assert (tmp_path / "robustness_instructions.png").stat().st_size > 0
  assert not (tmp_path / "robustness_dose.png").exists()
  # The default suite ends with the language level.
  assert robustness.DEFAULT_LEVELS[-1] == ("language", "paraphrase=true")
