"""Fixed reference policies: uniformly random play, and a greedy predator that tags whatever is in reach."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import TensorSpec


class UniformRandomPolicy(nn.Module):
    """Uniformly random actions for one group, drawn from its action spec (nothing learned).

    Discrete or continuous alike: the spec's own ``rand`` (uniform over the categories, or over a Box's
    bounds), with torch's global RNG, so ``torch.manual_seed`` makes it repeatable. It acts on tensordicts of
    the env's batch size, as ``env.rollout`` gives them.
    """

    def __init__(self, group: str, action_spec: TensorSpec) -> None:
        super().__init__()
        self.group, self.action_spec = group, action_spec

    @classmethod
    def for_env(cls, env, group: str) -> UniformRandomPolicy:
        return cls(group, env.full_action_spec[group, "action"])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        device = td.get((self.group, "observation")).device
        td.set((self.group, "action"), self.action_spec.rand().to(device))
        return td


class GreedyPredator(nn.Module):
    """Adversarial Pursuit's scripted predator: attack a prey in reach, else move at random.

    ``view2attack`` is MAgent2's map from view cells to attack actions (``get_view2attack``); the
    observation's channel 3 marks the other team's presence.
    """

    def __init__(self, group: str, view2attack: torch.Tensor, attack_base: int, n_moves: int = 5) -> None:
        super().__init__()
        self.group, self.n_moves = group, n_moves
        cells = (view2attack >= 0).nonzero()
        self.register_buffer("rows", cells[:, 0])
        self.register_buffer("cols", cells[:, 1])
        self.register_buffer("actions", attack_base + view2attack[cells[:, 0], cells[:, 1]].long())

    @classmethod
    def for_env(cls, env, group: str = "predator") -> GreedyPredator:
        engine = env.worlds[0].env
        handle = next(g.handle for g in env.groups if g.name == group)
        base, view2attack = engine.get_view2attack(handle)
        return cls(group, torch.as_tensor(view2attack), base)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get((self.group, "observation"))
        prey_in_reach = obs[..., self.rows, self.cols, 3] > 0  # [..., n_agents, n_cells]
        moves = torch.randint(0, self.n_moves, obs.shape[:-3], device=obs.device)
        first = prey_in_reach.float().argmax(-1)
        attack = self.actions[first]
        td.set((self.group, "action"), torch.where(prey_in_reach.any(-1), attack, moves))
        return td
