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
        ("marl-sp-train", "selfplay: max_reward, naive, none"),
        ("marl-sp-rollout", "== Configuration groups =="),
        ("marl-sp-report", "--threshold-hits"),
        ("marl-sp-evaluate", "--no-references"),
    ],
)
def test_entry_points_run_outside_the_repository(tmp_path, script, expected):
    result = subprocess.run(
        [str(BIN / script), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert expected in result.stdout
