"""Gates (curators, Hernandez et al.'s G): what enters the menagerie and what leaves it.

A gate sees the menagerie and a candidate snapshot (the policy that collected the last batch, carrying
that batch's mean reward) and returns the events it caused, each ``(event, snapshot)`` with event one of
``admit``, ``reject``, ``evict``.
"""

from __future__ import annotations

import math

from marl_sp.selfplay.menagerie import Menagerie, Snapshot

Events = list[tuple[str, Snapshot]]


class Gate:
    """Base gate: subclasses decide through ``curate``."""

    name = "gate"

    def curate(self, menagerie: Menagerie, candidate: Snapshot) -> Events:
        raise NotImplementedError

    @staticmethod
    def _admit(menagerie: Menagerie, candidate: Snapshot, evict: Snapshot | None = None) -> Events:
        events: Events = []
        if evict is not None:
            menagerie.remove(evict)
            events.append(("evict", evict))
        menagerie.add(candidate)
        events.append(("admit", candidate))
        return events


class FIFOGate(Gate):
    """The paper's naive scheme: the current policy always enters; when full, the oldest member leaves."""

    name = "fifo"

    def curate(self, menagerie: Menagerie, candidate: Snapshot) -> Events:
        oldest = menagerie.members[0] if menagerie.full else None
        return self._admit(menagerie, candidate, evict=oldest)


class MaxRewardGate(Gate):
    """The paper's max-reward scheme: while not full the policy enters; once full it enters only if its
    mean reward is higher than the lowest member's, which then leaves (members of unknown reward rank
    lowest)."""

    name = "max_reward"

    def curate(self, menagerie: Menagerie, candidate: Snapshot) -> Events:
        if not menagerie.full:
            return self._admit(menagerie, candidate)
        lowest = min(menagerie.members, key=lambda m: _rank(m.reward))
        if _rank(candidate.reward) > _rank(lowest.reward):
            return self._admit(menagerie, candidate, evict=lowest)
        return [("reject", candidate)]


class RewardMarginGate(Gate):
    """Admit the current policy only once it beats the newest member's reward by ``margin``.

    The threshold rule of RLlib's and ML-Agents' self-play examples (a snapshot is added when the
    learner has clearly surpassed the last one), on reward rather than win rate so that it applies to
    mixed games; when full, the oldest member leaves.
    """

    name = "reward_margin"

    def __init__(self, margin: float = 0.0) -> None:
        self.margin = float(margin)

    def curate(self, menagerie: Menagerie, candidate: Snapshot) -> Events:
        newest = menagerie.members[-1] if len(menagerie) else None
        if newest is not None and not _rank(candidate.reward) > _rank(newest.reward) + self.margin:
            return [("reject", candidate)]
        oldest = menagerie.members[0] if menagerie.full else None
        return self._admit(menagerie, candidate, evict=oldest)


def _rank(reward: float | None) -> float:
    return -math.inf if reward is None or math.isnan(reward) else reward
