"""A self-playing group's actor in collection: its current policy, and a frozen snapshot where a role says."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from marl_sp.collect import WORLD_KEY
from marl_sp.ppo import GroupPolicy, check_outputs
from marl_sp.selfplay.menagerie import Snapshot


@dataclass(frozen=True)
class _Split:
    """Where each network acts, for one draw and one set of worlds: computed when those change."""

    flag: torch.Tensor  # [worlds, n_agents] bool: the frozen flag the batch carries
    mode: str  # "current": nobody frozen here; "frozen": everybody; "both"
    agents: torch.Tensor | None = None  # flat agent indices, the current policy's first ("both")
    n_mine: int = 0  # how many of them are the current policy's
    order: torch.Tensor | None = None  # puts [mine, theirs] back in agent order


class SelfPlayActor(TensorDictModuleBase):
    """A group's actor in collection: the current policy, and a frozen snapshot where ``frozen`` says.

    Each network runs only on its own agents (one actor's worth of compute); their distribution parameters
    (logits, or a Gaussian's loc and scale) go through the current policy's own TorchRL sampling module, so
    exploration settings apply as usual, once each network's are checked to be finite (``check_outputs``:
    the learner's, the snapshot's). The ``(group, "frozen")`` flag goes into the batch so the learner can
    leave the snapshot's transitions out.

    The frozen mask (``[num_envs, n_agents]``, every world of a batch) is a buffer, like the snapshot's
    parameters: ``update_policy_weights_`` takes both to collector workers, each of which plays the rows of
    its own worlds (``WORLD_KEY``). Give ``num_envs`` and ``n_agents`` when the actor goes to workers: the
    buffer's shape is then fixed before they map it.
    """

    def __init__(
        self, group: str, current: GroupPolicy, *, num_envs: int | None = None, n_agents: int | None = None
    ) -> None:
        super().__init__()
        self.group = group
        self.current_policy = current
        self.frozen_policy = copy.deepcopy(current)  # one memo: its network stays its actor's submodule
        self.frozen_policy.actor.requires_grad_(False)
        self.current, self.frozen_actor = current.actor, self.frozen_policy.actor  # the modules, registered
        self.in_keys = list(current.actor.in_keys)
        self.out_keys = list(current.actor.out_keys) + [(group, "frozen")]
        self.register_buffer("frozen_mask", torch.zeros(num_envs or 0, n_agents or 0, dtype=torch.bool))
        self.register_buffer("draws", torch.zeros((), dtype=torch.long))  # counts the masks set
        self._split: tuple[tuple, _Split] | None = None

    # ------------------------------------------------------------------ the draw
    @property
    def frozen(self) -> torch.Tensor | None:
        """``[num_envs, n_agents]`` bool: the agents that act with the snapshot; None when nobody does."""
        return self.frozen_mask.clone() if self.frozen_mask.any() else None

    @frozen.setter
    def frozen(self, mask: torch.Tensor | None) -> None:
        if mask is None:
            self.frozen_mask.zero_()
        elif mask.shape == self.frozen_mask.shape:
            self.frozen_mask.copy_(mask)  # in place: collector workers map this very buffer
        elif self.frozen_mask.numel():
            raise ValueError(
                f"a frozen mask of shape {tuple(mask.shape)} for an actor built for "
                f"{tuple(self.frozen_mask.shape)} (num_envs, n_agents)"
            )
        else:  # an actor built without its shape, in this process only: the first mask sets it
            self.frozen_mask = mask.to(torch.bool).clone()
        self.draws += 1

    def load_snapshot(self, snapshot: Snapshot) -> None:
        """The frozen agents act with ``snapshot`` from now on."""
        TensorDict.from_module(self.frozen_actor).data.copy_(snapshot.params)

    def restart_from(self, snapshot: Snapshot) -> None:
        """The current policy's parameters become ``snapshot``'s (training goes on from there)."""
        TensorDict.from_module(self.current).data.copy_(snapshot.params)

    # ------------------------------------------------------------------ collection
    def _split_for(self, td: TensorDictBase, agents: torch.Size, device: torch.device) -> _Split:
        """This step's ``_Split``, computed again only when the draw, the worlds or the shape change."""
        world = td.get(WORLD_KEY, None)
        first = int(world.reshape(-1)[0]) if world is not None else 0
        key = (int(self.draws), first, tuple(agents), device)
        if self._split is not None and self._split[0] == key:
            return self._split[1]
        n_worlds = agents[-2] if len(agents) >= 2 else 1
        rows = self.frozen_mask[first : first + n_worlds] if self.frozen_mask.numel() else None
        if rows is None or not rows.any():
            split = _Split(torch.zeros(agents, dtype=torch.bool, device=device), "current")
        else:
            flag = rows.to(device).expand(agents).contiguous()
            flat = flag.reshape(-1)
            if flat.all():
                split = _Split(flag, "frozen")
            else:
                order = torch.cat([(~flat).nonzero().squeeze(1), flat.nonzero().squeeze(1)])
                split = _Split(flag, "both", order, int((~flat).sum()), order.argsort())
        self._split = (key, split)
        return split

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        g = self.group
        agents = td.get(g).batch_size  # [..., n_agents], whatever the observation's shape
        device = td.get((g, "observation")).device
        split = self._split_for(td, agents, device)
        current_net, frozen_net = self.current_policy.network, self.frozen_policy.network
        if split.mode != "both":  # one network for all these worlds: the current one or the snapshot's
            network, source = (
                (current_net, "learner") if split.mode == "current" else (frozen_net, "snapshot")
            )
            td = network(td)  # the snapshot's parameters need no gradient: nothing is recorded
            outputs = {k: td.get(k) for k in network.out_keys}
            check_outputs(g, source, outputs, [td.get(k) for k in network.in_keys])
        else:
            # the raw modules on plain tensors: one gather of each input (as rows) into [mine, theirs]
            mine, theirs = [], []
            for key in current_net.in_keys:
                x = td.get(key)
                event = x.shape[len(agents) :]
                rows = x.reshape(agents.numel(), -1).index_select(0, split.agents)
                mine.append(rows[: split.n_mine].view(-1, *event))
                theirs.append(rows[split.n_mine :].view(-1, *event))
            own, their = current_net.module(*mine), frozen_net.module(*theirs)
            own = own if isinstance(own, tuple) else (own,)
            their = their if isinstance(their, tuple) else (their,)
            check_outputs(g, "learner", dict(zip(current_net.out_keys, own, strict=True)), mine)
            check_outputs(g, "snapshot", dict(zip(frozen_net.out_keys, their, strict=True)), theirs)
            for key, mine_value, their_value in zip(current_net.out_keys, own, their, strict=True):
                value = torch.cat([mine_value, their_value]).index_select(0, split.order)
                td.set(key, value.view(*agents, *value.shape[1:]))
        td = self.current_policy.sampling(td)  # sample actions and their log-probabilities
        td.set((g, "frozen"), split.flag.clone())
        return td
