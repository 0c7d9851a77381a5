"""Self-play for one group (Hernandez et al.'s Algorithm 1): menagerie, sampling distribution, gate.

Per iteration, around the usual collect-and-update step of that group:

1. the batch is collected with the current policy and, per ``role``, the sampled past policy;
2. the gate considers the policy that collected it (its parameters before the update, carrying the mean
   episode return per agent of the agents it controlled in that batch);
3. the group learns from the transitions of its current policy only;
4. every ``resample_every`` iterations the sampler draws the past policy for the next ones.

How the sampled policy plays (``role``):

- ``teammates``: a ``frozen_share`` of the group's agents in every world act with it;
- ``restart``: the current policy's parameters are replaced by it, and training continues from there;
- ``opponents``: in a ``frozen_share`` of the worlds the whole group acts with it, so the other groups
  learn against it; the current policy learns only from the worlds it plays in.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from marl_sp.ppo import current_policy_steps
from marl_sp.run import RunDir, append_jsonl
from marl_sp.selfplay.gates import Gate
from marl_sp.selfplay.menagerie import Menagerie, Snapshot
from marl_sp.selfplay.samplers import Sampler

ROLES = ("teammates", "restart", "opponents")


@dataclass
class Role:
    """How a sampled snapshot plays; ``conf/selfplay/role/``."""

    name: str = "teammates"
    frozen_share: float = 0.5
    resample_every: int = 1

    def __post_init__(self) -> None:
        if self.name not in ROLES:
            raise ValueError(f"Unknown selfplay role {self.name!r}; choices: {list(ROLES)}")
        if not 0.0 < self.frozen_share < 1.0 and self.name != "restart":
            raise ValueError(f"selfplay.role.frozen_share must lie in (0, 1), got {self.frozen_share}")
        if not isinstance(self.resample_every, int) or self.resample_every < 1:
            raise ValueError(
                f"selfplay.role.resample_every must be an integer >= 1, got {self.resample_every!r}"
            )
        if self.name == "restart" and self.resample_every < 2:
            raise ValueError(
                "selfplay.role=restart needs resample_every >= 2: a policy restarted every iteration is "
                "never itself evaluated, so the gate would only ever see snapshots it already holds"
            )


class SelfPlayActor(TensorDictModuleBase):
    """A group's actor in collection: the current policy, and a frozen snapshot where ``frozen`` says.

    Each network runs only on its own agents (one actor's worth of compute); their distribution parameters
    (logits, or a Gaussian's loc and scale) go through the current actor's own TorchRL sampling module, so
    exploration settings apply as usual. The ``(group, "frozen")`` flag goes into the batch so the learner
    can leave the snapshot's transitions out.
    """

    def __init__(self, group: str, current: TensorDictModuleBase) -> None:
        super().__init__()
        self.group = group
        self.current = current  # a ProbabilisticActor: [parameter network, sampling module]
        self.frozen_actor = copy.deepcopy(current).requires_grad_(False)
        self.in_keys = list(current.in_keys)
        self.out_keys = list(current.out_keys) + [(group, "frozen")]
        self.frozen: torch.Tensor | None = None  # [num_envs, n_agents] bool, or None: nobody frozen

    def load_snapshot(self, snapshot: Snapshot) -> None:
        TensorDict.from_module(self.frozen_actor).data.copy_(snapshot.params)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        g = self.group
        agents = td.get(g).batch_size  # [..., n_agents], whatever the observation's shape
        device = td.get((g, "observation")).device
        if self.frozen is None or not self.frozen.any():
            td = self.current(td)
            td.set((g, "frozen"), torch.zeros(agents, dtype=torch.bool, device=device))
            return td
        frozen = self.frozen.to(device).expand(agents)
        current_net, frozen_net = self.current.module[0], self.frozen_actor.module[0]
        flat = td.get(g).select(*[key[1:] for key in current_net.in_keys]).reshape(-1)
        flat_frozen = frozen.reshape(-1)
        mine, theirs = (~flat_frozen).nonzero().squeeze(1), flat_frozen.nonzero().squeeze(1)
        own = current_net(TensorDict({g: flat[mine]}, batch_size=mine.shape))
        with torch.no_grad():
            their = frozen_net(TensorDict({g: flat[theirs]}, batch_size=theirs.shape))
        for key in current_net.out_keys:  # (group, "logits") or (group, "loc"), (group, "scale")
            own_value = own.get(key)
            value = own_value.new_empty(flat.shape[0], *own_value.shape[1:])
            value[mine], value[theirs] = own_value, their.get(key)
            td.set(key, value.reshape(*agents, *own_value.shape[1:]))
        td = self.current.module[1](td)  # sample actions and their log-probabilities
        td.set((g, "frozen"), frozen.clone())
        return td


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
        seed: int = 0,
    ) -> None:
        self.group, self.actor, self.gate, self.sampler, self.role = group, actor, gate, sampler, role
        self.menagerie = Menagerie(size, directory)
        self.num_envs, self.n_agents, self.episode_length = num_envs, n_agents, episode_length
        self.log_path = Path(log_path)
        self.rewards: deque[float] = deque(maxlen=reward_window)
        self.generator = torch.Generator().manual_seed(seed)
        self.sampled: Snapshot | None = None
        self.restarted_from: int | None = None  # set while the current policy is exactly a member

    # ------------------------------------------------------------------ the loop's hooks
    def start(self, iteration: int) -> None:
        """Algorithm 1, line 1: the menagerie starts with the initial policy (reward not yet known)."""
        first = self.menagerie.snapshot(self.actor.current, iteration, math.nan)
        self.menagerie.add(first)
        self._log(iteration, "admit", first, math.nan)
        self.resample(iteration)

    def after_collection(self, iteration: int, batch: TensorDictBase) -> dict[str, float]:
        """Gate the policy that collected ``batch``; tell the sampler how it fared."""
        reward = self.own_reward(batch)
        self.rewards.append(reward)
        smoothed = sum(self.rewards) / len(self.rewards)
        if self.sampled is not None:
            self.sampler.observe(self.sampled, reward)
        if self.restarted_from is not None:
            self.restarted_from = None  # these parameters are a member already: nothing to gate
        else:
            candidate = self.menagerie.snapshot(self.actor.current, iteration, smoothed)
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
        if self.role.name == "restart":
            TensorDict.from_module(self.actor.current).data.copy_(self.sampled.params)
            self.restarted_from = self.sampled.id
            return
        self.actor.load_snapshot(self.sampled)
        self.actor.frozen = self._frozen_mask()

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

    def _frozen_mask(self) -> torch.Tensor:
        frozen = torch.zeros(self.num_envs, self.n_agents, dtype=torch.bool)
        if self.role.name == "teammates":
            k = max(1, min(self.n_agents - 1, round(self.role.frozen_share * self.n_agents)))
            for w in range(self.num_envs):
                frozen[w, torch.randperm(self.n_agents, generator=self.generator)[:k]] = True
        else:  # opponents: whole worlds
            k = max(1, min(self.num_envs - 1, round(self.role.frozen_share * self.num_envs)))
            frozen[torch.randperm(self.num_envs, generator=self.generator)[:k]] = True
        return frozen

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
        append_jsonl(self.log_path, record)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "menagerie": self.menagerie.state_dict(),
            "sampled": None if self.sampled is None else self.sampled.meta(),
            "frozen": self.actor.frozen,
            "restarted_from": self.restarted_from,
            "rewards": list(self.rewards),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sampled = state["sampled"]
        self.menagerie.load_state_dict(state["menagerie"], keep={sampled["id"]} if sampled else None)
        self.sampled = None
        if sampled is not None:
            members = {m.id: m for m in self.menagerie}
            # a draw evicted since it was drawn still plays until the next draw: read it from its folder
            self.sampled = members.get(sampled["id"]) or self.menagerie.read(sampled)
            if self.role.name != "restart":
                self.actor.load_snapshot(self.sampled)
        self.actor.frozen = state["frozen"]
        self.restarted_from = state["restarted_from"]
        self.rewards.extend(state["rewards"])
        self.generator.set_state(state["generator"])

    def kept_snapshots(self) -> set[int]:
        """Snapshot folders to keep besides the members': the draw that is playing."""
        return {self.sampled.id} if self.sampled is not None else set()


def make_selfplay(
    cfg,
    env,
    actors: dict[str, TensorDictModuleBase],
    *,
    num_envs: int,
    episode_length: int | None,
    run_dir: str | Path,
    seed: int,
) -> dict[str, SelfPlay]:
    """One ``SelfPlay`` per group in ``cfg.groups`` (a ``conf/selfplay/`` scheme); none for ``none``.

    ``actors`` maps each group to its collection actor: self-playing groups' entries are replaced by a
    ``SelfPlayActor`` around them.
    """
    from marl_sp.config import build

    groups = cfg.get("groups") or []
    groups = [groups] if isinstance(groups, str) else list(groups)
    if not groups:
        if cfg.get("name", "none") != "none":
            raise ValueError(
                f"selfplay.groups=[] under selfplay={cfg.name}: must name at least one group that "
                "self-plays (or use selfplay=none)"
            )
        return {}
    unknown = [g for g in groups if g not in env.group_map]
    if unknown:
        raise ValueError(
            f"selfplay.groups {unknown} are not groups of this env; choices: {list(env.group_map)}"
        )
    window = cfg.get("reward_window", 1)
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"selfplay.reward_window must be an integer >= 1, got {window!r}")
    if not episode_length:
        raise ValueError(
            "self-play needs the env's episode length (env.max_cycles) to measure a policy's reward"
        )
    role = build(cfg.role)
    out = {}
    for i, group in enumerate(groups):
        n_agents = len(env.group_map[group])
        if role.name == "teammates" and n_agents < 2:
            raise ValueError(f"selfplay/role=teammates needs a group of 2+ agents; {group!r} has {n_agents}")
        if role.name == "opponents" and num_envs < 2:
            raise ValueError(
                "selfplay/role=opponents needs 2+ worlds per batch (frames_per_batch / rollout_fragment)"
            )
        actor = SelfPlayActor(group, actors[group])
        actors[group] = actor
        out[group] = SelfPlay(
            group,
            actor,
            size=cfg.get("size"),
            gate=build(cfg.gate),
            sampler=build(cfg.sampler),
            role=role,
            num_envs=num_envs,
            n_agents=n_agents,
            episode_length=episode_length,
            directory=RunDir(run_dir).menagerie(group),
            log_path=RunDir(run_dir).menagerie_log,
            reward_window=window,
            seed=seed + 1000 * (i + 1),
        )
    return out
