"""The PettingZoo backend's speed on MPE simple_tag (4 agents): training, and where the time goes.

    python benchmarks/bench_pettingzoo.py [--iterations 6] [--seconds 3] [--out FILE.json]

(1) env steps/s of the real ``train`` loop (``env=simple_tag``, its ``ppo_mpe`` preset), split into
    collection and learning; (2) env steps/s of each layer with random actions: the PettingZoo parallel API
    alone, one stock ``PettingZooWrapper``, and the ``PettingZooBatch`` of 20 worlds the trainer steps;
    (3) where a training env step's time goes: the MPE env itself, TorchRL's wrapper and SerialEnv over it,
    the policy, the collector's own work and learning, from (1), (2) and a timed policy call.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import warnings
from pathlib import Path

import torch
from common import bench_parallel_api, config, timed  # benchmarks/common.py
from tensordict.nn import TensorDictSequential
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_sp.building import build
from marl_sp.envs import make_env, make_parallel_env
from marl_sp.ppo import GroupLearner
from marl_sp.train import train

ENV = dict(num_good=1, num_adversaries=3, num_obstacles=2, max_cycles=25, continuous_actions=False)


def bench_training(iterations: int) -> dict:
    cfg = config("env=simple_tag", f"total_env_steps={iterations * 1000}", "progress=false")
    with tempfile.TemporaryDirectory() as run_dir:
        train(cfg, run_dir)
        rows = list(csv.DictReader(open(Path(run_dir) / "metrics.csv")))[1:]  # the first warms up
    collect = sum(float(r["collect_s"]) for r in rows)
    learn = sum(float(r["train_s"]) for r in rows)
    return {
        "env_steps_per_s": 1000 * len(rows) / (collect + learn),
        "collect_env_steps_per_s": 1000 * len(rows) / collect,
        "collect_share": collect / (collect + learn),
        "iterations_timed": len(rows),
    }


def bench_torchrl(env, seconds: float) -> float:
    state = {"td": env.reset()}

    def step():
        _, state["td"] = env.step_and_maybe_reset(env.rand_action(state["td"]))

    return timed(step, seconds, env.batch_size.numel() or 1)


def stock_wrapper() -> PettingZooWrapper:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return PettingZooWrapper(
            env=make_parallel_env("simple_tag", **ENV), categorical_actions=True, done_on_any=False, seed=0
        )


def bench_policy(seconds: float) -> float:
    """Seconds per call of the ppo_mpe policy (both groups' actors) on a batch of all the worlds."""
    cfg = config("env=simple_tag")
    algo, model = build(cfg.algo), build(cfg.model)
    env = make_env("simple_tag", backend="pettingzoo", num_envs=algo.num_envs, **ENV)
    policy = TensorDictSequential(*[GroupLearner(env, g, model, algo).actor for g in env.group_map])
    td = env.reset()

    @torch.no_grad()
    def call():
        with set_exploration_type(ExplorationType.RANDOM):
            policy(td.clone())

    return 1.0 / timed(call, seconds, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=6, help="training iterations of 1,000 env steps")
    parser.add_argument("--seconds", type=float, default=3.0, help="time per layer measurement")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/pettingzoo.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    training = bench_training(args.iterations)
    layers = {
        "PettingZoo parallel API (1 world)": bench_parallel_api("simple_tag", args.seconds, **ENV),
        "stock PettingZooWrapper (1 world)": bench_torchrl(stock_wrapper(), args.seconds),
        "PettingZooBatch (20 worlds, as trained)": bench_torchrl(
            make_env("simple_tag", backend="pettingzoo", num_envs=20, **ENV), args.seconds
        ),
    }
    policy_call_s = bench_policy(args.seconds)
    # Seconds per env step of each part of a training iteration: the env itself (the parallel API), the
    # wrapper and SerialEnv over it (random actions through PettingZooBatch, less the env), the policy
    # (one call per step of all the worlds), the collector's own bookkeeping (the rest of collection),
    # and learning (GAE and the PPO epochs).
    api = layers["PettingZoo parallel API (1 world)"]
    batched = layers["PettingZooBatch (20 worlds, as trained)"]
    num_envs = build(config("env=simple_tag").algo).num_envs
    per_step = {
        "MPE env (PettingZoo parallel API)": 1 / api,
        "TorchRL PettingZooWrapper and SerialEnv": 1 / batched - 1 / api,
        "policy (both actors)": policy_call_s / num_envs,
    }
    per_step["collector's own work"] = max(
        0.0, 1 / training["collect_env_steps_per_s"] - sum(per_step.values())
    )
    per_step["learning (GAE, PPO epochs)"] = (
        1 / training["env_steps_per_s"] - 1 / training["collect_env_steps_per_s"]
    )
    total = sum(per_step.values())
    results = {
        "torch_threads": torch.get_num_threads(),
        "training": training,
        "layers": layers,
        "policy_call_s": policy_call_s,
        "time_per_env_step_s": per_step,
    }
    print(f"\nMPE simple_tag (4 agents), {results['torch_threads']} torch threads\n")
    print("| measurement | env steps/s |\n|---|---:|")
    print(f"| training end to end (ppo_mpe) | {training['env_steps_per_s']:,.0f} |")
    print(f"| collection alone, in training | {training['collect_env_steps_per_s']:,.0f} |")
    for name, rate in layers.items():
        print(f"| {name}, random actions | {rate:,.0f} |")
    print("\n| where a training env step's time goes | µs | share |\n|---|---:|---:|")
    for part, seconds in per_step.items():
        print(f"| {part} | {seconds * 1e6:,.0f} | {seconds / total:.0%} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
