"""Accuracy of each gate reward (``selfplay.reward``): how often the max-reward gate decides right between two
real snapshots of one run, and how many iterations its decision lags a change in quality.

1. **Snapshots.** The menagerie of one training run (``--run``; a naive run whose ``selfplay.size`` is at
   least its number of iterations keeps every candidate): one predator snapshot per iteration.
2. **Truth.** Each snapshot's predators (the whole group) against the run's final prey,
   ``--truth-episodes`` seeded episodes (the same seeds for every snapshot): its mean hits per episode, the
   quality the study ranks.
   A second, independent set of ``--pool-episodes`` seeded episodes per snapshot is what the gate rewards
   are drawn from, each episode kept as its predators' reward per agent in ``SEGMENT``-step segments (the
   part of an episode one iteration's batch holds).
3. **Pairs.** Snapshots whose truths differ by about 5% and by about 20% (``GAPS``), at most ``--pairs`` of
   each, from the later half of the run first (where learning levels off and the gate's decisions matter).
4. **Training-like streams.** As ``ppo_fast`` collects on map 45 (8 worlds x 125 steps an iteration,
   500-step episodes, staggered: 2 episodes end an iteration, each spanning 4 iterations, each of its
   segments played by the policy of the iteration it fell in), one stream of episodes and batches per
   draw (``--streams``), drawn from the snapshots' pools, feeds every score, so that two windows share the
   episodes they both hold, as in training. Two streams:
   - *the run's own*: iteration t is played by the snapshot of t (or the last one evaluated before it); the
     gate judges the later snapshot of a pair, at its iteration, against the earlier one's score at its own;
   - *a switch*: member A plays until every window holds only its episodes and is scored, then candidate B
     plays, and at each iteration k after the switch the gate compares B's score with A's (both ways round:
     A then B, and B then A).
5. **What it reports**, per gate reward and gap: P(correct decision) in the run's stream; after a switch,
   P(correct) at k = 1, once settled (k past every window), and the lag: iterations until P(correct) has
   come 90% of the way from a coin flip to its settled value. "Correct" is the better snapshot in hits; the
   last column judges by the truth episodes' reward per agent instead, the quantity every gate reward
   estimates (the two part where more attacks bring more hits but cost more than they bring).

The rewards: ``batch`` (the candidate's own batch), ``smoothed`` over the run's window of
``metrics_smoothing_episodes`` episodes, ``window`` over the episodes of the last ``--window-iterations``
iterations (RLlib's 100 episodes at 8 episodes an iteration: the paper's 12.5), and ``evaluation`` with N
seeded episodes of the candidate (the same seeds for A and B, as the gate plays them).

    .venv/bin/python benchmarks/bench_gate_accuracy.py --run outputs/gate_accuracy/source [--out DIR]
    .venv/bin/python benchmarks/bench_gate_accuracy.py --train   # trains the source run first (resumable)
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from marl_sp.building import build
from marl_sp.envs.stats import EpisodeStats
from marl_sp.envs.tasks import HITS, make_task
from marl_sp.evaluate import load_policies
from marl_sp.run import RunDir, read_tensors

GROUP = "predator"
SEGMENT = 125  # steps per world per iteration (ppo_fast: 1,000 env steps in 8 worlds)
WORLDS = 8
EPISODE = 500  # map 45's max_cycles
SEGMENTS = EPISODE // SEGMENT  # iterations an episode spans
EPISODES_PER_ITERATION = WORLDS * SEGMENT // EPISODE  # 2
GAPS = {"5%": (0.03, 0.07), "20%": (0.15, 0.25)}  # relative differences in truth that make a pair
SOURCE = (
    "env.map_size=45 algo=ppo_fast selfplay=naive selfplay.size=100 total_env_steps=100000 torch_threads=1 "
    "seed=0 progress=false checkpoint_every=10"
)
HORIZON = 80  # iterations after a switch that the stream is followed for


@dataclass
class Evaluated:
    """One snapshot's evaluation: truth (mean hits) and its pool of episodes, as segment rewards."""

    iteration: int
    hits: float
    reward: float  # the truth episodes' mean reward per agent: what every gate reward estimates
    segments: np.ndarray  # [pool episodes, SEGMENTS]: predators' reward per agent in each segment


@torch.no_grad()
def play_segments(env, policies: dict, task, seed: int, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(hits per episode, predators' reward per agent per segment [episodes, SEGMENTS]) of ``episodes``
    seeded episodes, ``WORLDS`` at a time from a common reset."""
    from tensordict.nn import TensorDictSequential
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    policy = TensorDictSequential(*[policies[g] for g in env.group_map])
    stats = EpisodeStats.for_env(env, task)
    torch.manual_seed(seed)
    env.set_seed(seed)
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(EPISODE * math.ceil(episodes / WORLDS), policy, break_when_any_done=False)
    hits = [r[f"{GROUP}/{HITS}"] for r in stats.update(rollout)]
    reward = rollout.get(("next", GROUP, "reward")).squeeze(-1).double().mean(-1)  # [worlds, T] per agent
    per_segment = reward.reshape(WORLDS, -1, SEGMENTS, SEGMENT).sum(-1).reshape(-1, SEGMENTS)
    return np.array(hits[:episodes]), per_segment[:episodes].numpy()


def evaluate_snapshots(run: Path, every: int, truth_episodes: int, pool_episodes: int, cache: Path) -> dict:
    """Each kept snapshot (one in ``every``) evaluated against the run's final prey; cached as JSON."""
    done = json.loads(cache.read_text()) if cache.exists() else {}
    saved = RunDir(run).load_checkpoint()
    cfg = saved["config"]
    if cfg["env"].get("max_cycles") != EPISODE:
        raise ValueError(
            f"{run}: env.max_cycles={cfg['env'].get('max_cycles')}; the stream model needs {EPISODE}"
        )
    env = build(OmegaConf.create(cfg["env"]), num_envs=WORLDS, stagger=False, seed=0)
    policies = load_policies(run, env)
    task = make_task(cfg["env"])
    folders = sorted((RunDir(run).path / "menagerie" / GROUP).glob("snapshot_*"))
    log = [json.loads(line) for line in RunDir(run).menagerie_log.read_text().splitlines()]
    iteration_of = {e["id"]: e["iteration"] for e in log if e.get("event") == "admit"}
    snapshot_actor = policies[GROUP]
    for folder in folders[::every]:
        key = folder.name
        if key in done:
            continue
        start = time.perf_counter()
        read_tensors(folder).to_module(snapshot_actor)
        hits, truth = play_segments(env, policies, task, seed=10_000, episodes=truth_episodes)
        _, segments = play_segments(env, policies, task, seed=20_000, episodes=pool_episodes)
        snapshot_id = int(key.split("_")[1])
        done[key] = {
            "iteration": iteration_of.get(snapshot_id, snapshot_id),
            "hits": float(hits.mean()),
            "hits_se": float(hits.std(ddof=1) / math.sqrt(len(hits))),
            "reward": float(truth.sum(1).mean()),
            "segments": segments.tolist(),
        }
        cache.write_text(json.dumps(done))
        print(f"{key}: hits {hits.mean():.0f} ({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return done


def pairs_of(snapshots: list[Evaluated], gap: tuple[float, float], limit: int) -> list[tuple[int, int]]:
    """Up to ``limit`` pairs (i, j), i before j, whose truths differ by a share within ``gap`` of the
    better one, later snapshots first, each snapshot in one pair at most."""
    candidates = []
    for i in range(len(snapshots)):
        for j in range(i + 1, len(snapshots)):
            a, b = snapshots[i].hits, snapshots[j].hits
            share = abs(a - b) / max(a, b)
            if gap[0] <= share <= gap[1]:
                candidates.append((-(i + j), i, j))
    chosen, used = [], set()
    for _, i, j in sorted(candidates):
        if i not in used and j not in used:
            chosen.append((i, j))
            used |= {i, j}
        if len(chosen) == limit:
            break
    return chosen


def scores_along(
    pools: np.ndarray, owner: np.ndarray, reward: str, n: int, streams: int, rng: np.random.Generator
) -> np.ndarray:
    """A gate reward's score at every iteration of ``streams`` streams [streams, iterations], where the
    policy playing at iteration t is ``pools[owner[t]]`` (pools: [snapshots, episodes, SEGMENTS]).

    ``batch``: one segment per world of the policy at t, scaled to an episode; ``smoothed``: the last ``n``
    episodes; ``window``: the episodes that ended in the last ``n`` iterations; ``evaluation``: ``n``
    episodes of the policy at t, the same pool episodes all along a stream (the gate's seeds are fixed).
    Episodes end ``EPISODES_PER_ITERATION`` an iteration, each of its segments played by the policy of the
    iteration it fell in; every score of a stream reads the one stream of episodes, as in training."""
    steps, (_, episodes, segments) = len(owner), pools.shape
    if reward == "evaluation":
        picks = np.argsort(rng.random((streams, episodes)), axis=1)[:, :n]  # [streams, n]
        returns = pools.sum(-1)[owner]  # [iterations, episodes]
        return returns[:, picks].mean(-1).T
    if reward == "batch":
        shape = (streams, steps, WORLDS)
        drawn = pools[
            owner[None, :, None], rng.integers(episodes, size=shape), rng.integers(segments, size=shape)
        ]
        return segments * drawn.mean(-1)
    # segment s of an episode ending at iteration t was played at iteration t - (segments - 1) + s
    played_at = np.clip(np.arange(steps)[:, None] - (segments - 1) + np.arange(segments), 0, steps - 1)
    picked = rng.integers(episodes, size=(streams, steps, EPISODES_PER_ITERATION, segments))
    ended = pools[owner[played_at][None, :, None, :], picked, np.arange(segments)].sum(-1)
    span = math.ceil(n / EPISODES_PER_ITERATION) if reward == "smoothed" else n  # iterations in the window
    total = np.concatenate([np.zeros((streams, 1)), np.cumsum(ended.sum(-1), axis=1)], axis=1)
    at = np.arange(steps)
    counted = np.minimum(at + 1, span)
    return (total[:, at + 1] - total[:, at + 1 - counted]) / (counted * EPISODES_PER_ITERATION)


def switch_accuracy(
    member: Evaluated, candidate: Evaluated, kind: str, n: int, streams: int, rng, truth: str
):
    """P(correct) at each of the ``HORIZON`` iterations after the member, having played until every window
    held only its episodes (and been scored), hands over to the candidate."""
    before = 64  # iterations of the member first: more than any window
    owner = np.r_[np.zeros(before + 1, dtype=int), np.ones(HORIZON, dtype=int)]
    scores = scores_along(np.stack([member.segments, candidate.segments]), owner, kind, n, streams, rng)
    admit = scores[:, before + 1 :] > scores[:, [before]]
    return (admit == (getattr(candidate, truth) > getattr(member, truth))).mean(0)


def stream_accuracy(snapshots: list[Evaluated], pairs, kind: str, n: int, streams: int, rng, truth: str):
    """P(correct) of the gate deciding on the later snapshot of each pair against the earlier one, both scored
    in one stream through the run's own sequence of snapshots (an iteration without an evaluated snapshot
    plays the last one evaluated before it)."""
    iterations = np.array([s.iteration for s in snapshots])
    owner = np.searchsorted(iterations, np.arange(iterations[-1] + 1), side="right") - 1
    owner = np.maximum(owner, 0)
    pools = np.stack([s.segments for s in snapshots])
    scores = scores_along(pools, owner, kind, n, streams, rng)
    correct = []
    for i, j in pairs:
        a, b = snapshots[i], snapshots[j]
        admit = scores[:, b.iteration] > scores[:, a.iteration]
        correct.append((admit == (getattr(b, truth) > getattr(a, truth))).mean())
    return float(np.mean(correct)) if correct else math.nan


def accuracy(snapshots: list[Evaluated], pairs, rewards: dict, streams: int, seed: int, truth: str) -> dict:
    """Per reward: P(correct) in the run's stream, and at each iteration after a switch (over the pairs
    and both directions), the better snapshot being the one of more ``truth`` (``hits``, or ``reward``:
    the quantity every gate reward estimates)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (kind, n) in rewards.items():
        after = [
            switch_accuracy(a, b, kind, n, streams, rng, truth)
            for i, j in pairs
            for a, b in ((snapshots[i], snapshots[j]), (snapshots[j], snapshots[i]))
        ]
        out[name] = {
            "stream": stream_accuracy(snapshots, pairs, kind, n, streams, rng, truth),
            "after_switch": np.mean(after, axis=0) if after else np.full(HORIZON, math.nan),
        }
    return out


def lag(p: np.ndarray) -> int | None:
    """Iterations after a switch until the decision has come 90% of the way from a coin flip to its
    settled accuracy (None if it never settles above a coin flip)."""
    settled = p[-1]
    if not settled > 0.5:
        return None
    return int(np.nonzero(p >= 0.5 + 0.9 * (settled - 0.5))[0][0]) + 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=Path("outputs/gate_accuracy/source"))
    parser.add_argument("--train", action="store_true", help=f"train the source run first: {SOURCE}")
    parser.add_argument("--every", type=int, default=3, help="evaluate one snapshot in this many")
    parser.add_argument("--truth-episodes", type=int, default=32)
    parser.add_argument("--pool-episodes", type=int, default=32)
    parser.add_argument("--pairs", type=int, default=4, help="pairs per gap")
    parser.add_argument("--streams", type=int, default=4000)
    parser.add_argument("--smoothing-episodes", type=int, default=100, help="the run's window")
    parser.add_argument("--window-iterations", type=int, default=12)
    parser.add_argument("--evaluation-episodes", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--out", type=Path, default=None, help="default: <run>/gate_accuracy")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.train:
        command = [sys.executable, "-m", "marl_sp.train", *SOURCE.split(), f"hydra.run.dir={args.run}"]
        subprocess.run(command, check=False)  # exit 0, or "complete, skipped" when it already is
    out = args.out or args.run / "gate_accuracy"
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    raw = evaluate_snapshots(
        args.run, args.every, args.truth_episodes, args.pool_episodes, out / "snapshots.json"
    )
    snapshots = sorted(
        (Evaluated(v["iteration"], v["hits"], v["reward"], np.array(v["segments"])) for v in raw.values()),
        key=lambda s: s.iteration,
    )
    rewards = {
        "batch": ("batch", 1),
        f"smoothed ({args.smoothing_episodes} episodes)": ("smoothed", args.smoothing_episodes),
        f"window ({args.window_iterations} iterations)": ("window", args.window_iterations),
        **{f"evaluation ({n} episodes)": ("evaluation", n) for n in args.evaluation_episodes},
    }
    table = {}
    for gap, bounds in GAPS.items():
        pairs = pairs_of(snapshots, bounds, args.pairs)
        table[gap] = {
            "pairs": [(snapshots[i].iteration, snapshots[j].iteration) for i, j in pairs],
            "accuracy": accuracy(snapshots, pairs, rewards, args.streams, args.seed, "hits"),
            "on_reward": accuracy(snapshots, pairs, rewards, args.streams, args.seed, "reward"),
        }
    print(
        f"{len(snapshots)} snapshots of {args.run} evaluated ({args.truth_episodes} truth and "
        f"{args.pool_episodes} pool episodes each); {args.streams} streams per pair and direction; "
        f"{time.perf_counter() - start:.0f} s"
    )
    for gap, entry in table.items():
        print(f"pairs at {gap}: {entry['pairs']}")
    lines = [
        "| `selfplay.reward` | gap in hits | pairs | P(correct), the run's stream | after a switch: next "
        "decision | settled | lag (iterations) | P(correct) on reward: stream / settled |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in rewards:
        for gap, entry in table.items():
            p, q = entry["accuracy"][name], entry["on_reward"][name]
            after = p["after_switch"]
            lines.append(
                f"| {name} | {gap} | {len(entry['pairs'])} | {p['stream']:.2f} | {after[0]:.2f} "
                f"| {after[-1]:.2f} | {lag(after) or 'never'} "
                f"| {q['stream']:.2f} / {q['after_switch'][-1]:.2f} |"
            )
    print("\n".join(lines))
    result = {
        gap: {
            "pairs": e["pairs"],
            **{
                key: {
                    k: {"stream": v["stream"], "after_switch": v["after_switch"].tolist()}
                    for k, v in e[key].items()
                }
                for key in ("accuracy", "on_reward")
            },
        }
        for gap, e in table.items()
    }
    (out / "accuracy.json").write_text(json.dumps(result, indent=1))
    (out / "accuracy.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
