"""Trainer speed on the paper's map: ppo_fast end to end, one ppo_rllib iteration, self-play's overhead.

    python benchmarks/bench_train.py [--device cpu] [--out benchmarks/results/train.json]

(1) ``ppo_fast`` agent steps/s end to end (collect + GAE + update) through the real ``train`` loop;
(2) the seconds of one ``ppo_rllib`` iteration (the paper's Table 1: 4,000 env steps = 300k agent
    transitions, 30 epochs of minibatch 128): collection and GAE measured whole, SGD on a fraction of
    the minibatches and scaled to all of them;
(3) SGD samples/s at minibatch 128, 1,024 and 4,096 (why ppo_fast uses large minibatches);
(4) collection with a frozen self-play snapshot playing half the predators, against ``selfplay=none``,
    in the same process, batches interleaved.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from common import config  # benchmarks/common.py
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector

from marl_sp.config import build
from marl_sp.envs import make_env
from marl_sp.ppo import GroupLearner
from marl_sp.selfplay import SelfPlayActor
from marl_sp.train import train


def bench_ppo_fast(device: str, iterations: int) -> dict:
    cfg = config(
        f"device={device}", f"total_env_steps={iterations * 1000}", "progress=false", "checkpoint_every=1000"
    )
    with tempfile.TemporaryDirectory() as run_dir:
        train(cfg, run_dir)
        import csv

        rows = list(csv.DictReader(open(Path(run_dir) / "metrics.csv")))
    timed = rows[1:]  # the first iteration pays for warm-up
    agent_steps = sum(
        float(r["agent_steps"]) - float(p["agent_steps"]) for p, r in zip(rows, timed, strict=False)
    )
    seconds = sum(float(r["collect_s"]) + float(r["train_s"]) for r in timed)
    return {
        "agent_steps_per_s": agent_steps / seconds,
        "env_steps_per_s": agent_steps / 75 / seconds,
        "collect_share": sum(float(r["collect_s"]) for r in timed) / seconds,
        "iterations_timed": len(timed),
    }


def learners_and_batch(algo_name: str, device: str, frames: int | None = None):
    cfg = config(f"algo={algo_name}", f"device={device}")
    algo = build(cfg.algo)
    model = build(cfg.model)
    env = make_env("adversarial_pursuit", num_envs=algo.num_envs, map_size=45, device=device)
    learners = {g: GroupLearner(env, g, model, algo, device=device) for g in env.group_map}
    policy = TensorDictSequential(*[lr.actor for lr in learners.values()])
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames or algo.frames_per_batch,
        total_frames=-1,
        device=device,
        auto_register_policy_transforms=False,
    )
    return env, algo, learners, collector


def bench_ppo_rllib_iteration(device: str, fraction_steps: int) -> dict:
    env, algo, learners, collector = learners_and_batch("ppo_rllib", device)
    batches = iter(collector)
    next(batches)  # warm-up
    t0 = time.perf_counter()
    batch = next(batches)
    collect_s = time.perf_counter() - t0
    out = {"collect_s": collect_s, "groups": {}}
    total = collect_s
    for group, learner in learners.items():
        t0 = time.perf_counter()
        learner.prepare(batch)
        data = learner.training_view(batch)
        prepare_s = time.perf_counter() - t0
        per_epoch = -(-data.shape[0] // algo.minibatch_size)
        steps = min(fraction_steps, per_epoch)
        order = torch.randperm(data.shape[0]).split(algo.minibatch_size)
        for index in order[:10]:  # warm-up
            learner.sgd_step(data[index])
        t0 = time.perf_counter()
        for index in order[:steps]:
            learner.sgd_step(data[index])
        per_step = (time.perf_counter() - t0) / steps
        sgd_s = per_step * per_epoch * algo.num_epochs
        out["groups"][group] = {
            "transitions": int(data.shape[0]),
            "sgd_steps": per_epoch * algo.num_epochs,
            "ms_per_sgd_step": per_step * 1000,
            "prepare_s": prepare_s,
            "sgd_s": sgd_s,
        }
        total += prepare_s + sgd_s
    out["iteration_s"] = total
    collector.shutdown()
    return out


def bench_minibatch_sizes(device: str, sizes=(128, 1024, 4096), seconds: float = 3.0) -> dict:
    env, algo, learners, collector = learners_and_batch("ppo_fast", device, frames=1000)
    batch = next(iter(collector))
    learner = learners["predator"]
    learner.prepare(batch)
    data = learner.training_view(batch)
    out = {}
    for size in sizes:
        order = torch.randperm(data.shape[0]).split(size)
        learner.sgd_step(data[order[0]])
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            learner.sgd_step(data[order[steps % (len(order) - 1)]])
            steps += 1
        out[size] = steps * size / (time.perf_counter() - t0)
    collector.shutdown()
    return out


def bench_selfplay_collection(device: str, seconds: float) -> dict:
    """Collection with and without a frozen snapshot, their batches interleaved (one of each per round,
    medians over the rounds), so that a shared machine's load falls on both alike."""
    env, algo, learners, _ = learners_and_batch("ppo_fast", device, frames=1000)
    num_envs = env.batch_size[0]
    selfplay_actor = SelfPlayActor("predator", learners["predator"].policy, num_envs=num_envs, n_agents=25)
    frozen = torch.zeros(num_envs, 25, dtype=torch.bool)
    frozen[:, ::2] = True  # half the predators of every world play the frozen snapshot
    selfplay_actor.frozen = frozen
    collectors, batches = {}, {}
    for name, predator in (("none", learners["predator"].actor), ("frozen_snapshot", selfplay_actor)):
        policy = TensorDictSequential(predator, learners["prey"].actor)
        collectors[name] = Collector(
            env,
            policy,
            frames_per_batch=1000,
            total_frames=-1,
            device=device,
            auto_register_policy_transforms=False,
        )
        batches[name] = iter(collectors[name])
        next(batches[name])  # warm-up
    times: dict[str, list[float]] = {name: [] for name in batches}
    start = time.perf_counter()
    while time.perf_counter() - start < 2 * seconds or len(times["none"]) < 3:
        for name, it in batches.items():
            t0 = time.perf_counter()
            frames = next(it).numel()
            times[name].append(time.perf_counter() - t0)
    for collector in collectors.values():
        collector.shutdown()
    rates = {name: frames / statistics.median(t) for name, t in times.items()}
    rates["slowdown"] = 1 - rates["frozen_snapshot"] / rates["none"]
    rates["rounds"] = len(times["none"])
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--iterations", type=int, default=6, help="ppo_fast iterations (1,000 env steps each)"
    )
    parser.add_argument(
        "--rllib-sgd-steps", type=int, default=400, help="SGD steps timed per group for ppo_rllib"
    )
    parser.add_argument("--seconds", type=float, default=8.0, help="time per collection measurement")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/train.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    results = {
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
        "ppo_fast": bench_ppo_fast(args.device, args.iterations),
        "ppo_rllib": bench_ppo_rllib_iteration(args.device, args.rllib_sgd_steps),
        "sgd_samples_per_s_by_minibatch": bench_minibatch_sizes(args.device),
        "selfplay_collection": bench_selfplay_collection(args.device, args.seconds),
    }
    fast, rllib, sp = results["ppo_fast"], results["ppo_rllib"], results["selfplay_collection"]
    threads = results["torch_threads"]
    print(f"\nAdversarial Pursuit map 45 (75 agents), device {args.device}, {threads} torch threads\n")
    print("| measurement | value |\n|---|---:|")
    print(f"| ppo_fast end to end, agent steps/s | {fast['agent_steps_per_s']:,.0f} |")
    print(f"| ppo_fast end to end, env steps/s | {fast['env_steps_per_s']:,.0f} |")
    print(f"| ppo_fast share of time collecting | {fast['collect_share']:.0%} |")
    print(
        f"| ppo_rllib one iteration, s (collect {rllib['collect_s']:.1f} s) | {rllib['iteration_s']:,.0f} |"
    )
    for group, g in rllib["groups"].items():
        steps = f"{g['sgd_steps']:,} SGD steps x {g['ms_per_sgd_step']:.2f} ms"
        print(f"| ppo_rllib {group}: {steps} | {g['sgd_s']:,.0f} s |")
    for size, rate in results["sgd_samples_per_s_by_minibatch"].items():
        print(f"| SGD samples/s at minibatch {size} | {rate:,.0f} |")
    print(f"| collection, selfplay=none, env steps/s | {sp['none']:,.0f} |")
    print(
        f"| collection, frozen snapshot for half the predators, env steps/s | {sp['frozen_snapshot']:,.0f} |"
    )
    print(f"| self-play collection slowdown | {sp['slowdown']:.1%} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=str))
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
