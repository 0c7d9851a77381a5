"""Self-play in Hernandez et al.'s terms: a ``Menagerie`` of past policies, a sampling distribution
(``Sampler``) that picks which past policy plays, a gate (``Gate``) that curates the menagerie, and the
``Role`` in which the sampled policy plays."""

from marl_sp.selfplay.actor import SelfPlayActor
from marl_sp.selfplay.gates import FIFOGate, Gate, MaxRewardGate, RewardMarginGate
from marl_sp.selfplay.menagerie import CandidateArchive, Menagerie, Snapshot
from marl_sp.selfplay.rewards import BatchReward, EvaluationReward, GateReward, SmoothedReward, WindowReward
from marl_sp.selfplay.roles import FrozenRole, Opponents, Restart, Role, Teammates
from marl_sp.selfplay.samplers import (
    DeltaUniformSampler,
    LatestRatioSampler,
    LatestSampler,
    PFSPSampler,
    Sampler,
    UniformSampler,
)
from marl_sp.selfplay.selfplay import (
    SelfPlay,
    SelfPlayContext,
    SelfPlays,
    SelfPlaySettings,
    collection_policy,
    make_selfplay,
)

__all__ = [
    "BatchReward",
    "CandidateArchive",
    "EvaluationReward",
    "GateReward",
    "SmoothedReward",
    "WindowReward",
    "DeltaUniformSampler",
    "FIFOGate",
    "FrozenRole",
    "Gate",
    "LatestRatioSampler",
    "LatestSampler",
    "MaxRewardGate",
    "Menagerie",
    "Opponents",
    "PFSPSampler",
    "Restart",
    "RewardMarginGate",
    "Role",
    "Sampler",
    "SelfPlay",
    "SelfPlayActor",
    "SelfPlayContext",
    "SelfPlaySettings",
    "SelfPlays",
    "Snapshot",
    "Teammates",
    "UniformSampler",
    "collection_policy",
    "make_selfplay",
]
