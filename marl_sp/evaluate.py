"""Play policies against each other without learning, over seeded episodes.

``play`` is the building block: it runs whole episodes of an env with one policy module per group
(a trained actor, a snapshot, or a scripted reference) and returns the per-episode statistics.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_sp.envs.stats import EpisodeStats


@torch.no_grad()
def play(
    env, policies: dict, name: str, episodes_per_world: int = 1, tag_penalty: float = -0.2
) -> list[dict]:
    """Episode records of ``policies`` (group -> module writing ``(group, "action")``) in ``env``.

    Actions are sampled from the policies (``ExplorationType.RANDOM``), as in training. Each world
    plays ``episodes_per_world`` whole episodes from a fresh reset.
    """
    missing = [g for g in env.group_map if g not in policies]
    if missing:
        raise ValueError(f"no policy for group(s) {missing}; groups: {list(env.group_map)}")
    policy = TensorDictSequential(*[policies[g] for g in env.group_map])
    stats = EpisodeStats.for_env(env, name, tag_penalty)
    steps = env.max_cycles * episodes_per_world if hasattr(env, "max_cycles") else None
    if steps is None:
        raise ValueError("play() needs an env with a fixed episode length (max_cycles)")
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(steps, policy, break_when_any_done=False)
    return stats.update(rollout)


def load_policies(run_dir, env, device: str = "cpu") -> dict:
    """The final actors of a training run (its ``checkpoints/last.pt``), one per group, for ``env``."""
    from pathlib import Path

    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from marl_sp.checkpoint import LAST, safe_load
    from marl_sp.ppo import make_actor

    saved = safe_load(Path(run_dir) / "checkpoints" / LAST, map_location=device)
    model = instantiate(OmegaConf.create(saved["config"])["model"], _convert_="object")
    actors = {}
    for group in env.group_map:
        actor = make_actor(env, group, model).to(device)
        actor.load_state_dict(saved["learners"][group]["actor"])
        actors[group] = actor.requires_grad_(False)
    return actors
