"""Decision noise of each gate reward (``selfplay.reward``): how often the max-reward gate's decision flips
when the same candidate is scored again.

A fixed candidate (greedy predators against uniformly random prey: nothing learns, so every difference
between two scorings is noise) plays staggered worlds in ``ppo_fast``'s layout. From that stream:

- ``batch``: the reward of one batch (``SelfPlay.own_reward``), each batch a scoring;
- ``smoothed``: the mean over ``metrics_smoothing_episodes`` episodes, scorings drawn by resampling the
  episodes played (with replacement);
- ``evaluation``: the mean over ``episodes`` episodes, likewise (a new seed per scoring; with one fixed
  seed, as the gate runs it, the same candidate always scores the same, and the noise moves to the
  comparison between candidates).

The gate compares the score with the menagerie's lowest member, here ``gap`` (a share of the candidate's
mean reward) below it: the size of the differences the gate decides on once learning levels off. The flip
rate is ``decision_flips`` over the scorings: the chance that two scorings of the same candidate disagree.

    .venv/bin/python benchmarks/bench_gate_noise.py [--batches 32] [--map-size 45] [--gap 0.035]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector

from marl_sp.envs import make_env
from marl_sp.envs.stats import EpisodeStats
from marl_sp.envs.tasks import GreedyPredator, make_task
from marl_sp.scripted import UniformRandomPolicy
from marl_sp.selfplay.rewards import decision_flips

GROUP = "predator"


def play_fixed_candidate(batches: int, map_size: int, worlds: int, steps: int, max_cycles: int, seed: int):
    """(per-batch rewards, per-episode rewards) of the fixed candidate, as the gate's variants read them."""
    torch.manual_seed(seed)
    env = make_env(
        "adversarial_pursuit",
        num_envs=worlds,
        map_size=map_size,
        max_cycles=max_cycles,
        stagger=True,
        seed=seed,
    )
    policy = TensorDictSequential(GreedyPredator.for_env(env), UniformRandomPolicy.for_env(env, "prey"))
    stats = EpisodeStats.for_env(env, make_task({"name": "adversarial_pursuit"}))
    collector = Collector(
        env,
        policy,
        frames_per_batch=worlds * steps,
        total_frames=worlds * steps * batches,
        auto_register_policy_transforms=False,
    )
    batch_rewards, episode_rewards = [], []
    for batch in collector:
        reward = batch.get(("next", GROUP, "reward")).double()
        batch_rewards.append(float(reward.mean()) * max_cycles)  # per agent step x episode length
        episode_rewards += [r[f"{GROUP}/reward_per_agent"] for r in stats.update(batch)]
    collector.shutdown()
    return np.array(batch_rewards), np.array(episode_rewards)


def flip_rates(
    batch_rewards: np.ndarray,
    episode_rewards: np.ndarray,
    *,
    smoothing_episodes: int = 100,
    evaluation_episodes: int = 8,
    gap: float = 0.035,
    scorings: int = 2000,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Per variant: the scorings' mean and std, and the flip rate against a member ``gap`` below."""
    rng = np.random.default_rng(seed)
    mean = float(episode_rewards.mean())
    threshold = mean - gap * abs(mean)

    def resampled(n: int) -> np.ndarray:
        return rng.choice(episode_rewards, size=(scorings, n), replace=True).mean(1)

    scores = {
        "batch": batch_rewards,
        "smoothed": resampled(smoothing_episodes),
        "evaluation": resampled(evaluation_episodes),
    }
    return {
        name: {
            "mean": float(s.mean()),
            "std": float(s.std(ddof=1)),
            "flip_rate": decision_flips(list(s > threshold)),
        }
        for name, s in scores.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=32)
    parser.add_argument("--map-size", type=int, default=45)
    parser.add_argument("--worlds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=125, help="steps per world per batch")
    parser.add_argument("--max-cycles", type=int, default=500)
    parser.add_argument("--gap", type=float, default=0.035)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start = time.perf_counter()
    batch_rewards, episode_rewards = play_fixed_candidate(
        args.batches, args.map_size, args.worlds, args.steps, args.max_cycles, args.seed
    )
    rates = flip_rates(batch_rewards, episode_rewards, gap=args.gap, seed=args.seed)
    print(
        f"map {args.map_size}, {args.worlds} worlds x {args.steps} steps, {len(batch_rewards)} batches, "
        f"{len(episode_rewards)} whole episodes, gap {args.gap:.1%} ({time.perf_counter() - start:.0f} s)"
    )
    print("| selfplay.reward | score mean | score std | decision flips |\n|---|---:|---:|---:|")
    for name, r in rates.items():
        print(f"| {name} | {r['mean']:.2f} | {r['std']:.2f} | {r['flip_rate']:.2f} |")


if __name__ == "__main__":
    main()
