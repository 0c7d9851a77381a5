"""Sweeps through Hydra's launchers, the report on them, cross-play evaluation, multi-process collection."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_sp.envs import make_env
from marl_sp.envs.tasks import make_task
from marl_sp.evaluate import cross_play, load_policies, play
from marl_sp.evaluate import main as evaluate_main
from marl_sp.report import load_runs, summarize
from marl_sp.report import main as report_main

ROOT = Path(__file__).resolve().parents[1]


def sweep(tmp_path: Path, launcher: str) -> Path:
    out = tmp_path / launcher
    command = [
        sys.executable,
        "-m",
        "marl_sp.train",
        "-m",
        "experiment=smoke",
        "selfplay=none,max_reward",
        "seed=0,1",
        f"hydra/launcher={launcher}",
        "torch_threads=1",
        f"hydra.sweep.dir={out}",
    ]
    env = {**os.environ, "WANDB_MODE": "offline", "RAY_USAGE_STATS_ENABLED": "0"}
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def final_values(run_dir: Path, metric: str) -> float:
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    return [float(r[metric]) for r in rows if r.get(metric)][-1]


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["local", "submitit_local", "ray"])
def test_a_2x2_sweep_runs_through_the_launcher_and_reports(tmp_path, launcher):
    sweep_dir = sweep(tmp_path, launcher)
    jobs = sorted(p for p in sweep_dir.iterdir() if (p / "metrics.csv").exists())
    assert len(jobs) == 4
    written = report_main([str(sweep_dir), "--reps", "50"])
    for name in (
        "fig2.png",
        "fig3.png",
        "profiles.png",
        "gate.png",
        "summary.md",
        "comparisons.csv",
        "gate.csv",
    ):
        assert (sweep_dir / "report" / name).stat().st_size > 0
    assert sweep_dir / "report" / "fig2.png" in written
    rows = {(r["label"], r["metric"]): r for r in summarize(load_runs(sweep_dir), reps=50)}
    for scheme, label in (("none", "baseline (none)"), ("max_reward", "max_reward")):
        runs = [j for j in jobs if f"selfplay={scheme}" in j.name]
        for metric in ("episode_reward_mean", "predator/hits"):
            finals = [final_values(j, metric) for j in runs]
            row = rows[label, metric]
            assert row["seeds"] == 2
            assert row["final_mean"] == pytest.approx(np.mean(finals))
            assert row["final_std"] == pytest.approx(np.std(finals, ddof=1))
            assert row["iqm_ci_low"] <= row["iqm"] <= row["iqm_ci_high"]


@pytest.mark.slow
def test_cross_play_diagonal_equals_each_runs_own_match(tmp_path):
    runs = []
    for seed in (0, 1):
        run_dir = tmp_path / f"run{seed}"
        command = [
            sys.executable,
            "-m",
            "marl_sp.train",
            "experiment=smoke",
            f"seed={seed}",
            f"hydra.run.dir={run_dir}",
        ]
        result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-3000:]
        runs.append(run_dir)
    env = make_env("adversarial_pursuit", num_envs=2, seed=7, map_size=20, max_cycles=100)
    policies = [load_policies(r, env) for r in runs]
    predators = {f"run{i}": p["predator"] for i, p in enumerate(policies)}
    prey = {f"run{i}": p["prey"] for i, p in enumerate(policies)}
    task = make_task({"name": "adversarial_pursuit"})
    setup = task.crossplay(env)
    matrix = {
        (r["predators"], r["prey"]): r
        for r in cross_play(env, predators, prey, task=task, setup=setup, episodes_per_world=1, seed=7)
    }
    for i, own in enumerate(policies):
        torch.manual_seed(7)
        env.set_seed(7)
        records = play(env, own, task)
        assert matrix[f"run{i}", f"run{i}"]["per_episode_hits"] == [r["predator/hits"] for r in records]
        assert matrix[f"run{i}", f"run{i}"]["hits_mean"] == pytest.approx(
            np.mean([r["predator/hits"] for r in records])
        )
    # the whole CLI: matrix, ratings, heatmap and a rendered episode
    written = evaluate_main(
        [
            str(tmp_path),
            "--episodes",
            "1",
            "--worlds",
            "2",
            "--out",
            str(tmp_path / "eval"),
            "--gif",
            str(runs[0]),
        ]
    )
    names = {p.name for p in written}
    assert names == {
        "crossplay.csv",
        "crossplay_groups.csv",
        "ratings.csv",
        "crossplay.md",
        "crossplay.png",
        "episode.gif",
    }
    table = list(csv.DictReader((tmp_path / "eval" / "crossplay.csv").open()))
    assert len(table) == 4 * 3  # (2 runs + greedy + random predators) x (2 runs + random prey)
    greedy = [float(r["hits_mean"]) for r in table if r["predators"] == "greedy (scripted)"]
    rand = [float(r["hits_mean"]) for r in table if r["predators"] == "random"]
    assert min(greedy) > max(rand), "the scripted greedy predator must out-hit random play"


def test_two_collector_workers_train_like_one(make_cfg, tmp_path):
    from conftest import TINY

    from marl_sp.train import train

    row = train(make_cfg(*TINY, "total_env_steps=600", "collector.num_workers=2"), tmp_path)
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert row["env_steps"] == 600 and row["predator/sgd_steps"] > 0
    with pytest.raises(ValueError, match="must divide"):
        train(make_cfg(*TINY, "collector.num_workers=3"), tmp_path / "odd")
