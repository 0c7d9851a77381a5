"""The gate-accuracy benchmark's stream model (benchmarks/bench_gate_accuracy.py), on made-up snapshots whose
truth is known: a long window decides late, a candidate's own batch or evaluation decides at once."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

spec = importlib.util.spec_from_file_location(
    "bench_gate_accuracy", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_gate_accuracy.py"
)
bench = sys.modules.setdefault(spec.name, importlib.util.module_from_spec(spec))  # dataclasses look it up
spec.loader.exec_module(bench)


def snapshot(iteration: int, level: float, spread: float, rng: np.random.Generator) -> object:
    """A snapshot whose episodes' segments average ``level`` (its hits and reward, per segment)."""
    segments = level + spread * rng.standard_normal((64, bench.SEGMENTS))
    return bench.Evaluated(iteration, hits=4 * level, reward=4 * level, segments=segments)


def test_a_window_decides_late_and_surely_a_candidates_own_score_at_once_and_noisily() -> None:
    """Two snapshots 20% apart, each episode's return with a 25% spread. Its own batch and its evaluation
    judge the candidate at once, the batch often wrongly; a window of episodes first holds mostly the
    member's, then settles on the right answer with more of them than a batch or 8 episodes hold."""
    rng = np.random.default_rng(0)
    snapshots = [snapshot(10, 1.0, 0.5, rng), snapshot(20, 1.2, 0.5, rng)]
    assert bench.pairs_of(snapshots, bench.GAPS["20%"], limit=4) == [(0, 1)]
    assert bench.pairs_of(snapshots, bench.GAPS["5%"], limit=4) == []
    rewards = {
        "batch": ("batch", 1),
        "smoothed": ("smoothed", 100),
        "window": ("window", 12),
        "evaluation": ("evaluation", 8),
    }
    got = bench.accuracy(snapshots, [(0, 1)], rewards, streams=400, seed=0, truth="hits")
    after = {name: entry["after_switch"] for name, entry in got.items()}
    assert bench.lag(after["batch"]) == 1 and bench.lag(after["evaluation"]) == 1
    assert bench.lag(after["smoothed"]) > 2 and bench.lag(after["window"]) > 2
    assert after["smoothed"][-1] > 0.98 and after["window"][-1] > 0.95
    assert 0.6 < after["batch"][-1] < 0.9 and after["batch"][-1] < after["evaluation"][-1] < 0.99
    # in the run's stream the candidate is judged at the iteration it first plays: by its own episodes only
    # in its evaluation
    assert got["evaluation"]["stream"] > 0.85 > 0.7 > got["smoothed"]["stream"]


def test_an_episode_across_the_switch_is_part_member_part_candidate() -> None:
    """Segments worth 0 under the member and 1 under the candidate: the window of the last 2 episodes
    reads k of 4 segments of the candidate's play k iterations after the switch."""
    pools = np.stack([np.zeros((4, bench.SEGMENTS)), np.ones((4, bench.SEGMENTS))])
    owner = np.r_[np.zeros(5, dtype=int), np.ones(6, dtype=int)]
    scores = bench.scores_along(pools, owner, "smoothed", 2, 3, np.random.default_rng(0))
    assert scores[0, 4:].tolist() == [0, 1, 2, 3, 4, 4, 4]
    batch = bench.scores_along(pools, owner, "batch", 1, 3, np.random.default_rng(0))
    assert batch[0].tolist() == [0] * 5 + [4] * 6
