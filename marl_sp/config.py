"""Start-up checks of a run's configuration: fail before any work, naming the bad value and the choices."""

from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf


def check_config(cfg: DictConfig) -> None:
    """Checks that no single config group can make by itself (they validate their own fields)."""
    if not isinstance(cfg.total_env_steps, int) or cfg.total_env_steps < 1:
        raise ValueError(f"total_env_steps must be a positive integer, got {cfg.total_env_steps!r}")
    if not isinstance(cfg.checkpoint_every, int) or cfg.checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be a positive integer, got {cfg.checkpoint_every!r}")
    try:
        device = torch.device(cfg.device)
    except RuntimeError as err:
        raise ValueError(f"device {cfg.device!r} is not a torch device (e.g. cpu, cuda, cuda:1)") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {cfg.device!r} asked for, but CUDA is not available here; use device=cpu")


#: What a resumed run may change of its saved configuration: how long and how it runs, not what it is.
RESUMABLE = (
    "total_env_steps",
    "checkpoint_every",
    "progress",
    "device",
    "torch_threads",
    "logger",
    "collector",
)


def resumed_config(saved: dict, cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """A checkpoint's configuration, with the keys the user overrode taken from the composed ``cfg``."""
    resumed = OmegaConf.create(saved)
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        if key.split(".")[0].split("/")[0] not in RESUMABLE:
            raise ValueError(
                f"a resumed run keeps its configuration; {key!r} cannot change (can: {list(RESUMABLE)})"
            )
        key = key.replace("/", ".")  # a group choice (logger=wandb) brings the whole group
        OmegaConf.update(resumed, key, OmegaConf.select(cfg, key), merge=False)
    return resumed


def check_selfplay(cfg: DictConfig, selfplay: dict, train_groups: list[str]) -> None:
    """Self-play needs learning groups, and frozen snapshots need the worlds in this process."""
    idle = [g for g in selfplay if g not in train_groups]
    if idle:
        raise ValueError(
            f"selfplay.groups {idle} do not learn (train_groups: {train_groups}): nothing to self-play"
        )
    workers = cfg.collector.num_workers
    if workers != 1 and any(sp.role.name != "restart" for sp in selfplay.values()):
        raise ValueError(
            f"collector.num_workers={workers} works with selfplay=none or selfplay/role=restart only: "
            "frozen snapshots choose their agents in the main process"
        )


def resolve_train_groups(cfg: DictConfig, env) -> list[str]:
    """The groups that learn: ``train_groups`` (all groups when null), checked against the env's."""
    groups = list(env.group_map)
    if cfg.train_groups is None:
        return groups
    wanted = [cfg.train_groups] if isinstance(cfg.train_groups, str) else list(cfg.train_groups)
    unknown = [g for g in wanted if g not in groups]
    if unknown:
        raise ValueError(f"train_groups {unknown} are not groups of env {cfg.env.name!r}; choices: {groups}")
    return wanted


def build(node, **kwargs):
    """``hydra.utils.instantiate`` that surfaces a config group's own ``ValueError`` as it is.

    Hydra wraps every error raised while building an object; a bad value is the user's to fix, so its
    message (which names the value and the choices) should be what they see.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node, _convert_="object", **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, ValueError):
            raise err.__cause__ from None
        raise
