"""Episode statistics over collected batches, for any grouped env.

Per group: the mean episode return per agent (RLlib's ``policy_reward_mean``) and the team's sum; over all
agents the summed return (RLlib's ``episode_reward_mean``). For Adversarial Pursuit also the predators'
attacks (tag actions, each costing ``tag_penalty``) and hits (attacks that land on a prey: +1 to the
predator, -1 to the prey), so that per episode

    predators' sum = hits + tag_penalty * attacks,   prey's sum = -hits,   all agents = tag_penalty * attacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase


@dataclass(frozen=True)
class AttackCounter:
    """Counts a group's attack actions (those numbered ``first_action`` and up) and the hits they score."""

    group: str = "predator"
    first_action: int = 5
    penalty: float = -0.2


class EpisodeStats:
    """Accumulates per-world, per-agent returns across batches; reports each finished episode once.

    ``update`` takes a collector batch of shape ``[num_envs, T]`` (or ``[T]`` with one world), adds its
    rewards to the running returns and returns one record per episode that ended in it. Episodes that
    straddle batches are carried over, so no episode is cut in two.
    """

    def __init__(self, groups: dict[str, int], num_envs: int, attack: AttackCounter | None = None) -> None:
        self.groups = dict(groups)
        self.num_envs = num_envs
        self.attack = attack
        # float64: thousands of -0.2 penalties summed in float32 drift off the whole number of hits
        self._returns = {g: torch.zeros(num_envs, n, dtype=torch.float64) for g, n in self.groups.items()}
        self._attacks = torch.zeros(num_envs, dtype=torch.float64)

    @classmethod
    def for_env(cls, env, name: str, tag_penalty: float = -0.2) -> EpisodeStats:
        """Statistics for a grouped env; Adversarial Pursuit also counts attacks and hits."""
        groups = {group: len(agents) for group, agents in env.group_map.items()}
        attack = AttackCounter(penalty=tag_penalty) if name == "adversarial_pursuit" else None
        return cls(groups, env.batch_size.numel() or 1, attack)

    def update(self, batch: TensorDictBase) -> list[dict[str, float]]:
        if batch.ndim == 1:
            batch = batch.unsqueeze(0)
        keys = [("next", "done"), *[("next", g, "reward") for g in self.groups]]
        if self.attack:
            keys += [(self.attack.group, "action"), (self.attack.group, "mask")]
        batch = batch.select(*keys, strict=False).to("cpu")  # not the observations
        done = batch.get(("next", "done")).reshape(self.num_envs, -1)
        rewards = {g: batch.get(("next", g, "reward")).squeeze(-1).double() for g in self.groups}
        attacks = self._attack_counts(batch) if self.attack else None
        episodes = []
        for w in range(self.num_envs):
            start = 0
            for t in done[w].nonzero().flatten().tolist() + [None]:
                stop = None if t is None else t + 1
                for g, r in rewards.items():
                    self._returns[g][w] += r[w, start:stop].sum(0)
                if attacks is not None:
                    self._attacks[w] += attacks[w, start:stop].sum()
                if t is None:
                    break
                episodes.append(self._finish(w))
                start = stop
        return episodes

    def _attack_counts(self, batch: TensorDictBase) -> torch.Tensor:
        group = self.attack.group
        actions = batch.get((group, "action"))
        attacked = actions >= self.attack.first_action
        mask = batch.get((group, "mask"), None)
        if mask is not None:
            attacked &= mask
        return attacked.sum(-1).double()

    def _finish(self, w: int) -> dict[str, float]:
        record: dict[str, float] = {}
        total = 0.0
        for g, returns in self._returns.items():
            team = float(returns[w].sum())
            record[f"{g}/reward_per_agent"] = float(returns[w].mean())
            record[f"{g}/team_return"] = team
            total += team
            returns[w] = 0.0
        record["episode_reward"] = total
        if self.attack:
            g = self.attack.group
            attacks = float(self._attacks[w])
            hits = float(round(record[f"{g}/team_return"] - self.attack.penalty * attacks))
            record[f"{g}/attacks"] = attacks
            record[f"{g}/hits"] = hits
            record[f"{g}/hit_rate"] = hits / attacks if attacks else 0.0
            self._attacks[w] = 0.0
        return record


def mean_records(records: list[dict[str, float]]) -> dict[str, float]:
    """The mean of each statistic over episodes (``episode_reward`` becomes ``episode_reward_mean``)."""
    if not records:
        return {}
    keys = records[0].keys()
    means = {k: sum(r[k] for r in records) / len(records) for k in keys}
    means["episode_reward_mean"] = means.pop("episode_reward")
    means["episodes"] = float(len(records))
    return means
