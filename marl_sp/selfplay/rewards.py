"""What the gate reads as a candidate's reward (``selfplay.reward``, ``conf/selfplay/reward/``).

The paper's gate compares "the reward" of the current policy with the menagerie's; which number that is
changes how often its decision is noise. Four readings:

- ``batch``: the mean episode return per agent of the agents the candidate controlled in the batch it
  collected (``SelfPlay.own_reward``), averaged over the last ``selfplay.reward_window`` batches;
- ``window``: the mean over the episodes that ended in the last ``iterations`` iterations (RLlib's 100
  episodes at the paper's 8 an iteration: 12.5);
- ``smoothed``: RLlib's ``policy_reward_mean``, the mean ``<group>/reward_per_agent`` (the current
  policy's agents only) over the last ``metrics_smoothing_episodes`` finished episodes: the paper's most
  plausible reading. It lags: those episodes were played by the last few iterations' policies;
- ``evaluation``: ``episodes`` seeded episodes of the candidate (the whole group) against the other groups'
  current policies, without learning; the same seeds every time, so two candidates meet the same worlds.

Each is a ``GateReward``: ``observe`` sees every iteration's data, ``score`` gives the candidate's reward
when the gate acts (every ``selfplay.gate_every`` iterations).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import nn

from marl_sp.building import check_bounds
from marl_sp.envs import MAX_WORLDS, WORLDS_WHY
from marl_sp.envs.tasks import REWARD_PER_AGENT
from marl_sp.episodes import play

#: ``selfplay.reward`` by name, the class each choice builds.
REWARDS = {
    "batch": "marl_sp.selfplay.BatchReward",
    "smoothed": "marl_sp.selfplay.SmoothedReward",
    "window": "marl_sp.selfplay.WindowReward",
    "evaluation": "marl_sp.selfplay.EvaluationReward",
}


@dataclass
class RewardContext:
    """What a gate reward may need from the run, handed over by ``SelfPlay`` from its ``SelfPlayContext``."""

    group: str
    reward_window: int = 1
    smoothing_episodes: int = 100
    policies: Mapping[str, nn.Module] = field(default_factory=dict)  # every group's current actor
    make_env: Callable[[int], Any] | None = None  # worlds -> a fresh env, in lockstep, for evaluation
    task: Any = None


class GateReward:
    """Base: the batch's reward, unless a subclass reads another."""

    name: ClassVar[str] = "gate_reward"

    def bind(self, context: RewardContext) -> None:
        self.context = context

    def observe(self, batch_reward: float, episode_rewards: Sequence[float]) -> None:
        """Every iteration: the candidate's batch reward and the group's episodes that ended."""

    def score(self, candidate: nn.Module) -> float:
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class BatchReward(GateReward):
    """The candidate's own batch (today's default before this choice existed), over ``reward_window``."""

    name = "batch"

    def bind(self, context: RewardContext) -> None:
        super().bind(context)
        self.rewards: deque[float] = deque(maxlen=context.reward_window)

    def observe(self, batch_reward: float, episode_rewards: Sequence[float]) -> None:
        self.rewards.append(batch_reward)

    def score(self, candidate: nn.Module) -> float:
        return sum(self.rewards) / len(self.rewards) if self.rewards else math.nan

    def state_dict(self) -> dict[str, Any]:
        return {"rewards": list(self.rewards)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rewards.extend(state.get("rewards", []))


class SmoothedReward(GateReward):
    """RLlib's ``policy_reward_mean`` over the last ``metrics_smoothing_episodes`` episodes; until the
    first episode ends, the candidate's batch reward."""

    name = "smoothed"

    def bind(self, context: RewardContext) -> None:
        super().bind(context)
        self.episodes: deque[float] = deque(maxlen=context.smoothing_episodes)
        self.last_batch = math.nan

    def observe(self, batch_reward: float, episode_rewards: Sequence[float]) -> None:
        self.last_batch = batch_reward
        self.episodes.extend(r for r in episode_rewards if not math.isnan(r))

    def score(self, candidate: nn.Module) -> float:
        return sum(self.episodes) / len(self.episodes) if self.episodes else self.last_batch

    def state_dict(self) -> dict[str, Any]:
        return {"episodes": list(self.episodes), "last_batch": self.last_batch}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.episodes.extend(state.get("episodes", []))
        self.last_batch = state.get("last_batch", math.nan)


class WindowReward(SmoothedReward):
    """The mean ``<group>/reward_per_agent`` of the episodes that ended in the last ``iterations``
    iterations; until the first episode ends, the candidate's batch reward.

    A window counted in iterations, not episodes: RLlib's 100 episodes span 12.5 iterations at the paper's 8
    episodes an iteration, but 50 at ``ppo_fast``'s 2, where they mostly hold earlier policies' play.
    """

    name = "window"

    def __init__(self, iterations: int = 12) -> None:
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise ValueError(f"selfplay.reward.iterations={iterations!r}: must be an integer >= 1")
        self.iterations = iterations

    def bind(self, context: RewardContext) -> None:
        super().bind(context)
        self.windows: deque[list[float]] = deque(maxlen=self.iterations)

    def observe(self, batch_reward: float, episode_rewards: Sequence[float]) -> None:
        self.last_batch = batch_reward
        self.windows.append([r for r in episode_rewards if not math.isnan(r)])

    def score(self, candidate: nn.Module) -> float:
        rewards = [r for window in self.windows for r in window]
        return sum(rewards) / len(rewards) if rewards else self.last_batch

    def state_dict(self) -> dict[str, Any]:
        return {"windows": [list(w) for w in self.windows], "last_batch": self.last_batch}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.windows.extend(state.get("windows", []))
        self.last_batch = state.get("last_batch", math.nan)


class EvaluationReward(GateReward):
    """``episodes`` seeded episodes of the candidate against the other groups' current policies.

    Played in an env of its own (``worlds`` worlds in lockstep, whole episodes), with the torch RNG forked
    so that training's random stream is left as it was.
    """

    name = "evaluation"

    def __init__(self, episodes: int = 8, worlds: int = 4, seed: int = 1234) -> None:
        for key, value in (("episodes", episodes), ("worlds", worlds)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"selfplay.reward.{key}={value!r}: must be an integer >= 1")
        check_bounds("selfplay.reward.worlds", worlds, 1, MAX_WORLDS, *WORLDS_WHY)
        self.episodes, self.worlds, self.seed = episodes, worlds, int(seed)
        self.env = None

    def bind(self, context: RewardContext) -> None:
        super().bind(context)
        if context.make_env is None or context.task is None:
            raise ValueError("selfplay/reward=evaluation needs an env factory and the task (train.py's)")

    def score(self, candidate: nn.Module, seed: int | None = None) -> float:
        values = [r[f"{self.context.group}/{REWARD_PER_AGENT}"] for r in self.records(candidate, seed)]
        return sum(values) / len(values) if values else math.nan

    @torch.no_grad()
    def records(self, candidate: nn.Module, seed: int | None = None) -> list[dict[str, float]]:
        """The episode records (``EpisodeStats``) of the ``episodes`` that ``score`` averages: torch and
        the worlds seeded with ``seed`` (default: ``self.seed``; world i gets the i-th seed of the env's
        chain from it, ``marl_sp.evaluate.world_seeds``), each world playing whole episodes from there."""
        context = self.context
        if self.env is None:
            self.env = context.make_env(self.worlds)
        policies = {g: candidate if g == context.group else p for g, p in context.policies.items()}
        seed = self.seed if seed is None else seed
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.env.set_seed(seed)
            records = play(self.env, policies, context.task, math.ceil(self.episodes / self.worlds))
        return records[: self.episodes]


def reward_node(value: Any) -> Any:
    """``selfplay.reward`` as a config node: a choice's name becomes that choice's class; anything else
    that is not a node is an error naming the value and the choices."""
    if value is None:
        return {"_target_": REWARDS["batch"]}
    if isinstance(value, str):
        if value not in REWARDS:
            raise ValueError(f"selfplay.reward={value!r}: must be one of {sorted(REWARDS)}")
        return {"_target_": REWARDS[value]}
    return value
