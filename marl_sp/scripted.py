"""Fixed reference policies for any env: uniformly random play (env-specific ones live with their task,
``marl_sp.envs.tasks``)."""

from __future__ import annotations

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
