"""Statistics of closed-loop evaluations: binomial intervals, paired tests, seed aggregates.

Pure functions of evaluation records (the dicts `vdp_jax.experiments.compare.read_run` and
`vdp_jax.experiments.robustness.read_point` return): per-episode outcomes of runs evaluated on
the same resets are paired episode by episode, so their differences are tested with the exact
sign test on discordant episodes rather than by comparing two rates.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np


# ----------------------------------------------------------------------------- tests, intervals
def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
  """Wilson score interval of a binomial proportion (95% for z = 1.96); (0, 1) without trials."""
  if trials == 0:
    return (0.0, 1.0)
  p = successes / trials
  denom = 1.0 + z * z / trials
  centre = (p + z * z / (2 * trials)) / denom
  half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
  return (max(0.0, centre - half), min(1.0, centre + half))


def sign_test_p(only_a: int, only_b: int) -> float:
  """Exact two-sided sign test (McNemar's exact test) on discordant pairs: under H0 each of the
  n = only_a + only_b discordant episodes goes either way with probability 1/2, so
  p = min(1, 2 P(Binomial(n, 1/2) <= min(only_a, only_b))); 1.0 when n = 0."""
  if only_a < 0 or only_b < 0:
    raise ValueError(f"sign test: counts must be >= 0, got {only_a}, {only_b}")
  n = only_a + only_b
  tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1))
  return min(1.0, 2 * tail / 2**n) if n else 1.0


def better_by_wilson(
  wins: int, trials: int, baseline_wins: int, baseline_trials: int, z: float = 1.96
) -> dict[str, Any]:
  """Whether a policy's success rate is statistically above a baseline's: its Wilson interval
  (``wilson_interval``, 95% for z = 1.96) lies wholly above the baseline's, i.e. the policy's lower
  end exceeds the baseline's upper end. Non-overlapping 95% intervals are a stricter criterion than
  a 5% test of the difference, so a pass is a clear one. Returns {"better": bool, "rate",
  "interval", "baseline_rate", "baseline_interval", "message": one line with all the numbers}."""
  for name, k, n in (("policy", wins, trials), ("baseline", baseline_wins, baseline_trials)):
    if not 0 <= k <= n:
      raise ValueError(f"better_by_wilson: {name} successes must be in [0, trials], got {k} of {n}")
  interval, base = wilson_interval(wins, trials, z), wilson_interval(baseline_wins, baseline_trials, z)
  better = trials > 0 and baseline_trials > 0 and interval[0] > base[1]
  rate = wins / trials if trials else float("nan")
  base_rate = baseline_wins / baseline_trials if baseline_trials else float("nan")
  message = (
    f"{wins}/{trials} ({rate:.1%}, Wilson 95% [{interval[0]:.1%}, {interval[1]:.1%}]) against "
    f"{baseline_wins}/{baseline_trials} ({base_rate:.1%}, [{base[0]:.1%}, {base[1]:.1%}]): "
    + ("the intervals are apart" if better else "the intervals overlap, so it is not shown better")
  )
  return {
    "better": bool(better),
    "rate": rate,
    "interval": list(interval),
    "baseline_rate": base_rate,
    "baseline_interval": list(base),
    "message": message,
  }


def permutation_p_larger(larger: np.ndarray, other: np.ndarray, permutations: int = 20000) -> float | None:
  """One-sided permutation p that the values of `larger` are larger than those of `other`: the
  share of random relabellings of the pooled values whose difference of group means is at least
  the observed one, (1 + count) / (1 + permutations). A fixed rng makes a summary reproducible.
  None when either group is empty."""
  if not len(larger) or not len(other):
    return None
  pooled = np.concatenate([larger, other])
  observed = larger.mean() - other.mean()
  rng = np.random.default_rng(0)
  order = np.argsort(rng.random((permutations, len(pooled))), axis=1)
  shuffled = pooled[order]
  diffs = shuffled[:, : len(larger)].mean(axis=1) - shuffled[:, len(larger) :].mean(axis=1)
  return float((1 + np.sum(diffs >= observed - 1e-12)) / (1 + permutations))


def mean_and_std(values: Sequence[float]) -> tuple[float | None, float | None]:
  """(mean, sample std with ddof=1); None for the mean without values, for the std below two."""
  mean = statistics.fmean(values) if values else None
  return mean, statistics.stdev(values) if len(values) > 1 else None


# ----------------------------------------------------------------------------- pairing
def pair_counts(
  reference: Sequence[bool], method: Sequence[bool], counts: Sequence[int] = (0, 0, 0, 0)
) -> list[int]:
  """`counts` plus one entry per episode pair, as [only reference, only method, both, neither]."""
  out = list(counts)
  for x, y in zip(reference, method):
    out[(0 if x else 1) if x != y else (2 if x else 3)] += 1
  return out


def paired_fields(counts: Sequence[int]) -> dict[str, Any]:
  """`pair_counts` by name, with the sign-test p of the discordant pairs."""
  return {
    "only_reference": counts[0],
    "only_method": counts[1],
    "both": counts[2],
    "neither": counts[3],
    "p": sign_test_p(counts[0], counts[1]),
  }


def paired_comparisons(
  records: Iterable[Mapping[str, Any]], methods: Sequence[str], tasks: Sequence[str]
) -> list[dict[str, Any]]:
  """Each method against the first one (the reference), episode by episode, per task.

  Two finished runs of one task and seed are paired when their reports share the evaluation seed
  and the episode count (the same resets). Per (method, task), over the seeds where a pair exists:
  episodes won only by the reference, only by the method, both, neither, and the exact sign-test p
  of the discordant ones (pooling seeds is valid: under H0 every discordant episode is a fair
  coin). The same counts per intermediate stage ("stages": whether an episode ever reached it)
  where every paired seed's two reports have that stage per episode. Methods or tasks without a
  pair are left out."""
  if len(methods) < 2:
    return []
  runs = {
    (r["method"], r["task"], r["seed"]): r
    for r in records
    if r["status"] == "done" and r.get("episode_success")
  }
  reference, out = methods[0], []
  for task in tasks:
    for method in methods[1:]:
      counts, seeds = [0, 0, 0, 0], []
      stage_counts: dict[str, list[int]] | None = None  # stages every paired seed has, in order
      for seed in sorted(s for (m, t, s) in runs if m == method and t == task):
        run, ref = runs[(method, task, seed)], runs.get((reference, task, seed))
        if ref is None or ref.get("eval_seed") != run.get("eval_seed"):
          continue
        a, b = ref["episode_success"], run["episode_success"]
        if len(a) != len(b):
          continue
        seeds.append(seed)
        counts = pair_counts(a, b, counts)
        sa, sb = ref.get("episode_subgoals") or {}, run.get("episode_subgoals") or {}
        here = [st for st in sa if len(sa[st]) == len(a) and len(sb.get(st, ())) == len(a)]
        if stage_counts is None:
          stage_counts = {st: [0, 0, 0, 0] for st in here}
        stage_counts = {st: pair_counts(sa[st], sb[st], c) for st, c in stage_counts.items() if st in here}
      if seeds:
        out.append(
          {
            "reference": reference,
            "method": method,
            "task": task,
            "seeds": seeds,
            **paired_fields(counts),
            "stages": {st: paired_fields(c) for st, c in (stage_counts or {}).items()},
          }
        )
  return out


# ----------------------------------------------------------------------------- method x task tables
def aggregate(records: Iterable[Mapping[str, Any]], methods: Sequence[str], tasks: Sequence[str]) -> dict:
  """Per (method, task): rates of finished seeds, mean, sample std, failed / pending seeds, and
  per intermediate stage the mean over finished seeds of the fraction of episodes that reached
  it ("subgoals", from the reports' subgoal_rates); per method: the average of the task means
  (None unless every task has one). Fractions, not %."""
  by_key: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
  for r in records:
    by_key.setdefault((r["method"], r["task"]), []).append(r)
  cells: dict[str, dict[str, dict[str, Any]]] = {}
  average: dict[str, float | None] = {}
  for method in methods:
    cells[method] = {}
    for task in tasks:
      runs = sorted(by_key.get((method, task), []), key=lambda r: r["seed"])
      done = [r for r in runs if r["status"] == "done"]
      rates = [float(r["success_rate"]) for r in done]
      stages: dict[str, list[float]] = {}
      for r in done:
        for stage, rate in (r.get("subgoal_rates") or {}).items():
          stages.setdefault(stage, []).append(float(rate))
      mean, std = mean_and_std(rates)
      cells[method][task] = {
        "rates": rates,
        "seeds": [r["seed"] for r in done],
        "failed": [r["seed"] for r in runs if r["status"] == "failed"],
        "pending": [r["seed"] for r in runs if r["status"] == "pending"],
        "total": len(runs),
        "mean": mean,
        "std": std,
        "nonfinite_physics": any(r.get("errors") for r in done),
        "subgoals": {stage: statistics.fmean(v) for stage, v in stages.items()},
      }
    means = [cells[method][t]["mean"] for t in tasks]
    average[method] = statistics.fmean(means) if means and all(m is not None for m in means) else None
  return {"cells": cells, "average": average}


def stage_funnel(
  records: Iterable[Mapping[str, Any]], methods: Sequence[str], tasks: Sequence[str]
) -> dict[str, dict[str, dict[str, Any]]]:
  """Per task and method, the task's stages in order (the envs' subgoal_names, then "success") as
  a funnel, pooled over the finished seeds whose reports have per-episode stages: "reached" (the
  episodes that ever reached each) and "went_on" / "of" (of the episodes that reached the
  previous stage, how many reached this one too; for the first stage, of all episodes). Says at
  which stage a method loses its episodes: a low first count with a normal went_on later is a
  reach problem, not a manipulation one. Tasks or methods without such reports are left out."""
  out: dict[str, dict[str, dict[str, Any]]] = {}
  for task in tasks:
    for method in methods:
      runs = [
        r
        for r in records
        if r["method"] == method and r["task"] == task and r["status"] == "done" and r.get("episode_subgoals")
      ]
      runs = [
        r for r in runs if all(len(v) == len(r["episode_success"]) for v in r["episode_subgoals"].values())
      ]
      if not runs:
        continue
      names = list(runs[0]["episode_subgoals"])
      runs = [r for r in runs if list(r["episode_subgoals"]) == names]  # same stages, same order
      columns = [[x for r in runs for x in r["episode_subgoals"][n]] for n in names]
      columns.append([x for r in runs for x in r["episode_success"]])
      episodes = len(columns[0])
      previous, reached, went_on, of = [True] * episodes, [], [], []
      for column in columns:
        reached.append(sum(column))
        went_on.append(sum(p and c for p, c in zip(previous, column)))
        of.append(sum(previous))
        previous = column
      out.setdefault(task, {})[method] = {
        "seeds": [r["seed"] for r in runs],
        "episodes": episodes,
        "stages": names + ["success"],
        "reached": reached,
        "went_on": went_on,
        "of": of,
      }
  return out


# ----------------------------------------------------------------------------- perturbation levels
def _index(records: Sequence[Mapping[str, Any]]) -> tuple[dict, list]:
  """Records by (task, method, seed, level), and the sorted seeds among them."""
  return {(r["task"], r["method"], r["seed"], r["level"]): r for r in records}, sorted(
    {r["seed"] for r in records}
  )


def _both_done(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
  return a.get("status") == b.get("status") == "done"


def level_summary(
  records: Sequence[Mapping[str, Any]],
  methods: Sequence[str],
  tasks: Sequence[str],
  levels: Sequence[str],
  nominal: str = "nominal",
) -> dict[str, Any]:
  """Per task, method and level (names; `nominal` the unperturbed one): finished seeds' rates,
  mean and sample std (fractions); the mean over perturbed levels (where every perturbed level
  has a mean); and per perturbed level the episodes, pooled over the seeds finished at both
  levels, that succeed only nominally (`lost`) or only perturbed (`gained`), with the sign-test p
  of those, and the successes kept (`retained`: perturbed over nominal successes on the same
  resets, None without a nominal success), which compares methods whose nominal rates differ."""
  by_key, seeds = _index(records)
  cells: dict[str, Any] = {}
  for task in tasks:
    cells[task] = {}
    for method in methods:
      row = {}
      for level in levels:
        done = [
          by_key[k]
          for s in seeds
          if (k := (task, method, s, level)) in by_key and by_key[k]["status"] == "done"
        ]
        rates = [r["success_rate"] for r in done]
        mean, std = mean_and_std(rates)
        row[level] = {
          "rates": rates,
          "seeds": [r["seed"] for r in done],
          "mean": mean,
          "std": std,
          "failed": sum(
            1 for s in seeds if by_key.get((task, method, s, level), {}).get("status") == "failed"
          ),
        }
        if level != nominal:
          counts = [0, 0, 0, 0]
          for s in seeds:
            before = by_key.get((task, method, s, nominal), {})
            after = by_key.get((task, method, s, level), {})
            if _both_done(before, after):
              counts = pair_counts(before["episode_success"], after["episode_success"], counts)
          lost, gained, both, neither = counts
          row[level]["paired"] = {
            "lost": lost,
            "gained": gained,
            "both": both,
            "neither": neither,
            "p": sign_test_p(lost, gained),
            "retained": (both + gained) / (both + lost) if both + lost else None,
          }
      perturbed = [row[lv]["mean"] for lv in levels if lv != nominal]
      row["perturbed_mean"] = statistics.fmean(perturbed) if perturbed and None not in perturbed else None
      cells[task][method] = row
  return {"cells": cells, "seeds": seeds}


def _split_counts(nominal: np.ndarray, shifted: np.ndarray, mask: np.ndarray) -> dict[str, int]:
  """Episodes in `mask`, their nominal and perturbed successes, lost and gained."""
  return {
    "episodes": int(np.sum(mask)),
    "nominal": int(np.sum(nominal & mask)),
    "perturbed": int(np.sum(shifted & mask)),
    "lost": int(np.sum(nominal & ~shifted & mask)),
    "gained": int(np.sum(~nominal & shifted & mask)),
  }


def dose_summary(
  records: Sequence[Mapping[str, Any]],
  methods: Sequence[str],
  tasks: Sequence[str],
  levels: Sequence[str],
  bins: int = 3,
  nominal: str = "nominal",
) -> dict[str, Any]:
  """Per task and perturbed level with per-episode draws (`perturbation_draws`): the episodes,
  pooled over seeds finished at the level and nominally, split into `bins` equal-count bins
  (quantile edges) of the level's dose (`vdp_jax.envs.perturb.episode_dose`: e.g. the front
  camera's rotation). The draws depend on the reset seed only, so every method's bins hold the
  same episodes. Per method and bin: episodes, nominal and perturbed successes, lost, gained and
  the median dose; per method the permutation p that lost nominal successes had larger doses
  than kept ones (`permutation_p_larger`)."""
  from vdp_jax.envs.perturb import episode_dose  # pylint: disable=import-outside-toplevel

  by_key, seeds = _index(records)
  out: dict[str, Any] = {}
  for task in tasks:
    out[task] = {}
    for level in levels:
      if level == nominal:
        continue
      per_seed = {}  # seed -> (draw name, description, dose (episodes,))
      for s in seeds:
        for m in methods:
          record = by_key.get((task, m, s, level), {})
          dose = episode_dose(record.get("draws") or {}) if record.get("status") == "done" else None
          if dose is not None:
            per_seed[s] = dose
            break
      if not per_seed:
        continue
      names = {d[0] for d in per_seed.values()}
      name, what, _ = next(iter(per_seed.values()))
      edges = np.quantile(np.concatenate([d[2] for d in per_seed.values()]), np.linspace(0, 1, bins + 1))
      rows = {}
      for method in methods:
        dose, before, after = [], [], []
        for s, (_, _, d) in per_seed.items():
          a = by_key.get((task, method, s, nominal), {})
          b = by_key.get((task, method, s, level), {})
          if _both_done(a, b) and len(a["episode_success"]) == len(d):
            dose.append(d)
            before.append(np.asarray(a["episode_success"], bool))
            after.append(np.asarray(b["episode_success"], bool))
        if not dose:
          continue
        dose, before, after = np.concatenate(dose), np.concatenate(before), np.concatenate(after)
        which = np.clip(np.searchsorted(edges, dose, side="right") - 1, 0, bins - 1)
        rows[method] = {
          "bins": [
            {
              **_split_counts(before, after, k := which == b),
              "median_dose": float(np.median(dose[k])) if k.any() else None,
            }
            for b in range(bins)
          ],
          "p_lost_larger": permutation_p_larger(dose[before & ~after], dose[before & after]),
          "seeds": sorted(per_seed),
        }
      out[task][level] = {
        "draw": name if len(names) == 1 else sorted(names),
        "dose": what,
        "edges": edges.tolist(),
        "methods": rows,
      }
  return out


def instruction_summary(
  records: Sequence[Mapping[str, Any]],
  methods: Sequence[str],
  tasks: Sequence[str],
  levels: Sequence[str],
  nominal: str = "nominal",
) -> dict[str, Any]:
  """Per task and level whose episodes were told rewrites of the instruction (Perturbation.paraphrase:
  ``instruction_index`` in the draws): per method and rewrite, the episodes pooled over seeds
  finished at the level and nominally, their nominal and perturbed successes, lost and gained, and
  the sign-test p of lost against gained; per rewrite its text and its cosine similarity to the
  trained-with instruction embedding where the reports give them."""
  by_key, seeds = _index(records)
  out: dict[str, Any] = {}
  for task in tasks:
    for level in levels:
      texts, cosine, rows = None, None, {}
      for method in methods:
        told, before, after = [], [], []
        for s in seeds:
          a = by_key.get((task, method, s, nominal), {})
          b = by_key.get((task, method, s, level), {})
          index = (b.get("draws") or {}).get("instruction_index")
          if index is None or not _both_done(a, b) or len(a["episode_success"]) != len(index):
            continue
          texts = texts or b.get("instructions") or None
          cosine = cosine or b.get("instruction_cosine") or None
          told.append(np.asarray(index, np.int64))
          before.append(np.asarray(a["episode_success"], bool))
          after.append(np.asarray(b["episode_success"], bool))
        if not told:
          continue
        told, before, after = np.concatenate(told), np.concatenate(before), np.concatenate(after)
        per = []
        for k in range(int(told.max()) + 1):
          counts = _split_counts(before, after, told == k)
          per.append({**counts, "p": sign_test_p(counts["lost"], counts["gained"])})
        rows[method] = per
      if rows:
        count = max(len(v) for v in rows.values())
        out.setdefault(task, {})[level] = {
          "instructions": list(texts) if texts else [f"rewrite {k}" for k in range(count)],
          "cosine": list(cosine) if cosine else None,
          "methods": rows,
        }
  return out
