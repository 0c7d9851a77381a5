"""Sweeps through Hydra's launchers, the report on them, cross-play evaluation, multi-process collection."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_sp import sweep as sweeps
from marl_sp.envs import make_env
from marl_sp.envs.tasks import make_task
from marl_sp.evaluate import cross_play, load_policies, play
from marl_sp.evaluate import main as evaluate_main
from marl_sp.report import load_runs, summarize
from marl_sp.report import main as report_main
from marl_sp.run import EXIT_STOPPED, load_checkpoint, read_csv
from marl_sp.train import RunStopped, train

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
    """The report's final value, by hand: the mean over the last 10% of the run's episodes, from the
    per-iteration means (``<metric>_iter``) weighted by the episodes that ended in each iteration."""
    rows = [r for r in csv.DictReader((run_dir / "metrics.csv").open()) if r.get(f"{metric}_iter")]
    values = [float(r[f"{metric}_iter"]) for r in rows]
    episodes = [float(r["episodes_this_iteration"]) for r in rows]
    share, taken, total = 0.1 * sum(episodes), 0.0, 0.0
    for value, count in zip(reversed(values), reversed(episodes), strict=True):
        take = min(count, share - taken)
        if take <= 0:
            break
        total, taken = total + take * value, taken + take
    return total / taken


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


@pytest.mark.slow  # make test at most 90 s; the workers' own test (test_selfplay_workers.py) stays fast
def test_two_collector_workers_train_like_one(make_cfg, tmp_path):
    from conftest import TINY

    row = train(make_cfg(*TINY, "total_env_steps=400", "collector.num_workers=2"), tmp_path)
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert row["env_steps"] == 400 and row["predator/sgd_steps"] > 0
    with pytest.raises(ValueError, match="must divide"):
        train(make_cfg(*TINY, "collector.num_workers=3"), tmp_path / "odd")


# ---------------------------------------------------------------- sweeps and signals

#: three jobs of 8 iterations, two at a time: the third waits for a free worker
SIGNAL_SWEEP = [
    "experiment=smoke",
    "seed=0,1,2",
    "total_env_steps=1600",
    "checkpoint_every=1000",  # no checkpoint before the end but the one a stop writes
    "hydra/launcher=local",
    "torch_threads=1",
]


def run_sweep(sweep_dir: Path, wait: bool = True):
    command = [sys.executable, "-m", "marl_sp.train", "-m", *SIGNAL_SWEEP, f"hydra.sweep.dir={sweep_dir}"]
    env = {**os.environ, "WANDB_MODE": "offline"}
    if wait:
        return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    return subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def job_dir(sweep_dir: Path, seed: int) -> Path | None:
    jobs = [p for p in sweep_dir.glob("*") if f"seed={seed}" in p.name.split(",")]
    return jobs[0] if jobs else None


def done(sweep_dir: Path, seed: int) -> list[int]:
    job = job_dir(sweep_dir, seed)
    header, rows, _ = read_csv(job / "metrics.csv") if job else ([], [], False)
    return [int(float(r[header.index("iteration")])) for r in rows]


def state(sweep_dir: Path, seed: int) -> str:
    return json.loads((job_dir(sweep_dir, seed) / "run.json").read_text())["state"]


def wait_until(proc: subprocess.Popen, condition, timeout: float = 300) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if condition():
            return True
        time.sleep(0.05)
    return False


def stopped_cleanly(sweep_dir: Path, seed: int) -> int:
    """The iteration a job stopped at, after checking that its checkpoint and its log agree."""
    at = load_checkpoint(job_dir(sweep_dir, seed) / "checkpoints" / "last.pt")["iteration"]
    assert (
        state(sweep_dir, seed) == "stopped"
        and 1 <= at < 8
        and done(sweep_dir, seed) == list(range(1, at + 1))
    )
    return at


@pytest.mark.slow
def test_a_signal_to_one_sweep_job_stops_it_alone_and_the_same_sweep_resumes_it(tmp_path):
    sweep_dir = tmp_path / "sweep"
    proc = run_sweep(sweep_dir, wait=False)
    assert wait_until(proc, lambda: len(done(sweep_dir, 0)) >= 2), proc.communicate()[1][-3000:]
    os.kill(json.loads((job_dir(sweep_dir, 0) / ".lock").read_text())["pid"], signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == EXIT_STOPPED, err[-3000:]
    at = stopped_cleanly(sweep_dir, 0)
    for seed in (1, 2):  # its sibling, and the job queued behind them, go on
        assert state(sweep_dir, seed) == "complete" and done(sweep_dir, seed) == list(range(1, 9))
    assert f"{job_dir(sweep_dir, 0).name}: stopped by SIGTERM at iteration {at} of 8" in out
    assert f"{job_dir(sweep_dir, 1).name}: complete: iteration 8 of 8" in out

    again = run_sweep(sweep_dir)
    assert again.returncode == 0, again.stderr[-3000:]
    assert done(sweep_dir, 0) == list(range(1, 9)) and state(sweep_dir, 0) == "complete"
    assert again.stderr.count("complete, skipped") == 2


@pytest.mark.slow
def test_a_signal_to_the_sweep_stops_every_job_cleanly_and_the_same_sweep_finishes_them(tmp_path):
    sweep_dir = tmp_path / "sweep"
    proc = run_sweep(sweep_dir, wait=False)
    assert wait_until(proc, lambda: done(sweep_dir, 0) and done(sweep_dir, 1)), proc.communicate()[1][-3000:]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == EXIT_STOPPED, err[-3000:]
    for seed in (0, 1):
        at = stopped_cleanly(sweep_dir, seed)
        assert (
            f"{job_dir(sweep_dir, seed).name}: stopped by SIGTERM to the sweep at iteration {at} of 8" in out
        )
    assert done(sweep_dir, 2) == [] and "not started: the sweep was stopped" in err

    again = run_sweep(sweep_dir)
    assert again.returncode == 0, again.stderr[-3000:]
    assert all(done(sweep_dir, seed) == list(range(1, 9)) for seed in (0, 1, 2))


@pytest.mark.slow  # make test at most 90 s, like the other signal-to-a-sweep tests
def test_the_sweep_parent_on_a_signal_stops_its_jobs_then_says_what_became_of_each(
    make_cfg, tmp_path, capsys
):
    from conftest import TINY

    sweep_dir = tmp_path / "sweep"
    stop_file = sweeps.stop_file(sweep_dir)
    outcomes = sweeps.SweepOutcomes()
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep_dir)}}})
    outcomes.on_multirun_start(config)
    try:
        os.kill(os.getpid(), signal.SIGTERM)  # to the sweep's parent: it asks every job to stop
        with pytest.raises(RunStopped, match="SIGTERM to the sweep after iteration 1"):
            train(make_cfg(*TINY), sweep_dir / "seed=0", stop_file=stop_file)  # a job (in any process)
    finally:
        with pytest.raises(SystemExit) as ended:
            outcomes.on_multirun_end(config)
    assert ended.value.code == EXIT_STOPPED
    out = capsys.readouterr().out
    assert "seed=0: stopped by SIGTERM to the sweep at iteration 1 of 5" in out
    assert "the same command again resumes the stopped jobs" in out
    outcomes.on_multirun_start(config)  # the same sweep again: its jobs run
    assert not stop_file.exists()
    with pytest.raises(SystemExit):
        outcomes.on_multirun_end(config)


@pytest.mark.parametrize("preset", ["cpu_repro", "size_study", "role_pilot", "paper", "rllib_cpu", "smoke"])
def test_every_job_of_a_preset_sweep_composes_and_passes_the_start_up_checks(preset):
    """Each scheme and setting a preset's sweep runs (its ``hydra.sweeper.params``, every value of each) with
    that preset, composed and checked as its job would be: a preset that only composes with the default
    scheme would fail hours into a study."""
    from hydra import compose, initialize_config_dir

    from marl_sp import CONF_DIR
    from marl_sp.config import check_config
    from marl_sp.schemas import compose as compose_checked
    from marl_sp.schemas import register

    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        params = compose("config", [f"experiment={preset}"], return_hydra_config=True).hydra.sweeper.params
    choices = {k: str(v).split(",") for k, v in (params or {}).items() if k != "seed"}
    jobs = [[]]
    for key, values in choices.items():
        jobs = [[*job, f"{key}={v}"] for job in jobs for v in values]
    for job in jobs:
        cfg = compose_checked("config", [f"experiment={preset}", *job])
        check_config(cfg)
        if preset in ("cpu_repro", "size_study") and cfg.selfplay.name != "none":
            assert cfg.selfplay.reward._target_ == "marl_sp.selfplay.EvaluationReward", job
            assert (cfg.selfplay.reward.episodes, cfg.selfplay.equal_learning) == (16, True), job


def test_the_size_studys_size_10_jobs_are_the_main_studys_max_reward_runs():
    """``make size-study`` copies the main study's max-reward runs in as its size-10 runs and the sweep skips
    them as done: that holds only while the two presets compose to the same configuration for those jobs
    (a run dir continues only the run it holds)."""
    from marl_sp.schemas import compose, register

    register()
    for seed in (0, 4):
        main = compose("config", ["experiment=cpu_repro", f"seed={seed}", "selfplay=max_reward"])
        size = compose(
            "config", ["experiment=size_study", f"seed={seed}", "selfplay=max_reward", "selfplay.size=10"]
        )
        assert OmegaConf.to_container(main, resolve=True) == OmegaConf.to_container(size, resolve=True)
        other = compose(
            "config", ["experiment=size_study", f"seed={seed}", "selfplay=max_reward", "selfplay.size=3"]
        )
        assert OmegaConf.to_container(other, resolve=True) != OmegaConf.to_container(main, resolve=True)
