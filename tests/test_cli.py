"""The console entry points run from any folder and find the config tree."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


@pytest.mark.parametrize(
    "script, expected",
    [
        # in the slow set (make test at most 90 s): each is a fresh interpreter; the fast set runs
        # marl-sp-train --help outside the repository in the test below
        pytest.param("marl-sp-train", "selfplay: max_reward, naive, none", marks=pytest.mark.slow),
        pytest.param("marl-sp-rollout", "== Configuration groups ==", marks=pytest.mark.slow),
        pytest.param("marl-sp-report", "--threshold-hits", marks=pytest.mark.slow),
        pytest.param("marl-sp-evaluate", "--no-references", marks=pytest.mark.slow),
    ],
)
def test_entry_points_run_outside_the_repository(tmp_path, script, expected):
    result = subprocess.run(
        [str(BIN / script), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert expected in result.stdout


def test_train_help_lists_every_config_group_with_its_choices(tmp_path):
    # the console script, run outside the repository: it finds the config tree from anywhere
    result = subprocess.run(
        [str(BIN / "marl-sp-train"), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    groups = dict(line.split(": ", 1) for line in result.stdout.splitlines() if ": " in line)
    expected = {
        "algo": "ppo_fast, ppo_mpe, ppo_mpe_spread, ppo_rllib",
        "env": "adversarial_pursuit, adversarial_pursuit_pettingzoo, battle",
        "model": "cnn, cnn_padded, mlp",
        "selfplay": "max_reward, naive, none",
        "selfplay/gate": "fifo, max_reward, reward_margin",
        "selfplay/sampler": "delta_uniform, latest, latest_ratio, pfsp, uniform",
        "selfplay/role": "opponents, restart, teammates",
        "selfplay/reward": "batch, evaluation, smoothed, window",
        "logger": "csv, wandb",
        "experiment": "cpu_repro, default, paper",
    }
    for group, choices in expected.items():
        assert groups.get(group, "").startswith(choices), (group, groups.get(group))
    assert not any("_schema" in line for line in result.stdout.splitlines()), "schemas are no choices"
