"""Policy sampling distributions (Hernandez et al.'s Omega): which past policy plays next.

Every sampler defines its distribution over the menagerie's members (and ``None``, the current policy
itself, where it gives it a share) in ``distribution``; drawing from it is shared.
"""

from __future__ import annotations

import math

import torch

from marl_sp.building import check_range
from marl_sp.selfplay.menagerie import Menagerie, Snapshot

Choice = Snapshot | None  # None: the current policy


class Sampler:
    name = "sampler"

    def distribution(self, menagerie: Menagerie) -> list[tuple[Choice, float]]:
        raise NotImplementedError

    def sample(self, menagerie: Menagerie, generator: torch.Generator | None = None) -> Choice:
        if len(menagerie) == 0:
            return None
        choices = self.distribution(menagerie)
        probs = torch.tensor([p for _, p in choices], dtype=torch.float64)
        index = int(torch.multinomial(probs / probs.sum(), 1, generator=generator))
        return choices[index][0]

    def observe(self, snapshot: Snapshot, current_reward: float) -> None:
        """Told how the current policy fared in a batch the snapshot played in (PFSP uses it)."""


class UniformSampler(Sampler):
    """The paper's: every member equally likely."""

    name = "uniform"

    def distribution(self, menagerie: Menagerie) -> list[tuple[Choice, float]]:
        return [(m, 1.0 / len(menagerie)) for m in menagerie]


class LatestSampler(Sampler):
    """Always the newest member."""

    name = "latest"

    def distribution(self, menagerie: Menagerie) -> list[tuple[Choice, float]]:
        return [(menagerie.members[-1], 1.0)]


class LatestRatioSampler(Sampler):
    """ML-Agents' rule: with probability ``p`` the current policy, else a uniformly drawn member."""

    name = "latest_ratio"

    def __init__(self, p: float = 0.5) -> None:
        check_range("selfplay.sampler.p", p, 0, 1)
        self.p = p

    def distribution(self, menagerie: Menagerie) -> list[tuple[Choice, float]]:
        rest = (1.0 - self.p) / len(menagerie)
        return [(None, self.p)] + [(m, rest) for m in menagerie]


class DeltaUniformSampler(Sampler):
    """Bansal et al.'s delta-uniform: uniform over the newest ``(1 - delta)`` share of the menagerie."""

    name = "delta_uniform"

    def __init__(self, delta: float = 0.5) -> None:
        check_range("selfplay.sampler.delta", delta, 0, 1, high_open=True)
        self.delta = delta

    def distribution(self, menagerie: Menagerie) -> list[tuple[Choice, float]]:
        keep = max(1, math.ceil((1.0 - self.delta) * len(menagerie)))
        newest = menagerie.members[-keep:]
        return [(m, 1.0 / keep) for m in newest]


WEIGHTINGS = {
    "hard": lambda x: (1.0 - x) ** 2,  # focus on the members the current policy cannot beat
    "variance": lambda x: x * (1.0 - x),  # focus on even matches
    "linear": lambda x: 1.0 - x,
}


class PFSPSampler(Sampler):
    """AlphaStar's prioritized fictitious self-play: P(member B) proportional to f(x_B).

    ``x_B`` estimates how often the current policy beats B: after each batch B played in, the current
    policy's mean reward is compared with B's own (a win scores 1, a tie 0.5), averaged with rate
    ``ema`` into ``B.ratings["win_rate"]`` (0.5 before any game). In mixed games "beating" a past self
    means out-earning it, the reward share reading of the win rate.
    """

    name = "pfsp"

    def __init__(self, weighting: str = "hard", ema: float = 0.1, floor: float = 1e-3) -> None:
        if weighting not in WEIGHTINGS:
            raise ValueError(f"selfplay.sampler.weighting={weighting!r}: must be one of {sorted(WEIGHTINGS)}")
        check_range(
            "selfplay.sampler.ema", ema, 0, 1, low_open=True, note="(the rate of the win rate's mean)"
        )
        # the weights f(x) lie in [0, 1]; a floor of 0 lets every member's weight vanish at once
        check_range("selfplay.sampler.floor", floor, 0, 1, low_open=True)
        self.weighting, self.f, self.ema, self.floor = weighting, WEIGHTINGS[weighting], ema, floor

    def distribution(self, menagerie: Menagerie) -> list[tuple[Choice, float]]:
        weights = [max(self.f(m.ratings.get("win_rate", 0.5)), self.floor) for m in menagerie]
        total = sum(weights)
        return [(m, w / total) for m, w in zip(menagerie, weights, strict=True)]

    def observe(self, snapshot: Snapshot, current_reward: float) -> None:
        own = snapshot.reward
        if own is None or math.isnan(own) or math.isnan(current_reward):
            return
        outcome = 1.0 if current_reward > own else 0.5 if current_reward == own else 0.0
        x = snapshot.ratings.get("win_rate", 0.5)
        snapshot.ratings["win_rate"] = (1 - self.ema) * x + self.ema * outcome
        snapshot.ratings["games"] = snapshot.ratings.get("games", 0) + 1
