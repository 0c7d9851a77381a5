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

Nothing here changes the caller's actors: ``make_selfplay`` returns one ``SelfPlay`` per self-playing group,
each with its own ``SelfPlayActor`` around that group's policy, and ``collection_policy`` composes the
policy that collects from them, so the wiring cannot be done in an order that loses the frozen agents.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential

from marl_sp.building import build
from marl_sp.envs.tasks import REWARD_PER_AGENT
from marl_sp.ppo import GroupPolicy, current_policy_steps
from marl_sp.run import RunDir, append_jsonl
from marl_sp.selfplay.actor import SelfPlayActor
from marl_sp.selfplay.gates import Gate
from marl_sp.selfplay.menagerie import CandidateArchive, Menagerie, Snapshot
from marl_sp.selfplay.rewards import BatchReward, GateReward, RewardContext, reward_node
from marl_sp.selfplay.roles import Role
from marl_sp.selfplay.samplers import Sampler


class SelfPlay:
    """Self-play of one group: a ``Menagerie``, a ``Gate``, a ``Sampler`` and a ``Role``."""

    def __init__(
        self,
        group: str,
        actor: SelfPlayActor,
        *,
        size: int,
        gate: Gate,
        sampler: Sampler,
        role: Role,
        num_envs: int,
        n_agents: int,
        episode_length: int,
        directory: str | Path,
        log_path: str | Path,
        reward_window: int = 1,
        reward: GateReward | None = None,
        context: RewardContext | None = None,
        gate_every: int = 1,
        seed: int = 0,
        run_dir: str | Path | None = None,
        candidates: CandidateArchive | None = None,
    ) -> None:
        """``candidates``: where every gated candidate is kept (``selfplay.keep_candidates``); None keeps
        none."""
        role.check_group(group, n_agents, num_envs)
        self.group, self.actor, self.gate, self.sampler, self.role = group, actor, gate, sampler, role
        self.menagerie = Menagerie(size, directory, run_dir, template=TensorDict.from_module(actor.current))
        self.run_dir = run_dir
        self.num_envs, self.n_agents, self.episode_length = num_envs, n_agents, episode_length
        self.log_path = Path(log_path)
        self.rewards: deque[float] = deque(maxlen=reward_window)  # the batch rewards, for the log
        self.reward = reward if reward is not None else BatchReward()
        self.reward.bind(context or RewardContext(group, reward_window=reward_window))
        self.gate_every = gate_every
        self.generator = torch.Generator().manual_seed(seed)
        self.sampled: Snapshot | None = None
        self.restarted_from: int | None = None  # set while the current policy is exactly a member
        self.candidates = candidates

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
        self.rewards.append(reward)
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
            "rewards": list(self.rewards),
            "gate_reward": self.reward.state_dict(),
            "generator": self.generator.get_state(),
        }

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
        self.rewards.extend(state["rewards"])
        # a checkpoint from before selfplay.reward: its batch rewards were the gate's
        self.reward.load_state_dict(state.get("gate_reward", {"rewards": state["rewards"]}))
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
        if not isinstance(self.equal_learning, bool):
            raise ValueError(f"selfplay.equal_learning={self.equal_learning!r}: must be true or false")
        for key in ("size", "reward_window", "gate_every"):
            value = getattr(self, key)
            if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                raise ValueError(f"selfplay.{key}={value!r}: must be an integer >= 1")
        if not isinstance(self.keep_candidates, bool):
            raise ValueError(f"selfplay.keep_candidates={self.keep_candidates!r}: must be true or false")

    @classmethod
    def from_config(cls, node: Mapping[str, Any]) -> SelfPlaySettings:
        """The settings of a scheme's config (a mapping), naming a key the scheme does not have."""
        keys = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in node if k not in keys and not str(k).startswith("_"))
        if unknown:
            raise ValueError(f"selfplay.{unknown[0]}: unknown key; choices: {sorted(keys)}")
        return cls(**{k: v for k, v in node.items() if k in keys})


def make_selfplay(
    cfg,
    env,
    policies: Mapping[str, GroupPolicy],
    *,
    num_envs: int,
    episode_length: int | None,
    run_dir: str | Path,
    seed: int,
    smoothing_episodes: int = 100,
    make_eval_env=None,
    task=None,
) -> dict[str, SelfPlay]:
    """One ``SelfPlay`` per group in ``cfg.groups`` (a ``conf/selfplay/`` scheme); none for ``none``.

    Each wraps its group's policy (from ``policies``, which is left as it is) in a ``SelfPlayActor`` of
    its own; ``collection_policy`` puts those actors in the policy that collects. ``smoothing_episodes``,
    ``make_eval_env`` (worlds -> an env) and ``task`` are what ``selfplay/reward=smoothed`` and
    ``=evaluation`` read.
    """
    node = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    settings = SelfPlaySettings.from_config(node)
    if not settings.groups:
        return {}
    unknown = [g for g in settings.groups if g not in env.group_map]
    if unknown:
        raise ValueError(
            f"selfplay.groups {unknown} are not groups of this env; choices: {list(env.group_map)}"
        )
    if not episode_length:
        raise ValueError(
            "self-play needs the env's episode length (env.max_cycles) to measure a policy's reward"
        )
    role = build(cfg.role)
    actors = {g: p.actor for g, p in policies.items()}
    out = {}
    for i, group in enumerate(settings.groups):
        n_agents = len(env.group_map[group])
        context = RewardContext(
            group,
            reward_window=settings.reward_window,
            smoothing_episodes=smoothing_episodes,
            policies=actors,
            make_env=make_eval_env,
            task=task,
        )
        out[group] = SelfPlay(
            group,
            SelfPlayActor(group, policies[group], num_envs=num_envs, n_agents=n_agents),
            size=settings.size,
            gate=build(cfg.gate),
            sampler=build(cfg.sampler),
            role=role,
            num_envs=num_envs,
            n_agents=n_agents,
            episode_length=episode_length,
            directory=RunDir(run_dir).menagerie(group),
            log_path=RunDir(run_dir).menagerie_log,
            reward_window=settings.reward_window,
            reward=build(OmegaConf.create(settings.reward)),
            context=context,
            gate_every=settings.gate_every,
            seed=seed + 1000 * (i + 1),
            run_dir=run_dir,
            candidates=CandidateArchive(RunDir(run_dir).kept_candidates(group), run_dir)
            if settings.keep_candidates
            else None,
        )
    return out


def equal_learning(cfg, group_sizes: Mapping[str, int], num_envs: int) -> int:
    """The worlds a batch is collected from under ``selfplay.equal_learning``: ``num_envs`` (the baseline's),
    or more, so that every self-playing group's current policy acts in at least as many agent steps as the
    whole group does in ``num_envs`` worlds (the role's frozen agents take the rest). The learners are then
    limited to the baseline's transitions (``limit_learning``), so every group takes the baseline's SGD steps
    on the baseline's number of transitions per iteration; the extra worlds' env steps are self-play's
    overhead (``extra_env_steps``), like the gate's evaluation episodes."""
    node = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    settings = SelfPlaySettings.from_config(node)
    if not settings.groups or not settings.equal_learning:
        return num_envs
    role = build(cfg.role)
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
    self-playing group's ``SelfPlayActor`` in place of its own."""
    stray = [g for g in selfplay if g not in policies]
    if stray:
        raise ValueError(f"self-playing groups {stray} have no policy; groups: {list(policies)}")
    for group, sp in selfplay.items():
        if sp.actor.current_policy is not policies[group]:
            raise ValueError(f"group {group!r}'s SelfPlayActor wraps another policy than the one that learns")
    return TensorDictSequential(
        *(selfplay[g].actor if g in selfplay else policy.actor for g, policy in policies.items())
    )
