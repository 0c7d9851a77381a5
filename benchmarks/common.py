"""What the benchmarks share: a timing loop, the project's composed config, a PettingZoo API baseline."""

from __future__ import annotations

import time

from hydra import compose, initialize_config_dir

from marl_sp import CONF_DIR
from marl_sp.envs import make_parallel_env


def config(*overrides: str):
    """The project's Hydra config with ``overrides``, as ``python -m marl_sp.train`` composes it."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name="config", overrides=list(overrides))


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
