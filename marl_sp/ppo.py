"""PPO with parameter sharing for one group: its actor, critic, GAE, clipped loss and optimizer.

``GroupLearner`` owns everything one team needs to learn from a collector batch: TorchRL's ``GAE`` and
``ClipPPOLoss`` set to the group's keys, RLlib's adaptive KL penalty where asked (the paper's setup),
advantages standardised once per group batch, and one Adam optimizer.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.nn.distributions import AddStateIndependentNormalScale
from torch import nn
from torch.distributions import Categorical, kl_divergence
from torchrl.data import Bounded
from torchrl.data import Categorical as CategoricalSpec
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from marl_sp.building import check_bounds, check_like, check_mapping, check_range
from marl_sp.envs import MAX_WORLDS, WORLDS_WHY
from marl_sp.models import ModelFactory

#: The two parts of a group's learner, each with its own parameters and loss terms.
PARTS = ("actor", "critic")


@dataclass
class PPOSettings:
    """One algorithm preset (``conf/algo/``). Batch sizes count env steps; minibatches agent transitions."""

    name: str = "ppo"
    frames_per_batch: int = 1000  # env steps per iteration, all worlds together (RLlib's train_batch_size)
    rollout_fragment: int = 125  # steps GAE runs over before it bootstraps (RLlib's rollout_fragment_length)
    # Worlds stepped together. null: one fragment per world per iteration (frames_per_batch / rollout_fragment
    # worlds). Fewer is RLlib's layout: a few long-running worlds, each giving several consecutive fragments.
    num_worlds: int | None = None
    num_epochs: int = 4
    minibatch_size: int = 2048  # agent transitions per SGD step
    lr: float = 1e-3
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.05
    critic_coeff: float = 1.0
    loss_critic_type: str = "l2"
    value_clip: float | None = None  # PPO2-style clipping of the value around its old estimate
    max_grad_norm: float | None = 0.5
    normalize_advantage: bool = True  # standardise advantages once per group batch (RLlib does)
    kl_coeff: float = 0.0  # RLlib's KL penalty on top of clipping; 0 disables it
    kl_target: float = 0.01
    # An episode cut by the time limit: "bootstrap" its last value from the critic (correct for a limit
    # the agents don't observe), or treat it as "terminal" as RLlib of the paper's era did (last_r = 0).
    time_limit: str = "bootstrap"

    def __post_init__(self) -> None:
        for key in ("frames_per_batch", "rollout_fragment", "num_epochs", "minibatch_size"):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"algo.{key}={value!r}: must be a positive integer")
        if self.frames_per_batch % self.rollout_fragment:
            raise ValueError(
                f"algo.frames_per_batch ({self.frames_per_batch}) must be a multiple of "
                f"algo.rollout_fragment ({self.rollout_fragment}): each world collects whole fragments"
            )
        fragments = self.frames_per_batch // self.rollout_fragment
        if self.num_worlds is not None and (
            isinstance(self.num_worlds, bool)
            or not isinstance(self.num_worlds, int)
            or self.num_worlds < 1
            or fragments % self.num_worlds
        ):
            raise ValueError(
                f"algo.num_worlds={self.num_worlds!r} must be null or a positive divisor of the batch's "
                f"{fragments} fragments (frames_per_batch {self.frames_per_batch} / rollout_fragment "
                f"{self.rollout_fragment}), so that every world collects whole fragments"
            )
        # lr=1e10 ran to "complete" with a loss near 1e12 and zero entropy
        why = "(Adam moves each weight by about lr a step: past 1, more than the weights' own scale)"
        check_range("algo.lr", self.lr, 0, 1, low_open=True, note=why)
        check_range("algo.gamma", self.gamma, 0, 1, low_open=True)
        check_range("algo.lmbda", self.lmbda, 0, 1)
        # the ratio is clipped to [1 - eps, 1 + eps]: eps >= 1 leaves no lower bound
        check_range("algo.clip_epsilon", self.clip_epsilon, 0, 1, low_open=True, high_open=True)
        for key in ("entropy_coeff", "critic_coeff", "kl_coeff"):
            check_range(f"algo.{key}", getattr(self, key), 0)
        check_range("algo.kl_target", self.kl_target, 0, low_open=True)
        for key, off in (("value_clip", "no clipping of the value"), ("max_grad_norm", "no clipping")):
            if getattr(self, key) is not None:
                check_range(f"algo.{key}", getattr(self, key), 0, low_open=True, note=f"(or null: {off})")
        check_bounds(
            "algo.num_worlds" if self.num_worlds is not None else "algo.frames_per_batch / rollout_fragment",
            self.num_envs,
            1,
            MAX_WORLDS,
            *WORLDS_WHY,
        )
        if self.time_limit not in ("bootstrap", "terminal"):
            raise ValueError(f"algo.time_limit={self.time_limit!r}: must be one of ['bootstrap', 'terminal']")
        if self.loss_critic_type not in ("l2", "l1", "smooth_l1"):
            raise ValueError(
                f"algo.loss_critic_type={self.loss_critic_type!r}: must be one of ['l2', 'l1', 'smooth_l1']"
            )

    @property
    def num_envs(self) -> int:
        """Worlds stepped together: ``num_worlds``, or one rollout fragment each per iteration."""
        return self.num_worlds or self.frames_per_batch // self.rollout_fragment

    def check_minibatch(self, group: str, n_agents: int) -> None:
        """A minibatch larger than the group's whole batch is a configuration error."""
        batch = self.frames_per_batch * n_agents
        if self.minibatch_size > batch:
            raise ValueError(
                f"algo.minibatch_size ({self.minibatch_size}) is larger than group {group!r}'s batch of "
                f"{batch} agent transitions (frames_per_batch {self.frames_per_batch} x {n_agents} agents)"
            )


def as_fragments(batch: TensorDictBase, fragment: int) -> TensorDictBase:
    """A ``[worlds, T]`` batch as ``[worlds * T / fragment, fragment]`` rows of consecutive steps, so that
    GAE bootstraps from the critic at every fragment's end, as RLlib's sampler does (``truncate_episodes``),
    however many fragments a world collected in a row (``algo.num_worlds``)."""
    worlds, steps = batch.shape
    return batch if steps == fragment else batch.reshape(worlds * steps // fragment, fragment)


def current_policy_steps(group: TensorDictBase) -> torch.Tensor:
    """Where a group's current policy acted: agents still in play (``mask``) that no frozen self-play
    snapshot controlled (``frozen``)."""
    steps = torch.ones(group.shape, dtype=torch.bool, device=group.device)
    if "mask" in group.keys():
        steps &= group.get("mask")
    if "frozen" in group.keys():
        steps &= ~group.get("frozen")
    return steps


class NonFiniteData(FloatingPointError):
    """Numbers a run takes in, or computes from them, that are not finite (NaN or infinite): a group's
    observations or rewards from the env, or the logits (a distribution's parameters) the network of its
    learner or of a snapshot gives. The run stops there, its last checkpoint kept (``marl_sp.train``: one
    line naming the iteration too, and ``EXIT_NON_FINITE``)."""

    def __init__(self, group: str | None, source: str, what: str) -> None:
        self.group, self.source, self.what = group, source, what
        whose = f" of group {group!r}" if group is not None else ""
        super().__init__(f"non-finite {what}{whose} from the {source}")


def all_finite(tensors: Iterable[torch.Tensor]) -> bool:
    """Whether every number of the floating-point ``tensors`` is finite, from one sum of each: a sum is NaN
    or infinite where one of its numbers is, and costs a fraction of ``isfinite``'s pass (measured on one
    CPU thread: 0.08 s against 3.3 s over 150M numbers); only where a sum is not (finite numbers may
    overflow it) are the numbers themselves looked at."""
    floats = [t for t in tensors if t.is_floating_point()]
    if math.isfinite(sum(t.sum().item() for t in floats)):
        return True
    return all(bool(torch.isfinite(t).all()) for t in floats)


def check_outputs(
    group: str, source: str, outputs: Mapping[Any, torch.Tensor], inputs: Iterable[torch.Tensor]
) -> None:
    """Raise ``NonFiniteData`` unless a group's network gave finite ``outputs`` (its distribution's
    parameters, by key) before actions are sampled from them: naming the env where the network's ``inputs``
    (the observations) are not finite, else ``source`` (the learner, or a snapshot) and the outputs that
    are not. Otherwise torch's sampler fails, naming neither the group nor the cause."""
    if all_finite(outputs.values()):
        return
    if not all_finite(inputs):
        raise NonFiniteData(group, "env", "observations")
    bad = [k[-1] if isinstance(k, tuple) else k for k, v in outputs.items() if not all_finite([v])]
    raise NonFiniteData(group, source, " and ".join(bad))


def _is_non_finite_sampling(err: Exception) -> bool:
    """torch's words for sampling from a distribution with non-finite parameters."""
    return "probability tensor contains" in str(err) or "invalid values" in str(err)


class RLlibClipPPOLoss(ClipPPOLoss):
    """TorchRL's clipped PPO loss plus RLlib's KL penalty: ``kl_coeff * KL(old || new)``.

    RLlib's PPO adds the penalty on top of ratio clipping and adapts its coefficient once per iteration
    (x1.5 when the mean KL exceeds twice the target, x0.5 below half of it). The KL is exact, between the
    behaviour policy's distribution, rebuilt from the parameters the actor stored at collection time
    (categorical logits, or a Gaussian's loc and scale), and the current one.

    ``forward`` computes TorchRL's clipped surrogate, entropy bonus and critic loss with TorchRL's own
    pieces (its current-policy log-probability, entropy, value loss and masked reduction) but none of the
    diagnostics its ``ClipPPOLoss.forward`` adds each step (ESS, ratio max and mean, approximate KL). At
    the paper's minibatch of 128 the step is short enough for them to show (benchmarks/bench_learner.py
    times both); ``reference_forward`` is TorchRL's forward plus the KL term, and a test holds the two
    equal.
    """

    def __init__(self, *args, kl_coeff: float = 0.2, kl_target: float = 0.01, **kwargs) -> None:
        super().__init__(*args, log_explained_variance=False, **kwargs)
        self.kl_target = kl_target
        self.register_buffer("kl_coeff", torch.tensor(float(kl_coeff)))
        self.penalise_kl = kl_coeff > 0  # a coefficient of 0 stays 0; a plain bool reads no device value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.part_losses(tensordict, PARTS)

    def part_losses(self, tensordict: TensorDictBase, parts: tuple[str, ...] = PARTS) -> TensorDictBase:
        """The loss terms of ``parts``: the actor's (surrogate, entropy bonus, KL penalty) and/or the
        critic's. Each part's terms depend only on that part's parameters, so without joint gradient
        clipping the two parts can descend separately (``GroupLearner.separable``)."""
        keys = self.tensor_keys
        tensordict = tensordict.clone(False)  # the actor and critic write their outputs into the copy
        out = TensorDict()
        if "actor" in parts:
            old = self.actor_network.module[-1].get_dist(tensordict)  # from the stored parameters
            advantage = tensordict.get(keys.advantage)
            log_prob, dist, _ = self._get_cur_log_prob(tensordict)
            log_weight = (log_prob - tensordict.get(keys.sample_log_prob)).unsqueeze(-1)
            clipped = log_weight.clamp(*self._clip_bounds)
            gain = torch.minimum(log_weight.exp() * advantage, clipped.exp() * advantage)
            out.set("loss_objective", self._reduce_loss(-gain, tensordict).squeeze(-1))
            out.set("clip_fraction", (clipped != log_weight).to(log_weight.dtype).mean())
            if self.entropy_bonus:
                entropy = self._get_entropy(dist, adv_shape=advantage.shape[:-1])
                out.set("entropy", entropy.detach().mean())
                loss_entropy = self._weighted_loss_entropy(entropy)
                out.set("loss_entropy", self._reduce_loss(loss_entropy, tensordict).squeeze(-1))
            self._add_kl(out, old, dist, tensordict)
        if "critic" in parts:
            loss_critic, value_clip_fraction, _ = self.loss_critic(tensordict)
            out.set("loss_critic", self._reduce_loss(loss_critic, tensordict).squeeze(-1))
            if value_clip_fraction is not None:
                out.set("value_clip_fraction", value_clip_fraction)
        return out

    def reference_forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TorchRL's own ``ClipPPOLoss.forward`` plus the KL term: what ``forward`` must equal."""
        old = self.actor_network.module[-1].get_dist(tensordict)
        captured = {}
        original = self._get_cur_log_prob

        def capture(td, params=None):
            log_prob, dist, composite = original(td, params)
            captured["dist"] = dist
            return log_prob, dist, composite

        self._get_cur_log_prob = capture  # an instance attribute, removed below
        try:
            out = super().forward(tensordict)  # works on a shallow copy: the stored parameters stay
        finally:
            del self._get_cur_log_prob
        return self._add_kl(out, old, captured["dist"], tensordict)

    def _add_kl(self, out: TensorDictBase, old, new, tensordict: TensorDictBase) -> TensorDictBase:
        if isinstance(old, Categorical):  # RLlib's sum p0 (log p0 - log p1), without torch's masking
            kl = (old.probs * (old.logits - new.logits)).sum(-1, keepdim=True)
        else:  # both squashed Gaussians share the same bijection: the KL is that of the base normals
            kl = kl_divergence(old, new).unsqueeze(-1)
        mean_kl = self._reduce_loss(kl, tensordict, reduction="mean")
        out.set("kl", mean_kl.detach())
        if self.penalise_kl:
            out.set("loss_kl", self.kl_coeff * mean_kl)
        return out

    def update_kl_coeff(self, mean_kl: float) -> None:
        if mean_kl > 2.0 * self.kl_target:
            self.kl_coeff.mul_(1.5)
        elif mean_kl < 0.5 * self.kl_target:
            self.kl_coeff.mul_(0.5)


@dataclass
class GroupPolicy:
    """A group's shared policy with its parts named, so that nobody indexes into the actor.

    ``network`` maps observations to the distribution's parameters (logits, or a Gaussian's loc and scale);
    ``sampling`` draws actions and their log-probabilities from them; ``actor`` is the two in sequence, the
    TorchRL actor that collects and that the loss trains.
    """

    network: TensorDictModule
    sampling: TensorDictModuleBase
    actor: ProbabilisticActor

    def to(self, device) -> GroupPolicy:
        self.actor.to(device)  # in place: the network and the sampling module are its submodules
        return self


def make_policy(env, group: str, model: ModelFactory) -> GroupPolicy:
    """The group's shared policy over ``(group, "observation")``, its parts named; the TorchRL actor is
    chosen by the action spec.

    Discrete actions (``Categorical``) get a categorical policy over logits. Bounded continuous actions (a
    PettingZoo ``Box``) get a ``TanhNormal`` squashed into the spec's bounds, its location from the network
    and a learned state-independent log-std per action dimension (the scale starts at 1).
    """
    lead = len(env.batch_size) + 1  # batch dims and the group's agent dim
    obs_shape = tuple(env.observation_spec[group, "observation"].shape[lead:])
    spec = env.full_action_spec[group, "action"]
    event = tuple(spec.shape[lead:])
    if isinstance(spec, CategoricalSpec):
        net = model.actor(obs_shape, spec.space.n)
        params = {"logits": (group, "logits")}
        # no argument validation: it checks every logit and reads the result back at each of the
        # update's thousands of constructions; non-finite logits are caught by the update's own checks
        distribution, kwargs = Categorical, {"validate_args": False}
    elif isinstance(spec, Bounded) and spec.domain == "continuous" and len(event) == 1:
        net = nn.Sequential(model.actor(obs_shape, event[0]), AddStateIndependentNormalScale(event))
        params = {"loc": (group, "loc"), "scale": (group, "scale")}
        index = (0,) * lead
        distribution = TanhNormal
        kwargs = {"low": spec.space.low[index].clone(), "high": spec.space.high[index].clone()}
    else:
        raise ValueError(
            f"group {group!r}: no policy for its action spec {type(spec).__name__} of shape {event}; "
            "choices: Categorical (discrete actions) or Bounded continuous with one event dim (a Box)"
        )
    network = TensorDictModule(net, in_keys=[(group, "observation")], out_keys=list(params.values()))
    actor = ProbabilisticActor(
        network,
        in_keys=params,
        out_keys=[(group, "action")],
        distribution_class=distribution,
        distribution_kwargs=kwargs,
        return_log_prob=True,
        log_prob_key=(group, "action_log_prob"),
    )
    # ProbabilisticActor builds its sampling module itself, after the network: name it here, once
    return GroupPolicy(network=network, sampling=actor.module[-1], actor=actor)


class CollectingActor(TensorDictModuleBase):
    """A group's actor as it collects: its policy's network, the check that its logits are finite
    (``check_outputs``, source the learner), then its sampling. The policy's own modules and parameters,
    so that it acts as the learner's actor does, which goes without the check where it learns."""

    def __init__(self, group: str, policy: GroupPolicy) -> None:
        super().__init__()
        self.group, self.network, self.sampling = group, policy.network, policy.sampling
        self.in_keys, self.out_keys = list(policy.actor.in_keys), list(policy.actor.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.network(td)
        outputs = {k: td.get(k) for k in self.network.out_keys}
        check_outputs(self.group, "learner", outputs, [td.get(k) for k in self.network.in_keys])
        return self.sampling(td)


def make_actor(env, group: str, model: ModelFactory) -> ProbabilisticActor:
    """The group's shared policy as one TorchRL actor (``make_policy(...).actor``)."""
    return make_policy(env, group, model).actor


def make_critic(env, group: str, model: ModelFactory) -> TensorDictModule:
    """The group's shared value network, writing ``(group, "state_value")``."""
    obs_shape = tuple(env.observation_spec[group, "observation"].shape[len(env.batch_size) + 1 :])
    n_agents = len(env.group_map[group])
    in_keys = [(group, "observation")]
    state_shape = None
    if model.uses_state:
        if "state" not in env.observation_spec.keys():
            raise ValueError("model.critic_context=state needs env.return_state=true and an env with a state")
        state_shape = tuple(env.observation_spec["state"].shape[len(env.batch_size) :])
        in_keys.append("state")
    net = model.value(obs_shape, n_agents, state_shape)
    return TensorDictModule(net, in_keys=in_keys, out_keys=[(group, "state_value")])


class GroupLearner:
    """Learns one group's shared actor and critic from collector batches of shape ``[num_envs, T]``."""

    def __init__(self, env, group: str, model: ModelFactory, algo: PPOSettings, *, device="cpu") -> None:
        self.group, self.algo = group, algo
        self.n_agents = len(env.group_map[group])
        algo.check_minibatch(group, self.n_agents)
        self.centralised = model.critic == "centralised"
        self.policy = make_policy(env, group, model).to(device)
        self.actor = self.policy.actor
        self.critic = make_critic(env, group, model).to(device)
        self.loss = RLlibClipPPOLoss(
            self.actor,
            self.critic,
            kl_coeff=algo.kl_coeff,
            kl_target=algo.kl_target,
            clip_epsilon=algo.clip_epsilon,
            entropy_bonus=algo.entropy_coeff > 0,
            entropy_coeff=algo.entropy_coeff,
            critic_coeff=algo.critic_coeff,
            loss_critic_type=algo.loss_critic_type,
            clip_value=algo.value_clip,
            normalize_advantage=False,  # standardised once per group batch in prepare()
            functional=False,
        )
        keys = dict(
            reward=(group, "reward"),
            done=(group, "done"),
            # "terminal": every end of an episode, time limit included, stops the return there
            terminated=(group, "terminated" if algo.time_limit == "bootstrap" else "done"),
            value=(group, "state_value"),
            advantage=(group, "advantage"),
            value_target=(group, "value_target"),
        )
        self.loss.set_keys(action=(group, "action"), sample_log_prob=(group, "action_log_prob"), **keys)
        # Transitions of agents that no longer act (envs where agents die) or that a frozen self-play
        # snapshot controlled are left out of the loss.
        self.loss.loss_mask_key = (group, "train_mask")
        self.gae = GAE(gamma=algo.gamma, lmbda=algo.lmbda, value_network=None, differentiable=False)
        self.gae.set_keys(**keys)
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=algo.lr, fused=True)
        # selfplay.equal_learning's limits (marl_sp.selfplay.equal_learning): learn only from a batch's first
        # rows (fragments), or from at most so many transitions, the first in row order; None: no limit
        self.learn_rows: int | None = None
        self.max_transitions: int | None = None
        self.parameters = list(self.loss.parameters())
        # each part's parameters, as their indices in the optimizer's state
        position = {id(p): i for i, p in enumerate(self.parameters)}
        self.part_indices = {
            "actor": [position[id(p)] for p in self.actor.parameters()],
            "critic": [position[id(p)] for p in self.critic.parameters()],
        }

    # ------------------------------------------------------------------ advantages
    @torch.no_grad()
    def values(self, batch: TensorDictBase) -> None:
        """Write ``state_value`` and ``("next", state_value)`` with one critic pass over the batch.

        The next value of step t is the value of step t+1 unless the world was reset in between; only
        those steps (and each world's last one) need the critic on ``next``.
        """
        key = (self.group, "state_value")
        value = self.critic(batch.select(*self.critic.in_keys)).get(key)
        next_value = torch.empty_like(value)
        next_value[:, :-1] = value[:, 1:]
        fresh = batch.get(("next", "done")).squeeze(-1).clone()
        fresh[:, -1] = True
        next_td = batch.get("next")[fresh].select(*self.critic.in_keys)
        next_value[fresh] = self.critic(next_td).get(key)
        batch.set(key, value)
        batch.set(("next", *key), next_value)

    @torch.no_grad()
    def prepare(self, batch: TensorDictBase) -> dict[str, float]:
        """Values, GAE and standardised advantages for the whole batch; returns the critic's fit."""
        self.values(batch)
        self.gae(batch)
        advantage = batch.get((self.group, "advantage"))
        valid = self.train_mask(batch)
        batch.set((self.group, "train_mask"), valid)
        valid = valid.unsqueeze(-1)
        if self.algo.normalize_advantage:
            adv = advantage[valid]
            batch.set((self.group, "advantage"), (advantage - adv.mean()) / (adv.std() + 1e-8))
        target = batch.get((self.group, "value_target"))[valid]
        value = batch.get((self.group, "state_value"))[valid]
        explained = 1 - (target - value).var() / target.var().clamp_min(1e-8)
        return {
            "explained_variance": float(explained),
            "value_target_mean": float(target.mean()),
            "transitions": float(target.numel()),
        }

    def train_mask(self, batch: TensorDictBase) -> torch.Tensor:
        """``[num_envs, T, n_agents]``: the transitions this group's current policy learns from (within
        ``learn_rows`` and ``max_transitions``)."""
        mask = current_policy_steps(batch.get(self.group))
        if self.learn_rows is not None:
            mask[self.learn_rows :] = False
        if self.max_transitions is not None:
            mask &= mask.flatten().cumsum(0).reshape(mask.shape) <= self.max_transitions
        return mask

    def training_view(self, batch: TensorDictBase) -> TensorDictBase:
        """The rows SGD samples from: agent transitions, or env steps for a centralised critic.

        A local critic only needs each agent's own row, so minibatches are of agent transitions as in
        RLlib (and transitions it does not learn from are dropped). A centralised critic needs the whole group
        at each step, so its minibatches are of env steps, each carrying all the group's agents.
        """
        group = batch.get(self.group).reshape(-1, self.n_agents)
        if self.centralised:
            data = TensorDict({self.group: group}, batch_size=group.shape[:1])
            if "state" in self.critic.in_keys:
                data.set("state", batch.get("state").reshape(-1, *batch.get("state").shape[2:]))
            return data
        flat = group.reshape(-1)
        # only the rows learned from are kept, so the loss needs no mask (one masked mean less per term)
        flat = flat[flat.get("train_mask")].exclude("train_mask")
        return TensorDict({self.group: flat}, batch_size=flat.shape)

    # ------------------------------------------------------------------ update
    #: The loss module's outputs averaged into the iteration's stats (those it produces).
    LOGGED = ("loss_objective", "loss_critic", "loss_entropy", "loss_kl", "entropy", "clip_fraction", "kl")

    def update(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> dict[str, float]:
        """``prepare`` the batch, then ``descend``: the iteration's critic fit, mean losses and stats."""
        return {**self.prepare(batch), **self.descend(batch, generator)}

    @property
    def separable(self) -> bool:
        """Whether the actor and the critic can descend apart (``descend(parts=...)``) with the result of
        descending together: their parameters and loss terms are disjoint and Adam is elementwise, so only
        clipping the gradients' joint norm (``algo.max_grad_norm``) couples them."""
        return not self.algo.max_grad_norm

    def descend(
        self, batch: TensorDictBase, generator: torch.Generator | None = None, parts: tuple[str, ...] = PARTS
    ) -> dict[str, float]:
        """Several epochs of minibatch SGD on the prepared batch for ``parts``; their mean losses and stats.

        Nothing is read back to the host inside the loop (on a GPU each read is a sync): every step's
        outputs stay on the device, stacked and averaged once at the end. A non-finite loss is caught
        there too (or when a later step fails on what it left), and the update is undone, so the
        parameters and optimizer state stay those of the iteration's start. (TorchRL's loss itself still
        checks its analytic entropy for finiteness each step, one small read of its own.)
        """
        if not set(parts) <= set(PARTS) or not parts:
            raise ValueError(f"parts={parts!r}: choose among {PARTS}")
        if set(parts) != set(PARTS) and not self.separable:
            raise ValueError(
                f"group {self.group!r}: the actor and critic descend together under "
                f"algo.max_grad_norm={self.algo.max_grad_norm} (it clips their joint gradient norm)"
            )
        data = self.training_view(batch)
        rows = data.shape[0]
        per_row = self.n_agents if self.centralised else 1
        size = max(1, self.algo.minibatch_size // per_row)
        backup = self.backup()
        steps: list[TensorDictBase] = []
        failure: Exception | None = None
        try:
            with self._own_random_stream(generator):
                for _ in range(self.algo.num_epochs):
                    order = torch.randperm(rows, generator=generator, device="cpu").to(data.device)
                    shuffled = data[order]  # one gather per epoch; its minibatches are then slices (views)
                    for start in range(0, rows, size):
                        out = self.sgd_step(shuffled[start : start + size], parts)
                        steps.append(out.select(*self.LOGGED, "loss", strict=False))
        except (RuntimeError, ValueError) as err:  # torch's distributions refuse non-finite parameters
            failure = err
        steps_per_epoch = max(1, math.ceil(rows / size))
        if not steps:  # nothing to learn from (no transition of the current policy), or step 1 failed
            if failure is not None:
                raise failure
            return {"sgd_steps": 0.0}
        outputs = torch.stack(steps)  # [sgd steps]
        finite = torch.isfinite(outputs.get("loss"))
        if not bool(finite.all()):  # the one sync of the update
            self.restore(backup)
            bad = int((~finite).nonzero()[0])
            values = ", ".join(f"{k}={float(v):.4g}" for k, v in outputs[bad].items())
            raise FloatingPointError(
                f"non-finite PPO loss for group {self.group!r} at SGD step {bad} "
                f"(epoch {bad // steps_per_epoch}: {values}); the update was undone"
            ) from failure
        if failure is not None:
            self.restore(backup)
            if not _is_non_finite_sampling(failure):
                raise failure
            # the loss stayed finite, but a step blew the parameters up and the next one sampled from them
            raise FloatingPointError(
                f"group {self.group!r}: SGD step {len(steps)} (epoch {len(steps) // steps_per_epoch}) found "
                "the actor's distribution non-finite: an earlier step of this update blew the parameters up "
                f"(a learning rate too large? algo.lr={self.algo.lr:g}); the update was undone"
            ) from None
        stats: dict[str, float] = {}
        keys = [k for k in self.LOGGED if k in outputs.keys() and k != "kl"]
        means = [outputs.get(k).float().mean() for k in keys]
        if "actor" in parts:  # RLlib adapts its KL coefficient to the last epoch's mean KL
            keys.append("kl")
            means.append(outputs.get("kl")[-(len(steps) // self.algo.num_epochs) :].float().mean())
        stats.update(zip(keys, torch.stack(means).tolist(), strict=True))
        if "actor" in parts and self.algo.kl_coeff > 0:
            self.loss.update_kl_coeff(stats["kl"])
            stats["kl_coeff"] = float(self.loss.kl_coeff)
        stats["sgd_steps"] = float(len(steps))
        return stats

    @contextlib.contextmanager
    def _own_random_stream(self, generator: torch.Generator | None):
        """What the update draws from torch's global generator (a ``TanhNormal``'s sampled entropy) comes
        from a stream seeded by the group's own ``generator``, and the global one is left as it was: so an
        update draws the same whether it runs here or in a forked process, and a forked process, whose
        global generator would start from the same state every iteration, doesn't repeat its noise."""
        if generator is None:
            yield
            return
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        device = self.parameters[0].device
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(seed)
            yield

    def sgd_step(self, minibatch: TensorDictBase, parts: tuple[str, ...] = PARTS) -> TensorDictBase:
        """One gradient step of ``parts`` on a minibatch; their loss terms, with their sum as ``loss``.

        It does not check the loss (that would read it back to the host every step): ``update`` does, once.
        A part left out gets no gradient, so Adam leaves its parameters and moments as they were.
        """
        out = self.loss.part_losses(minibatch, parts)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.algo.max_grad_norm:
            torch.nn.utils.clip_grad_norm_(self.parameters, self.algo.max_grad_norm)
        self.optimizer.step()
        out.set("loss", loss.detach())
        return out.detach()

    def backup(self) -> dict:
        """The parameters and optimizer state, copied on the device (cheap next to an iteration's SGD)."""
        return {
            "parameters": [p.detach().clone() for p in self.parameters],
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
        }

    def restore(self, backup: dict) -> None:
        with torch.no_grad():
            for param, saved in zip(self.parameters, backup["parameters"], strict=True):
                param.copy_(saved)
        self.optimizer.load_state_dict(backup["optimizer"])

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "kl_coeff": self.loss.kl_coeff.clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.loss.kl_coeff.copy_(state["kl_coeff"])

    def check_state(self, state: Any, key: str) -> None:
        """A saved ``state_dict()`` before it is loaded: the actor's and critic's parameters and the KL
        coefficient of this learner's dtypes and shapes, finite (``check_like``); Adam's parameter groups
        over this learner's parameters, and its moments of their shapes; else a ValueError naming the key."""
        fresh = self.state_dict()
        check_mapping(key, state, fresh, ())
        for part in ("actor", "critic", "kl_coeff"):
            check_like(f"{key}.{part}", state[part], fresh[part])
        optimizer = f"{key}.optimizer"
        check_mapping(optimizer, state["optimizer"], ("state", "param_groups"), ())
        groups, fresh_groups = state["optimizer"]["param_groups"], fresh["optimizer"]["param_groups"]
        if not isinstance(groups, list) or len(groups) != len(fresh_groups):
            raise ValueError(
                f"{optimizer}.param_groups: must be a list of {len(fresh_groups)} parameter groups"
            )
        for i, (group, like) in enumerate(zip(groups, fresh_groups, strict=True)):
            check_mapping(f"{optimizer}.param_groups[{i}]", group, ("params",))
            if group["params"] != like["params"]:
                raise ValueError(f"{optimizer}.param_groups[{i}].params: must be {like['params']}")
            for name, value in group.items():  # its hyperparameters (an earlier torch's may lack some)
                if name in like and name != "params":
                    check_like(f"{optimizer}.param_groups[{i}].{name}", value, like[name])
        moments = state["optimizer"]["state"]
        check_mapping(f"{optimizer}.state", moments, (), range(len(self.parameters)))
        for index, entry in moments.items():  # a parameter not yet stepped has none
            param = self.parameters[index].detach().cpu()
            like = {"step": torch.zeros(()), "exp_avg": param, "exp_avg_sq": param}
            check_like(f"{optimizer}.state.{index}", entry, like)

    def load_part_state(self, state: dict, parts: tuple[str, ...]) -> None:
        """From a ``state_dict()``, only what ``descend(parts=parts)`` changes: those parts' parameters and
        Adam moments (and the KL coefficient with the actor)."""
        modules = {"actor": self.actor, "critic": self.critic}
        optimizer = self.optimizer.state_dict()
        for part in parts:
            modules[part].load_state_dict(state[part])
            for index in self.part_indices[part]:
                if index in state["optimizer"]["state"]:
                    optimizer["state"][index] = state["optimizer"]["state"][index]
        self.optimizer.load_state_dict(optimizer)
        if "actor" in parts:
            self.loss.kl_coeff.copy_(state["kl_coeff"])

    # ------------------------------------------------------------------ numerical health
    @torch.no_grad()
    def check_finite(self, batch: TensorDictBase) -> None:
        """Raise ``FloatingPointError`` if an update left this group's parameters, or the logits they give
        on the batch's observations (and the values on its last ones), non-finite: before the next
        collection samples from them and before a checkpoint keeps them. Once per iteration; the forward
        pass costs a few percent of the update's (measured: docs/training.md, "Non-finite numbers")."""
        bad = [
            f"{part} parameter {name}"
            for part, module in (("actor", self.actor), ("critic", self.critic))
            for name, p in module.named_parameters()
            if not torch.isfinite(p).all()
        ]
        if not bad:
            net = self.policy.network
            last = batch[:, -1].select(*self.critic.in_keys, strict=False).clone()
            outputs = [
                net(batch.select(*net.in_keys, strict=False).clone()).select(*net.out_keys),
                self.critic(last).select(*self.critic.out_keys),
            ]
            bad = [
                "/".join(k) if isinstance(k, tuple) else k
                for out in outputs
                for k, v in out.items(include_nested=True, leaves_only=True)
                if v.is_floating_point() and not torch.isfinite(v).all()
            ]
        if bad:
            raise FloatingPointError(
                f"group {self.group!r}: the update left non-finite {', '.join(bad[:4])}"
                + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
                + f" (a learning rate too large? algo.lr={self.algo.lr:g})"
            )
