"""Gates (curators, Hernandez et al.'s G): what enters the menagerie and what leaves it.

A gate sees the menagerie and a candidate snapshot (the policy that collected the last batch, carrying
that batch's mean reward) and returns the events it caused, each ``(event, snapshot)`` with event one of
``admit``, ``reject``, ``evict``. Beside the rules, their decisions replayed from a run's
``menagerie.jsonl`` (``compared_decisions``, ``first_unlike_fifo``), ranked as the gates rank.
"""

from __future__ import annotations

import math
from typing import Any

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
    """A score as the gates rank it: an unknown one lowest."""
    return -math.inf if reward is None or math.isnan(float(reward)) else float(reward)


# ---------------------------------------------------------------- the decisions, replayed from the log


def first_unlike_fifo(events: list[dict[str, Any]]) -> int | None:
    """The first iteration at which a gate did what the naive scheme's FIFO gate would not: a reject, or
    an eviction of a member other than the oldest; None if it never did (a FIFO gate never does). Up to
    there its menagerie is the one the naive scheme holds; with the same seed and settings, and neither
    run resumed before (a resume reseeds the worlds), so is the whole run."""
    members: list[int] = []
    for e in events:
        if e["event"] == "reject" or (e["event"] == "evict" and members[:1] != [e["id"]]):
            return int(e["iteration"])
        if e["event"] == "evict":
            members.pop(0)
        elif e["event"] == "admit":
            members.append(e["id"])
    return None


def compared_decisions(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The max-reward gate's decisions that compared its candidate with a member, replayed from one
    group's events of ``menagerie.jsonl`` (in log order): each reject (the candidate against the
    lowest-scored member) and each admission that evicted the lowest member, as ``{"iteration", "event",
    "candidate", "member"}``. Members enter at ``admit`` with the score they were admitted with, take a
    later ``score`` event's, and leave at ``evict``; the lowest is the first of the lowest score (an
    unknown score lowest), as the gate takes it."""
    members: dict[int, float] = {}  # id -> score, in the order they entered
    evicted: dict[int, int] = {}  # iteration -> the member evicted there
    decisions = []
    for e in events:
        event, snapshot, iteration = e["event"], e["id"], e["iteration"]
        if event == "evict":
            evicted[iteration] = snapshot
            members.pop(snapshot, None)
        elif event == "reject" and members:
            lowest = min(members, key=lambda m: members[m])
            decisions.append(
                {"iteration": iteration, "event": event, "candidate": snapshot, "member": lowest}
            )
        elif event == "admit":
            if iteration in evicted:
                member = evicted.pop(iteration)
                decisions.append(
                    {"iteration": iteration, "event": event, "candidate": snapshot, "member": member}
                )
            members[snapshot] = _rank(e.get("reward"))
        elif event == "score" and snapshot in members:
            members[snapshot] = _rank(e.get("reward"))
    return decisions
