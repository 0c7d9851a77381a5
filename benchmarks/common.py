"""What the benchmarks share: the project's composed config, map 45's learners, a timing loop, a PettingZoo
API baseline."""

from __future__ import annotations

import time

from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector

from marl_sp.building import build
from marl_sp.envs import make_env, make_parallel_env
from marl_sp.ppo import GroupLearner
from marl_sp.schemas import compose


def config(*overrides: str):
    """The project's Hydra config with ``overrides``, as ``python -m marl_sp.train`` composes it."""
    return compose("config", list(overrides))


def pursuit_learners(algo_name: str, device: str, frames: int | None = None):
    """Map 45 with ``algo_name``'s worlds, both groups' learners (the default model) and a collector of
    ``frames`` env steps per batch (the preset's by default): ``env, algo, learners, collector``."""
    cfg = config(f"algo={algo_name}", f"device={device}")
    algo, model = build(cfg.algo), build(cfg.model)
    env = make_env("adversarial_pursuit", num_envs=algo.num_envs, map_size=45, device=device)
    learners = {g: GroupLearner(env, g, model, algo, device=device) for g in env.group_map}
    policy = TensorDictSequential(*[learner.actor for learner in learners.values()])
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames or algo.frames_per_batch,
        total_frames=-1,
        device=device,
        auto_register_policy_transforms=False,
    )
    return env, algo, learners, collector


def timed(step_fn, seconds: float, steps_per_call: int) -> float:
    """Env steps per second of ``step_fn`` called for about ``seconds`` (after one warm-up call)."""
    step_fn()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step_fn()
        calls += 1
    return calls * steps_per_call / elapsed


def bench_parallel_api(name: str, seconds: float, **env_kwargs) -> float:
    """Env steps/s of one world through PettingZoo's own parallel API, random actions: the baseline
    every TorchRL path is compared to."""
    world = make_parallel_env(name, **env_kwargs)
    world.reset(seed=0)
    spaces = {a: world.action_space(a) for a in world.possible_agents}

    def step():
        world.step({a: spaces[a].sample() for a in world.agents})
        if not world.agents:
            world.reset()

    return timed(step, seconds, 1)
