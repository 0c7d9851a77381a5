"""Tasks: what is specific to one env, in one place (as BenchMARL keeps it per task).

A ``Task`` holds an env's extra episode statistics, the metrics the progress bar and the report show (with
their default thresholds), and its cross-play setup (which two groups meet, what ranks them, the fixed
reference policies). ``make_task(env_cfg)`` picks it by the env's name; every env without a task of its own
gets the generic ``Task``: the episode returns only, and cross-play between its two groups if it has two.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from marl_sp.scripted import UniformRandomPolicy

#: The keys of an episode record (``marl_sp.envs.stats.EpisodeStats``), each group's under
#: ``<group>/<key>``: the return per agent of the current policy's agents and of a frozen snapshot's, and the
#: team's summed return; then the summed return of all agents, and its mean over episodes (RLlib's
#: ``episode_reward_mean``, the paper's metric) with the number of episodes (``mean_records``).
REWARD_PER_AGENT = "reward_per_agent"
FROZEN_REWARD_PER_AGENT = "frozen_reward_per_agent"
TEAM_RETURN = "team_return"
EPISODE_REWARD = "episode_reward"
REWARD = "episode_reward_mean"
EPISODES = "episodes"
#: The metrics.csv column of the number of episodes that ended in a row's iteration (``train.py``).
ENDED = "episodes_this_iteration"
#: Adversarial Pursuit's statistics of its predators (``AdversarialPursuit.episode_stats``), also under
#: ``<group>/<key>``.
ATTACKS = "attacks"
HITS = "hits"
HIT_RATE = "hit_rate"
HITS_PER_AGENT = "hits_per_agent"
CURRENT_HIT_RATE = "current_hit_rate"
FROZEN_HITS_PER_AGENT = "frozen_hits_per_agent"
FROZEN_HIT_RATE = "frozen_hit_rate"
_REWARD_TITLE = "Mean episode reward (sum over all agents, RLlib's episode_reward_mean)"


@dataclass(frozen=True)
class Metric:
    """A per-iteration metric (a ``metrics.csv`` column) as the report and the progress bar show it.

    ``short`` names it in the progress bar and in the report's ``--threshold-<short>`` flag; ``fmt``, when
    set, puts it in the progress bar; ``title``, when set, gives it a panel in the report's fig2;
    ``verdicts``: the report judges the paper's claims on it too (besides the paper's own metric);
    ``counts``: what it counts, in words, for the report's tables.
    """

    key: str
    short: str
    ylabel: str
    threshold: float | None = None
    title: str | None = None
    fmt: str | None = None
    verdicts: bool = False
    counts: str = ""


@dataclass(frozen=True)
class CrossPlay:
    """Two groups that meet in cross-play: every row group policy against every column group policy.

    ``scores`` are (short name, per-episode record key, title) of the tabulated statistics, the first of
    which ranks the matches (higher is better for the row group, lower for the column group);
    ``sides`` name the two groups' policies in tables and figures; ``references`` are the fixed policies
    (label -> module) each group also fields, by group.
    """

    groups: tuple[str, str]
    sides: tuple[str, str]
    scores: tuple[tuple[str, str, str], ...]
    references: dict[str, dict[str, nn.Module]] = field(default_factory=dict)


class Task:
    """An env without statistics of its own: episode returns (``marl_sp.envs.stats``) and nothing more."""

    def __init__(self, env_cfg: Mapping[str, Any]) -> None:
        self.name = str(env_cfg["name"])

    @property
    def metrics(self) -> tuple[Metric, ...]:
        return (
            Metric(REWARD, "reward", "episode reward (sum over all agents)", title=_REWARD_TITLE, fmt=".1f"),
        )

    # ------------------------------------------------ episode statistics

    def batch_keys(self) -> list[tuple[str, ...]]:
        """The batch entries ``step_counts`` reads."""
        return []

    def step_counts(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Per-world, per-step quantities ``[num_envs, T]`` that are summed over each episode."""
        return {}

    def episode_stats(
        self, record: dict[str, float], sums: dict[str, float], sides: dict[str, dict[str, float]]
    ) -> dict[str, float]:
        """One finished episode's statistics, from its returns (``record``), its ``step_counts`` sums and,
        per group, the snapshot's part of it (``sides[group]``: ``frozen_return``, the return of the steps
        a frozen snapshot played; ``frozen_agents``, how many agents' worth of steps it played; ``agents``).
        """
        return {}

    # ------------------------------------------------ cross-play

    def crossplay(self, env) -> CrossPlay | None:
        """Two groups meet, ranked by the first one's team return, each also against uniform random play."""
        groups = list(env.group_map)
        if len(groups) != 2:
            return None
        first, second = groups
        return CrossPlay(
            groups=(first, second),
            sides=(first, second),
            scores=((TEAM_RETURN, f"{first}/{TEAM_RETURN}", f"{first}'s team return per episode"),),
            references={g: {"random": UniformRandomPolicy.for_env(env, g)} for g in groups},
        )


class AdversarialPursuit(Task):
    """MAgent2 Adversarial Pursuit: predators' attacks and hits, and cross-play predators vs prey.

    An attack costs the predator ``tag_penalty``; a hit (an attack that lands on a prey) gives it +1 and
    the prey -1, so per episode

        predators' sum = hits + tag_penalty * attacks,  prey's sum = -hits,  all = tag_penalty * attacks,

    and hits follow from the predators' return and the number of attack actions. In a self-playing group
    the snapshot's agents' steps are counted apart: ``hits_per_agent`` and ``current_hit_rate`` are the
    current policy's agents' alone, ``frozen_*`` the snapshot's; ``hits`` is the whole team's.
    """

    GROUP = "predator"
    #: MAgent2 numbers a predator's moves (step radius 1: 5 cells) before its attacks; the engine's
    #: ``get_view2attack`` reports the same base (tests/test_envs.py).
    ATTACK_BASE = 5
    TAG_PENALTY = -0.2  # MAgent2's default

    def __init__(self, env_cfg: Mapping[str, Any]) -> None:
        super().__init__(env_cfg)
        self.tag_penalty = float(env_cfg.get("tag_penalty", self.TAG_PENALTY))

    @property
    def metrics(self) -> tuple[Metric, ...]:
        g = self.GROUP
        (reward,) = super().metrics
        attacks = (
            "the sum of every agent's episode return; a hit gives its predator +1 and its prey −1, so hits "
            f"cancel and it is {self.tag_penalty:g} x attacks: it counts attacks (fewer is higher), not "
            "hunting"
        )
        return (
            Metric(reward.key, reward.short, reward.ylabel, -700.0, reward.title, reward.fmt, counts=attacks),
            Metric(
                f"{g}/{HITS_PER_AGENT}",
                "hits-per-agent",
                "hits per episode per predator of the current policy",
                40.0,  # 1,000 hits of 25 predators
                f"Hits per predator of the current policy ({g}/{HITS_PER_AGENT})",
                verdicts=True,
                counts="the hits of the current policy's predators per episode, per predator it fielded "
                "(a frozen snapshot's agents left out)",
            ),
            Metric(
                f"{g}/{HITS}",
                "hits",
                "hits per episode (count)",
                1000.0,
                fmt=".0f",
                counts="the whole team's hits per episode, a frozen snapshot's agents included",
            ),
            Metric(
                f"{g}/{CURRENT_HIT_RATE}",
                "current-hit-rate",
                "hits per attack of the current policy (fraction)",
                0.5,
            ),
            Metric(f"{g}/{HIT_RATE}", "hit-rate", "hits per attack of the team (fraction)", 0.5, fmt=".2f"),
            Metric(f"{g}/{FROZEN_HITS_PER_AGENT}", "frozen-hits", "hits per episode per snapshot predator"),
            Metric(f"{g}/{TEAM_RETURN}", "team-return", "predator team return per episode", 0.0),
            Metric(
                f"prey/{REWARD_PER_AGENT}",
                "prey-reward",
                "prey return per agent per episode",
                title=f"Prey return per agent (prey/{REWARD_PER_AGENT})",
                counts="each prey's episode return: −1 a hit taken",
            ),
        )

    def batch_keys(self) -> list[tuple[str, ...]]:
        return [(self.GROUP, "action"), (self.GROUP, "mask")]

    def step_counts(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        attacked = batch.get((self.GROUP, "action")) >= self.ATTACK_BASE
        mask = batch.get((self.GROUP, "mask"), None)  # dead agents' actions do not count
        if mask is not None:
            attacked &= mask
        counts = {"attacks": attacked.sum(-1).double()}
        frozen = batch.get((self.GROUP, "frozen"), None)
        if frozen is not None:  # a self-playing group: the snapshot's attacks apart
            counts["frozen_attacks"] = (attacked & frozen.reshape(attacked.shape)).sum(-1).double()
        return counts

    def episode_stats(
        self, record: dict[str, float], sums: dict[str, float], sides: dict[str, dict[str, float]]
    ) -> dict[str, float]:
        g, attacks = self.GROUP, sums["attacks"]
        hits = float(round(record[f"{g}/{TEAM_RETURN}"] - self.tag_penalty * attacks))
        side = sides.get(g, {})
        frozen_attacks = sums.get("frozen_attacks", 0.0)
        frozen_hits = float(round(side.get("frozen_return", 0.0) - self.tag_penalty * frozen_attacks))
        frozen_agents = side.get("frozen_agents", 0.0)
        current_agents = side.get("agents", 1.0) - frozen_agents
        current_hits, current_attacks = hits - frozen_hits, attacks - frozen_attacks
        stats = {
            f"{g}/{ATTACKS}": attacks,
            f"{g}/{HITS}": hits,
            f"{g}/{HIT_RATE}": hits / attacks if attacks else 0.0,
            f"{g}/{HITS_PER_AGENT}": current_hits / current_agents if current_agents > 1e-9 else math.nan,
            f"{g}/{CURRENT_HIT_RATE}": current_hits / current_attacks if current_attacks else 0.0,
        }
        if "frozen_attacks" in sums:
            played = frozen_agents > 1e-9
            stats[f"{g}/{FROZEN_HITS_PER_AGENT}"] = frozen_hits / frozen_agents if played else math.nan
            stats[f"{g}/{FROZEN_HIT_RATE}"] = frozen_hits / frozen_attacks if frozen_attacks else math.nan
        return stats

    def crossplay(self, env) -> CrossPlay:
        g = self.GROUP
        return CrossPlay(
            groups=(g, "prey"),
            sides=("predators", "prey"),
            scores=(
                (HITS, f"{g}/{HITS}", "Hits per episode"),
                (TEAM_RETURN, f"{g}/{TEAM_RETURN}", "Predators' team return per episode"),
                (HIT_RATE, f"{g}/{HIT_RATE}", "Hits per attack"),
            ),
            references={
                g: {
                    "greedy (scripted)": GreedyPredator.for_env(env),
                    "random": UniformRandomPolicy.for_env(env, g),
                },
                "prey": {"random": UniformRandomPolicy.for_env(env, "prey")},
            },
        )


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
    def for_env(cls, env, group: str = AdversarialPursuit.GROUP) -> GreedyPredator:
        """From the native backend's engine (``MAgentEnv``)."""
        engine = env.worlds[0].env
        handle = next(g.handle for g in env.groups if g.name == group)
        _, view2attack = engine.get_view2attack(handle)
        return cls(group, torch.as_tensor(view2attack), AdversarialPursuit.ATTACK_BASE)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get((self.group, "observation"))
        prey_in_reach = obs[..., self.rows, self.cols, 3] > 0  # [..., n_agents, n_cells]
        moves = torch.randint(0, self.n_moves, obs.shape[:-3], device=obs.device)
        first = prey_in_reach.float().argmax(-1)
        attack = self.actions[first]
        td.set((self.group, "action"), torch.where(prey_in_reach.any(-1), attack, moves))
        return td


TASKS: dict[str, type[Task]] = {"adversarial_pursuit": AdversarialPursuit}


def make_task(env_cfg: Mapping[str, Any]) -> Task:
    """The task of an env config (its ``name`` picks it; the generic ``Task`` for envs without one)."""
    return TASKS.get(str(env_cfg["name"]), Task)(env_cfg)


def known_metrics() -> dict[str, Metric]:
    """Every task's metrics by key (the report's threshold flags), the generic reward first."""
    out: dict[str, Metric] = {}
    for task in (Task, *TASKS.values()):
        for metric in task({"name": ""}).metrics:
            out.setdefault(metric.key, metric)
    return out
