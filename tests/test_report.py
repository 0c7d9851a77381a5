"""marl_sp.report on fake Hydra sweeps: files written, and summary numbers recomputed here by hand."""

from __future__ import annotations

import csv
import json
import re
import statistics
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from marl_sp.report import default_thresholds, load_runs, main, summarize

ITERATIONS = 20
EMPTY_FIRST = 2  # no episode has finished in the first iterations: empty cells
PREDATOR = ("predator/hits", "predator/attacks", "predator/hit_rate", "predator/team_return")


def reward(scheme: str, seed: int, i: int) -> float:
    if scheme == "max_reward" and seed == 1:  # rises to -600 at iteration 10, then falls to -1100: collapse
        return -1000.0 + 40 * i if i <= 10 else -600.0 - 50 * (i - 10)
    slope = 30 if scheme == "max_reward" else 20
    return -1000.0 + slope * i + 30 * seed


def metric_rows(scheme: str, seed: int, predator: bool) -> list[dict[str, object]]:
    rows = []
    for i in range(1, ITERATIONS + 1):
        row: dict[str, object] = {"iteration": i, "env_steps": 1000 * i, "wall_s": 0.5 * i}
        if i <= EMPTY_FIRST:
            row |= {"episode_reward_mean": ""} | ({k: "" for k in PREDATOR} if predator else {})
        else:
            r = reward(scheme, seed, i)
            hits = 5 * (r + 1100)
            attacks = 3 * hits + 100
            row["episode_reward_mean"] = r
            if predator:
                row |= {"predator/hits": hits, "predator/attacks": attacks}
                row |= {"predator/hit_rate": hits / attacks, "predator/team_return": hits - 0.2 * attacks}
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
    """The summary numbers of one scheme, from its metrics.csv files, in plain Python."""
    finals, bests, drops, steps, collapsed = [], [], [], [], 0
    for path in sorted(sweep.rglob(f"selfplay={scheme},seed=*/metrics.csv")):
        with path.open(newline="") as f:
            pairs = [(int(r["env_steps"]), float(r[metric])) for r in csv.DictReader(f) if r[metric] != ""]
        values = [v for _, v in pairs]
        finals.append(values[-1])
        bests.append(max(values))
        drops.append(max(max(values[: t + 1]) - values[t] for t in range(len(values))))
        steps += [next(s for s, v in pairs if v >= threshold)] if max(values) >= threshold else []
        best = max(values)
        collapsed += values[-1] < best - 0.5 * (best - values[0]) and best - values[-1] > 0.1 * abs(best)
    return {
        "seeds": len(finals),
        "final_mean": statistics.mean(finals),
        "final_std": statistics.pstdev(finals),
        "best_mean": statistics.mean(bests),
        "best_std": statistics.pstdev(bests),
        "max_drop_mean": statistics.mean(drops),
        "max_drop_std": statistics.pstdev(drops),
        "reached": len(steps),
        "steps_to_threshold_mean": statistics.mean(steps) if steps else float("nan"),
        "collapsed": collapsed,
    }


def test_report_files_and_numbers(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    written = main([str(sweep), "--out", str(out), "--threshold-hits", "1500"])

    printed = capsys.readouterr().out.splitlines()
    for name in ("fig2.png", "fig3.png", "summary.md", "summary.csv"):
        assert (out / name).stat().st_size > 0
        assert out / name in written and str(out / name) in printed
    assert not (out / "menagerie_size.png").exists()
    md = (out / "summary.md").read_text()
    for text in ("ddof=0", "0.5 (best − first value)", "threshold ≥ -700", "env: adversarial_pursuit"):
        assert text in md
    with (out / "summary.csv").open(newline="") as f:
        hits_rows = [r for r in csv.DictReader(f) if r["metric"] == "predator/hits"]
    assert [float(r["threshold"]) for r in hits_rows] == [1500.0, 1500.0]

    runs = load_runs(sweep)
    assert len(runs) == 4 and [r.label for r in runs] == ["naive", "naive", "max_reward", "max_reward"]
    thresholds = default_thresholds(runs) | {"predator/hits": 1500.0}
    rows = {(r["label"], r["metric"]): r for r in summarize(runs, thresholds)}
    assert len(rows) == 2 * 4
    for scheme in ("naive", "max_reward"):
        for metric, threshold in thresholds.items():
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

    main([str(sweep)])

    assert (sweep / "report" / "menagerie_size.png").stat().st_size > 0
    rows = summarize(load_runs(sweep))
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

    main([str(tmp_path)])
    err = capsys.readouterr().err
    assert f"warning: {crashed}: crashed at iteration 3 of 20: FloatingPointError: nan" in err
    assert f"warning: {never}: crashed before its first iteration" in err
    assert f"warning: {killed}: killed at iteration 8 of 30" in err
    assert f"warning: {torn}: metrics.csv has torn lines" in err
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "- runs: 2 in 1 groups" in summary
    assert f"- left out: `{killed}`: killed at iteration 8 of 30" in summary

    main([str(tmp_path), "--include-incomplete"])  # killed and torn runs join; crashed ones never do
    assert "- runs: 4 in 1 groups" in (tmp_path / "report" / "summary.md").read_text()
    runs = {r.path.name: r for r in load_runs(tmp_path, include_incomplete=True)}
    assert len(runs["torn"].env_steps) == ITERATIONS, "a torn metrics.csv is read up to its last whole row"
