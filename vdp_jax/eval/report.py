"""Tables, figures and output files of the comparison, robustness and sweep experiments.

Markdown tables and matplotlib figures (Agg backend) of the numbers `vdp_jax.eval.stats`
computes, and `write_compare_outputs` / `write_robustness_outputs`, which write a summary's
<name>.md, <name>.json and PNGs. Methods are shown by their display names (`method_label`),
tasks title-cased (`task_label`). Objects passed as `methods` to the comparison functions are
`vdp_jax.experiments.compare.Method`s (name, label, is_variant, description); `levels` are
`vdp_jax.experiments.robustness.Level`s (name, spec, perturbation).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from vdp_jax.eval import artifacts, stats
from vdp_jax.paths import as_path

if TYPE_CHECKING:
  from vdp_jax.experiments.compare import Method
  from vdp_jax.experiments.robustness import Level

DISPLAY_NAMES = {
  "bc": "BC",
  "diffusion_policy": "Diffusion Policy",
  "dit_block_policy": "DiT-Block Policy",
  "volumedp": "VolumeDP",
}
SWEEP_COLUMNS = ("train/loss", "train/diffusion_loss", "perf/samples_per_s")


def method_label(name: str) -> str:
  """The paper's name of a method, else the run name itself (a named variant)."""
  return DISPLAY_NAMES.get(name, name)


def task_label(task: str) -> str:
  return task.replace("_", " ").title()


def best_shown(values: Iterable[float | None]) -> float | None:
  """The highest displayed (rounded) percentage, if it beats another row's (else nothing is bold)."""
  shown = [round(100 * v, 1) for v in values if v is not None]
  return max(shown) if len(set(shown)) > 1 else None


def _percent(value: float, best: float | None) -> str:
  """`value` in % with one decimal, bold when it is the column's `best_shown`."""
  pct = round(100 * value, 1)
  return f"**{pct:.1f}**" if best is not None and pct == best else f"{pct:.1f}"


def _pyplot():
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  return plt


def save_figure(fig, path: str | os.PathLike) -> None:
  """`fig` as a PNG at `path` (its folder made when missing); the figure is closed."""
  plt = _pyplot()
  path = as_path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with path.open("wb") as f:
    fig.savefig(f, dpi=120, format="png")
  plt.close(fig)


# ----------------------------------------------------------------------------- comparison (Table II)
def format_cell(cell: Mapping[str, Any], best: float | None) -> str:
  """One Table II cell: mean % (bold if best, † for non-finite physics), ± std, failed / pending."""
  notes = [f"{len(cell[k])}/{cell['total']} {k}" for k in ("failed", "pending") if cell[k]]
  if cell["mean"] is None:
    text = "–"
  else:
    text = _percent(cell["mean"], best)
    if cell["nonfinite_physics"]:
      text += "†"
    if cell["std"] is not None:
      text += f" ± {100 * cell['std']:.1f}"
  return text + (f" ({', '.join(notes)})" if notes else "")


def stage_lists(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]) -> dict:
  """Task -> its stage names in first-seen order, for the tasks whose reports have stages."""
  found = {}
  for task in tasks:
    stages = list(
      dict.fromkeys(s for m in methods for s in summary["cells"][m.name][task].get("subgoals", {}))
    )
    if stages:
      found[task] = stages
  return found


def format_subgoals(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]) -> list[str]:
  """Markdown lines of one table per task whose runs report intermediate stages (the envs'
  ``subgoal_names``): % of episodes that ever reached each stage, mean over the finished seeds
  whose reports have them, and the success rate beside them. Where every method scores 0 this is
  what tells them apart."""
  lines: list[str] = []
  for task, stages in stage_lists(summary, methods, tasks).items():
    if not lines:
      lines += [
        "",
        (
          "Intermediate stages: % of evaluation episodes that ever reached each, mean over the finished seeds "
          "whose reports have them (the success column: over all finished seeds)."
        ),
      ]
    lines += ["", f"{task_label(task)}:", "", "| Method | " + " | ".join(stages) + " | success |"]
    lines.append("|---|" + "---:|" * (len(stages) + 1))
    for m in methods:
      cell = summary["cells"][m.name][task]
      if cell["mean"] is None:
        continue
      values = [cell["subgoals"].get(s) for s in stages] + [cell["mean"]]
      lines.append(
        f"| {m.label} | " + " | ".join("–" if v is None else f"{100 * v:.1f}" for v in values) + " |"
      )
  return lines


def format_funnel(
  funnel: Mapping[str, Mapping[str, Mapping[str, Any]]], methods: Sequence[Method]
) -> list[str]:
  """Markdown lines of the `stats.stage_funnel` tables (nothing without per-episode stages)."""
  lines: list[str] = []
  for task, by_method in funnel.items():
    if not lines:
      lines += [
        "",
        (
          "Stage by stage, over the seeds with per-episode stages: of the episodes that reached the previous "
          "stage (the first: of all episodes), how many reached this one too."
        ),
      ]
    stages = next(iter(by_method.values()))["stages"]
    lines += ["", f"{task_label(task)}:", "", "| Method | seeds | " + " | ".join(stages) + " |"]
    lines.append("|---|---|" + "---:|" * len(stages))
    for m in methods:
      f = by_method.get(m.name)
      if f is None or f["stages"] != stages:
        continue
      cells = [f"{w}/{o} ({100 * w / o:.0f}%)" if o else f"{w}/0" for w, o in zip(f["went_on"], f["of"])]
      lines.append(f"| {m.label} | {', '.join(map(str, f['seeds']))} | " + " | ".join(cells) + " |")
  return lines


def format_paired(pairs: Sequence[Mapping[str, Any]], methods: Sequence[Method]) -> list[str]:
  """Markdown lines of the `stats.paired_comparisons` table (nothing without pairs)."""
  if not pairs:
    return []
  label = {m.name: m.label for m in methods}
  lines = [
    "",
    (
      f"Paired against {label[pairs[0]['reference']]} over the same evaluation resets: episodes that succeed "
      "only with the reference, only with the method, with both; p: exact two-sided sign test on the "
      "episodes where they differ."
    ),
    "",
    "| Method | Task | seeds | only reference | only method | both | p |",
    "|---|---|---|---:|---:|---:|---:|",
  ]
  for pair in pairs:
    lines.append(
      f"| {label[pair['method']]} | {task_label(pair['task'])} | {', '.join(map(str, pair['seeds']))} | "
      f"{pair['only_reference']} | {pair['only_method']} | {pair['both']} | {pair['p']:.3g} |"
    )
  staged = [pair for pair in pairs if pair.get("stages")]
  if staged:
    lines += [
      "",
      "The same by intermediate stage (episodes that ever reached it):",
      "",
      "| Method | Task | stage | only reference | only method | both | p |",
      "|---|---|---|---:|---:|---:|---:|",
    ]
    for pair in staged:
      for stage, c in pair["stages"].items():
        lines.append(
          f"| {label[pair['method']]} | {task_label(pair['task'])} | {stage} | "
          f"{c['only_reference']} | {c['only_method']} | {c['both']} | {c['p']:.3g} |"
        )
  return lines


def compare_markdown(
  summary: Mapping[str, Any],
  methods: Sequence[Method],
  tasks: Sequence[str],
  seeds: Sequence[int],
  episodes: Sequence[int] = (),
  pairs: Sequence[Mapping[str, Any]] = (),
  funnel: Mapping[str, Any] | None = None,
  suite: str = "the MJX tasks",
) -> str:
  """Table II of the paper from `stats.aggregate`: rows = methods, columns = tasks + Average,
  caption and footnotes; the stage tables, the stage funnel (`stats.stage_funnel`) and the paired
  table of `pairs` (`stats.paired_comparisons`) where given."""
  cells, average = summary["cells"], summary["average"]
  names = [m.name for m in methods]
  episode_text = "/".join(str(e) for e in sorted(set(episodes))) or "?"
  lines = [
    (
      f"Success rate (%) on {suite}: mean ± std over seeds {', '.join(map(str, seeds))} (sample "
      f"std, none with one seed), {episode_text} evaluation episodes per run. Average: the mean of the "
      "task means. The best of each column is bold."
    ),
    "",
    "| Method | " + " | ".join(task_label(t) for t in tasks) + " | Average |",
    "|---|" + "---:|" * (len(tasks) + 1),
  ]
  best = {t: best_shown(cells[n][t]["mean"] for n in names) for t in tasks}
  best_avg = best_shown(average[n] for n in names)
  for method in methods:
    row = [format_cell(cells[method.name][t], best[t]) for t in tasks]
    avg = average[method.name]
    row.append("–" if avg is None else _percent(avg, best_avg))
    lines.append(f"| {method.label} | " + " | ".join(row) + " |")
  lines += format_subgoals(summary, methods, tasks)
  lines += format_funnel(funnel or {}, methods)
  lines += format_paired(pairs, methods)
  variants = [m for m in methods if m.is_variant]
  if variants:
    lines += ["", "Variants:"]
    lines += [f"- `{m.name}`: {m.description}" for m in variants]
  if any(cells[n][t]["nonfinite_physics"] for n in names for t in tasks):
    lines += [
      "",
      "† some evaluation episodes had non-finite physics; they are left out of the rate (compare.json).",
    ]
  # Listed so that a failed run is seen, not only counted.
  failures = [(n, t, s) for n in names for t in tasks for s in cells[n][t]["failed"]]
  if failures:
    lines += [
      "",
      "Failed runs: " + ", ".join(f"{n}/{t}/seed{s}" for n, t, s in failures) + " (reasons in compare.json).",
    ]
  return "\n".join(lines) + "\n"


def compare_figure(
  summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str], suite: str = "the MJX tasks"
):
  """Grouped bars (one group per task and the average, one bar per method), std error bars, and
  each finished seed's rate as a black dot on its bar (with a handful of seeds the spread is
  better seen than summarised); a cell without a finished seed is written as 'failed' or left
  empty (pending). Returns the matplotlib figure."""
  plt = _pyplot()
  from matplotlib.lines import Line2D  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  columns = [task_label(t) for t in tasks] + ["Average"]
  width = 0.8 / max(1, len(methods))
  fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(columns)), 3.8))
  for i, method in enumerate(methods):
    cells = [summary["cells"][method.name][t] for t in tasks]
    means = [c["mean"] for c in cells] + [summary["average"][method.name]]
    stds = [c["std"] for c in cells] + [None]
    xs = [j + (i - (len(methods) - 1) / 2) * width for j in range(len(columns))]
    shown = [j for j, m in enumerate(means) if m is not None]
    bars = ax.bar(
      [xs[j] for j in shown],
      [100 * means[j] for j in shown],
      width,
      yerr=[math.nan if stds[j] is None else 100 * stds[j] for j in shown],  # no bar for one seed
      capsize=3,
      color=f"C{i % 10}",
    )
    ax.bar_label(bars, fmt="%.0f", fontsize=6, padding=1)
    for j, cell in enumerate(cells):
      if len(cell["rates"]) > 1:
        # Spread over the middle half of the bar so equal rates stay distinguishable.
        offsets = [width * (k / (len(cell["rates"]) - 1) - 0.5) / 2 for k in range(len(cell["rates"]))]
        ax.scatter(
          [xs[j] + o for o in offsets],
          [100 * r for r in cell["rates"]],
          s=9,
          color="black",
          zorder=3,
          label="_seed",
        )
      if cell["mean"] is None and cell["failed"]:
        ax.text(xs[j], 2, "failed", rotation=90, ha="center", va="bottom", fontsize=7, color="red")
  ax.set_xticks(range(len(columns)), columns)
  ax.set_ylabel("success rate (%)")
  ax.set_ylim(0, 105)
  # Patches, not the bars: a method without any finished run still gets its own colour.
  handles = [Patch(color=f"C{i % 10}", label=m.label) for i, m in enumerate(methods)]
  handles.append(Line2D([], [], marker="o", linestyle="", markersize=3, color="black", label="one seed"))
  ax.legend(handles=handles, fontsize=8)
  ax.set_title(f"{suite[0].upper()}{suite[1:]}: mean ± std over seeds")
  fig.tight_layout()
  return fig


def stage_figure(summary: Mapping[str, Any], methods: Sequence[Method], tasks: Sequence[str]):
  """One panel per task with stages: the stages in task order and then success on the x axis,
  one bar per method (the `format_subgoals` numbers), so the stage where a method falls behind
  is seen at a glance. A method without a finished seed on a task has no bars there. Returns the
  matplotlib figure, or None when no task reports stages."""
  stages_of = stage_lists(summary, methods, tasks)
  if not stages_of:
    return None
  plt = _pyplot()
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  width = 0.8 / max(1, len(methods))
  # At most three panels a row: five tasks in one row are too wide to read.
  ncols = min(3, len(stages_of))
  nrows = -(-len(stages_of) // ncols)
  fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.3 * nrows + 0.4), squeeze=False)
  panels = list(axes.flat)
  for ax in panels[len(stages_of) :]:
    ax.remove()
  for ax, (task, stages) in zip(panels, stages_of.items()):
    for i, method in enumerate(methods):
      cell = summary["cells"][method.name][task]
      if cell["mean"] is None:
        continue
      values = [cell["subgoals"].get(s) for s in stages] + [cell["mean"]]
      shown = [j for j, v in enumerate(values) if v is not None]
      bars = ax.bar(
        [j + (i - (len(methods) - 1) / 2) * width for j in shown],
        [100 * values[j] for j in shown],
        width,
        color=f"C{i % 10}",
      )
      ax.bar_label(bars, fmt="%.0f", fontsize=6, padding=1)
    # Stage names are snake_case predicates (the envs' subgoal_names); break them for the axis.
    ax.set_xticks(range(len(stages) + 1), [s.replace("_", "\n") for s in stages] + ["success"], fontsize=7)
    ax.set_title(task_label(task), fontsize=9)
    ax.set_ylim(0, 105)
  for row in axes:
    row[0].set_ylabel("episodes reaching it (%)", fontsize=8)
  handles = [Patch(color=f"C{i % 10}", label=m.label) for i, m in enumerate(methods)]
  panels[0].legend(handles=handles, fontsize=7, loc="upper right")  # success, the last group, is the lowest
  fig.suptitle("Intermediate stages, mean over seeds", fontsize=10)
  fig.tight_layout()
  return fig


# What a compare backend's tasks are, for captions and titles.
SUITES = {"mjx": "the MJX tasks", "maniskill": "the ManiSkill3 tasks"}


def write_compare_outputs(
  workdir: str,
  records: list[dict[str, Any]],
  methods: Sequence[Method],
  tasks: Sequence[str],
  seeds: Sequence[int],
  settings: Mapping[str, Any] | None = None,
  plot: bool = True,
  name: str = "compare",
) -> str:
  """<name>.md, <name>.json and (if `plot`) <name>.png, plus <name>_stages.png where the reports
  have task stages, under `workdir`; returns the Markdown."""
  names = [m.name for m in methods]
  summary = stats.aggregate(records, names, tasks)
  episodes = [r["episodes"] for r in records if r["status"] == "done" and r.get("episodes")]
  pairs = stats.paired_comparisons(records, names, tasks)
  funnel = stats.stage_funnel(records, names, tasks)
  suite = SUITES.get((settings or {}).get("backend", "mjx"), SUITES["mjx"])
  table = compare_markdown(summary, methods, tasks, seeds, episodes, pairs, funnel, suite)
  as_path(workdir).mkdir(parents=True, exist_ok=True)
  (as_path(workdir) / f"{name}.md").write_text(table, encoding="utf-8")
  if plot:
    save_figure(compare_figure(summary, methods, tasks, suite), os.path.join(workdir, f"{name}.png"))
    stages = stage_figure(summary, methods, tasks)
    if stages is not None:
      save_figure(stages, os.path.join(workdir, f"{name}_stages.png"))
  artifacts.write_json(
    os.path.join(workdir, f"{name}.json"),
    {
      "settings": dict(settings or {}),
      "methods": [{"name": m.name, "overrides": m.overrides} for m in methods],
      "tasks": list(tasks),
      "seeds": list(seeds),
      "runs": records,
      "summary": summary,
      "paired": pairs,
      "stage_funnel": funnel,
    },
  )
  return table


# ----------------------------------------------------------------------------- robustness (Table III)
def _level_cell(cell: Mapping[str, Any], best: float | None) -> str:
  if cell["mean"] is None:
    return "–" + (f" ({cell['failed']} failed)" if cell["failed"] else "")
  return _percent(cell["mean"], best) + (f" ± {100 * cell['std']:.1f}" if cell["std"] is not None else "")


def robustness_markdown(
  summary: Mapping[str, Any], methods: Sequence[str], tasks: Sequence[str], levels: Sequence[Level]
) -> str:
  """Per task, from `stats.level_summary`: success (%) per method and level with the mean over
  perturbed levels, then per method the episodes each level loses and gains against nominal."""
  lines = [
    "# Robustness: success rate (%) under perturbation (the form of the paper's Table III)",
    "",
    (
      f"Seeds {', '.join(map(str, summary['seeds']))}; mean ± sample std over the seeds that finished. "
      "Levels (vdp_jax.envs.Perturbation):"
    ),
    "",
  ]
  lines += [f"- `{lv.name}`: " + (f"`{lv.spec}`" if lv.spec else "the task as trained") for lv in levels]
  for task in tasks:
    rows = summary["cells"][task]
    lines += ["", f"## {task_label(task)}", ""]
    lines.append("| Method | " + " | ".join(lv.name for lv in levels) + " | perturbed mean |")
    lines.append("|---|" + "---:|" * (len(levels) + 1))
    bests = {lv.name: best_shown(rows[m][lv.name]["mean"] for m in methods) for lv in levels}
    best_mean = best_shown(rows[m]["perturbed_mean"] for m in methods)
    for method in methods:
      row = rows[method]
      mean = row["perturbed_mean"]
      mean_text = "–" if mean is None else _percent(mean, best_mean)
      cells = [_level_cell(row[lv.name], bests[lv.name]) for lv in levels]
      lines.append(f"| {method_label(method)} | " + " | ".join(cells) + f" | {mean_text} |")
    lines += [
      "",
      (
        "Against nominal, the same resets (episodes pooled over seeds): episodes lost / gained, the "
        "sign-test p of those, and the successes kept (perturbed successes over nominal ones)."
      ),
      "",
      "| Method | " + " | ".join(lv.name for lv in levels[1:]) + " |",
      "|---|" + "---:|" * (len(levels) - 1),
    ]
    for method in methods:
      pairs = [rows[method][lv.name]["paired"] for lv in levels[1:]]
      cells = [
        f"{p['lost']} / {p['gained']}, p={p['p']:.2g}"
        + ("" if p["retained"] is None else f"; kept {100 * p['retained']:.0f}%")
        if p["lost"] + p["gained"] + p["both"] + p["neither"]
        else "–"
        for p in pairs
      ]
      lines.append(f"| {method_label(method)} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def _kept(b: Mapping[str, Any]) -> str:
  """Successes kept in %: perturbed over nominal successes of a bin or rewrite."""
  return f"{100 * b['perturbed'] / b['nominal']:.0f}%" if b["nominal"] else "–"


def instruction_markdown(told: Mapping[str, Any], methods: Sequence[str], tasks: Sequence[str]) -> str:
  """Per task and language level (`stats.instruction_summary`): successes kept under each rewrite,
  a column per method."""
  lines = []
  for task in tasks:
    for level, entry in (told.get(task) or {}).items():
      shown = [m for m in methods if m in entry["methods"]]
      lines += [
        "",
        f"## {task_label(task)}: by instruction ({level})",
        "",
        (
          "Successes kept under each rewrite of the instruction (perturbed over nominal successes on the "
          "same resets, pooled over seeds; nominal successes in brackets; lost / gained, sign-test p); "
          "cosine: the rewrite's embedding against the trained-with one."
        ),
        "",
        "| Told | cosine | " + " | ".join(method_label(m) for m in shown) + " |",
        "|---|---:|" + "---:|" * len(shown),
      ]
      for k, text in enumerate(entry["instructions"]):
        cells = []
        for m in shown:
          per = entry["methods"][m]
          if k >= len(per):
            cells.append("–")
            continue
          b = per[k]
          cells.append(f"{_kept(b)} ({b['nominal']}); {b['lost']} / {b['gained']}, p = {b['p']:.2g}")
        cos = entry.get("cosine")
        cos = f"{cos[k]:.2f}" if cos and k < len(cos) else "–"
        lines.append(f"| {text} | {cos} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + ("\n" if lines else "")


def dose_markdown(dose: Mapping[str, Any], methods: Sequence[str], tasks: Sequence[str]) -> str:
  """The dose tables of `stats.dose_summary`: per task and level, successes kept per dose bin and
  the permutation p that lost successes had larger draws."""
  lines = []
  for task in tasks:
    if not dose.get(task):
      continue
    lines += [
      "",
      f"## {task_label(task)}: by perturbation size",
      "",
      (
        "Episodes pooled over seeds and split into equal-count bins of each level's draw (the same "
        "episodes for every method): successes kept per bin (perturbed over nominal successes, with "
        "nominal successes in brackets), small to large; p: one-sided permutation test that the "
        "nominal successes lost had larger draws than those kept."
      ),
      "",
      "| Level | draw: bin edges | Method | kept per bin | p |",
      "|---|---|---|---|---:|",
    ]
    for level, entry in dose[task].items():
      edges = " / ".join(f"{e:.3g}" for e in entry["edges"])
      for i, method in enumerate(m for m in methods if m in entry["methods"]):
        row = entry["methods"][method]
        kept = ", ".join(f"{_kept(b)} ({b['nominal']})" for b in row["bins"])
        p = "–" if row["p_lost_larger"] is None else f"{row['p_lost_larger']:.2g}"
        head = f"{level} | {entry['dose']}: {edges}" if i == 0 else " | "
        lines.append(f"| {head} | {method_label(method)} | {kept} | {p} |")
  return "\n".join(lines) + ("\n" if lines else "")


def dose_figure(dose: Mapping[str, Any], methods: Sequence[str], tasks: Sequence[str]):
  """A panel per (task, level) with draws: successes kept (%) against the bin's median dose, a
  line per method, each point labelled with its nominal successes. None when no level has draws."""
  panels = [(task, level, entry) for task in tasks for level, entry in dose.get(task, {}).items()]
  if not panels:
    return None
  plt = _pyplot()
  cols = min(4, len(panels))
  rows = -(-len(panels) // cols)
  fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
  for ax, (task, level, entry) in zip(axes.flat, panels):
    for i, method in enumerate(methods):
      row = entry["methods"].get(method)
      if row is None:
        continue
      points = [
        (b["median_dose"], 100 * b["perturbed"] / b["nominal"], b["nominal"])
        for b in row["bins"]
        if b["nominal"]
      ]
      if points:
        xs, ys, _ = zip(*points)
        ax.plot(xs, ys, "o-", color=f"C{i % 10}", label=method_label(method))
        for x, y, n in points:  # the nominal successes behind each point: few means noisy
          ax.annotate(
            str(n), (x, y), textcoords="offset points", xytext=(3, 3), fontsize=5, color=f"C{i % 10}"
          )
    ax.axhline(100, color="grey", lw=0.8, ls="--")
    ax.set_ylim(bottom=0)
    ax.set_xlabel(entry["dose"], fontsize=7)
    ax.set_ylabel("successes kept (%)", fontsize=7)
    ax.set_title(f"{task_label(task)}: {level}", fontsize=8)
    ax.tick_params(labelsize=7)
  for ax in list(axes.flat)[len(panels) :]:
    ax.axis("off")
  axes.flat[0].legend(fontsize=6)
  fig.tight_layout()
  return fig


def instruction_figure(told: Mapping[str, Any], methods: Sequence[str], tasks: Sequence[str]):
  """dose_figure's panels for the language levels (`stats.instruction_summary`): successes kept
  under each rewrite against its cosine to the trained-with embedding (the rewrite's index where
  the reports give no cosine). None when no level told rewrites."""
  as_dose: dict[str, Any] = {}
  for task in tasks:
    for level, entry in (told.get(task) or {}).items():
      cosine = entry.get("cosine")
      x = list(cosine) if cosine else list(range(len(entry["instructions"])))
      order = sorted(range(len(x)), key=lambda k: x[k])
      as_dose.setdefault(task, {})[level] = {
        "dose": "rewrite's cosine to the trained-with instruction" if cosine else "rewrite",
        "methods": {
          m: {"bins": [{**per[k], "median_dose": x[k]} for k in order if k < len(per)]}
          for m, per in entry["methods"].items()
        },
      }
  return dose_figure(as_dose, methods, tasks)


def robustness_figure(
  summary: Mapping[str, Any], methods: Sequence[str], tasks: Sequence[str], levels: Sequence[Level]
):
  """One panel per task: grouped bars (a group per level, a bar per method), std error bars, a
  dot per finished seed. Returns the matplotlib figure."""
  plt = _pyplot()
  width = 0.8 / max(1, len(methods))
  fig, axes = plt.subplots(
    len(tasks), 1, figsize=(max(6.0, 1.1 * len(levels) + 2), 3.2 * len(tasks)), squeeze=False
  )
  for ax, task in zip(axes[:, 0], tasks):
    for i, method in enumerate(methods):
      row = summary["cells"][task][method]
      for j, level in enumerate(levels):
        cell = row[level.name]
        x = j + (i - (len(methods) - 1) / 2) * width
        if cell["mean"] is not None:
          ax.bar(
            x,
            100 * cell["mean"],
            width,
            yerr=None if cell["std"] is None else 100 * cell["std"],
            capsize=2,
            color=f"C{i % 10}",
            label=method_label(method) if j == 0 else "_",
          )
          ax.scatter([x] * len(cell["rates"]), [100 * r for r in cell["rates"]], s=7, color="black", zorder=3)
    ax.set_xticks(range(len(levels)), [lv.name for lv in levels], rotation=20, fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{task_label(task)}: success under perturbation (dots: seeds)", fontsize=9)
    ax.legend(fontsize=7)
  fig.tight_layout()
  return fig


def levels_figure(records: Sequence[Mapping[str, Any]], tasks: Sequence[str], levels: Sequence[Level]):
  """What each level looks like: per task a row per level, the first frame of the rollout GIF of
  the first finished record (the same method and seed for every level where one has them all),
  so the perturbations can be seen side by side. None when no GIF exists."""
  import imageio.v3 as iio  # pylint: disable=import-outside-toplevel

  def gif(record):
    path = os.path.splitext(record.get("report", ""))[0] + ".gif"
    return path if os.path.exists(path) else None

  panels = []
  for task in tasks:
    done = [r for r in records if r["task"] == task and r["status"] == "done" and gif(r)]
    runs = list(dict.fromkeys((r["method"], r["seed"]) for r in done))
    have = {(r["method"], r["seed"], r["level"]): r for r in done}
    complete = [run for run in runs if all((*run, lv.name) in have for lv in levels)]
    for level in levels:
      chosen = next((have[(*run, level.name)] for run in complete + runs if (*run, level.name) in have), None)
      if chosen is not None:
        frame = iio.imread(gif(chosen), index=0)
        panels.append(
          (f"{task_label(task)}: {level.name} ({chosen['method']}, seed {chosen['seed']})", frame)
        )
  if not panels:
    return None
  plt = _pyplot()
  height, width = panels[0][1].shape[:2]
  fig, axes = plt.subplots(
    len(panels), 1, figsize=(8.0, len(panels) * (8.0 * height / width + 0.35)), squeeze=False
  )
  for ax, (title, frame) in zip(axes[:, 0], panels):
    ax.imshow(frame)
    ax.set_title(title, fontsize=8, loc="left")
    ax.axis("off")
  fig.tight_layout()
  return fig


def write_robustness_outputs(
  workdir: str,
  records: list[dict[str, Any]],
  methods: Sequence[str],
  tasks: Sequence[str],
  levels: Sequence[Level],
  name: str = "robustness",
  plot: bool = True,
  dose_bins: int = 3,
) -> str:
  """<name>.md and <name>.json under `workdir` (the level, dose and instruction summaries of
  `stats`), and with `plot` <name>.png plus, where they have data, <name>_dose.png,
  <name>_instructions.png and <name>_levels.png; returns the Markdown."""
  names = [lv.name for lv in levels]
  summary = stats.level_summary(records, methods, tasks, names, nominal=names[0])
  summary["dose"] = stats.dose_summary(records, methods, tasks, names, bins=dose_bins, nominal=names[0])
  summary["by_instruction"] = stats.instruction_summary(records, methods, tasks, names, nominal=names[0])
  table = (
    robustness_markdown(summary, methods, tasks, levels)
    + dose_markdown(summary["dose"], methods, tasks)
    + instruction_markdown(summary["by_instruction"], methods, tasks)
  )
  as_path(workdir).mkdir(parents=True, exist_ok=True)
  (as_path(workdir) / f"{name}.md").write_text(table, encoding="utf-8")
  artifacts.write_json(
    os.path.join(workdir, f"{name}.json"),
    {
      "levels": [{"name": lv.name, "spec": lv.spec, "perturbation": lv.perturbation} for lv in levels],
      "methods": list(methods),
      "tasks": list(tasks),
      "records": records,
      "summary": summary,
    },
  )
  if plot:
    figures = {
      "": robustness_figure(summary, methods, tasks, levels),
      "_dose": dose_figure(summary["dose"], methods, tasks),
      "_instructions": instruction_figure(summary["by_instruction"], methods, tasks),
      "_levels": levels_figure(records, tasks, levels),
    }
    for suffix, fig in figures.items():
      if fig is not None:
        save_figure(fig, os.path.join(workdir, f"{name}{suffix}.png"))
  return table


# ----------------------------------------------------------------------------- sweeps
def sweep_table(rows: list[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
  """Markdown table of `vdp_jax.experiments.sweep.summary_rows`: run, status, step, then the
  chosen metric columns (default: loss, diffusion loss, samples/s and every eval/*success_rate
  present)."""
  if columns is None:
    evals = sorted({k for r in rows for k in r if k.startswith("eval/") and k.endswith("success_rate")})
    columns = [c for c in SWEEP_COLUMNS if any(c in r for r in rows)] + evals
  header = ["run", "status", "step", *columns]
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  for r in rows:
    cells = [r["name"], r["status"], str(r.get("step", "-"))]
    for c in columns:
      v = r.get(c)
      cells.append("-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v))
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)
