"""Episode statistics over collected batches, for any grouped env.

Per group: the mean episode return per agent (RLlib's ``policy_reward_mean``) and the team's sum; over all
agents the summed return (RLlib's ``episode_reward_mean``); and whatever the env's task adds
(``marl_sp.envs.tasks``: e.g. attacks and hits), from per-step counts summed over each episode.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from marl_sp.envs.tasks import Task


class EpisodeStats:
    """Accumulates per-world, per-agent returns across batches; reports each finished episode once.

    ``update`` takes a collector batch of shape ``[num_envs, T]`` (or ``[T]`` with one world), adds its
    rewards (and the task's step counts) to the running sums and returns one record per episode that ended
    in it. Episodes that straddle batches are carried over, so no episode is cut in two.
    """

    def __init__(self, groups: dict[str, int], num_envs: int, task: Task) -> None:
        self.groups = dict(groups)
        self.num_envs = num_envs
        self.task = task
        # float64: thousands of -0.2 penalties summed in float32 drift off the whole number of hits
        self._returns = {g: torch.zeros(num_envs, n, dtype=torch.float64) for g, n in self.groups.items()}
        self._sums: dict[str, torch.Tensor] = {}

    @classmethod
    def for_env(cls, env, task: Task) -> EpisodeStats:
        """Statistics of a grouped env, with its task's own."""
        groups = {group: len(agents) for group, agents in env.group_map.items()}
        return cls(groups, env.batch_size.numel() or 1, task)

    def update(self, batch: TensorDictBase) -> list[dict[str, float]]:
        if batch.ndim == 1:
            batch = batch.unsqueeze(0)
        keys = [("next", "done"), *[("next", g, "reward") for g in self.groups], *self.task.batch_keys()]
        batch = batch.select(*keys, strict=False).to("cpu")  # not the observations
        done = batch.get(("next", "done")).reshape(self.num_envs, -1)
        per_step = {g: batch.get(("next", g, "reward")).squeeze(-1).double() for g in self.groups}
        counts = self.task.step_counts(batch)
        for name in counts:
            self._sums.setdefault(name, torch.zeros(self.num_envs, dtype=torch.float64))
        episodes = []
        for w in range(self.num_envs):
            start = 0
            for t in done[w].nonzero().flatten().tolist() + [None]:
                stop = None if t is None else t + 1
                for g, r in per_step.items():
                    self._returns[g][w] += r[w, start:stop].sum(0)
                for name, c in counts.items():
                    self._sums[name][w] += c[w, start:stop].sum()
                if t is None:
                    break
                episodes.append(self._finish(w))
                start = stop
        return episodes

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
        sums = {name: float(s[w]) for name, s in self._sums.items()}
        for s in self._sums.values():
            s[w] = 0.0
        record.update(self.task.episode_stats(record, sums))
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
