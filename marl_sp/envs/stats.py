"""Episode statistics over collected batches, for any grouped env.

Per group: the mean episode return per agent (RLlib's ``policy_reward_mean``) and the team's sum; over all
agents the summed return (RLlib's ``episode_reward_mean``); and whatever the env's task adds
(``marl_sp.envs.tasks``: e.g. attacks and hits), from per-step counts summed over each episode.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from marl_sp.envs.tasks import (
    EPISODE_REWARD,
    EPISODES,
    FROZEN_REWARD_PER_AGENT,
    REWARD,
    REWARD_PER_AGENT,
    TEAM_RETURN,
    Task,
)


class EpisodeStats:
    """Accumulates per-world, per-agent returns across batches; reports each finished episode once.

    ``update`` takes a collector batch of shape ``[num_envs, T]`` (or ``[T]`` with one world), adds its
    rewards (and the task's step counts) to the running sums and returns one record per episode that ended
    in it. Episodes that straddle batches are carried over, so no episode is cut in two. Episodes that did
    not start at the episode's first step (a staggered world's shortened first episode: the env's root
    ``episode_step`` says so) are left out: they are not whole episodes.

    In a self-playing group (its batch has ``(group, "frozen")``), ``<group>/reward_per_agent`` is the
    current policy's agents' only and ``<group>/frozen_reward_per_agent`` the snapshot's: each agent's
    return is split by who controlled it at each step, and each agent counts towards either side by the
    share of its steps it played there (so an agent frozen for half the episode counts half).
    """

    def __init__(self, groups: dict[str, int], num_envs: int, task: Task) -> None:
        self.groups = dict(groups)
        self.num_envs = num_envs
        self.task = task
        # float64: thousands of -0.2 penalties summed in float32 drift off the whole number of hits
        zeros = {g: torch.zeros(num_envs, n, dtype=torch.float64) for g, n in self.groups.items()}
        self._returns = {g: z.clone() for g, z in zeros.items()}
        self._frozen_returns = {g: z.clone() for g, z in zeros.items()}
        self._acted = {g: z.clone() for g, z in zeros.items()}  # steps each agent was in play
        self._frozen_steps = {g: z.clone() for g, z in zeros.items()}  # ... of them played by the snapshot
        self._sums: dict[str, torch.Tensor] = {}
        self._length = torch.zeros(num_envs, dtype=torch.long)  # steps of the episode under way
        self._partial = torch.zeros(num_envs, dtype=torch.bool)  # it did not start at the first step
        self.selfplay_groups: set[str] = set()
        self.shortened = 0  # episodes left out because they did not start at the first step

    @classmethod
    def for_env(cls, env, task: Task) -> EpisodeStats:
        """Statistics of a grouped env, with its task's own."""
        groups = {group: len(agents) for group, agents in env.group_map.items()}
        return cls(groups, env.batch_size.numel() or 1, task)

    def update(self, batch: TensorDictBase) -> list[dict[str, float]]:
        if batch.ndim == 1:
            batch = batch.unsqueeze(0)
        keys = [("next", "done"), "episode_step", *self.task.batch_keys()]
        for g in self.groups:
            keys += [("next", g, "reward"), (g, "mask"), (g, "frozen")]
        batch = batch.select(*keys, strict=False).to("cpu")  # not the observations
        done = batch.get(("next", "done")).reshape(self.num_envs, -1)
        episode_step = batch.get("episode_step", None)
        if episode_step is not None:
            episode_step = episode_step.reshape(self.num_envs, -1)
        per_step, acted, frozen = {}, {}, {}
        for g in self.groups:
            per_step[g] = batch.get(("next", g, "reward")).squeeze(-1).double()
            mask = batch.get((g, "mask"), None)
            acted[g] = torch.ones_like(per_step[g]) if mask is None else mask.double()
            if (g, "frozen") in batch.keys(include_nested=True):
                self.selfplay_groups.add(g)
                frozen[g] = batch.get((g, "frozen")).double() * acted[g]
        counts = self.task.step_counts(batch)
        for name in counts:
            self._sums.setdefault(name, torch.zeros(self.num_envs, dtype=torch.float64))
        episodes = []
        for w in range(self.num_envs):
            start = 0
            for t in done[w].nonzero().flatten().tolist() + [None]:
                stop = None if t is None else t + 1
                if self._length[w] == 0 and episode_step is not None and start < done.shape[1]:
                    self._partial[w] = bool(episode_step[w, start] > 0)
                self._length[w] += (done.shape[1] if stop is None else stop) - start
                for g, r in per_step.items():
                    self._returns[g][w] += r[w, start:stop].sum(0)
                    self._acted[g][w] += acted[g][w, start:stop].sum(0)
                    if g in frozen:
                        f = frozen[g][w, start:stop]
                        self._frozen_returns[g][w] += (r[w, start:stop] * f).sum(0)
                        self._frozen_steps[g][w] += f.sum(0)
                for name, c in counts.items():
                    self._sums[name][w] += c[w, start:stop].sum()
                if t is None:
                    break
                record = self._finish(w)
                if record is not None:
                    episodes.append(record)
                start = stop
        return episodes

    def _finish(self, w: int) -> dict[str, float] | None:
        """World ``w``'s episode record (None for a shortened one), its sums cleared for the next."""
        record: dict[str, float] = {}
        sides: dict[str, dict[str, float]] = {}
        total = 0.0
        for g, returns in self._returns.items():
            team = float(returns[w].sum())
            acted = self._acted[g][w].clamp(min=1.0)  # an agent never in play counts as the current's
            frozen_share = self._frozen_steps[g][w] / acted
            frozen_return = self._frozen_returns[g][w].clone()
            record[f"{g}/{REWARD_PER_AGENT}"] = _per_agent(returns[w] - frozen_return, 1.0 - frozen_share)
            if g in self.selfplay_groups:
                record[f"{g}/{FROZEN_REWARD_PER_AGENT}"] = _per_agent(frozen_return, frozen_share)
            record[f"{g}/{TEAM_RETURN}"] = team
            # each side's part of the team, for the task's statistics of the current policy's agents alone
            sides[g] = {
                "frozen_return": float(frozen_return.sum()),
                "frozen_agents": float(frozen_share.sum()),
            }
            sides[g]["agents"] = float(len(returns[w]))
            total += team
            for sums in (returns, self._frozen_returns[g], self._acted[g], self._frozen_steps[g]):
                sums[w] = 0.0
        record[EPISODE_REWARD] = total
        sums = {name: float(s[w]) for name, s in self._sums.items()}
        for s in self._sums.values():
            s[w] = 0.0
        partial = bool(self._partial[w])
        self._length[w], self._partial[w] = 0, False
        if partial:
            self.shortened += 1
            return None
        record.update(self.task.episode_stats(record, sums, sides))
        return record


def _per_agent(returns: torch.Tensor, shares: torch.Tensor) -> float:
    """Return per agent of one side: its agents' summed return over the number of agents it fielded."""
    agents = float(shares.sum())
    return float(returns.sum()) / agents if agents > 1e-9 else math.nan


def mean_records(records: list[dict[str, float]]) -> dict[str, float]:
    """The mean of each statistic over episodes (``episode_reward`` becomes ``episode_reward_mean``);
    NaNs (e.g. the snapshot's reward in an episode it did not play) are left out of a statistic's mean."""
    if not records:
        return {}
    keys = dict.fromkeys(k for r in records for k in r)
    means = {}
    for k in keys:
        values = [r[k] for r in records if k in r and not math.isnan(r[k])]
        means[k] = sum(values) / len(values) if values else math.nan
    means[REWARD] = means.pop(EPISODE_REWARD)
    means[EPISODES] = float(len(records))
    return means
