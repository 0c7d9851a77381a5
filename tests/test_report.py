"""marl_sp.report on fake Hydra sweeps: files written, and summary numbers recomputed here by hand."""

from __future__ import annotations

import csv
import json
import re
import statistics
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from marl_sp import evidence
from marl_sp.report import aligned, default_thresholds, load_runs, main, summarize

ITERATIONS = 20
EMPTY_FIRST = 2  # no episode has finished in the first iterations: empty cells
PREDATOR = ("predator/hits", "predator/attacks", "predator/hit_rate", "predator/team_return")
ENDED = "episodes_this_iteration"


def reward(scheme: str, seed: int, i: int) -> float:
    if scheme == "max_reward" and seed == 1:  # rises to -600 at iteration 10, then falls to -1100: collapse
        return -1000.0 + 40 * i if i <= 10 else -600.0 - 50 * (i - 10)
    slope = 30 if scheme == "max_reward" else 20
    return -1000.0 + slope * i + 30 * seed


def metric_rows(scheme: str, seed: int, predator: bool) -> list[dict[str, object]]:
    """Rows as training logs them: per iteration the episodes that ended (1 or 2), their means in the
    ``_iter`` columns, and in the plain columns a moving mean over every episode so far (what a long
    ``metrics_smoothing_episodes`` window logs), which no statistic may read."""
    rows, seen = [], []
    for i in range(1, ITERATIONS + 1):
        row: dict[str, object] = {"iteration": i, "env_steps": 1000 * i, "wall_s": 0.5 * i}
        keys = ["episode_reward_mean", *(PREDATOR if predator else ())]
        if i <= EMPTY_FIRST:
            row |= {k: "" for k in keys} | {f"{k}_iter": "" for k in keys} | {ENDED: 0}
        else:
            r = reward(scheme, seed, i)
            hits = 5 * (r + 1100)
            attacks = 3 * hits + 100
            now = {"episode_reward_mean": r}
            if predator:
                now |= {"predator/hits": hits, "predator/attacks": attacks}
                now |= {"predator/hit_rate": hits / attacks, "predator/team_return": hits - 0.2 * attacks}
            episodes = 1 + i % 2
            seen += [now] * episodes
            row |= {f"{k}_iter": v for k, v in now.items()} | {ENDED: episodes}
            row |= {k: statistics.mean(e[k] for e in seen) for k in now}
        rows.append(row)
    return rows


def write_job(job: Path, config: dict, rows: list[dict[str, object]]) -> None:
    (job / ".hydra").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(config), job / ".hydra" / "config.yaml")
    with (job / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def job_config(scheme: str, seed: int, size: int | None = 10, role: str = "teammates", env: str = "") -> dict:
    selfplay = {"name": scheme, "groups": []}
    if scheme != "none":
        selfplay |= {"groups": ["predator"], "size": size, "role": {"name": role, "frozen_share": 0.5}}
    # ${seed}: the saved config keeps Hydra's interpolations
    env_cfg = {"name": env or "adversarial_pursuit", "seed": "${seed}"}
    return {"seed": seed, "selfplay": selfplay, "algo": {"name": "ppo_rllib"}, "env": env_cfg}


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    """2 schemes x 2 seeds, 3 levels deep like multirun/<date>/<time>/<job>, plus a dir that is no job."""
    root = tmp_path / "multirun"
    for scheme in ("naive", "max_reward"):
        for seed in (0, 1):
            job = root / "2025-01-01" / "12-00-00" / f"selfplay={scheme},seed={seed}"
            write_job(job, job_config(scheme, seed), metric_rows(scheme, seed, True))
    (root / "2025-01-01" / "not_a_job").mkdir()
    (root / "2025-01-01" / "not_a_job" / "metrics.csv").write_text("iteration,env_steps\n1,1000\n")
    return root


def expected(sweep: Path, scheme: str, metric: str, threshold: float) -> dict[str, float]:
    """The summary numbers of one scheme, from the per-iteration columns of its metrics.csv files, in plain
    Python. With 18 iterations of values the smoothing window is one iteration: the curve is the values."""
    finals, bests, drops, steps, collapsed = [], [], [], [], 0
    for path in sorted(sweep.rglob(f"selfplay={scheme},seed=*/metrics.csv")):
        with path.open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if r[f"{metric}_iter"] != ""]
        pairs = [(int(r["env_steps"]), float(r[f"{metric}_iter"])) for r in rows]
        episodes = [int(r[ENDED]) for r in rows]
        values = [v for _, v in pairs]
        share, taken, total = 0.1 * sum(episodes), 0.0, 0.0  # final: the last 10% of the episodes
        for v, e in zip(reversed(values), reversed(episodes), strict=True):
            take = min(e, share - taken)
            if take <= 0:
                break
            total, taken = total + take * v, taken + take
        finals.append(total / taken)
        best, first, end = max(values), values[0], values[-1]
        bests.append(best)
        drops.append(max(max(values[: t + 1]) - values[t] for t in range(len(values))))
        steps += [next(s for s, v in pairs if v >= threshold)] if best >= threshold else []
        retained = (end - first) / (best - first) if best > first else float(end == first)
        collapsed += retained < 2 / 3 and best - end > 0.1 * abs(best)
    return {
        "seeds": len(finals),
        "final_mean": statistics.mean(finals),
        "final_std": statistics.stdev(finals),
        "best_mean": statistics.mean(bests),
        "best_std": statistics.stdev(bests),
        "max_drop_mean": statistics.mean(drops),
        "max_drop_std": statistics.stdev(drops),
        "reached": len(steps),
        "steps_to_threshold_mean": statistics.mean(steps) if steps else float("nan"),
        "collapsed": collapsed,
    }


def test_report_files_and_numbers(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    written = main([str(sweep), "--out", str(out), "--threshold-hits", "1500", "--reps", "50"])

    printed = capsys.readouterr().out.splitlines()
    for name in ("fig2.png", "fig3.png", "profiles.png", "summary.md", "summary.csv", "comparisons.csv"):
        assert (out / name).stat().st_size > 0
        assert out / name in written and str(out / name) in printed
    assert not (out / "menagerie_size.png").exists()
    assert not (out / "gate.png").exists()  # no menagerie.jsonl in these runs: gate.csv has no rows
    assert (out / "gate.csv").read_text().startswith("run,label,seed,policy_group,candidates,admits,rejects")
    md = (out / "summary.md").read_text()
    for text in (
        "ddof=1",
        "kept less than 0.67 of their gain",
        "threshold ≥ -700",
        "env: adversarial_pursuit",
    ):
        assert text in md
    with (out / "summary.csv").open(newline="") as f:
        hits_rows = [r for r in csv.DictReader(f) if r["metric"] == "predator/hits"]
    assert [float(r["threshold"]) for r in hits_rows] == [1500.0, 1500.0]

    runs = load_runs(sweep)
    assert len(runs) == 4 and [r.label for r in runs] == ["naive", "naive", "max_reward", "max_reward"]
    thresholds = default_thresholds(runs) | {"predator/hits": 1500.0}
    rows = {(r["label"], r["metric"]): r for r in summarize(runs, thresholds, reps=50)}
    assert len(rows) == 2 * 4
    for scheme in ("naive", "max_reward"):
        for metric, threshold in thresholds.items():
            if metric not in ("episode_reward_mean", *PREDATOR):  # a task metric these runs don't log
                continue
            want = expected(sweep, scheme, metric, threshold)
            got = rows[scheme, metric]
            assert got["threshold"] == threshold
            for key, value in want.items():
                assert got[key] == pytest.approx(value, nan_ok=True), (scheme, metric, key)

    # the hand-made cases: seed 1 of max_reward collapses and reaches -700 at 8000 steps, seed 0 at 10000
    assert rows["max_reward", "episode_reward_mean"]["collapsed"] == 1
    assert rows["naive", "episode_reward_mean"]["collapsed"] == 0
    assert rows["max_reward", "episode_reward_mean"]["steps_to_threshold_mean"] == 9000
    assert rows["max_reward", "episode_reward_mean"]["max_drop_mean"] == pytest.approx(500 / 2)


def test_menagerie_sizes_and_missing_predator_columns(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    write_job(sweep / "none", job_config("none", 0, env="battle"), metric_rows("none", 0, False))
    for scheme in ("naive", "max_reward"):
        for size in (1, 5):
            job = sweep / f"{scheme}_size{size}"
            write_job(job, job_config(scheme, 0, size=size, env="battle"), metric_rows(scheme, 0, False))

    main([str(sweep), "--reps", "20"])

    assert (sweep / "report" / "menagerie_size.png").stat().st_size > 0
    rows = summarize(load_runs(sweep), reps=20)
    assert {r["metric"] for r in rows} == {"episode_reward_mean"}  # no predator columns: only the reward
    labels = [r["label"] for r in rows]
    sizes = ["naive size=1", "naive size=5", "max_reward size=1", "max_reward size=5"]
    assert labels == ["baseline (none)", *sizes]


def test_roles_in_labels(tmp_path: Path) -> None:
    for role in ("teammates", "restart"):
        write_job(tmp_path / role, job_config("naive", 0, role=role), metric_rows("naive", 0, True))
    assert sorted(r.label for r in load_runs(tmp_path)) == ["naive / restart", "naive / teammates"]


def test_empty_sweep_names_the_dir(tmp_path: Path) -> None:
    (tmp_path / "job" / ".hydra").mkdir(parents=True)  # no metrics.csv: not a run
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path))):
        main([str(tmp_path)])


def test_crashed_incomplete_and_torn_runs_are_named_and_left_out(tmp_path: Path, capsys) -> None:
    budget = {"total_env_steps": 1000 * ITERATIONS, "algo": {"name": "ppo_rllib", "frames_per_batch": 1000}}
    for seed in (0, 1):
        write_job(
            tmp_path / f"ok{seed}", job_config("naive", seed) | budget, metric_rows("naive", seed, True)
        )
    crashed = tmp_path / "crashed"
    write_job(crashed, job_config("naive", 2) | budget, metric_rows("naive", 2, True)[:3])
    (crashed / "run.json").write_text(json.dumps({"state": "crashed", "error": "FloatingPointError: nan"}))
    never = tmp_path / "never_started"  # failed at start-up: a Hydra config, no metrics.csv
    (never / ".hydra").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(job_config("naive", 3) | budget), never / ".hydra" / "config.yaml")
    killed = tmp_path / "killed"
    write_job(
        killed,
        job_config("naive", 4) | budget | {"total_env_steps": 30000},
        metric_rows("naive", 4, True)[:8],
    )
    (killed / "run.json").write_text(
        json.dumps({"state": "running", "iterations": 30})
    )  # as SIGKILL leaves it
    torn = tmp_path / "torn"
    write_job(torn, job_config("naive", 5) | budget, metric_rows("naive", 5, True))
    with (torn / "metrics.csv").open("a") as f:
        f.write("21,21000,10.")  # a row cut by a kill

    main([str(tmp_path), "--reps", "20"])
    err = capsys.readouterr().err
    assert f"warning: {crashed}: crashed at iteration 3 of 20: FloatingPointError: nan" in err
    assert f"warning: {never}: crashed before its first iteration" in err
    assert f"warning: {killed}: killed at iteration 8 of 30" in err
    assert f"warning: {torn}: metrics.csv has torn lines" in err
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "- runs: 2 in 1 groups" in summary
    assert f"- left out: `{killed}`: killed at iteration 8 of 30" in summary

    # killed and torn runs join; crashed ones never do
    main([str(tmp_path), "--include-incomplete", "--reps", "20"])
    assert "- runs: 4 in 1 groups" in (tmp_path / "report" / "summary.md").read_text()
    runs = {r.path.name: r for r in load_runs(tmp_path, include_incomplete=True)}
    assert len(runs["torn"].env_steps) == ITERATIONS, "a torn metrics.csv is read up to its last whole row"


# ---------------------------------------------------------------- rliable statistics, claims, gate

CLAIM_ITERATIONS = 40


def shaped(shape: str, seed: int, i: int) -> float:
    """Hand-made curves: "early" peaks at iteration 12 and falls far, "late" peaks at 25 and falls,
    "rising" rises to the end; a little seeded wiggle so that seeds differ."""
    wiggle = 5 * seed + 3 * ((i * (seed + 1)) % 3)
    if shape == "early":
        return -1000 + 40 * min(i, 12) - 45 * max(0, i - 12) + wiggle
    if shape == "late":
        return -1000 + 40 * min(i, 25) - 45 * max(0, i - 25) + wiggle
    return -1000 + 30 * i + wiggle


def shaped_rows(shape: str, seed: int) -> list[dict[str, object]]:
    rows = []
    for i in range(1, CLAIM_ITERATIONS + 1):
        r = "" if i <= EMPTY_FIRST else shaped(shape, seed, i)
        rows.append({"iteration": i, "env_steps": 1000 * i, "episode_reward_mean": r})
    return rows


def write_gate_log(job: Path, seed: int, size: int = 3) -> None:
    """A menagerie.jsonl as SelfPlay writes it: the initial admission at iteration 0, its score at 1, then
    per iteration an admission (with an eviction first once full) or a rejection; samples in between."""

    def record(iteration: int, event: str, snapshot: int) -> str:
        return json.dumps({"iteration": iteration, "group": "predator", "event": event, "id": snapshot})

    lines, members, next_id = [record(0, "admit", 0), record(0, "sample", 0), record(1, "score", 0)], [0], 1
    for i in range(2, CLAIM_ITERATIONS + 1):
        if (i + seed) % 3 == 0 and i > 5:  # a reject every third iteration from iteration 6 on
            lines.append(record(i, "reject", next_id))
        else:
            if len(members) == size:
                lines.append(record(i, "evict", members.pop(0)))
            members.append(next_id)
            lines.append(record(i, "admit", next_id))
        next_id += 1
        lines.append(record(i, "sample", members[0]))
    (job / "menagerie.jsonl").write_text("\n".join(lines) + "\n")


def claims_sweep(root: Path, shapes: dict[str, str], seeds: int = 5) -> Path:
    for scheme, shape in shapes.items():
        for seed in range(seeds):
            job = root / f"selfplay={scheme},seed={seed}"
            write_job(job, job_config(scheme, seed), shaped_rows(shape, seed))
            if scheme != "none":
                write_gate_log(job, seed)
    return root


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def verdicts(out: Path) -> dict[str, str]:
    table = (out / "summary.md").read_text().split("## The paper's claims")[1].split("\n## ")[0]
    cells = [line.split(" | ") for line in table.splitlines() if line.startswith("| ") and "**" in line]
    return {c[0].lstrip("| "): c[1].strip("*") for c in cells}


PAPER = {"none": "early", "naive": "late", "max_reward": "rising"}
REVERSED = {"none": "rising", "naive": "late", "max_reward": "early"}


@pytest.mark.parametrize(
    "shapes, seeds, verdict",
    [(PAPER, 5, "supported"), (REVERSED, 5, "contradicted"), (PAPER, 2, "can't tell at this budget")],
)
def test_claims_summary_and_comparisons(tmp_path: Path, shapes: dict, seeds: int, verdict: str) -> None:
    sweep = claims_sweep(tmp_path / "sweep", shapes, seeds)
    out = tmp_path / "out"
    main([str(sweep), "--out", str(out), "--reps", "100"])

    got = verdicts(out)
    assert len(got) == 5 and set(got.values()) == {verdict}, got

    summary = read_rows(out / "summary.csv")
    assert {"iqm", "iqm_ci_low", "iqm_ci_high", "auc_iqm", "auc_iqm_ci_low", "auc_iqm_ci_high"} <= set(
        summary[0]
    )
    for row in summary:
        for prefix in ("", "auc_"):
            low, point, high = (float(row[f"{prefix}iqm{s}"]) for s in ("_ci_low", "", "_ci_high"))
            assert low <= point <= high, row
        # final: the last 10% of 38 one-episode iterations, i.e. the last 3 and 0.8 of the one before
        last = range(CLAIM_ITERATIONS - 3, CLAIM_ITERATIONS + 1)
        finals = [
            sum(w * shaped(shapes[r.scheme], r.seed, i) for w, i in zip((0.8, 1, 1, 1), last, strict=True))
            / 3.8
            for r in load_runs(sweep)
            if r.group == row["label"]
        ]
        assert float(row["final_std"]) == pytest.approx(statistics.stdev(finals))

    comparisons = read_rows(out / "comparisons.csv")
    assert list(comparisons[0])[:7] == [
        "scheme_x",
        "scheme_y",
        "metric",
        "statistic",
        "probability_of_improvement",
        "ci_low",
        "ci_high",
    ]
    pairs = {(c["scheme_x"], c["scheme_y"], c["statistic"]): c for c in comparisons}
    assert len(pairs) == 3 * 2 * 5  # 3 ordered pairs both ways, 5 statistics of the claims' metric
    for (x, y, stat), c in pairs.items():
        p, low, high = (float(c[k]) for k in ("probability_of_improvement", "ci_low", "ci_high"))
        assert 0 <= low <= p <= high <= 1
        assert p + float(pairs[y, x, stat]["probability_of_improvement"]) == pytest.approx(1)
    # The claims quote the very interval comparisons.csv holds for the same pair, read either way round.
    claim = (out / "summary.md").read_text().split("| max-reward > naive > baseline")[1].split("\n")[0]
    if seeds == 5:
        row = pairs["naive", "baseline (none)", "final"]
        keys = ("probability_of_improvement", "ci_low", "ci_high")
        quoted = evidence.Interval(*(float(row[k]) for k in keys))
        assert f"P(naive > baseline) = {quoted}" in claim, (claim, quoted)
    if seeds == 5 and shapes is PAPER:  # 5 seeds that never overlap: P = 1 with CI [1, 1]
        assert float(pairs["max_reward", "naive", "final"]["ci_low"]) == 1.0
        assert "1.00 [1.00, 1.00] (degenerate)" in (out / "summary.md").read_text()
    assert re.search(r"The verdicts read \d+ intervals of 95%", (out / "summary.md").read_text())

    if seeds == 2:  # the bootstrap is seeded: a second report is the same
        main([str(sweep), "--out", str(tmp_path / "again"), "--reps", "100"])
        for name in ("comparisons.csv", "summary.csv"):
            assert (tmp_path / "again" / name).read_text() == (out / name).read_text()


def test_probability_of_improvement_is_one_interval_read_both_ways() -> None:
    """P(Y > X) is 1 - P(X > Y) on the same resamples: the CI mirrors exactly, in either call order."""
    x, y = [3.0, 1.0, 4.0, 1.5, 5.0], [2.0, 6.0, 0.5, 3.5, 2.5, 4.5]
    xy = evidence.probability_of_improvement(x, y, reps=500)
    yx = evidence.probability_of_improvement(y, x, reps=500)
    assert (yx.point, yx.low, yx.high) == pytest.approx((1 - xy.point, 1 - xy.high, 1 - xy.low))
    assert xy.low < xy.point < xy.high  # a real interval, not a degenerate one that mirrors trivially


def test_a_mean_over_a_few_episodes_has_a_student_t_interval() -> None:
    """8 seeded episodes are too few for the normal 1.96: the interval is Student-t's, 2.365 for 7 df."""
    x = [3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0]
    got = evidence.mean_interval(x)
    half = 2.3646 * statistics.stdev(x) / 8**0.5
    assert (got.point, got.low, got.high) == pytest.approx((3.875, 3.875 - half, 3.875 + half), rel=1e-4)
    assert np.isnan(evidence.mean_interval([1.0]).low)


def test_crossplay_by_group_scores_each_side_against_trained_opponents_only() -> None:
    from marl_sp.envs.tasks import CrossPlay
    from marl_sp.evaluate import by_group

    setup = CrossPlay(("predator", "prey"), ("predators", "prey"), (("hits", "predator/hits", "Hits"),))
    names = {f"{g} s{i}": g for g in ("a", "b") for i in range(3)}
    # a's predators out-hit b's by 100 against every trained prey; b's prey concede 50 fewer than a's;
    # the reference column, if it counted, would put b's predators first
    hits = {name: (200 if g == "a" else 100) + i for i, (name, g) in enumerate(names.items())}
    conceded = {name: (0 if g == "a" else -50) for name, g in names.items()}
    results = [
        {"predators": p, "prey": q, "hits_mean": float(hits[p] + conceded[q])} for p in names for q in names
    ] + [{"predators": p, "prey": "random", "hits_mean": 5000.0 - hits[p]} for p in names]
    rows = {(r["side"], r["group"], r.get("versus")): r for r in by_group(results, setup, names)}
    assert len(rows) == 2 * (2 + 2)
    a_own = [hits[n] - 25 for n in names if names[n] == "a"]  # the mean of +0 and -50 over the prey
    assert rows["predators", "a", None]["iqm"] == pytest.approx(statistics.mean(a_own))
    assert rows["predators", "a", "b"]["probability_of_improvement"] == 1.0
    assert rows["prey", "b", "a"]["probability_of_improvement"] == 1.0  # fewer hits conceded is better
    assert rows["prey", "b", "a"]["ci_low"] == 1.0 and rows["predators", "b", "a"]["ci_high"] == 0.0
    assert by_group(results, setup, {}) == []  # no trained runs named: nothing to group


def test_gate_csv_counts_match_the_menagerie_logs(tmp_path: Path) -> None:
    sweep = claims_sweep(tmp_path / "sweep", PAPER, seeds=2)
    out = tmp_path / "out"
    main([str(sweep), "--out", str(out), "--reps", "20"])

    gate = read_rows(out / "gate.csv")
    assert (out / "gate.png").stat().st_size > 0
    assert len(gate) == 2 * 2  # the self-play runs only
    for row in gate:
        job = sweep / f"selfplay={row['label']},seed={row['seed']}"
        events = [json.loads(line) for line in (job / "menagerie.jsonl").read_text().splitlines()]
        count = {e: sum(r["event"] == e for r in events) for e in ("admit", "reject", "evict")}
        assert int(row["admits"]) == count["admit"] - 1  # the initial policy is no candidate
        assert int(row["rejects"]) == count["reject"] > 0
        assert int(row["evictions"]) == count["evict"]
        assert int(row["candidates"]) == CLAIM_ITERATIONS - 1  # one per iteration from the second
        first = next(r["iteration"] for r in events if r["event"] == "reject")
        assert int(row["first_reject_iteration"]) == first
        assert float(row["first_reject_env_steps"]) == 1000 * first
        later = sum(r["event"] == "admit" and r["iteration"] > first for r in events)
        assert int(row["admits_after_first_reject"]) == later  # 0: the menagerie froze at its first reject


@pytest.mark.slow  # make test at most 90 s; the report's own tests on synthetic sweeps stay fast
def test_a_real_smoke_sweep_reports_statistics_and_gate(make_cfg, tmp_path: Path) -> None:
    """Two real smoke runs (the baseline and max-reward) through the whole report."""
    from marl_sp.train import train

    sweep = tmp_path / "sweep"
    for scheme in ("none", "max_reward"):
        train(make_cfg("experiment=smoke", f"selfplay={scheme}", "torch_threads=1"), sweep / scheme)
    out = tmp_path / "out"
    main([str(sweep), "--out", str(out), "--reps", "20"])

    for name in ("profiles.png", "gate.png", "comparisons.csv", "gate.csv", "summary.csv"):
        assert (out / name).stat().st_size > 0
    (row,) = read_rows(out / "gate.csv")
    events = [
        json.loads(line) for line in (sweep / "max_reward" / "menagerie.jsonl").read_text().splitlines()
    ]
    assert int(row["rejects"]) == sum(e["event"] == "reject" for e in events)
    assert int(row["admits"]) == sum(e["event"] == "admit" and e["iteration"] > 0 for e in events)
    assert int(row["evictions"]) == sum(e["event"] == "evict" for e in events)
    assert set(verdicts(out).values()) == {"can't tell at this budget"}  # one seed each
    for c in read_rows(out / "comparisons.csv"):
        assert 0 <= float(c["ci_low"]) <= float(c["probability_of_improvement"]) <= float(c["ci_high"]) <= 1


# ---------------------------------------------------------------- per-iteration statistics, not the window

STUDY_ITERATIONS = 140  # the study's 140k env steps at 1,000 a batch, 2 episodes ending per iteration
SMOOTHING_EPISODES = 100  # the logged moving mean's window: 50 iterations, more than a third of the run


def logged_run(
    job: Path,
    hits_at: dict[int, float],
    seed: int = 0,
    noise: float = 0.0,
    iterations: int = STUDY_ITERATIONS,
) -> None:
    """A run dir whose metrics.csv is what training logs: per iteration two episodes with the given hits
    (plus seeded noise), their mean in ``_iter``, and the moving mean over the last 100 episodes."""
    rng = np.random.default_rng(seed)
    recent: list[float] = []
    rows = []
    for i in range(1, iterations + 1):
        episodes = list(hits_at[i] + noise * rng.standard_normal(2))
        recent = (recent + episodes)[-SMOOTHING_EPISODES:]
        rows.append(
            {
                "iteration": i,
                "env_steps": 1000 * i,
                "predator/hits": statistics.mean(recent),
                "predator/hits_iter": statistics.mean(episodes),
                ENDED: 2,
            }
        )
    write_job(job, job_config("none", seed), rows)


def test_a_late_collapse_is_flagged(tmp_path: Path) -> None:
    """Hits rise to 1,800, hold, then fall to 900 over the last 20% of the run: a collapse. The 100-episode
    mean, which reaches back 50 iterations, still reads 1,530 at the end and would flag none."""
    fall_from = int(0.8 * STUDY_ITERATIONS)
    hits = {
        i: min(200 + 40 * i, 1800) - max(0, i - fall_from) * 900 / (STUDY_ITERATIONS - fall_from)
        for i in range(1, STUDY_ITERATIONS + 1)
    }
    logged_run(tmp_path / "run", hits, noise=30.0)

    (row,) = [r for r in summarize(load_runs(tmp_path), reps=20) if r["metric"] == "predator/hits"]
    assert row["collapsed"] == 1
    assert row["final_mean"] < 1200  # the mean over the last 10% of the episodes: 900 to 1,350
    assert row["best_mean"] == pytest.approx(1800, abs=60)


def test_a_flat_run_has_no_step_where_a_long_window_would_fill(tmp_path: Path) -> None:
    """Hits rise until 20k env steps and hold at 1,500 after: every statistic and the drawn curve read
    1,500 from the plateau on, with no step at 50 iterations (100 episodes), where the logged moving mean
    first forgets the rise and jumps."""
    hits = {i: min(100 * i, 1500.0) for i in range(1, STUDY_ITERATIONS + 1)}
    for length in (45, 60, STUDY_ITERATIONS):  # the run stopped before, just after and long after the fill
        logged_run(tmp_path / f"cut{length}", hits, iterations=length)

    for run in load_runs(tmp_path):
        row = next(
            r for r in summarize([run], {"predator/hits": 1400.0}, reps=20) if r["metric"] == "predator/hits"
        )
        assert row["final_mean"] == pytest.approx(1500) and row["best_mean"] == pytest.approx(1500)
        assert row["steps_to_threshold_mean"] <= 15_000
        assert row["collapsed"] == 0 and row["max_drop_mean"] == pytest.approx(0)
        steps, values = aligned([run], "predator/hits")
        plateau = values[0][steps >= 20_000]  # the smoothing window (at most 7 iterations) past the rise
        assert plateau == pytest.approx(np.full_like(plateau, 1500.0))
    logged = run.metrics["predator/hits"]
    assert logged[54] - logged[44] > 100  # the logged 100-episode mean jumps as the window fills


def test_verdicts_on_hunting_beside_the_papers_metric_which_says_what_it_counts(tmp_path: Path) -> None:
    """Runs that log the current policy's hits per predator are judged on them too, and the report says
    that the paper's metric counts attacks."""
    for scheme in ("none", "max_reward"):
        for seed in range(2):
            rows = [
                {
                    "iteration": i,
                    "env_steps": 1000 * i,
                    "episode_reward_mean_iter": -0.2 * 30 * i,
                    "predator/hits_per_agent_iter": 2.0 * i + seed,
                    ENDED: 2,
                }
                for i in range(1, 21)
            ]
            write_job(tmp_path / f"{scheme}{seed}", job_config(scheme, seed), rows)
    main([str(tmp_path), "--reps", "20"])
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "## The paper's claims, on `episode_reward_mean`" in summary
    assert "## The paper's claims, on `predator/hits_per_agent`" in summary
    assert "it counts attacks (fewer is higher), not hunting" in summary
    comparisons = read_rows(tmp_path / "report" / "comparisons.csv")
    assert {c["statistic"] for c in comparisons if c["metric"] == "predator/hits_per_agent"} == set(
        evidence.SCALARS
    )


# ---------------------------------------------------------------- shipped runs

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
TABLES = ("summary.md", "summary.csv", "comparisons.csv", "gate.csv", "gate_correlation.csv", "runs.csv")


def write_candidates(job: Path, seed: int) -> list[dict[str, float]]:
    """A candidates.csv as ``marl_sp.evaluate candidates`` writes it, for the gate log's candidates: the
    independent reward a noisy copy of the gate's score; the hits minus the score for the first 6
    candidates, empty for the others."""
    from marl_sp.run import CANDIDATE_FIELDS, write_csv

    events = [json.loads(line) for line in (job / "menagerie.jsonl").read_text().splitlines()]
    gated = [e for e in events if e["event"] in ("admit", "reject") and e["iteration"] > 0]
    rng = np.random.default_rng(seed)
    rows = []
    for k, e in enumerate(gated):
        score = float(k % 7 + seed)
        reward = score + float(rng.normal())
        row = [
            "predator",
            e["id"],
            e["iteration"],
            e["event"],
            score,
            reward,
            (-score if k < 6 else ""),
            16,
            7,
        ]
        rows.append(dict(zip(CANDIDATE_FIELDS, row, strict=True)))
    write_csv(job / "candidates.csv", list(CANDIDATE_FIELDS), [list(r.values()) for r in rows])
    return rows


def test_the_report_rebuilds_byte_for_byte_from_shipped_runs(tmp_path: Path) -> None:
    """``ship_runs`` keeps what the report reads (rows, gate events, the candidates' independent evaluation,
    status and config) and nothing else; the tables rebuilt from the shipped copy are the sweep's own, byte
    for byte."""
    from marl_sp.runs import ship_runs

    sweep = claims_sweep(tmp_path / "sweep", PAPER, seeds=5)
    for job in sweep.iterdir():
        config = OmegaConf.to_container(OmegaConf.load(job / ".hydra" / "config.yaml"))
        (job / "run.json").write_text(json.dumps({"state": "complete", "config": config}))
        if "max_reward" in job.name:
            write_candidates(job, int(job.name[-1]))
    main([str(sweep), "--out", str(tmp_path / "from_sweep"), "--reps", "50"])
    ship_runs(sweep, tmp_path / "shipped")
    assert sorted(p.name for p in (tmp_path / "shipped").rglob("*") if p.is_file()) == sorted(
        ["metrics.csv", "menagerie.jsonl", "run.json"] * 10
        + ["metrics.csv", "run.json"] * 5
        + ["candidates.csv"] * 5
    )
    assert len(read_rows(tmp_path / "from_sweep" / "gate_correlation.csv")) == 5
    main([str(tmp_path / "shipped"), "--out", str(tmp_path / "from_shipped"), "--reps", "50"])
    for name in TABLES:
        built = (tmp_path / "from_shipped" / name).read_text()
        assert built == (tmp_path / "from_sweep" / name).read_text().replace(
            str(sweep), str(tmp_path / "shipped")
        )


def test_the_report_gives_each_runs_rank_correlation_of_gate_and_independent_scores(tmp_path: Path) -> None:
    """gate_correlation.csv and summary.md give, per run with a candidates.csv, ``evidence.rank_correlation``
    of the gate's scores with the independent reward and hits (NaN hits left out); other runs have none."""
    sweep = claims_sweep(tmp_path / "sweep", {"naive": "late", "max_reward": "rising"}, seeds=2)
    tables = {seed: write_candidates(sweep / f"selfplay=max_reward,seed={seed}", seed) for seed in (0, 1)}
    main([str(sweep), "--out", str(tmp_path / "out"), "--reps", "200"])
    got = read_rows(tmp_path / "out" / "gate_correlation.csv")
    assert [(r["run"], r["policy_group"]) for r in got] == [
        ("max_reward s0", "predator"),
        ("max_reward s1", "predator"),
    ]
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "## The gate's scores against an independent evaluation (gate_correlation.csv)" in summary
    for row, (seed, table) in zip(got, tables.items(), strict=True):
        gate = [r["gate_score"] for r in table]
        reward = evidence.rank_correlation(gate, [r["reward_per_agent"] for r in table], 200)
        hits = [r["hits_per_agent"] if r["hits_per_agent"] != "" else np.nan for r in table]
        rho_hits = evidence.rank_correlation(gate, hits, 200)
        assert rho_hits.point == pytest.approx(-1.0) and reward.point > 0.5
        assert float(row["spearman_reward"]) == pytest.approx(reward.point)
        assert (float(row["reward_ci_low"]), float(row["reward_ci_high"])) == pytest.approx(
            (reward.low, reward.high)
        )
        assert float(row["spearman_hits"]) == pytest.approx(rho_hits.point)
        assert (row["candidates"], row["episodes"]) == (str(len(table)), "16")
        assert f"| max_reward s{seed} | predator | {len(table)} | 16 | {reward} | {rho_hits} |" in summary


def test_the_report_checks_each_max_reward_decision_against_the_independent_evaluation(
    tmp_path: Path,
) -> None:
    """gate_correlation.csv replays the max-reward gate's log: a reject compared the candidate with the
    lowest-scored member, an admission with the member it evicted; the independent rewards decide each
    again, the initial policy (never evaluated again) left out, and the share that agree has its exact CI;
    a FIFO gate's evictions compare nothing."""
    from marl_sp.report import compared_decisions
    from marl_sp.run import CANDIDATE_FIELDS, write_csv

    sweep = claims_sweep(tmp_path / "sweep", {"naive": "late", "max_reward": "rising"}, seeds=1)
    job = sweep / "selfplay=max_reward,seed=0"

    def event(iteration: int, kind: str, snapshot: int, reward: float | None = None) -> str:
        return json.dumps(
            {"iteration": iteration, "group": "predator", "event": kind, "id": snapshot, "reward": reward}
        )

    log = [  # a menagerie of 2: (iteration, event, id, the gate's score)
        (0, "admit", 0, None),
        (1, "score", 0, 1.0),
        (2, "admit", 1, 3.0),  # not full: no comparison
        (3, "evict", 0, None),
        (3, "admit", 2, 2.0),  # against member 0, the initial policy
        (4, "reject", 3, 1.5),  # against member 2 (2.0 < 3.0)
        (5, "evict", 2, None),
        (5, "admit", 4, 5.0),  # against member 2
        (6, "reject", 5, 2.5),  # against member 1 (3.0 < 5.0)
    ]
    (job / "menagerie.jsonl").write_text("\n".join(event(*e) for e in log) + "\n")
    independent = {1: 3.0, 2: 2.0, 3: 1.0, 4: 1.0, 5: 4.0}  # agrees at 4; not at 5 (1 < 2) nor 6 (4 > 3)
    rows = [
        ["predator", i, it, kind, score, independent[i], "", 8, 7]
        for it, kind, i, score in log
        if kind in ("admit", "reject") and it > 0
    ]
    write_csv(job / "candidates.csv", list(CANDIDATE_FIELDS), rows)

    naive, run = load_runs(sweep)
    assert naive.scheme == "naive" and compared_decisions(naive, "predator") == []  # FIFO compares nothing
    assert [
        (d["iteration"], d["event"], d["candidate"], d["member"]) for d in compared_decisions(run, "predator")
    ] == [
        (3, "admit", 2, 0),
        (4, "reject", 3, 2),
        (5, "admit", 4, 2),
        (6, "reject", 5, 1),
    ]
    main([str(sweep), "--out", str(tmp_path / "out"), "--reps", "50"])
    (got,) = read_rows(tmp_path / "out" / "gate_correlation.csv")
    share = evidence.proportion_interval(1, 3)
    assert (got["decisions"], got["decisions_from_first_reject"], got["agree_from_first_reject"]) == (
        "3",
        "3",
        "1",
    )
    assert [float(got[k]) for k in ("agree", "agree_ci_low", "agree_ci_high")] == pytest.approx(
        [1 / 3, share.low, share.high]
    )
    assert 0.0 < share.low < 1 / 3 < share.high < 1.0
    assert f"| 3 | {share} | 1 / 3 |" in (tmp_path / "out" / "summary.md").read_text()


def test_the_gate_parts_from_fifo_at_its_first_reject_or_its_first_eviction_of_a_younger_member() -> None:
    """gate.csv's first_unlike_fifo_iteration: where a max-reward run's menagerie stops being the naive
    run's."""
    from marl_sp.selfplay.gates import first_unlike_fifo

    def log(*events: tuple[int, str, int]) -> list[dict]:
        return [{"iteration": i, "event": e, "id": k} for i, e, k in events]

    fifo = log(
        (0, "admit", 0), (1, "admit", 1), (2, "evict", 0), (2, "admit", 2), (3, "evict", 1), (3, "admit", 3)
    )
    assert first_unlike_fifo(fifo) is None
    younger = log(
        (0, "admit", 0), (1, "admit", 1), (2, "evict", 0), (2, "admit", 2), (3, "evict", 2), (3, "admit", 3)
    )
    assert first_unlike_fifo(younger) == 3
    assert first_unlike_fifo(log((0, "admit", 0), (1, "admit", 1), (2, "reject", 2))) == 2


def test_the_report_says_what_each_run_learned_from_and_where_it_resumed(tmp_path: Path) -> None:
    """runs.csv and summary.md: per run its iterations, env steps, equal learning's extra env steps, its
    training time, where it resumed, and per learning group the transitions and SGD steps an iteration."""
    for scheme, transitions, sgd in (("none", 25_000, 52), ("naive", 20_000, 40)):
        job = tmp_path / "sweep" / f"selfplay={scheme},seed=0"
        rows = [
            {
                "iteration": i,
                "env_steps": 1000 * i,
                "extra_env_steps": (250 * i if scheme == "naive" else 0),
                "wall_s": 2.5 * i,
                "predator/transitions": transitions,
                "predator/sgd_steps": sgd + (i % 2),  # means over the iterations: sgd + 0.5
                "episode_reward_mean_iter": float(i),
                "episodes_this_iteration": 2,
            }
            for i in range(1, 11)
        ]
        write_job(job, job_config(scheme, 0), rows)
        config = OmegaConf.to_container(OmegaConf.load(job / ".hydra" / "config.yaml"))
        status = {"state": "complete", "config": config, "resumed_at": [4, 7] if scheme == "naive" else []}
        (job / "run.json").write_text(json.dumps(status))
    main([str(tmp_path / "sweep"), "--out", str(tmp_path / "out"), "--reps", "50"])
    got = {r["run"]: r for r in read_rows(tmp_path / "out" / "runs.csv")}
    assert set(got) == {"baseline (none) s0", "naive s0"}
    naive = got["naive s0"]
    assert (naive["iterations"], naive["env_steps"], naive["extra_env_steps"], naive["wall_s"]) == (
        "10.0",
        "10000.0",
        "2500.0",
        "25.0",
    )
    assert naive["resumed_at"] == "4 7" and got["baseline (none) s0"]["resumed_at"] == ""
    assert float(naive["predator/transitions_per_iteration"]) == 20_000
    assert float(naive["predator/sgd_steps_per_iteration"]) == 40.5
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "| naive s0 | 10 | 10,000 | 2,500 | 25 | 4 7 | 20,000 / 40.5 |" in summary
    assert "| baseline (none) s0 | 10 | 10,000 | 0 | 25 | – | 25,000 / 52.5 |" in summary


@pytest.mark.slow
@pytest.mark.parametrize("study", [RESULTS, RESULTS / "size"], ids=["main", "size"])
def test_docs_results_tables_are_rebuilt_from_their_shipped_runs(
    study: Path, tmp_path: Path, monkeypatch
) -> None:
    """``make report`` and ``make publish-size``: every table of a study in docs/results comes out of its
    shipped runs (``runs/``) byte for byte."""
    if not (study / "runs").is_dir():
        pytest.skip(f"{study} ships no runs yet")
    root = RESULTS.parents[1]
    monkeypatch.chdir(root)  # the summary names its sweep dir as make gives it
    main([str((study / "runs").relative_to(root)), "--out", str(tmp_path)])
    for name in TABLES:
        assert (tmp_path / name).read_text() == (study / name).read_text(), name


# ---------------------------------------------------------------- the menagerie-size study

SIZES = (1, 3, 10, 30)
SIZE_FINAL = {1: 0, 3: 10, 10: 20, 30: 22}  # size 30's seeds overlap size 10's: a P strictly inside (0, 1)
SIZE_BATCH = 500  # env steps an iteration: not the default 1,000, so that the env-step columns read it


def sampled_lag(size: int, seed: int) -> int:
    """How many iterations old the snapshot is that each of a run's draws after the first takes."""
    return 2 * SIZES.index(size) + seed % 2


def size_rejects(size: int, seed: int) -> int:
    return (seed + SIZES.index(size)) % 3


def size_sweep(root: Path) -> Path:
    """4 sizes x 5 seeds of max-reward self-play and 5 baseline seeds. Each run logs, over 20 iterations
    of one episode, 0 for its first 10 and ``SIZE_FINAL[size] + seed`` for its last 10 (so its final value
    is that and its AUC half of it), the hits per predator reversed; and a menagerie log with
    ``size_rejects`` rejects at iterations 1, 2, an admission at every other iteration, the initial draw
    at iteration 0 and from iteration 10 on a draw each iteration of the snapshot taken ``sampled_lag``
    iterations before."""
    for scheme, sizes in (("none", (None,)), ("max_reward", SIZES)):
        for size in sizes:
            for seed in range(5):
                job = root / f"selfplay={scheme},selfplay.size={size},seed={seed}"
                config = job_config(scheme, seed, size=size)
                config["algo"]["frames_per_batch"] = SIZE_BATCH
                late = SIZE_FINAL[size] + seed if size else 5.0
                rows = [
                    {
                        "iteration": i,
                        "env_steps": SIZE_BATCH * i,
                        "episode_reward_mean_iter": 0.0 if i <= 10 else late,
                        "predator/hits_per_agent_iter": 100.0 - (0.0 if i <= 10 else late),
                        ENDED: 1,
                    }
                    for i in range(1, 21)
                ]
                write_job(job, config, rows)
                if size is None:
                    continue
                events = [("admit", 0, 0), ("sample", 0, 0)]
                for i in range(1, 21):
                    events.append(("reject" if i <= size_rejects(size, seed) else "admit", i, i))
                    if i >= 10:
                        events.append(("sample", i, i - sampled_lag(size, seed)))
                (job / "menagerie.jsonl").write_text(
                    "".join(
                        json.dumps({"iteration": i, "group": "predator", "event": e, "id": snapshot}) + "\n"
                        for e, i, snapshot in events
                    )
                )
    return root


def iqm_of_five(values: list[float]) -> float:
    """The interquartile mean of five runs: the mean of the middle three."""
    assert len(values) == 5
    return statistics.mean(sorted(values)[1:4])


def test_a_size_sweep_reports_iqms_neighbours_and_sampled_ages_per_size(tmp_path: Path) -> None:
    from marl_sp.report import size_gate, size_iqms, size_scalars

    sweep = size_sweep(tmp_path / "sweep")
    out = tmp_path / "out"
    main([str(sweep), "--out", str(out), "--reps", "50"])
    assert (out / "menagerie_size.png").stat().st_size > 0

    runs = load_runs(sweep)
    iqms = size_iqms(size_scalars(runs, "episode_reward_mean"), ("final", "auc"), reps=50)
    assert list(iqms) == ["max_reward"] and list(iqms["max_reward"]) == list(SIZES)
    for size, got in iqms["max_reward"].items():
        finals = [SIZE_FINAL[size] + seed for seed in range(5)]
        assert got["final"].point == pytest.approx(iqm_of_five(finals))
        assert got["auc"].point == pytest.approx(iqm_of_five([x / 2 for x in finals]))
        assert got["final"].low <= got["final"].point <= got["final"].high

    # gate.csv: each run's rejects and the sampled member's mean age (the first draw, at iteration 0, is of
    # the initial policy: age 0; the 11 after it each sampled_lag old), in iterations and in env steps
    gate = {(int(r["seed"]), r["label"]): r for r in read_rows(out / "gate.csv")}
    assert len(gate) == 4 * 5
    for size in SIZES:
        for seed in range(5):
            row = gate[seed, f"max_reward size={size}"]
            age = 11 * sampled_lag(size, seed) / 12
            assert int(row["rejects"]) == size_rejects(size, seed)
            assert float(row["sampled_age_iterations"]) == pytest.approx(age)
            assert float(row["sampled_age_env_steps"]) == pytest.approx(SIZE_BATCH * age)
    activity = size_iqms(size_gate(runs, list(gate.values())), ("rejects", "sampled_age_iterations"), reps=50)
    for size, got in activity["max_reward", "predator"].items():
        ages = [11 * sampled_lag(size, seed) / 12 for seed in range(5)]
        assert got["sampled_age_iterations"].point == pytest.approx(iqm_of_five(ages))
        assert got["rejects"].point == pytest.approx(iqm_of_five([size_rejects(size, s) for s in range(5)]))

    section = (out / "summary.md").read_text().split("## Menagerie size")[1].split("\n## ")[0]
    assert "size 1: ≥ 500; size 3: ≥ 1,500; size 10: ≥ 5,000; size 30: ≥ 15,000" in section
    assert (
        "### `episode_reward_mean` per size" in section
        and "### `predator/hits_per_agent` per size" in section
    )
    reward = section.split("### `predator/hits_per_agent`")[0]
    # sizes 1, 3, 10 never overlap: P = 1 on both statistics; 30 vs 10 by hand: pairs of seeds (x, y) with
    # 22 + x > 20 + y, ties half, of 25
    for a, b in ((1, 3), (3, 10)):
        assert (
            f"| max_reward | {a} → {b} | 1.00 [1.00, 1.00] (degenerate) | 1.00 [1.00, 1.00] (degenerate) |"
            in reward
        )
    poi = sum((x + 2 > y) + 0.5 * (x + 2 == y) for x in range(5) for y in range(5)) / 25
    line = next(x for x in reward.splitlines() if x.startswith("| max_reward | 10 → 30 |"))
    assert line.split(" | ")[2].startswith(f"{poi:.3f} [")  # the same P on the AUC: half of each value
    assert line.split(" | ")[3].startswith(f"{poi:.3f} [")
    iqm = iqms["max_reward"][30]["final"]
    assert f"| max_reward | 30 | 5 | {iqm} |" in reward
    gate_lines = [x for x in section.splitlines() if x.startswith("| max_reward | predator |")]
    assert len(gate_lines) == 4


def test_the_size_study_preset_sweeps_sizes_and_seeds_on_the_main_studys_settings() -> None:
    from hydra import compose, initialize_config_dir

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base=None):
        study = compose("config", ["experiment=size_study"], return_hydra_config=True)
        main_study = compose("config", ["experiment=cpu_repro"], return_hydra_config=True)
    assert dict(study.hydra.sweeper.params) == {
        "seed": "0,1,2,3,4",
        "selfplay": "max_reward",
        "selfplay.size": "1,3,10,30",
    }
    for key in ("env", "algo", "total_env_steps", "checkpoint_every", "torch_threads", "progress"):
        assert study[key] == main_study[key], key
    assert study.hydra.launcher == main_study.hydra.launcher
