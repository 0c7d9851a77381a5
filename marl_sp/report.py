"""Figures and a summary of a Hydra multirun sweep: ``python -m marl_sp.report <sweep dir> [--out DIR]``.

Reads every run dir up to 3 levels below the sweep dir (``marl_sp.runs.find_runs``: crashed, incomplete and
torn runs are named in a warning line and left out unless ``--include-incomplete``) and writes
``fig2.png`` (mean ± std over seeds per label, as the paper's Fig. 2), ``fig3.png`` (every trial per label,
as Fig. 3), ``menagerie_size.png`` and a menagerie-size section in ``summary.md`` (when the sweep varies
``selfplay.size``: per size the IQMs, P(improvement) between neighbouring sizes, the gate's activity and
the sampled member's age), ``profiles.png`` (performance profiles of the final values over seeds),
``summary.md`` / ``summary.csv`` (final, best, steps to a threshold, collapse, and the IQM of the final
value and of the area under the curve with 95% CIs, per label and metric), ``comparisons.csv`` (the
probability of improvement of each label over each other, with its CI), the paper's claims with a verdict
each in ``summary.md``, what each run did (its env steps, training time, resumes, and the transitions and
SGD steps each group learned from an iteration) in ``runs.csv``, the gate's activity per run in ``gate.csv``
and ``gate.png``, and, for runs whose
candidates were evaluated again (``candidates.csv``), the rank correlation of the gate's scores with that
evaluation, and the share of the max-reward gate's decisions it makes the same way, in
``gate_correlation.csv``. The statistics and the verdict rules are in ``marl_sp.evidence``.

A run the report cannot read or use, whatever is wrong in it, is left out and named (a warning line and
``summary.md``), and the others are reported; a metrics cell that is empty or not finite is a missing value.
Every file is written through ``marl_sp.run.atomic_path``: a temporary renamed over the old name, so a
file linked there (a planted hard link) keeps its content.
"""

from __future__ import annotations

import argparse
import math
import warnings
from collections.abc import Iterable
from functools import reduce
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.figure import Figure  # a bare Figure renders with Agg and leaves pyplot's state alone
from matplotlib.ticker import FuncFormatter

from marl_sp import evidence
from marl_sp.envs.tasks import ENDED, REWARD, Metric, known_metrics, make_task
from marl_sp.run import csv_lines, inside, markdown_text, save_figure, write_text
from marl_sp.runs import (
    Run,
    assign_labels,
    each_usable,
    find_runs,
    selfplay_sizes,
    usable_runs,
    writable_output,
)
from marl_sp.selfplay import gates

STEPS_LABEL = "environment steps (all worlds)"
MAX_DEPTH = 3


def _get(cfg: dict[str, Any], dotted: str) -> Any:
    node: Any = cfg
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node


def load_runs(
    sweep_dir: str | Path, include_incomplete: bool = False, found: list[Run] | None = None
) -> list[Run]:
    """A sweep's runs (``marl_sp.runs.find_runs``), labelled, ordered: baseline, naive, max_reward, others;
    then role, size, seed. Crashed, incomplete and torn runs are left out, each with a warning line,
    unless ``include_incomplete`` (crashed ones and runs without a row are always left out); so is, marked
    unreadable, a run that cannot be read or that the report fails on (``use_alone``), whatever is wrong in
    it. ``found``: the sweep's runs if already found (those left out here are marked among them)."""
    found = find_runs([sweep_dir], max_depth=MAX_DEPTH) if found is None else found
    runs = [r for r in usable_runs(found, include_incomplete) if len(r.env_steps)]
    runs = [r for r, _ in each_usable(runs, use_alone, "the report used its metrics, logs and config")[0]]
    if not runs:
        raise FileNotFoundError(f"No runs with metrics in {sweep_dir} that can be reported")
    assign_labels(runs)  # labels from what varies among the runs shown
    return runs


#: Bootstrap resamples of ``use_alone``, which looks for errors, not intervals.
TRIAL_REPS = 10


def use_alone(run: Run) -> None:
    """Everything the report computes from one run, on that run alone (its statistics, curves, gate rows,
    correlations and what it did): an error here is the run's, which ``load_runs`` then leaves out rather
    than let it stop the report of the others."""
    alone = [run]
    summarize(alone, reps=TRIAL_REPS)
    for metric in metrics_of(alone):
        aligned(alone, metric)
    gate_rows(alone)
    correlation_rows(alone, reps=TRIAL_REPS)
    run_rows(alone)
    history_spans(alone)


def metrics_of(runs: list[Run]) -> dict[str, Metric]:
    """The metrics the runs' env tasks report (``marl_sp.envs.tasks``), by key, in the tasks' order."""
    out: dict[str, Metric] = {}
    for task in {r.config["env"]["name"]: make_task(r.config["env"]) for r in runs}.values():
        for metric in task.metrics:
            out.setdefault(metric.key, metric)
    return out


def default_thresholds(runs: list[Run]) -> dict[str, float | None]:
    """Each metric's default threshold, from the runs' env tasks."""
    return {key: metric.threshold for key, metric in metrics_of(runs).items()}


def groups_of(runs: list[Run]) -> dict[str, list[Run]]:
    """Runs by trial group, in the runs' order; runs of a group differ only by seed."""
    out: dict[str, list[Run]] = {}
    for r in runs:
        out.setdefault(r.group, []).append(r)
    return out


# ---------------------------------------------------------------- statistics


def iteration_column(run: Run, metric: str) -> str | None:
    """The column holding a metric's per-iteration values: ``<metric>_iter`` (the episodes that ended in
    each iteration), or the metric's own column in logs without one; None if the run lacks the metric."""
    for column in (f"{metric}_iter", metric):
        if column in run.metrics:
            return column
    return None


def curve(run: Run, metric: str) -> evidence.Curve:
    """A run's per-iteration values of a metric, weighted by the episodes behind each (empty if the run
    lacks the metric); every statistic and figure of the report reads these."""
    column = iteration_column(run, metric)
    if column is None:
        return evidence.Curve.of([], [])
    return evidence.Curve.of(run.env_steps, run.metrics[column], run.metrics.get(ENDED))


def has_metric(run: Run, metric: str) -> bool:
    return len(curve(run, metric)) > 0


def aligned(runs: list[Run], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values[run, step]): each run's smoothed curve (``evidence.smoothed``) on the env steps any
    run has a value at, NaN where a run has none."""
    curves = [curve(r, metric) for r in runs]
    steps = reduce(np.union1d, [c.steps for c in curves], np.array([]))  # sorted, even for one run
    values = np.full((len(runs), len(steps)), np.nan)
    for i, c in enumerate(curves):
        values[i, np.searchsorted(steps, c.steps)] = evidence.smoothed(c)
    return steps, values


def nan_mean_std(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample std (ddof=1) over runs (axis 0), ignoring NaN; NaN where no run has a value (and
    the std NaN where only one has)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN steps before the first episode ends
        return np.nanmean(values, axis=0), np.nanstd(values, axis=0, ddof=1)


def _mean_std(xs: list[float]) -> tuple[float, float]:
    """Mean and sample std (ddof=1; NaN for one value)."""
    if not xs:
        return math.nan, math.nan
    return float(np.mean(xs)), float(np.std(xs, ddof=1)) if len(xs) > 1 else math.nan


def summarize_metric(
    label: str,
    runs: list[Run],
    metric: str,
    threshold: float | None,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
) -> dict[str, Any]:
    """One summary row: a metric over the seeds of one trial group (statistics: ``evidence.run_scalars``)."""
    curves = [curve(r, metric) for r in runs]
    scalars = [evidence.run_scalars(c) for c in curves]

    def spread(key: str) -> tuple[float, float]:
        return _mean_std([x[key] for x in scalars])

    final_iqm = evidence.iqm([x["final"] for x in scalars], reps, seed)
    auc_iqm = evidence.iqm([x["auc"] for x in scalars], reps, seed)
    hits = [] if threshold is None else [evidence.steps_to(c, threshold) for c in curves]
    hits = [x for x in hits if not math.isnan(x)]
    return {
        "label": label,
        "metric": metric,
        "seeds": len(curves),
        "final_mean": spread("final")[0],
        "final_std": spread("final")[1],
        "best_mean": spread("best")[0],
        "best_std": spread("best")[1],
        "threshold": threshold,
        "reached": None if threshold is None else len(hits),
        "steps_to_threshold_mean": _mean_std(hits)[0],
        "max_drop_mean": spread("max_drop")[0],
        "max_drop_std": spread("max_drop")[1],
        "collapsed": int(sum(x["collapsed"] for x in scalars)),
        "iqm": final_iqm.point,  # of the final value
        "iqm_ci_low": final_iqm.low,
        "iqm_ci_high": final_iqm.high,
        "auc_mean": spread("auc")[0],
        "auc_std": spread("auc")[1],
        "auc_iqm": auc_iqm.point,
        "auc_iqm_ci_low": auc_iqm.low,
        "auc_iqm_ci_high": auc_iqm.high,
    }


def summarize(
    runs: list[Run],
    thresholds: dict[str, float] | None = None,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
) -> list[dict[str, Any]]:
    """The rows of summary.csv: per trial group and per metric of the runs' tasks that its runs have.

    ``thresholds`` override the tasks' defaults (``default_thresholds``) for the metrics they name;
    ``reps`` and ``seed`` are the bootstraps' (``marl_sp.evidence``).
    """
    thresholds = default_thresholds(runs) | (thresholds or {})
    rows = []
    for group, members in groups_of(runs).items():
        for metric in metrics_of(runs):
            having = [r for r in members if has_metric(r, metric)]
            if having:
                rows.append(summarize_metric(group, having, metric, thresholds.get(metric), reps, seed))
    return rows


def scalars_of(runs: list[Run], metric: str) -> dict[str, dict[str, list[float]]]:
    """Per trial group, each per-run scalar of ``marl_sp.evidence.run_scalars`` as a list over its runs that
    have the metric."""
    out: dict[str, dict[str, list[float]]] = {}
    for group, members in groups_of(runs).items():
        per_run = [evidence.run_scalars(curve(r, metric)) for r in members if has_metric(r, metric)]
        if per_run:
            out[group] = {k: [x[k] for x in per_run] for k in evidence.RUN_STATISTICS}
    return out


#: What comparisons.csv compares: the final value and the area under the curve of every metric, and for
#: the claims' metric also the scalars its verdicts read.
COMPARED = ("final", "auc")


COMPARISON_FIELDS = [
    "scheme_x",
    "scheme_y",
    "metric",
    "statistic",
    "probability_of_improvement",
    "ci_low",
    "ci_high",
    "seeds_x",
    "seeds_y",
]


def claims_metrics(runs: list[Run]) -> list[str]:
    """The metrics the paper's claims are judged on by default: the paper's own (the reward), and those
    the runs' tasks mark for verdicts (e.g. the current policy's hits), where the runs have them."""
    marked = [
        m.key for m in metrics_of(runs).values() if m.verdicts and any(has_metric(r, m.key) for r in runs)
    ]
    return [REWARD, *marked]


def comparisons(
    runs: list[Run],
    judged: list[str] | None = None,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
) -> list[dict[str, Any]]:
    """The rows of comparisons.csv: for each metric and compared scalar, the probability of improvement
    of every group over every other (both orders: the second is 1 − the first, CI flipped); every scalar
    the claims read for the ``judged`` metrics (default: ``claims_metrics``), the final value and the AUC
    for the others."""
    judged = claims_metrics(runs) if judged is None else judged
    rows = []
    for metric in metrics_of(runs):
        scalars = scalars_of(runs, metric)
        compared = evidence.SCALARS if metric in judged else COMPARED
        groups = list(scalars)
        for i, x in enumerate(groups):
            for y in groups[i + 1 :]:
                for key in compared:
                    p = evidence.probability_of_improvement(scalars[x][key], scalars[y][key], reps, seed)
                    for a, b, q in ((x, y, p), (y, x, evidence.flipped(p))):
                        rows.append(
                            {
                                "scheme_x": a,
                                "scheme_y": b,
                                "metric": metric,
                                "statistic": key,
                                "probability_of_improvement": q.point,
                                "ci_low": q.low,
                                "ci_high": q.high,
                                "seeds_x": len(scalars[a][key]),
                                "seeds_y": len(scalars[b][key]),
                            }
                        )
    return rows


def scheme_groups(runs: list[Run]) -> dict[str, str | None]:
    """The trial group the claims read for each of the paper's schemes: its first (in the runs' order)."""
    first: dict[str, str] = {}
    for r in runs:
        first.setdefault(r.scheme, r.group)
    return {s: first.get(s) for s in ("none", "naive", "max_reward")}


def paper_claims(
    runs: list[Run],
    claims_metric: str = REWARD,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
    min_seeds: int = evidence.MIN_SEEDS,
) -> list[evidence.Claim]:
    """The paper's claims on ``claims_metric``, a verdict each (``marl_sp.evidence.claims``)."""
    scalars = scalars_of(runs, claims_metric)
    g = {s: (name if name in scalars else None) for s, name in scheme_groups(runs).items()}
    return evidence.claims(scalars, g["none"], g["naive"], g["max_reward"], reps, seed, min_seeds)


# ---------------------------------------------------------------- gate activity

GATE_FIELDS = (
    "run",
    "label",
    "seed",
    "policy_group",
    "candidates",
    "admits",
    "rejects",
    "evictions",
    "first_reject_iteration",
    "first_reject_env_steps",
    "admits_after_first_reject",
    "first_unlike_fifo_iteration",
    "sampled_age_iterations",
    "sampled_age_env_steps",
)


def gate_events(run: Run) -> list[dict[str, Any]]:
    """The admit, reject, evict and sample events of a run's ``menagerie.jsonl`` (none for a baseline)."""
    return [r for r in run.events if r["event"] in ("admit", "reject", "evict", "sample")]


def frames_per_batch(run: Run) -> float:
    """The env steps of one of the run's iterations (``algo.frames_per_batch``); NaN if its config has
    none."""
    steps = _get(run.config, "algo.frames_per_batch")
    return math.nan if steps is None else float(steps)


def _steps_at(run: Run, iteration: int) -> float:
    """The env steps at the end of an iteration, from metrics.csv; NaN if it has no such row."""
    its = run.metrics.get("iteration")
    if its is None:
        return math.nan
    hit = np.nonzero(its == iteration)[0]
    return float(run.env_steps[hit[-1]]) if hit.size else math.nan


def gate_rows(runs: list[Run]) -> list[dict[str, Any]]:
    """The rows of gate.csv: per self-play run and self-play group, what the gate did with the candidates
    (the policy after each update): admitted, rejected, the members it evicted, and how many it admitted
    after its first reject (0: the menagerie froze at that reject), and the first iteration at which it
    did what FIFO would not (``gates.first_unlike_fifo``). The initial policy,
    admitted at iteration 0 before any gate, counts in neither ``candidates`` nor ``admits``. The sampled
    member's age: ``evidence.sampled_age``, in iterations and in env steps."""
    rows = []
    for run in runs:
        if run.scheme == "none":
            continue
        events = gate_events(run)
        for group in dict.fromkeys(e.get("group") for e in events):
            mine = [e for e in events if e.get("group") == group]
            admits = sum(e["event"] == "admit" and e["iteration"] > 0 for e in mine)
            rejects = [e for e in mine if e["event"] == "reject"]
            first = rejects[0]["iteration"] if rejects else None
            age = evidence.sampled_age(mine)
            rows.append(
                {
                    "run": run.name,
                    "label": run.group,
                    "seed": run.seed,
                    "policy_group": group,
                    "candidates": admits + len(rejects),
                    "admits": admits,
                    "rejects": len(rejects),
                    "evictions": sum(e["event"] == "evict" for e in mine),
                    "first_reject_iteration": first,
                    "first_reject_env_steps": math.nan if first is None else _steps_at(run, first),
                    "admits_after_first_reject": None
                    if first is None
                    else sum(e["event"] == "admit" and e["iteration"] > first for e in mine),
                    "first_unlike_fifo_iteration": gates.first_unlike_fifo(mine),
                    "sampled_age_iterations": age,
                    "sampled_age_env_steps": age * frames_per_batch(run),
                }
            )
    return rows


# ---------------------------------------------------------------- the gate's scores, checked

CORRELATION_FIELDS = (
    "run",
    "label",
    "seed",
    "policy_group",
    "candidates",
    "episodes",
    "spearman_reward",
    "reward_ci_low",
    "reward_ci_high",
    "spearman_hits",
    "hits_ci_low",
    "hits_ci_high",
    "decisions",
    "agree",
    "agree_ci_low",
    "agree_ci_high",
    "decisions_from_first_reject",
    "agree_from_first_reject",
)

MAX_REWARD_GATE = "marl_sp.selfplay.MaxRewardGate"


def compared_decisions(run: Run, group: str) -> list[dict[str, Any]]:
    """A max-reward run's gate decisions that compared its candidate with a member, replayed from its
    ``menagerie.jsonl`` (``gates.compared_decisions``); empty for a run with another gate (its
    evictions compare nothing)."""
    gate = _get(run.config, "selfplay.gate._target_")
    if gate != MAX_REWARD_GATE and not (gate is None and run.scheme == "max_reward"):
        return []
    return gates.compared_decisions([e for e in run.events if e.get("group") == group])


def correlation_rows(runs: list[Run], reps: int = evidence.REPS, seed: int = evidence.SEED) -> list[dict]:
    """The rows of gate_correlation.csv: per run with a ``candidates.csv`` (``marl_sp.evaluate
    candidates``) and per group in it, Spearman's rank correlation over its candidates of the gate's
    score with the independent evaluation's reward per agent, and with its hits per agent, each with its
    bootstrap 95% CI (``evidence.rank_correlation``); and for a max-reward gate, how many of its
    decisions that compared the candidate with a member (``compared_decisions``) the independent rewards
    make the same way, with the exact 95% CI of that share, overall and from its first reject on (where
    all rejects mean a menagerie that froze: the check of whether it should have)."""
    rows = []
    for run in runs:
        for group in dict.fromkeys(r["group"] for r in run.candidates):
            mine = [r for r in run.candidates if r["group"] == group]
            gate = [r["gate_score"] for r in mine]
            reward, hits = (
                evidence.rank_correlation(gate, [r[key] for r in mine], reps, seed)
                for key in ("reward_per_agent", "hits_per_agent")
            )
            decisions = compared_decisions(run, group)
            independent = {r["id"]: r["reward_per_agent"] for r in mine}
            agree, checked = evidence.decision_agreement(decisions, independent)
            share = evidence.proportion_interval(agree, checked)
            first = next((d["iteration"] for d in decisions if d["event"] == "reject"), math.inf)
            late_agree, late = evidence.decision_agreement(
                [d for d in decisions if d["iteration"] >= first], independent
            )
            rows.append(
                {
                    "run": run.name,
                    "label": run.group,
                    "seed": run.seed,
                    "policy_group": group,
                    "candidates": len(mine),
                    "episodes": min(r["episodes"] for r in mine),
                    "spearman_reward": reward.point,
                    "reward_ci_low": reward.low,
                    "reward_ci_high": reward.high,
                    "spearman_hits": hits.point,
                    "hits_ci_low": hits.low,
                    "hits_ci_high": hits.high,
                    "decisions": checked,
                    "agree": share.point,
                    "agree_ci_low": share.low,
                    "agree_ci_high": share.high,
                    "decisions_from_first_reject": late,
                    "agree_from_first_reject": late_agree,
                }
            )
    return rows


# ---------------------------------------------------------------- what each run did

LEARNING = ("transitions", "sgd_steps")


def _last(run: Run, key: str) -> float:
    """A metrics.csv column's last logged value; NaN if it has none."""
    values = run.metrics.get(key)
    logged = values[~np.isnan(values)] if values is not None else np.array([])
    return float(logged[-1]) if logged.size else math.nan


def _per_iteration(run: Run, key: str) -> float:
    values = run.metrics.get(key)
    return float(np.nanmean(values)) if values is not None and not np.isnan(values).all() else math.nan


def learning_groups(runs: list[Run]) -> list[str]:
    """The groups that learned in any of the runs (those with a ``<group>/transitions`` column)."""
    suffix = "/" + LEARNING[0]
    return sorted({k[: -len(suffix)] for r in runs for k in r.metrics if k.endswith(suffix)})


def run_rows(runs: list[Run]) -> list[dict[str, Any]]:
    """The rows of runs.csv: per run its iterations and env steps; the env steps equal learning's extra
    worlds played besides (``extra_env_steps``; the gate's evaluation episodes are not counted); its training
    time (``wall_s``, summed over its sittings, the iterations a resume redid left out); the iterations it
    resumed at; and per learning group the transitions and SGD steps it learned from an iteration (means
    over its iterations): what a comparison of schemes holds equal, or does not."""
    groups = learning_groups(runs)
    rows = []
    for run in runs:
        row = {
            "run": run.name,
            "label": run.group,
            "seed": run.seed,
            "iterations": _last(run, "iteration"),
            "env_steps": float(run.env_steps[-1]) if run.env_steps.size else math.nan,
            "extra_env_steps": _last(run, "extra_env_steps"),
            "wall_s": _last(run, "wall_s"),
            "resumed_at": " ".join(map(str, run.resumed_at)),
        }
        for group in groups:
            for what in LEARNING:
                row[f"{group}/{what}_per_iteration"] = _per_iteration(run, f"{group}/{what}")
        rows.append(row)
    return rows


def _runs_table(rows: list[dict[str, Any]], learned: list[str]) -> list[str]:
    out = [
        "",
        "## What each run did (runs.csv)",
        "",
        "Extra env steps: what equal learning's extra worlds played besides the budget (the gate's "
        "evaluation episodes not counted); training time: `wall_s`, summed over a run's sittings; per "
        "learning group, the transitions and SGD steps it learned from an iteration (means over the run's "
        "iterations).",
        "",
        "| run | iterations | env steps | extra env steps | training time (s) | resumed at | "
        + " | ".join(f"{markdown_text(g)}: transitions / SGD steps per iteration" for g in learned)
        + " |",
        "|---|---:|---:|---:|---:|---|" + "---:|" * len(learned),
    ]
    for r in rows:
        cells = [
            _count(r["iterations"]),
            _count(r["env_steps"]),
            _count(r["extra_env_steps"]),
            _count(r["wall_s"]),
            r["resumed_at"] or "–",
            *(
                f"{_count(r[f'{g}/transitions_per_iteration'])} / {_count(r[f'{g}/sgd_steps_per_iteration'])}"
                for g in learned
            ),
        ]
        out.append(f"| {markdown_text(r['run'])} | " + " | ".join(cells) + " |")
    return out


def _count(x: float) -> str:
    return "–" if _missing(x) else f"{x:,.0f}" if float(x).is_integer() or abs(x) >= 100 else f"{x:,.1f}"


# ---------------------------------------------------------------- menagerie size

#: gate.csv's columns that the size study summarizes per menagerie size.
SIZE_GATE = ("admits", "rejects", "sampled_age_iterations", "sampled_age_env_steps")
#: Per key (a label, or a label and a policy group), per menagerie size, per statistic: a value per run.
BySize = dict[Any, dict[int, dict[str, list[float]]]]


def _by_size(items: Iterable[tuple[Any, int, dict[str, float]]]) -> BySize:
    """(key, size, a run's statistics) triples gathered into a list per key, size and statistic, sizes
    in increasing order."""
    out: BySize = {}
    for key, size, values in items:
        cell = out.setdefault(key, {}).setdefault(size, {})
        for name, value in values.items():
            cell.setdefault(name, []).append(value)
    return {key: dict(sorted(sizes.items())) for key, sizes in out.items()}


def size_scalars(runs: list[Run], metric: str) -> BySize:
    """Per self-play label and menagerie size, the per-run scalars (``evidence.run_scalars``) of a metric
    over the seeds that have it."""
    return _by_size(
        (r.label, r.size, evidence.run_scalars(curve(r, metric)))
        for r in runs
        if r.scheme != "none" and r.size is not None and has_metric(r, metric)
    )


def size_gate(runs: list[Run], gate: list[dict[str, Any]]) -> BySize:
    """Per (self-play label, policy group) and menagerie size, gate.csv's ``SIZE_GATE`` columns over its
    runs."""
    by_name = {r.name: r for r in runs}
    return _by_size(
        (
            (by_name[row["run"]].label, row["policy_group"]),
            by_name[row["run"]].size,
            {k: row[k] for k in SIZE_GATE},
        )
        for row in gate
        if by_name[row["run"]].size is not None
    )


def size_iqms(
    values: BySize, statistics: tuple[str, ...], reps: int = evidence.REPS, seed: int = evidence.SEED
) -> dict[Any, dict[int, dict[str, evidence.Interval]]]:
    """Per key and size, the IQM over runs with its 95% CI of each of ``statistics``."""
    return {
        key: {
            size: {name: evidence.iqm(cell[name], reps, seed) for name in statistics}
            for size, cell in sizes.items()
        }
        for key, sizes in values.items()
    }


def history_spans(runs: list[Run]) -> dict[int, set[int]]:
    """Per menagerie size N, the env steps of history N members span at least: one candidate per
    ``selfplay.gate_every`` iterations of ``algo.frames_per_batch`` env steps, N x gate_every x
    frames_per_batch: a value per distinct setting among the runs of that size whose configs have
    frames_per_batch (none: unknown)."""
    spans: dict[int, set[int]] = {}
    for r in runs:
        if r.scheme != "none" and r.size is not None:
            gate_every = _get(r.config, "selfplay.gate_every") or 1  # SelfPlay's default
            span = r.size * gate_every * frames_per_batch(r)
            known = spans.setdefault(r.size, set())
            if not math.isnan(span):
                known.add(int(span))
    return dict(sorted(spans.items()))


# ---------------------------------------------------------------- figures


#: Line style and marker per group, so that curves lying on one another stay distinguishable.
LINE_STYLES = (("-", "o"), ("--", "s"), ("-.", "^"), (":", "D"))


def _styles(groups: list[str]) -> dict[str, dict[str, Any]]:
    """Colour, line style and marker per group (fixed by the group's place in the order)."""
    palette = matplotlib.colormaps["tab10"].colors
    return {
        g: {"color": palette[i % len(palette)], "ls": LINE_STYLES[i % 4][0], "marker": LINE_STYLES[i % 4][1]}
        for i, g in enumerate(groups)
    }


def _thousands(axis: Any) -> None:
    axis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:,.0f}" if abs(x) >= 1000 else f"{x:g}"))


def _style(ax: Any, title: str, ylabel: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(STEPS_LABEL)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    _thousands(ax.xaxis)
    _thousands(ax.yaxis)


def plot_iterations(ax: Any, runs: list[Run], metric: str, color: Any) -> None:
    """Every run's per-iteration values, thin and light: the data under a mean curve."""
    for r in runs:
        c = curve(r, metric)
        ax.plot(c.steps, c.values, color=color, lw=0.6, alpha=0.25, zorder=1)


def plot_band(ax: Any, runs: list[Run], metric: str, style: dict[str, Any], label: str) -> None:
    """Mean over runs of their smoothed curves, thick, with a ±1 std band, over every run's per-iteration
    values, light; a marker at every twelfth of the points."""
    plot_iterations(ax, runs, metric, style["color"])
    steps, values = aligned(runs, metric)
    mean, std = nan_mean_std(values)
    keep = ~np.isnan(mean)
    steps, mean, std = steps[keep], mean[keep], std[keep]
    markevery = max(1, len(steps) // 12)
    ax.plot(
        steps,
        mean,
        color=style["color"],
        ls=style["ls"],
        marker=style["marker"],
        markevery=markevery,
        ms=4,
        lw=2,
        label=label,
        zorder=3,
    )
    ax.fill_between(steps, mean - std, mean + std, color=style["color"], alpha=0.15, lw=0)


def plot_fig2(runs: list[Run], path: Path, root: Path | None = None) -> Path:
    """Mean ± std over seeds per group against env steps: a panel per metric with a title (the reward, and
    the task's headline statistic, e.g. hits) that the runs have."""
    titled = [m for m in metrics_of(runs).values() if m.title]
    metrics = [m for m in titled if any(has_metric(r, m.key) for r in runs)]
    if not metrics:
        raise ValueError(f"No run has any of {[m.key for m in titled]}; nothing to plot")
    groups = groups_of(runs)
    styles = _styles(list(groups))
    fig = Figure(figsize=(7 * len(metrics), 5), layout="constrained")
    for i, metric in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), i + 1)
        for g, members in groups.items():
            having = [r for r in members if has_metric(r, metric.key)]
            if having:
                plot_band(ax, having, metric.key, styles[g], f"{g}, n={len(having)} seeds")
        _style(ax, metric.title, metric.ylabel)
        ax.legend(fontsize=8)
    fig.suptitle(
        f"Mean over seeds of each run's curve smoothed over {evidence.WINDOW:.0%} of its iterations, shaded "
        "±1 sample std (ddof=1); light: every run's per-iteration values",
        fontsize=9,
    )
    return save_figure(fig, path, root)


def plot_fig3(runs: list[Run], path: Path, metric: str = REWARD, root: Path | None = None) -> Path:
    """One panel per group: each trial thin, their mean thick, ±1 std shaded."""
    shown = metrics_of(runs)[metric]
    groups = {g: [r for r in rs if has_metric(r, metric)] for g, rs in groups_of(runs).items()}
    groups = {g: rs for g, rs in groups.items() if rs}
    styles = _styles(list(groups))
    ncols = min(3, len(groups))
    nrows = math.ceil(len(groups) / ncols)
    fig = Figure(figsize=(5 * ncols, 3.8 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, sharey=True, squeeze=False).ravel()
    for i, (ax, (g, members)) in enumerate(zip(axes, groups.items(), strict=False)):
        for r in members:  # each trial's smoothed curve dark and thin over the band, the mean bold
            c = curve(r, metric)
            ax.plot(c.steps, evidence.smoothed(c), color="0.25", lw=0.9, alpha=0.8, zorder=2)
        plot_band(ax, members, metric, styles[g], "mean ± std")
        ax.plot([], [], color="0.25", lw=0.9, alpha=0.8, label=f"trials, smoothed (n={len(members)})")
        _style(ax, g, shown.ylabel)
        # axis labels on the outer panels only; x ticks stay on all, as a last row may be short
        ax.set_ylabel(shown.ylabel if i % ncols == 0 else "")
        ax.set_xlabel(STEPS_LABEL if i + ncols >= len(groups) else "")
        ax.legend(fontsize=8)
    for ax in axes[len(groups) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"{shown.title or shown.ylabel}: every trial, smoothed over {evidence.WINDOW:.0%} of its iterations "
        "(light: per iteration)",
        fontsize=11,
    )
    return save_figure(fig, path, root)


#: The two rows of menagerie_size.png and of the size section: the final value and the time-averaged one.
SIZE_STATISTICS = {"final": "final", "auc": "time-averaged (AUC)"}


def plot_menagerie_size(
    runs: list[Run],
    path: Path,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
    root: Path | None = None,
) -> Path:
    """The IQM over seeds with its 95% CI against menagerie size (log scale), one line per self-play
    scheme, the baseline's as a band: a column per metric with a title in fig2, a row for the final value
    and one for the AUC."""
    titled = [m for m in metrics_of(runs).values() if m.title and any(has_metric(r, m.key) for r in runs)]
    styles = _styles(list(dict.fromkeys(r.label for r in runs)))  # the colours fig2 gives these labels
    sizes = selfplay_sizes(runs)
    fig = Figure(figsize=(6 * len(titled), 8), layout="constrained")
    axes = fig.subplots(2, len(titled), squeeze=False)
    for j, metric in enumerate(titled):
        values = size_scalars(runs, metric.key)
        iqms = size_iqms(values, tuple(SIZE_STATISTICS), reps, seed)
        baseline = scalars_of([r for r in runs if r.scheme == "none"], metric.key)
        for i, (statistic, name) in enumerate(SIZE_STATISTICS.items()):
            ax = axes[i, j]
            for label, by_size in iqms.items():
                xs = list(by_size)
                got = [by_size[x][statistic] for x in xs]
                points = np.array([p.point for p in got])
                yerr = np.array([points - [p.low for p in got], [p.high for p in got] - points])
                n = sum(len(cell[statistic]) for cell in values[label].values())
                shown = f"{label}, n={n} runs over {len(xs)} sizes"
                ax.errorbar(xs, points, yerr=yerr, capsize=4, label=shown, **styles[label])
            for group, scores in baseline.items():
                b = evidence.iqm(scores[statistic], reps, seed)
                ax.axhline(b.point, color="gray", ls="--", label=f"{group}, n={len(scores[statistic])} seeds")
                ax.axhspan(b.low, b.high, color="gray", alpha=0.15, lw=0)
            ax.set_xscale("log")
            ax.set_xticks(sizes, [str(x) for x in sizes])
            ax.minorticks_off()
            ax.set_title(f"{metric.title}: {name}", fontsize=9)
            ax.set_xlabel("menagerie size (snapshots, log scale)")
            ax.set_ylabel(metric.ylabel)
            ax.grid(True, alpha=0.3)
            _thousands(ax.yaxis)
            ax.legend(fontsize=8)
    fig.suptitle(
        f"IQM over seeds against menagerie size, bars its 95% stratified-bootstrap CI; top: the final value "
        f"(last {evidence.FINAL:.0%} of the episodes), bottom: the AUC (all of them)",
        fontsize=9,
    )
    return save_figure(fig, path, root)


def plot_profiles(
    runs: list[Run],
    path: Path,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
    root: Path | None = None,
) -> Path:
    """Performance profiles (Agarwal et al. 2021) of the final values over seeds: per group, the fraction
    of its runs whose final value exceeds tau, against tau, with a 95% stratified-bootstrap band; a panel
    per metric with a title in fig2."""
    titled = [m for m in metrics_of(runs).values() if m.title]
    metrics = [m for m in titled if any(has_metric(r, m.key) for r in runs)]
    if not metrics:
        raise ValueError(f"No run has any of {[m.key for m in titled]}; nothing to plot")
    styles = _styles(list(groups_of(runs)))
    fig = Figure(figsize=(7 * len(metrics), 5), layout="constrained")
    for i, metric in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), i + 1)
        finals = {g: x["final"] for g, x in scalars_of(runs, metric.key).items()}
        every = np.concatenate([np.asarray(v, dtype=float) for v in finals.values()])
        low, high = float(every.min()), float(every.max())
        pad = 0.05 * (high - low) or max(1.0, 0.05 * abs(low))
        taus = np.linspace(low - pad, high + pad, 101)
        profiles, cis = evidence.performance_profile(finals, taus, reps, seed)
        for g, profile in profiles.items():
            st = styles[g]
            ax.plot(
                taus, profile, color=st["color"], ls=st["ls"], lw=2, label=f"{g}, n={len(finals[g])} seeds"
            )
            ax.fill_between(taus, cis[g][0], cis[g][1], color=st["color"], alpha=0.15, lw=0)
        ax.set_title(f"Performance profile: final {metric.key}", fontsize=10)
        ax.set_xlabel(f"τ: final {metric.ylabel}")
        ax.set_ylabel("fraction of runs with final value > τ")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True, alpha=0.3)
        _thousands(ax.xaxis)
        ax.legend(fontsize=8)
    fig.suptitle("Performance profiles over seeds, shaded 95% stratified-bootstrap CI", fontsize=9)
    return save_figure(fig, path, root)


def plot_gate(runs: list[Run], rows: list[dict[str, Any]], path: Path, root: Path | None = None) -> Path:
    """Gate activity: per run the candidates admitted and rejected and the members evicted (bars), and
    the cumulative rejects against env steps (a line per run, a dot at its first reject)."""
    fig = Figure(figsize=(max(8, 0.6 * len(rows) + 4), 8), layout="constrained")
    bars, cumulative = fig.subplots(2, 1)
    x = np.arange(len(rows))
    for j, (key, colour) in enumerate(
        (("admits", "tab:green"), ("rejects", "tab:red"), ("evictions", "0.5"))
    ):
        bars.bar(x + (j - 1) * 0.27, [r[key] for r in rows], 0.27, color=colour, label=key)
    bars.set_xticks(
        x, [f"{r['run']}" + (f" ({r['policy_group']})" if r["policy_group"] else "") for r in rows]
    )
    bars.tick_params(axis="x", labelrotation=30, labelsize=8)
    bars.set_xlim(-0.7, len(rows) - 0.3)
    bars.set_ylabel("events (count)")
    bars.set_title("Gate decisions per run: candidates admitted, rejected; members evicted", fontsize=10)
    bars.grid(True, axis="y", alpha=0.3)
    bars.legend(fontsize=8)
    styles = _styles(list(groups_of(runs)))
    by_name = {r.name: r for r in runs}
    per_group = {g: sum(by_name[r["run"]].group == g for r in rows) for g in groups_of(runs)}
    labelled: set[str] = set()
    for row in rows:
        run = by_name[row["run"]]
        its = [
            e["iteration"]
            for e in gate_events(run)
            if e["event"] == "reject" and e.get("group") == row["policy_group"]
        ]
        steps = np.concatenate([[0.0], [_steps_at(run, i) for i in its], [float(run.env_steps[-1])]])
        counts = np.concatenate([[0], np.arange(1, len(its) + 1), [len(its)]])
        st = styles[run.group]
        label = None if run.group in labelled else f"{run.group}, n={per_group[run.group]} runs"
        labelled.add(run.group)
        cumulative.step(steps, counts, where="post", color=st["color"], ls=st["ls"], lw=1.2, label=label)
        if its:
            cumulative.plot(steps[1], 1, marker=st["marker"], color=st["color"], ms=5)
    _style(cumulative, "Cumulative rejects (a marker at each run's first)", "rejects so far (count)")
    cumulative.legend(fontsize=8)
    return save_figure(fig, path, root)


# ---------------------------------------------------------------- summary files


def _missing(x: Any) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def _pm(mean: float, std: float) -> str:
    """mean ± std with as many decimals as the mean's size calls for, the same for both (– for a std of
    one seed)."""
    if _missing(mean):
        return "–"
    decimals = 1 if abs(mean) >= 100 else 2 if abs(mean) >= 1 else 3
    return f"{mean:.{decimals}f} ± " + ("–" if _missing(std) else f"{std:.{decimals}f}")


def _ci(point: float, low: float, high: float) -> str:
    return str(evidence.Interval(point, low, high)) if not _missing(point) else "–"


def _distinct(runs: list[Run], key: str) -> str:
    return markdown_text(", ".join(sorted({str(_get(r.config, key)) for r in runs})))


def markdown_summary(
    runs: list[Run],
    rows: list[dict[str, Any]],
    sweep_dir: Path,
    left_out: list[Run] | None = None,
    claims: dict[str, list[evidence.Claim]] | None = None,
    compared: list[dict[str, Any]] | None = None,
    gate: list[dict[str, Any]] | None = None,
    reps: int = evidence.REPS,
    seed: int = evidence.SEED,
    min_seeds: int = evidence.MIN_SEEDS,
    correlations: list[dict[str, Any]] | None = None,
    runs_table: list[dict[str, Any]] | None = None,
) -> str:
    """summary.md: a header, the runs left out and why, the definitions, the paper's claims with their
    verdicts on each metric ``claims`` holds them for, one table per metric, the comparisons on those
    metrics, the menagerie-size section (when the runs vary ``selfplay.size``), what each run did
    (``runs_table``: ``run_rows``), the gate's activity and
    the rank correlation of its scores with an independent evaluation (``correlations``, where runs have
    it). Text from the run dirs (names, paths, errors) is escaped (``markdown_text``): it cannot start a
    line."""
    lines = [
        f"# Sweep summary: `{markdown_text(sweep_dir)}`",
        "",
        f"- runs: {len(runs)} in {len(groups_of(runs))} groups",
        *[
            f"- left out: `{markdown_text(r.path)}`: {markdown_text(r.detail)}"
            + (" (torn metrics.csv)" if r.torn else "")
            for r in left_out or []
        ],
        *[
            f"- resumed: `{markdown_text(r.name)}` at iteration {', '.join(map(str, r.resumed_at))} "
            "(its worlds reseeded there)"
            for r in runs
            if r.resumed_at
        ],
        f"- env: {_distinct(runs, 'env.name')}",
        f"- algo: {_distinct(runs, 'algo.name')}",
        "- mean ± std over seeds; std is the sample std (ddof=1), – with one seed",
        f"- IQM: interquartile mean over seeds, [95% CI] from a stratified bootstrap of {reps} resamples "
        f"(seed {seed}; Agarwal et al. 2021, `rliable`); an interval marked (degenerate) is one every "
        "resample agreed on: with a handful of runs a side, what groups that do not overlap give, not "
        "certainty",
        *_sources(runs),
        f"- smoothed: a centred mean over {evidence.WINDOW:.0%} of a run's iterations, weighted by their "
        "episodes (the figures' curves; best, steps to threshold, max drop and collapse read it)",
        f"- final: the mean over the last {evidence.FINAL:.0%} of each run's episodes; AUC: the mean over "
        "all of them (the area under the per-episode curve over its length); best: the smoothed maximum",
        "- steps to threshold: first env_steps at which the smoothed value ≥ threshold, mean over the runs "
        "that reached it, with how many did",
        "- max drop: per run, the largest fall of the smoothed curve m below its running best, "
        "max_t(max_{s≤t} m_s − m_t)",
        f"- collapsed: runs that ended (the mean of their last {evidence.WINDOW:.0%} of iterations) having "
        f"kept less than {evidence.COLLAPSE_RETAINED:.2g} of their gain over their first "
        f"{evidence.WINDOW:.0%}, by more than {evidence.COLLAPSE_SIZE:g} of their best's size",
    ]
    metrics = metrics_of(runs)
    for metric, judged in (claims or {}).items():
        lines += _claims_section(judged, metrics.get(metric), metric, runs, min_seeds)
    for metric in metrics:
        lines += _metric_table([r for r in rows if r["metric"] == metric], metrics[metric])
    for metric in claims or {}:
        shown = [c for c in compared or [] if c["metric"] == metric]
        if shown:
            lines += _comparisons_table(shown, metric, list(groups_of(runs)))
    if len(selfplay_sizes(runs)) > 1:
        lines += _size_section(runs, gate or [], reps, seed)
    if runs_table:
        lines += _runs_table(runs_table, learning_groups(runs))
    if gate is not None:
        lines += _gate_table(gate)
    if correlations:
        lines += _correlation_table(correlations, reps, seed)
    return "\n".join(lines) + "\n"


def _size_section(runs: list[Run], gate: list[dict[str, Any]], reps: int, seed: int) -> list[str]:
    """Per menagerie size: the IQMs of the claims' metrics, P(improvement) between neighbouring sizes, the
    gate's activity and the sampled member's age, and what a size means in env steps of history."""
    spans = "; ".join(
        f"size {size}: "
        + (" or ".join(f"≥ {x:,}" for x in sorted(xs)) or "unknown (no algo.frames_per_batch)")
        for size, xs in history_spans(runs).items()
    )
    out = [
        "",
        "## Menagerie size (menagerie_size.png)",
        "",
        "The gate judges one candidate (the current policy) every `selfplay.gate_every` iterations of "
        "`algo.frames_per_batch` env steps, so a menagerie of N members spans at least N x gate_every x "
        "frames_per_batch env steps of training history, N candidates' worth (more once the gate "
        "rejects); size 1 holds the newest admitted policy only. From these runs' configs, in env steps: "
        f"{spans}.",
        "",
        "IQM over seeds [95% CI]; P(b > a): the probability that a run at size b beats one at the smaller "
        "neighbouring size a, with its 95% CI.",
    ]
    for metric in claims_metrics(runs):
        values = size_scalars(runs, metric)
        if not values:
            continue
        iqms = size_iqms(values, tuple(SIZE_STATISTICS), reps, seed)
        out += [
            "",
            f"### `{metric}` per size",
            "",
            "| scheme | size | seeds | final IQM [95% CI] | AUC IQM [95% CI] |",
            "|---|---:|---:|---:|---:|",
        ]
        for label, by_size in iqms.items():
            for size, got in by_size.items():
                seeds = len(values[label][size]["final"])
                out.append(f"| {markdown_text(label)} | {size} | {seeds} | {got['final']} | {got['auc']} |")
        out += ["", "| scheme | a → b | P(b > a), final | P(b > a), AUC |", "|---|---|---:|---:|"]
        for label, by_size in values.items():
            final, auc = (
                evidence.neighbour_improvements({k: v[name] for k, v in by_size.items()}, reps, seed)
                for name in ("final", "auc")
            )
            for (a, b, p_final), (_, _, p_auc) in zip(final, auc, strict=True):
                out.append(f"| {markdown_text(label)} | {a} → {b} | {p_final} | {p_auc} |")
    counts = size_gate(runs, gate)
    activity = size_iqms(counts, SIZE_GATE, reps, seed)
    if activity:
        out += [
            "",
            "### Gate activity per size (gate.csv)",
            "",
            "IQM over runs [95% CI] of the gate's admits and rejects, and of the sampled member's age: per "
            "run, the mean over its draws (`sample` events of `menagerie.jsonl`) of the draw's iteration "
            "minus the iteration its snapshot was taken at (its `admit` event's), in iterations and in env "
            "steps.",
            "",
            "| scheme | group | size | runs | admits | rejects | sampled age (iterations) "
            "| sampled age (env steps) |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for (label, group), by_size in activity.items():
            for size, got in by_size.items():
                n = len(counts[label, group][size]["admits"])
                cells = " | ".join(str(got[k]) for k in SIZE_GATE)
                out.append(f"| {markdown_text(label)} | {markdown_text(group)} | {size} | {n} | {cells} |")
    return out


def _claims_section(
    claims: list[evidence.Claim], shown: Metric | None, metric: str, runs: list[Run], min_seeds: int
) -> list[str]:
    used = {s: g for s, g in scheme_groups(runs).items() if g is not None}
    out = ["", f"## The paper's claims, on `{metric}`", ""]
    if shown is not None and shown.counts:
        out += [f"`{metric}` is {shown.counts}.", ""]
    out += [
        "Groups read: "
        + ", ".join(f"{markdown_text(s)} = `{markdown_text(g)}`" for s, g in used.items())
        + ". "
        "P(A > B): probability of improvement (a random run of A beats one of B; ties half) with its 95% "
        "CI; R: IQM over seeds of the fraction of its gain a run kept at its end (see collapsed), with its "
        f"95% CI; collapses: R's CI high < {evidence.COLLAPSE_RETAINED:.2g}; keeps its gain: R's CI low > "
        f"{evidence.COLLAPSE_RETAINED:.2g}; a claim needs {min_seeds} seeds of each scheme it names (rules: "
        "`marl_sp.evidence`).",
        "",
        "| claim | verdict | numbers | rule |",
        "|---|---|---|---|",
    ]
    out += [f"| {c.claim} | **{c.verdict}** | {c.evidence} | {c.rule} |" for c in claims]
    read = sum(c.intervals for c in claims)
    out += [
        "",
        f"The verdicts read {read} intervals of 95%: with no true difference anywhere, about "
        f"{0.05 * read:.1f} of them would exclude their bound by chance alone (more with few seeds a side, "
        "where a percentile bootstrap's intervals are too narrow).",
    ]
    return out


def _sources(runs: list[Run]) -> list[str]:
    """Which values the statistics read: the per-iteration ones, or (logs without them) the logged ones."""
    metrics = metrics_of(runs)
    older = [r for r in runs if any(iteration_column(r, m) == m for m in metrics)]
    line = (
        "- statistics and curves read per-iteration values: the mean of the episodes that ended in each "
        "iteration (the `<metric>_iter` columns), weighted by their number, never the logged moving mean "
        "over `metrics_smoothing_episodes`"
    )
    if older:
        line += "; runs whose logs lack them are read as logged: " + ", ".join(f"`{r.name}`" for r in older)
    return [line]


def _comparisons_table(rows: list[dict[str, Any]], metric: str, order: list[str]) -> list[str]:
    """Each pair once, the later group in ``order`` (e.g. max_reward) as X: P(Y > X) = 1 − P."""
    rows = [c for c in rows if order.index(c["scheme_x"]) > order.index(c["scheme_y"])]
    out = [
        "",
        f"## Probability of improvement on `{metric}` (comparisons.csv: both orders, every metric)",
        "",
        "| X | Y | statistic | P(X > Y) [95% CI] |",
        "|---|---|---|---:|",
    ]
    for c in rows:
        ci = _ci(c["probability_of_improvement"], c["ci_low"], c["ci_high"])
        out.append(
            f"| {markdown_text(c['scheme_x'])} | {markdown_text(c['scheme_y'])} | {c['statistic']} | {ci} |"
        )
    return out


def _gate_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ["", "## Gate activity (gate.csv, gate.png)", ""]
    if not rows:
        return [*out, "No self-play run: no gate."]
    out += [
        "Candidates: the policies after each update that the gate judged (the initial policy, admitted "
        "at iteration 0, is not one).",
        "",
        "| run | group | candidates | admits | rejects | evictions | first reject (env steps) "
        "| admits after it |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        first = r["first_reject_env_steps"]
        first_text = "never" if r["first_reject_iteration"] is None else f"{first:,.0f}"
        out.append(
            f"| {markdown_text(r['run'])} | {markdown_text(r['policy_group'])} | {r['candidates']} "
            f"| {r['admits']} | {r['rejects']} "
            f"| {r['evictions']} | {first_text} "
            f"| {'' if r['admits_after_first_reject'] is None else r['admits_after_first_reject']} |"
        )
    return out


def _correlation_table(rows: list[dict[str, Any]], reps: int, seed: int) -> list[str]:
    out = [
        "",
        "## The gate's scores against an independent evaluation (gate_correlation.csv)",
        "",
        "Per run and group, over the candidates the gate judged: Spearman's rank correlation ρ of the "
        "gate's score of each with an independent evaluation of it (`python -m marl_sp.evaluate "
        "candidates`: the same match, the candidate against the policies the gate played it against, in "
        "seeded episodes disjoint from the gate's), on the reward per agent and on the hits per agent of "
        f"the current policy's agents; [95% CI]: percentile bootstrap of {reps} resamples of the candidates "
        f"(seed {seed}), which treats them as exchangeable (consecutive ones are alike: if anything too "
        "narrow).",
        "",
        "Decisions: the max-reward gate's decisions that compared the candidate with the lowest-scored "
        "member (every reject, and every admission that evicted that member) where both were evaluated "
        "again (the initial policy never was); same: the share of them the independent rewards per agent "
        "decide the same way (admit when the candidate's is above the member's), [95% CI] exact "
        "(Clopper-Pearson); from the first reject: the same decided / the decisions from the gate's first "
        "reject on, where a menagerie that rejects everything froze. Both evaluations are noisy, so "
        "agreement is a floor on the gate's accuracy on its own decisions, not the accuracy itself.",
        "",
        "| run | group | candidates | episodes each | ρ(gate, reward) [95% CI] | ρ(gate, hits) [95% CI] "
        "| decisions | same [95% CI] | from the first reject: same / decisions |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        reward = _ci(r["spearman_reward"], r["reward_ci_low"], r["reward_ci_high"])
        hits = _ci(r["spearman_hits"], r["hits_ci_low"], r["hits_ci_high"])
        same = _ci(r["agree"], r["agree_ci_low"], r["agree_ci_high"])
        late = f"{r['agree_from_first_reject']} / {r['decisions_from_first_reject']}"
        out.append(
            f"| {markdown_text(r['run'])} | {markdown_text(r['policy_group'])} | {r['candidates']} "
            f"| {r['episodes']} | {reward} | {hits} | {r['decisions']} | {same} | {late} |"
        )
    return out


def _metric_table(rows: list[dict[str, Any]], shown: Metric) -> list[str]:
    if not rows:
        return []
    threshold = rows[0]["threshold"]
    header = f"steps to ≥ {threshold:g}" if threshold is not None else "steps to threshold"
    out = [
        "",
        f"## {shown.key}" + (f" (threshold ≥ {threshold:g})" if threshold is not None else ""),
        "",
        *([f"{shown.ylabel}: {shown.counts}.", ""] if shown.counts else []),
        f"| label | seeds | final | final IQM [95% CI] | AUC IQM [95% CI] | best | {header} | reached "
        "| max drop | collapsed |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        steps = r["steps_to_threshold_mean"]
        reached = "–" if r["reached"] is None else f"{r['reached']}/{r['seeds']}"
        out.append(
            f"| {markdown_text(r['label'])} | {r['seeds']} | {_pm(r['final_mean'], r['final_std'])} "
            f"| {_ci(r['iqm'], r['iqm_ci_low'], r['iqm_ci_high'])} "
            f"| {_ci(r['auc_iqm'], r['auc_iqm_ci_low'], r['auc_iqm_ci_high'])} "
            f"| {_pm(r['best_mean'], r['best_std'])} | {'–' if math.isnan(steps) else f'{steps:,.0f}'} "
            f"| {reached} "
            f"| {_pm(r['max_drop_mean'], r['max_drop_std'])} | {r['collapsed']}/{r['seeds']} |"
        )
    return out


def write_csv(
    rows: list[dict[str, Any]], path: Path, fields: list[str] | None = None, root: Path | None = None
) -> Path:
    """A table (summary.csv, comparisons.csv, gate.csv), NaN and None as empty cells (as metrics.csv
    writes them); ``fields`` name the columns of an empty one; ``root``: the dir it must stay in."""
    columns = list(rows[0]) if rows else fields or ["label", "metric"]
    table = [["" if _missing(row.get(k)) else row.get(k) for k in columns] for row in rows]
    write_text(path, csv_lines([columns, *table]), root)
    return path


# ---------------------------------------------------------------- CLI


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m marl_sp.report", description=__doc__.splitlines()[0])
    p.add_argument("sweep_dir", type=Path, help="a Hydra multirun dir (job dirs up to 3 levels below)")
    p.add_argument("--out", type=Path, default=None, help="output dir (default: <sweep dir>/report)")
    p.add_argument(
        "--include-incomplete", action="store_true", help="also count runs that stopped before their budget"
    )
    p.add_argument(
        "--reps", type=int, default=evidence.REPS, help=f"bootstrap resamples (default {evidence.REPS})"
    )
    p.add_argument(
        "--bootstrap-seed",
        type=int,
        default=evidence.SEED,
        help=f"the bootstraps' seed (default {evidence.SEED})",
    )
    p.add_argument(
        "--min-seeds",
        type=int,
        default=evidence.MIN_SEEDS,
        help=f"seeds per scheme below which a claim can't be told (default {evidence.MIN_SEEDS})",
    )
    p.add_argument(
        "--claims-metric",
        nargs="+",
        default=None,
        help=f"the metrics the paper's claims are judged on (default: {REWARD}, the paper's, and the "
        "task's hunting metric, e.g. predator/hits_per_agent)",
    )
    for metric in known_metrics().values():  # every task's: the sweep dir is not read yet
        p.add_argument(
            f"--threshold-{metric.short}",
            type=float,
            default=None,
            dest=f"threshold:{metric.key}",
            help=f"threshold of {metric.key} (default: the env task's)",
        )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> list[Path]:
    """Write the figures and summaries of a sweep; returns (and prints) the written paths."""
    args = parse_args(argv)
    prefix = "threshold:"
    thresholds = {
        key[len(prefix) :]: value
        for key, value in vars(args).items()
        if key.startswith(prefix) and value is not None
    }
    found = find_runs([args.sweep_dir], max_depth=MAX_DEPTH)
    runs = load_runs(args.sweep_dir, args.include_incomplete, found)
    out = args.out if args.out is not None else args.sweep_dir / "report"
    root = writable_output(out, [args.sweep_dir])  # in the sweep dir: no link planted there is followed out

    def output(name: str) -> Path:
        return inside(root, out / name)

    reps, seed = args.reps, args.bootstrap_seed
    judged = args.claims_metric or claims_metrics(runs)
    rows = summarize(runs, thresholds, reps, seed)
    written = [
        plot_fig2(runs, output("fig2.png"), root=root),
        plot_fig3(runs, output("fig3.png"), root=root),
    ]
    if len(selfplay_sizes(runs)) > 1:
        written.append(plot_menagerie_size(runs, output("menagerie_size.png"), reps, seed, root))
    written.append(plot_profiles(runs, output("profiles.png"), reps, seed, root))
    compared = comparisons(runs, judged, reps, seed)
    claims = {metric: paper_claims(runs, metric, reps, seed, args.min_seeds) for metric in judged}
    gate = gate_rows(runs)
    if gate:
        written.append(plot_gate(runs, gate, output("gate.png"), root))
    used = {r.path for r in runs}
    left_out = [r for r in found if r.path not in used]
    correlations = correlation_rows(runs, reps, seed)
    did = run_rows(runs)
    summary = markdown_summary(
        runs,
        rows,
        args.sweep_dir,
        left_out,
        claims,
        compared,
        gate,
        reps,
        seed,
        args.min_seeds,
        correlations,
        did,
    )
    write_text(output("summary.md"), summary, root)
    written += [
        output("summary.md"),
        write_csv(rows, output("summary.csv"), root=root),
        write_csv(compared, output("comparisons.csv"), COMPARISON_FIELDS, root),
        write_csv(gate, output("gate.csv"), list(GATE_FIELDS), root),
        write_csv(correlations, output("gate_correlation.csv"), list(CORRELATION_FIELDS), root),
        write_csv(did, output("runs.csv"), ["run"], root),
    ]
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
