"""Episodes played without learning: the loop that evaluation (``marl_sp.evaluate``) and the gate's
``selfplay/reward=evaluation`` share."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_sp.envs.stats import EpisodeStats
from marl_sp.envs.tasks import Task


@torch.no_grad()
def play(env, policies: dict, task: Task, episodes_per_world: int = 1) -> list[dict]:
    """Episode records of ``policies`` (group -> module writing ``(group, "action")``) in ``env``.

    Actions are sampled from the policies (``ExplorationType.RANDOM``), as in training. Each world
    plays ``episodes_per_world`` whole episodes from a fresh reset.
    """
    missing = [g for g in env.group_map if g not in policies]
    if missing:
        raise ValueError(f"no policy for group(s) {missing}; groups: {list(env.group_map)}")
    policy = TensorDictSequential(*[policies[g] for g in env.group_map])
    stats = EpisodeStats.for_env(env, task)
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(env.max_cycles * episodes_per_world, policy, break_when_any_done=False)
    return stats.update(rollout)
