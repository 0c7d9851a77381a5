"""Environments: one grouped TorchRL layout over two backends.

``make_env`` is the one entry point; ``backend="magent"`` is the fast native batch of MAgent2 worlds,
``backend="pettingzoo"`` any installed PettingZoo parallel env through TorchRL's own wrapper.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.envs import EnvBase

from marl_sp.envs.magent import MAGENT_ENVS, MAgentEnv
from marl_sp.envs.pettingzoo import PETTINGZOO_ENVS, make_parallel_env, make_pettingzoo_env

BACKENDS = ("magent", "pettingzoo")

__all__ = ["BACKENDS", "MAGENT_ENVS", "PETTINGZOO_ENVS", "MAgentEnv", "make_env", "make_parallel_env"]


def make_env(
    name: str,
    *,
    backend: str = "magent",
    num_envs: int = 1,
    seed: int | None = 0,
    device: str | torch.device = "cpu",
    stagger: bool = False,
    **env_kwargs: Any,
) -> EnvBase:
    """A grouped multi-agent TorchRL env of batch size ``[num_envs]``.

    Args:
        name: a MAgent2 env (``adversarial_pursuit``, ``battle``, ...), a known PettingZoo env
            (``simple_tag``, ...) or, with ``backend="pettingzoo"``, a module path in an installed package
            of ``marl_sp.envs.pettingzoo.ENV_PACKAGES`` (never one found in the working directory).
        backend: ``"magent"`` (native, batched; MAgent2 envs only) or ``"pettingzoo"`` (TorchRL's wrapper).
        num_envs: worlds stepped together in this process.
        seed: seed of the first world; the others follow TorchRL's seed chain.
        device: where the env's tensors live.
        stagger: desynchronise the worlds (``MAgentEnv``; native backend only): world ``i``'s first
            episode is shortened so the phases spread evenly over the episode length.
        env_kwargs: passed to the env (``map_size``, ``max_cycles``, ``tag_penalty``, ``return_state`` ...).
    """
    if backend not in BACKENDS:
        raise ValueError(f"Unknown backend {backend!r}; choices: {list(BACKENDS)}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    if backend == "magent":
        if name not in MAGENT_ENVS:
            raise ValueError(
                f"Unknown env {name!r} for backend 'magent'; choices: {sorted(MAGENT_ENVS)} "
                f"(other PettingZoo envs, e.g. {sorted(PETTINGZOO_ENVS)}, use backend='pettingzoo')"
            )
        return MAgentEnv(name, num_envs=num_envs, seed=seed, device=device, stagger=stagger, **env_kwargs)
    if stagger:
        raise ValueError(f"env.stagger=true needs backend 'magent' (env {name!r} uses backend {backend!r})")
    return make_pettingzoo_env(name, num_envs=num_envs, seed=seed, device=device, **env_kwargs)
