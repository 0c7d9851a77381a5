"""Environments: one grouped TorchRL layout over two backends.

``make_env`` is the one entry point; ``backend="magent"`` is the fast native batch of MAgent2 worlds,
``backend="pettingzoo"`` any installed PettingZoo parallel env through TorchRL's own wrapper.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torchrl.envs import EnvBase

from marl_sp.building import check_bounds, check_node, check_range, check_value
from marl_sp.envs.magent import MAGENT_ENVS, MAgentEnv, check_magent_config
from marl_sp.envs.pettingzoo import (
    PETTINGZOO_ENVS,
    check_pettingzoo_config,
    check_pettingzoo_name,
    make_parallel_env,
    make_pettingzoo_env,
)

BACKENDS = ("magent", "pettingzoo")
#: The most worlds one env steps together: far above any preset's (8 to 32), below where their engines and
#: buffers (one MAgent2 engine per world) would exhaust a machine's memory before the first batch.
MAX_WORLDS = 1024
#: Why a count of worlds is bounded so, below and above (``check_bounds``'s reasons).
WORLDS_WHY = ("a world at least", "the most worlds one env steps together")

__all__ = [
    "BACKENDS",
    "MAX_WORLDS",
    "WORLDS_WHY",
    "MAGENT_ENVS",
    "PETTINGZOO_ENVS",
    "MAgentEnv",
    "check_env_config",
    "check_env_name",
    "make_env",
    "make_parallel_env",
]


def check_env_name(name: str, backend: str) -> None:
    """A backend and an env it can run, else an error naming the key, the value and the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"env.backend={backend!r}: must be one of {list(BACKENDS)}")
    if backend == "pettingzoo":
        check_pettingzoo_name(name)
    elif name not in MAGENT_ENVS:
        raise ValueError(
            f"env.name={name!r}: must be one of {sorted(MAGENT_ENVS)} for env.backend=magent "
            f"(other PettingZoo envs, e.g. {sorted(PETTINGZOO_ENVS)}, use env.backend=pettingzoo)"
        )


def check_env_config(env: Mapping[str, Any]) -> None:
    """The env group's checks, before any env is made (the group has no schema: its keys pass through to the
    env): ``make_env``'s own keys and the episode length, the backend and env name, then the env's keywords,
    a MAgent2 env's on the native backend (``check_magent_config``; the stock wrapper's keywords are
    MAgent2's too, and the env names any it does not take), any other's as PettingZoo's
    (``check_pettingzoo_config``)."""
    check_node(env, make_env, "env.")
    if env.get("max_cycles") is not None:
        check_value("env.max_cycles", env["max_cycles"], int)
        check_range("env.max_cycles", env["max_cycles"], 1)
    backend = env.get("backend", "magent")
    check_env_name(env.get("name"), backend)
    if env["name"] not in MAGENT_ENVS:
        check_pettingzoo_config(env, known=[make_env])
    elif backend == "magent":
        check_magent_config(env)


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
    check_env_name(name, backend)
    check_value("env.num_envs", num_envs, int)
    check_bounds("env.num_envs", num_envs, 1, MAX_WORLDS, *WORLDS_WHY)
    if backend == "magent":
        return MAgentEnv(name, num_envs=num_envs, seed=seed, device=device, stagger=stagger, **env_kwargs)
    if stagger:
        raise ValueError(f"env.stagger=true needs backend 'magent' (env {name!r} uses backend {backend!r})")
    return make_pettingzoo_env(name, num_envs=num_envs, seed=seed, device=device, **env_kwargs)
