"""How a sampled past policy plays (``conf/selfplay/role/``): one class per role, each with its own hooks.

- ``Teammates``: a ``frozen_share`` of the group's agents in every world act with it;
- ``Opponents``: in a ``frozen_share`` of the worlds the whole group acts with it, so the other groups
  learn against it; the current policy learns only from the worlds it plays in;
- ``Restart``: the current policy's parameters are replaced by it, and training continues from there.

``SelfPlay`` calls ``check_group`` once per group at start-up, ``draw`` whenever the sampler draws a
snapshot, and ``resume`` when a checkpoint brings a draw back. The frozen agents are drawn here, in the
main process, for every world of a batch; the ``SelfPlayActor`` takes them to the collector workers.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import torch

from marl_sp.building import check_range
from marl_sp.selfplay.menagerie import Snapshot

if TYPE_CHECKING:
    from marl_sp.selfplay.actor import SelfPlayActor


@dataclass(kw_only=True)
class Role:
    """What a role shares: its ``name`` (the label runs are grouped and reported by) and how often the
    sampler draws (``resample_every`` iterations)."""

    name: str = ""
    resample_every: int = 1

    def __post_init__(self) -> None:
        own = type(self).__dataclass_fields__["name"].default
        if self.name != own:
            raise ValueError(f"selfplay.role.name={self.name!r}: {type(self).__name__} is role {own!r}")
        if not isinstance(self.resample_every, int) or self.resample_every < 1:
            raise ValueError(
                f"selfplay.role.resample_every must be an integer >= 1, got {self.resample_every!r}"
            )

    def check_group(self, group: str, n_agents: int, num_envs: int) -> None:
        """Raise ``ValueError`` if this role cannot play in ``group`` with ``num_envs`` worlds a batch."""

    def draw(
        self, actor: SelfPlayActor, snapshot: Snapshot, *, num_envs: int, n_agents: int, generator
    ) -> bool:
        """Put a freshly drawn ``snapshot`` in play; whether the current policy now is exactly it."""
        raise NotImplementedError

    def resume(self, actor: SelfPlayActor, snapshot: Snapshot) -> None:
        """Bring back the draw a checkpoint recorded (its frozen agents are restored by ``SelfPlay``)."""

    def equal_learning_worlds(self, num_envs: int, n_agents: int) -> int:
        """The fewest worlds in which the current policy acts for at least as many of the group's agents as
        all of them in ``num_envs`` worlds without self-play (``selfplay.equal_learning``)."""
        return num_envs


@dataclass(kw_only=True)
class FrozenRole(Role):
    """A role in which a ``frozen_share`` of the group plays the snapshot, whose transitions don't train."""

    frozen_share: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        check_range("selfplay.role.frozen_share", self.frozen_share, 0, 1, low_open=True, high_open=True)

    def frozen_mask(self, num_envs: int, n_agents: int, generator: torch.Generator) -> torch.Tensor:
        """``[num_envs, n_agents]`` bool: the agents that act with the snapshot."""
        raise NotImplementedError

    def draw(
        self, actor: SelfPlayActor, snapshot: Snapshot, *, num_envs: int, n_agents: int, generator
    ) -> bool:
        actor.load_snapshot(snapshot)
        actor.frozen = self.frozen_mask(num_envs, n_agents, generator)
        return False

    def resume(self, actor: SelfPlayActor, snapshot: Snapshot) -> None:
        actor.load_snapshot(snapshot)

    def equal_learning_worlds(self, num_envs: int, n_agents: int) -> int:
        # how many agents a mask freezes does not depend on the draw
        def current(worlds: int) -> int:
            return int((~self.frozen_mask(worlds, n_agents, torch.Generator().manual_seed(0))).sum())

        worlds = num_envs
        while current(worlds) < num_envs * n_agents:
            worlds += 1
        return worlds


@dataclass(kw_only=True)
class Teammates(FrozenRole):
    """A share of the group's agents in every world act with the snapshot (at least one, never all)."""

    name: str = "teammates"
    frozen_share: float = 0.2

    def check_group(self, group: str, n_agents: int, num_envs: int) -> None:
        if n_agents < 2:
            raise ValueError(f"selfplay/role=teammates needs a group of 2+ agents; {group!r} has {n_agents}")

    def frozen_mask(self, num_envs: int, n_agents: int, generator: torch.Generator) -> torch.Tensor:
        frozen = torch.zeros(num_envs, n_agents, dtype=torch.bool)
        k = max(1, min(n_agents - 1, round(self.frozen_share * n_agents)))
        for world in range(num_envs):
            frozen[world, torch.randperm(n_agents, generator=generator)[:k]] = True
        return frozen


@dataclass(kw_only=True)
class Opponents(FrozenRole):
    """In a share of the worlds (at least one, never all) the whole group acts with the snapshot."""

    name: str = "opponents"
    frozen_share: float = 0.25

    def check_group(self, group: str, n_agents: int, num_envs: int) -> None:
        if num_envs < 2:
            raise ValueError(
                "selfplay/role=opponents needs 2+ worlds per batch (frames_per_batch / rollout_fragment)"
            )

    def frozen_mask(self, num_envs: int, n_agents: int, generator: torch.Generator) -> torch.Tensor:
        frozen = torch.zeros(num_envs, n_agents, dtype=torch.bool)
        k = max(1, min(num_envs - 1, round(self.frozen_share * num_envs)))
        frozen[torch.randperm(num_envs, generator=generator)[:k]] = True
        return frozen


@dataclass(kw_only=True)
class Restart(Role):
    """The current policy's parameters are replaced by the snapshot's; nobody plays frozen."""

    name: str = "restart"
    resample_every: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.resample_every < 2:
            raise ValueError(
                "selfplay.role=restart needs resample_every >= 2: a policy restarted every iteration is "
                "never itself evaluated, so the gate would only ever see snapshots it already holds"
            )

    def draw(
        self, actor: SelfPlayActor, snapshot: Snapshot, *, num_envs: int, n_agents: int, generator
    ) -> bool:
        actor.restart_from(snapshot)
        return True


#: Before roles were classes, checkpoints' configs named one ``Role`` class and the role by ``name``.
LEGACY_TARGET = "marl_sp.selfplay.Role"
TARGETS = {cls().name: f"marl_sp.selfplay.{cls.__name__}" for cls in (Teammates, Opponents, Restart)}


def upgrade_role_config(role: dict) -> dict:
    """A role config a checkpoint of an earlier version saved, as this version's: its role's own class,
    with the keys that class takes (``restart`` no longer takes ``frozen_share``); others as they are."""
    if role.get("_target_") != LEGACY_TARGET:
        return role
    if role.get("name") not in TARGETS:
        raise ValueError(f"selfplay.role.name={role.get('name')!r}: must be one of {sorted(TARGETS)}")
    target = TARGETS[role["name"]]
    from hydra.utils import get_object

    keys = {f.name for f in fields(get_object(target))}
    return {"_target_": target, **{k: v for k, v in role.items() if k in keys}}
