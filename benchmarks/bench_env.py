"""Environment throughput on the paper's map: every layer, one run, ratios to the stock wrapper and raw loop.

    python benchmarks/bench_env.py [--seconds 3] [--map-size 45] [--out benchmarks/results/env.json]

(a) the raw MAgent2 engine loop (batched per-group calls, observations fetched each step), (b) the
PettingZoo parallel dict API, (c) TorchRL's stock ``PettingZooWrapper``, (d) the native ``MAgentEnv`` at
``num_envs`` 1, 8 and 16, with random actions and with a small shared MLP policy per group in the loop.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import torch
from common import bench_parallel_api, timed  # benchmarks/common.py
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.modules import ProbabilisticActor

from marl_sp.envs import make_env, make_parallel_env


def bench_raw_engine(map_size: int, seconds: float) -> float:
    world = make_parallel_env("adversarial_pursuit", map_size=map_size)
    world.reset(seed=0)
    engine, rng = world.env, np.random.default_rng(0)
    sizes = [engine.get_num(h) for h in world.handles]
    n_actions = [engine.get_action_space(h)[0] for h in world.handles]
    frames = [0]

    def step():
        for handle, n, k in zip(world.handles, sizes, n_actions, strict=True):
            engine.set_action(handle, rng.integers(0, k, n, dtype=np.int32))
        engine.step()
        for handle in world.handles:
            engine.get_observation(handle)
            engine.get_reward(handle)
            engine.get_alive(handle)
        engine.clear_dead()
        frames[0] += 1
        if frames[0] % world.max_cycles == 0:
            world.reset()

    return timed(step, seconds, 1)


def bench_stock_wrapper(map_size: int, seconds: float) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = PettingZooWrapper(
            env=make_parallel_env("adversarial_pursuit", map_size=map_size),
            categorical_actions=True,
            done_on_any=False,
            seed=0,
        )
    return bench_torchrl(env, None, seconds)


def mlp_policy(env) -> TensorDictSequential:
    """One small MLP actor per group, its parameters shared by the group's agents."""
    actors = []
    for group in env.group_map:
        obs_shape = env.observation_spec[group, "observation"].shape[-3:]  # H, W, C
        n_actions = env.full_action_spec[group, "action"].space.n
        net = nn.Sequential(
            nn.Flatten(-3), nn.Linear(int(np.prod(obs_shape)), 64), nn.Tanh(), nn.Linear(64, n_actions)
        )
        module = TensorDictModule(net, in_keys=[(group, "observation")], out_keys=[(group, "logits")])
        actors.append(
            ProbabilisticActor(
                module,
                in_keys={"logits": (group, "logits")},
                out_keys=[(group, "action")],
                distribution_class=torch.distributions.Categorical,
                return_log_prob=False,
            )
        )
    return TensorDictSequential(*actors)


def bench_torchrl(env, policy, seconds: float) -> float:
    """Env steps/s of step_and_maybe_reset, as a collector drives it."""
    num_envs = env.batch_size.numel() or 1
    state = {"td": env.reset()}

    @torch.no_grad()
    def step():
        td = state["td"]
        td = env.rand_action(td) if policy is None else policy(td)
        _, state["td"] = env.step_and_maybe_reset(td)

    return timed(step, seconds, num_envs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--map-size", type=int, default=45)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/env.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    n_agents = len(make_parallel_env("adversarial_pursuit", map_size=args.map_size).possible_agents)

    rows = [
        ("(a) raw MAgent2 engine loop", bench_raw_engine(args.map_size, args.seconds)),
        (
            "(b) PettingZoo parallel API",
            bench_parallel_api("adversarial_pursuit", args.seconds, map_size=args.map_size),
        ),
        ("(c) TorchRL stock PettingZooWrapper", bench_stock_wrapper(args.map_size, args.seconds)),
    ]
    for num_envs in (1, 8, 16):
        env = make_env("adversarial_pursuit", num_envs=num_envs, map_size=args.map_size)
        rows.append(
            (f"(d) native MAgentEnv, num_envs={num_envs}, random", bench_torchrl(env, None, args.seconds))
        )
        rows.append(
            (
                f"(d) native MAgentEnv, num_envs={num_envs}, MLP policy",
                bench_torchrl(env, mlp_policy(env), args.seconds),
            )
        )
        env.close()

    raw, stock = rows[0][1], rows[2][1]
    results = [
        {
            "path": name,
            "env_steps_per_s": rate,
            "agent_steps_per_s": rate * n_agents,
            "x_stock_wrapper": rate / stock,
            "share_of_raw_loop": rate / raw,
        }
        for name, rate in rows
    ]
    print(
        f"\nAdversarial Pursuit, map {args.map_size} ({n_agents} agents), "
        f"{torch.get_num_threads()} torch threads\n"
    )
    print(f"| {'path':<46} | env steps/s | agent steps/s | x stock (c) | of raw (a) |")
    print(f"|{'-' * 48}|------------:|--------------:|------------:|-----------:|")
    for r in results:
        print(
            f"| {r['path']:<46} | {r['env_steps_per_s']:11,.0f} | {r['agent_steps_per_s']:13,.0f} "
            f"| {r['x_stock_wrapper']:10.1f}x | {r['share_of_raw_loop']:9.0%} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"map_size": args.map_size, "n_agents": n_agents, "results": results}, indent=2)
    )
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
