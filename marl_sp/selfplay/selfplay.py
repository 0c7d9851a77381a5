"""Self-play for one group (Hernandez et al.'s Algorithm 1): menagerie, sampling distribution, gate.

Per iteration, around the usual collect-and-update step of that group:

1. the batch is collected with the current policy and, per ``role``, the sampled past policy;
2. every ``gate_every`` iterations the gate considers the policy that collected it (its parameters before
   the update), carrying the reward ``selfplay.reward`` reads for it (``rewards.py``: its batch, the
   smoothed episode reward of the group, or seeded evaluation episodes); with ``keep_candidates`` the
   candidate and the policies it played against are kept (``CandidateArchive``), admitted or not;
3. the group learns from the transitions of its current policy only;
4. every ``resample_every`` iterations the sampler draws the past policy for the next ones.

How the sampled policy plays is its ``Role``'s (``roles.py``: teammates, opponents, restart).

Nothing here changes the caller's actors: ``make_selfplay`` returns ``SelfPlays``, one ``SelfPlay`` per
self-playing group (none under ``selfplay=none``), each with its own ``SelfPlayActor`` around that group's
policy, and ``collection_policy`` composes the policy that collects from them, so the wiring cannot be done
in an order that loses the frozen agents. The training loop calls ``SelfPlays`` once per step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn

from marl_sp.building import build, check_like, check_mapping, check_numbers, check_value
from marl_sp.envs.tasks import REWARD_PER_AGENT
from marl_sp.ppo import CollectingActor, GroupPolicy, current_policy_steps
from marl_sp.run import RunDir, append_jsonl
from marl_sp.selfplay.actor import SelfPlayActor
from marl_sp.selfplay.menagerie import CandidateArchive, Menagerie, Snapshot, check_member
from marl_sp.selfplay.rewards import RewardContext, reward_node


@dataclass(frozen=True)
class SelfPlayContext:
    """What self-play takes from the run: the env's groups, the worlds of a batch, where to write, the seed,
    and what the gate's reward reads (``rewards.RewardContext``)."""

    group_sizes: Mapping[str, int]  # the env's agents per group
    num_envs: int  # the worlds of a batch
    episode_length: int | None  # the env's max_cycles: a policy's reward is measured per episode
    run_dir: Path
    seed: int = 0
    smoothing_episodes: int = 100  # selfplay/reward=smoothed's episodes
    actors: Mapping[str, nn.Module] = field(default_factory=dict)  # every group's current actor
    make_eval_env: Callable[[int], Any] | None = None  # worlds -> an env, for selfplay/reward=evaluation
    task: Any = None


class SelfPlay:
    """Self-play of one group: a ``Menagerie``, a ``Gate``, a ``Sampler`` and a ``Role``, built from the
    scheme's ``settings``."""

    def __init__(
        self, group: str, actor: SelfPlayActor, settings: SelfPlaySettings, context: SelfPlayContext
    ) -> None:
        self.group, self.actor = group, actor
        self.gate, self.sampler, self.role = (
            build(p) for p in (settings.gate, settings.sampler, settings.role)
        )
        self.num_envs, self.n_agents = context.num_envs, context.group_sizes[group]
        self.episode_length = context.episode_length
        self.role.check_group(group, self.n_agents, self.num_envs)
        self.run_dir = context.run_dir
        run = RunDir(context.run_dir)
        self.menagerie = Menagerie(
            settings.size, run.menagerie(group), self.run_dir, template=TensorDict.from_module(actor.current)
        )
        self.log_path = run.menagerie_log
        # selfplay.keep_candidates: every gated candidate kept, for an independent evaluation
        self.candidates = (
            CandidateArchive(run.kept_candidates(group), self.run_dir) if settings.keep_candidates else None
        )
        self.reward = build(settings.reward)
        self.reward.bind(
            RewardContext(
                group,
                reward_window=settings.reward_window,
                smoothing_episodes=context.smoothing_episodes,
                policies=context.actors,
                make_env=context.make_eval_env,
                task=context.task,
            )
        )
        self.gate_every = settings.gate_every
        self.generator = torch.Generator().manual_seed(
            context.seed + 1000 * (settings.groups.index(group) + 1)
        )
        self.sampled: Snapshot | None = None
        self.restarted_from: int | None = None  # set while the current policy is exactly a member

    # ------------------------------------------------------------------ the loop's hooks
    def start(self, iteration: int) -> None:
        """Algorithm 1, line 1: the menagerie starts with the initial policy (reward not yet known)."""
        first = self.menagerie.snapshot(self.actor.current, iteration, math.nan)
        self.menagerie.add(first)
        self._drop_void_candidates()
        self._log(iteration, "admit", first, math.nan)
        # The first batch is collected by exactly these parameters: it scores this member rather than
        # admitting a second copy of it (which naive sampling would then draw twice as often).
        self.restarted_from = first.id
        self.resample(iteration)

    def after_collection(
        self, iteration: int, batch: TensorDictBase, episodes: list[dict[str, float]] = ()
    ) -> dict[str, float]:
        """Gate the policy that collected ``batch`` (every ``gate_every`` iterations); tell the sampler how
        it fared. ``episodes``: the episode records (``EpisodeStats``) that ended in ``batch``."""
        reward = self.own_reward(batch)
        key = f"{self.group}/{REWARD_PER_AGENT}"
        self.reward.observe(reward, [e[key] for e in episodes if key in e])
        if self.sampled is not None:
            self.sampler.observe(self.sampled, reward)
        if self.restarted_from is not None:  # these parameters are a member already: nothing to gate
            member = next((m for m in self.menagerie if m.id == self.restarted_from), None)
            if member is not None and math.isnan(member.reward):  # the initial policy's reward, now known
                member.reward = score = self.reward.score(self.actor.current)
                self._log(iteration, "score", member, score)
            self.restarted_from = None
        elif iteration % self.gate_every == 0:
            smoothed = self.reward.score(self.actor.current)
            candidate = self.menagerie.snapshot(self.actor.current, iteration, smoothed)
            if self.candidates is not None:  # its match: the policies the gate's evaluation played
                self.candidates.keep(
                    candidate.id, {**self.reward.context.policies, self.group: self.actor.current}
                )
            for event, snapshot in self.gate.curate(self.menagerie, candidate):
                # an eviction happens before its admission: log the members as they stood then
                before_admit = [m for m in self.menagerie.summary() if m["id"] != candidate.id]
                self._log(
                    iteration, event, snapshot, smoothed, members=before_admit if event == "evict" else None
                )
        return {"own_reward": reward}

    def resample(self, iteration: int) -> None:
        """Draw the past policy for the next iterations and put it in its role."""
        if iteration % self.role.resample_every:
            return
        self.sampled = self.sampler.sample(self.menagerie, self.generator)
        self._log(iteration, "sample", self.sampled, math.nan)
        self.actor.frozen = None
        if self.sampled is None:
            return
        restarted = self.role.draw(
            self.actor, self.sampled, num_envs=self.num_envs, n_agents=self.n_agents, generator=self.generator
        )
        if restarted:
            self.restarted_from = self.sampled.id

    def metrics(self) -> dict[str, float]:
        rewards = [m.reward for m in self.menagerie if not math.isnan(m.reward)]
        return {
            "menagerie_size": float(len(self.menagerie)),
            "sampled_id": float(self.sampled.id) if self.sampled is not None else -1.0,
            "menagerie_reward_mean": sum(rewards) / len(rewards) if rewards else math.nan,
        }

    # ------------------------------------------------------------------ helpers
    def own_reward(self, batch: TensorDictBase) -> float:
        """Mean episode return per agent of the agents the current policy controlled in ``batch``.

        Measured as the mean reward per agent step times the episode length, so that it is the return
        of exactly the parameters that collected the batch even when episodes span several batches.
        """
        reward = batch.get(("next", self.group, "reward")).squeeze(-1)
        mine = current_policy_steps(batch.get(self.group))
        steps = mine.sum()
        return float(reward[mine].sum() / steps * self.episode_length) if steps else math.nan

    def _log(
        self,
        iteration: int,
        event: str,
        snapshot: Snapshot | None,
        reward: float,
        members: list | None = None,
    ) -> None:
        record = {
            "iteration": iteration,
            "group": self.group,
            "event": event,
            "id": None if snapshot is None else snapshot.id,
            "reward": None if math.isnan(reward) else reward,
            "snapshot_reward": None if snapshot is None or math.isnan(snapshot.reward) else snapshot.reward,
            "members": self.menagerie.summary() if members is None else members,
        }
        append_jsonl(self.log_path, record, self.run_dir)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "menagerie": self.menagerie.state_dict(),
            "sampled": None if self.sampled is None else self.sampled.meta(),
            "frozen": self.actor.frozen,
            "restarted_from": self.restarted_from,
            "gate_reward": self.reward.state_dict(),
            "generator": self.generator.get_state(),
        }

    def check_state(self, state: Any, key: str) -> None:
        """A saved ``state_dict()`` before it is loaded: the menagerie's (``Menagerie.check_state``), the
        draw's metadata, a frozen mask of this run's worlds and agents, the gate reward's numbers and the
        generator's state; else a ValueError naming the key."""
        # gate_reward: absent from checkpoints of a version before selfplay.reward ("rewards" then)
        check_mapping(key, state, ("menagerie", "sampled", "frozen", "restarted_from", "generator"))
        self.menagerie.check_state(state["menagerie"], f"{key}.menagerie")
        if state["sampled"] is not None:
            check_member(state["sampled"], f"{key}.sampled")
        if state["frozen"] is not None:
            frozen = torch.zeros(self.num_envs, self.n_agents, dtype=torch.bool)
            check_like(f"{key}.frozen", state["frozen"], frozen)
        check_value(f"{key}.restarted_from", state["restarted_from"], int | None)
        for name in ("gate_reward", "rewards"):
            check_numbers(f"{key}.{name}", state.get(name, {}))
        check_like(f"{key}.generator", state["generator"], self.generator.get_state())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sampled = state["sampled"]
        self.menagerie.load_state_dict(state["menagerie"], keep={sampled["id"]} if sampled else None)
        self._drop_void_candidates()
        self.sampled = None
        if sampled is not None:
            members = {m.id: m for m in self.menagerie}
            # a draw evicted since it was drawn still plays until the next draw: read it from its folder
            self.sampled = members.get(sampled["id"]) or self.menagerie.read(sampled)
            self.role.resume(self.actor, self.sampled)
        self.actor.frozen = state["frozen"]
        self.restarted_from = state["restarted_from"]
        # a checkpoint from before selfplay.reward: its batch rewards (its "rewards") were the gate's
        self.reward.load_state_dict(state.get("gate_reward", {"rewards": state.get("rewards", [])}))
        self.generator.set_state(state["generator"])

    def _drop_void_candidates(self) -> None:
        """Candidates kept by a run killed after the checkpoint it starts from: their ids come again."""
        if self.candidates is not None:
            self.candidates.drop_from(self.menagerie.next_id)

    def kept_snapshots(self) -> set[int]:
        """Snapshot folders to keep besides the members': the draw that is playing."""
        return {self.sampled.id} if self.sampled is not None else set()


@dataclass
class SelfPlaySettings:
    """The keys of a self-play scheme (``conf/selfplay/``) besides its parts, with their types and ranges.

    ``gate``, ``sampler`` and ``role`` are the configs of those parts; each is checked by its own class.
    """

    name: str = "none"
    groups: list[str] | str | None = field(default_factory=list)  # the groups that self-play
    size: int | None = None  # the menagerie's capacity
    reward_window: int = 1  # iterations of the candidate's own reward averaged by selfplay/reward=batch
    gate_every: int = 1  # iterations between the gate's decisions
    equal_learning: bool = False  # extra worlds give the group the baseline's transitions (equal_learning)
    keep_candidates: bool = False  # keep every gated candidate's match in the run dir (CandidateArchive)
    reward: dict | str | None = None  # what the gate reads as the candidate's reward (rewards.py)
    gate: dict | None = None
    sampler: dict | None = None
    role: dict | None = None

    def __post_init__(self) -> None:
        groups = self.groups or []
        self.groups = [groups] if isinstance(groups, str) else list(groups)
        if self.name != "none" and not self.groups:
            raise ValueError(
                f"selfplay.groups=[] under selfplay={self.name}: must name at least one group that "
                "self-plays (or use selfplay=none)"
            )
        if len(set(self.groups)) < len(self.groups):
            raise ValueError(f"selfplay.groups={self.groups}: must name each group once")
        if not self.groups:
            return
        self.reward = reward_node(self.reward)  # a bad name fails here, naming the choices
        for key in ("equal_learning", "keep_candidates"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"selfplay.{key}={getattr(self, key)!r}: must be true or false")
        for key in ("size", "reward_window", "gate_every"):
            value = getattr(self, key)
            if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                raise ValueError(f"selfplay.{key}={value!r}: must be an integer >= 1")

    def check_parts(self) -> None:
        """The ranges of the gate, sampler, role and reward the scheme names, built as settings alone (their
        types are the schemas'), before any env or network exists."""
        if not self.groups:
            return
        for part in (self.gate, self.sampler, self.role, self.reward):
            if part is not None:
                build(OmegaConf.create(part))

    @classmethod
    def from_config(cls, node: Mapping[str, Any]) -> SelfPlaySettings:
        """The settings of a scheme's config (a mapping or a config node), naming a key the scheme does
        not have."""
        node = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)
        keys = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in node if k not in keys and not str(k).startswith("_"))
        if unknown:
            raise ValueError(f"selfplay.{unknown[0]}: unknown key; choices: {sorted(keys)}")
        return cls(**{k: v for k, v in node.items() if k in keys})


class SelfPlays(Mapping[str, SelfPlay]):
    """Every self-playing group's ``SelfPlay``, by group, behind one call per step of the training loop;
    empty (every call does nothing) under ``selfplay=none``."""

    def __init__(self, by_group: Mapping[str, SelfPlay] | None = None) -> None:
        self.by_group = dict(by_group or {})

    def __getitem__(self, group: str) -> SelfPlay:
        return self.by_group[group]

    def __iter__(self) -> Iterator[str]:
        return iter(self.by_group)

    def __len__(self) -> int:
        return len(self.by_group)

    def start(self, iteration: int = 0) -> None:
        """A fresh run: each menagerie starts with the initial policy, and the first draw is made."""
        for sp in self.values():
            sp.start(iteration)

    def observe(self, iteration: int, batch: TensorDictBase, episodes: list[dict[str, float]]) -> dict:
        """The batch of ``iteration`` collected (before the update): each group gates the policy that
        collected it; its metrics, as ``<group>/<metric>``."""
        return {
            f"{g}/{k}": v
            for g, sp in self.items()
            for k, v in {**sp.after_collection(iteration, batch, episodes), **sp.metrics()}.items()
        }

    def after_update(self, iteration: int) -> None:
        """``iteration`` done: each group draws its past policy for the next ones (when its role says)."""
        for sp in self.values():
            sp.resample(iteration)

    def state_dict(self) -> dict[str, dict[str, Any]]:
        return {g: sp.state_dict() for g, sp in self.items()}

    def load_state_dict(self, state: Mapping[str, dict[str, Any]]) -> None:
        for group, sp in self.items():
            sp.load_state_dict(state[group])

    def after_checkpoint(self) -> None:
        """A checkpoint is safely written: delete the snapshot folders it no longer refers to (neither a
        member nor the draw that is playing)."""
        for sp in self.values():
            sp.menagerie.collect_garbage(keep=sp.kept_snapshots())


def make_selfplay(
    settings: SelfPlaySettings, policies: Mapping[str, GroupPolicy], context: SelfPlayContext
) -> SelfPlays:
    """One ``SelfPlay`` per group in ``settings.groups`` (a ``conf/selfplay/`` scheme); none for ``none``.

    Each wraps its group's policy (from ``policies``, which is left as it is) in a ``SelfPlayActor`` of
    its own; ``collection_policy`` puts those actors in the policy that collects.
    """
    if not settings.groups:
        return SelfPlays()
    unknown = [g for g in settings.groups if g not in context.group_sizes]
    if unknown:
        raise ValueError(
            f"selfplay.groups {unknown} are not groups of this env; choices: {list(context.group_sizes)}"
        )
    if not context.episode_length:
        raise ValueError(
            "self-play needs the env's episode length (env.max_cycles) to measure a policy's reward"
        )
    return SelfPlays(
        {
            group: SelfPlay(
                group,
                SelfPlayActor(
                    group, policies[group], num_envs=context.num_envs, n_agents=context.group_sizes[group]
                ),
                settings,
                context,
            )
            for group in settings.groups
        }
    )


def equal_learning(settings: SelfPlaySettings, group_sizes: Mapping[str, int], num_envs: int) -> int:
    """The worlds a batch is collected from under ``selfplay.equal_learning``: ``num_envs`` (the baseline's),
    or more, so that every self-playing group's current policy acts in at least as many agent steps as the
    whole group does in ``num_envs`` worlds (the role's frozen agents take the rest). The learners are then
    limited to the baseline's transitions (``limit_learning``), so every group takes the baseline's SGD steps
    on the baseline's number of transitions per iteration; the extra worlds' env steps are self-play's
    overhead (``extra_env_steps``), like the gate's evaluation episodes."""
    if not settings.groups or not settings.equal_learning:
        return num_envs
    role = build(settings.role)
    return max(
        role.equal_learning_worlds(num_envs, group_sizes[g]) for g in settings.groups if g in group_sizes
    )


def limit_learning(
    learners: Mapping[str, Any], selfplay: Mapping[str, SelfPlay], rows: int, steps: int
) -> None:
    """Under ``selfplay.equal_learning``: a self-playing group learns from at most the baseline's
    transitions (``steps`` env steps of all its agents), the other groups from the baseline's worlds alone
    (the first ``rows`` rows of a batch)."""
    for group, learner in learners.items():
        if group in selfplay:
            learner.max_transitions = steps * learner.n_agents
        else:
            learner.learn_rows = rows


def collection_policy(
    policies: Mapping[str, GroupPolicy], selfplay: Mapping[str, SelfPlay]
) -> TensorDictSequential:
    """The policy that collects: each group's actor (in ``policies``' order, the env's groups), a
    self-playing group's ``SelfPlayActor`` in place of its own; each checks that the logits it samples from
    are finite (``marl_sp.ppo.check_outputs``)."""
    stray = [g for g in selfplay if g not in policies]
    if stray:
        raise ValueError(f"self-playing groups {stray} have no policy; groups: {list(policies)}")
    for group, sp in selfplay.items():
        if sp.actor.current_policy is not policies[group]:
            raise ValueError(f"group {group!r}'s SelfPlayActor wraps another policy than the one that learns")
    return TensorDictSequential(
        *(selfplay[g].actor if g in selfplay else CollectingActor(g, p) for g, p in policies.items())
    )
