"""A self-playing group's actor in collection: its current policy, and a frozen snapshot where a role says."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from marl_sp.ppo import GroupPolicy
from marl_sp.selfplay.menagerie import Snapshot


class SelfPlayActor(TensorDictModuleBase):
    """A group's actor in collection: the current policy, and a frozen snapshot where ``frozen`` says.

    Each network runs only on its own agents (one actor's worth of compute); their distribution parameters
    (logits, or a Gaussian's loc and scale) go through the current policy's own TorchRL sampling module, so
    exploration settings apply as usual. The ``(group, "frozen")`` flag goes into the batch so the learner
    can leave the snapshot's transitions out.
    """

    def __init__(self, group: str, current: GroupPolicy) -> None:
        super().__init__()
        self.group = group
        self.current_policy = current
        self.frozen_policy = copy.deepcopy(current)  # one memo: its network stays its actor's submodule
        self.frozen_policy.actor.requires_grad_(False)
        self.current, self.frozen_actor = current.actor, self.frozen_policy.actor  # the modules, registered
        self.in_keys = list(current.actor.in_keys)
        self.out_keys = list(current.actor.out_keys) + [(group, "frozen")]
        self.frozen: torch.Tensor | None = None  # [num_envs, n_agents] bool, or None: nobody frozen

    def load_snapshot(self, snapshot: Snapshot) -> None:
        """The frozen agents act with ``snapshot`` from now on."""
        TensorDict.from_module(self.frozen_actor).data.copy_(snapshot.params)

    def restart_from(self, snapshot: Snapshot) -> None:
        """The current policy's parameters become ``snapshot``'s (training goes on from there)."""
        TensorDict.from_module(self.current).data.copy_(snapshot.params)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        g = self.group
        agents = td.get(g).batch_size  # [..., n_agents], whatever the observation's shape
        device = td.get((g, "observation")).device
        if self.frozen is None or not self.frozen.any():
            td = self.current(td)
            td.set((g, "frozen"), torch.zeros(agents, dtype=torch.bool, device=device))
            return td
        frozen = self.frozen.to(device).expand(agents)
        current_net, frozen_net = self.current_policy.network, self.frozen_policy.network
        flat = td.get(g).select(*[key[1:] for key in current_net.in_keys]).reshape(-1)
        flat_frozen = frozen.reshape(-1)
        mine, theirs = (~flat_frozen).nonzero().squeeze(1), flat_frozen.nonzero().squeeze(1)
        own = current_net(TensorDict({g: flat[mine]}, batch_size=mine.shape))
        with torch.no_grad():
            their = frozen_net(TensorDict({g: flat[theirs]}, batch_size=theirs.shape))
        for key in current_net.out_keys:  # (group, "logits") or (group, "loc"), (group, "scale")
            own_value = own.get(key)
            value = own_value.new_empty(flat.shape[0], *own_value.shape[1:])
            value[mine], value[theirs] = own_value, their.get(key)
            td.set(key, value.reshape(*agents, *own_value.shape[1:]))
        td = self.current_policy.sampling(td)  # sample actions and their log-probabilities
        td.set((g, "frozen"), frozen.clone())
        return td
