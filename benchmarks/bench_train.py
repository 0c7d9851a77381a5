"""Trainer speed on the paper's map: ppo_fast end to end with each model, and self-play's overhead.

    python benchmarks/bench_train.py [--device cpu] [--out benchmarks/results/train.json]

(1) ``ppo_fast`` agent steps/s end to end (collect + GAE + update) through the real ``train`` loop, with
    ``model=mlp`` (the default), ``model=cnn`` (strided) and ``model=cnn_padded``, as ratios to the MLP;
(2) collection with a frozen self-play snapshot playing half the predators, against ``selfplay=none``,
    in the same process, batches interleaved.
(The learner's SGD rates and one ``ppo_rllib`` iteration are in bench_learner.py.)
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from common import config, pursuit_learners  # benchmarks/common.py
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector

from marl_sp.selfplay import SelfPlayActor
from marl_sp.train import train

MODELS = ("mlp", "cnn", "cnn_padded")


def bench_ppo_fast(device: str, iterations: int, model: str = "mlp") -> dict:
    cfg = config(
        f"device={device}",
        f"model={model}",
        f"total_env_steps={iterations * 1000}",
        "progress=false",
        "checkpoint_every=1000",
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


def bench_selfplay_collection(device: str, seconds: float) -> dict:
    """Collection with and without a frozen snapshot, their batches interleaved (one of each per round,
    medians over the rounds), so that a shared machine's load falls on both alike."""
    env, algo, learners, _ = pursuit_learners("ppo_fast", device, frames=1000)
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
        "--iterations", type=int, default=5, help="ppo_fast iterations per model (1,000 env steps each)"
    )
    parser.add_argument("--seconds", type=float, default=8.0, help="time per collection measurement")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/train.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    results = {
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
        "ppo_fast": {m: bench_ppo_fast(args.device, args.iterations, m) for m in MODELS},
        "selfplay_collection": bench_selfplay_collection(args.device, args.seconds),
    }
    fast, sp = results["ppo_fast"], results["selfplay_collection"]
    threads = results["torch_threads"]
    print(f"\nAdversarial Pursuit map 45 (75 agents), device {args.device}, {threads} torch threads\n")
    print("| ppo_fast end to end | agent steps/s | x mlp | share collecting |\n|---|---:|---:|---:|")
    for model, r in fast.items():
        ratio = r["agent_steps_per_s"] / fast["mlp"]["agent_steps_per_s"]
        print(f"| model={model} | {r['agent_steps_per_s']:,.0f} | {ratio:.2f} | {r['collect_share']:.0%} |")
    print("\n| collection | env steps/s |\n|---|---:|")
    print(f"| selfplay=none | {sp['none']:,.0f} |")
    print(f"| frozen snapshot for half the predators | {sp['frozen_snapshot']:,.0f} |")
    print(f"| self-play collection slowdown | {sp['slowdown']:.1%} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=str))
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
