"""The PettingZoo backend's speed on MPE simple_tag (4 agents): training, and where the time goes.

    python benchmarks/bench_pettingzoo.py [--iterations 6] [--seconds 3] [--out FILE.json]

(1) env steps/s of the real ``train`` loop (``env=simple_tag``, its ``ppo_mpe`` preset), split into
    collection and learning; (2) env steps/s of each layer with random actions: the PettingZoo parallel API
    alone, one stock ``PettingZooWrapper``, and the ``PettingZooBatch`` of 20 worlds the trainer steps;
    (3) a profile of collection with the trained policy, its own time per function summed by where the
    function lives: the MPE env, TorchRL's PettingZoo wrapper, the rest of TorchRL and tensordict (the
    batched env, the collector, specs), the policy's torch modules, other.
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import json
import pstats
import tempfile
import time
import warnings
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from marl_sp.config import build
from marl_sp.envs import make_env, make_parallel_env
from marl_sp.ppo import GroupLearner
from marl_sp.train import train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
ENV = dict(num_good=1, num_adversaries=3, num_obstacles=2, max_cycles=25, continuous_actions=False)

#: Where a profiled function's own time is counted, by the first matching fragment of its file path.
PLACES = (
    ("torchrl/envs/libs/pettingzoo", "TorchRL PettingZooWrapper"),
    ("mpe2", "MPE env (mpe2, pettingzoo)"),
    ("pettingzoo", "MPE env (mpe2, pettingzoo)"),
    ("torch/nn", "policy (torch modules)"),
    ("torch/distributions", "policy (torch modules)"),
    ("torchrl", "TorchRL batched env, collector, specs"),
    ("tensordict", "TorchRL batched env, collector, specs"),
    ("numpy", "numpy"),
)


def config(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose(config_name="config", overrides=list(overrides))


def timed(step_fn, seconds: float, steps_per_call: int) -> float:
    step_fn()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step_fn()
        calls += 1
    return calls * steps_per_call / elapsed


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


def bench_parallel_api(seconds: float) -> float:
    world = make_parallel_env("simple_tag", **ENV)
    world.reset(seed=0)
    spaces = {a: world.action_space(a) for a in world.possible_agents}

    def step():
        world.step({a: spaces[a].sample() for a in world.agents})
        if not world.agents:
            world.reset()

    return timed(step, seconds, 1)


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


def profile_collection(frames: int) -> dict:
    """Own time per place while a Collector gathers ``frames`` env steps with the ppo_mpe policy."""
    cfg = config("env=simple_tag")
    algo, model = build(cfg.algo), build(cfg.model)
    env = make_env("simple_tag", backend="pettingzoo", num_envs=algo.num_envs, **ENV)
    learners = [GroupLearner(env, g, model, algo) for g in env.group_map]
    policy = TensorDictSequential(*[learner.actor for learner in learners])
    collector = Collector(
        env,
        policy,
        frames_per_batch=algo.frames_per_batch,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    next(batches)
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.enable()
    for _ in range(max(1, frames // algo.frames_per_batch)):
        next(batches)
    profiler.disable()
    wall = time.perf_counter() - start
    collector.shutdown()
    seconds: dict[str, float] = {}
    for (path, _, _), (_, _, own, _, _) in pstats.Stats(profiler).stats.items():
        place = next((name for fragment, name in PLACES if fragment in path), "other (Python, builtins)")
        seconds[place] = seconds.get(place, 0.0) + own
    total = sum(seconds.values())
    return {
        "env_steps_per_s_profiled": max(1, frames // algo.frames_per_batch) * algo.frames_per_batch / wall,
        "share": {k: v / total for k, v in sorted(seconds.items(), key=lambda kv: -kv[1])},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=6, help="training iterations of 1,000 env steps")
    parser.add_argument("--seconds", type=float, default=3.0, help="time per layer measurement")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/pettingzoo.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    training = bench_training(args.iterations)
    layers = {
        "PettingZoo parallel API (1 world)": bench_parallel_api(args.seconds),
        "stock PettingZooWrapper (1 world)": bench_torchrl(stock_wrapper(), args.seconds),
        "PettingZooBatch (20 worlds, as trained)": bench_torchrl(
            make_env("simple_tag", backend="pettingzoo", num_envs=20, **ENV), args.seconds
        ),
    }
    profile = profile_collection(frames=3000)
    results = {"torch_threads": torch.get_num_threads(), "training": training, "layers": layers, **profile}

    api, batch = (
        layers["PettingZoo parallel API (1 world)"],
        layers["PettingZooBatch (20 worlds, as trained)"],
    )
    print(f"\nMPE simple_tag (4 agents), {results['torch_threads']} torch threads\n")
    print("| measurement | env steps/s |\n|---|---:|")
    print(f"| training end to end (ppo_mpe) | {training['env_steps_per_s']:,.0f} |")
    print(
        f"| collection alone, in training ({training['collect_share']:.0%} of the time) "
        f"| {training['collect_env_steps_per_s']:,.0f} |"
    )
    for name, rate in layers.items():
        print(f"| {name}, random actions | {rate:,.0f} |")
    print(f"\nthe wrapper and batching cost {1 - batch / api:.0%} of the stepping time with random actions\n")
    print("| collection with the policy: own time in | share |\n|---|---:|")
    for place, share in profile["share"].items():
        print(f"| {place} | {share:.0%} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
