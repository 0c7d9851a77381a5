"""Self-play in Hernandez et al.'s terms: a ``Menagerie`` of past policies, a sampling distribution
(``Sampler``) that picks which past policy plays, and a gate (``Gate``) that curates the menagerie."""

from marl_sp.selfplay.gates import FIFOGate, Gate, MaxRewardGate, RewardMarginGate
from marl_sp.selfplay.menagerie import Menagerie, Snapshot
from marl_sp.selfplay.samplers import (
    DeltaUniformSampler,
    LatestRatioSampler,
    LatestSampler,
    PFSPSampler,
    Sampler,
    UniformSampler,
)
from marl_sp.selfplay.selfplay import ROLES, Role, SelfPlay, SelfPlayActor

__all__ = [
    "ROLES",
    "DeltaUniformSampler",
    "FIFOGate",
    "Gate",
    "LatestRatioSampler",
    "LatestSampler",
    "MaxRewardGate",
    "Menagerie",
    "PFSPSampler",
    "RewardMarginGate",
    "Role",
    "Sampler",
    "SelfPlay",
    "SelfPlayActor",
    "Snapshot",
    "UniformSampler",
]
