"""The fast SGD path keeps TorchRL's semantics, and side-by-side group updates equal sequential ones."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential
from test_pettingzoo import continuous_batch
from torch.distributions import Categorical, kl_divergence
from torchrl.collectors import Collector

from marl_sp.envs import make_env
from marl_sp.models import MLP
from marl_sp.ppo import GroupLearner, PPOSettings
from marl_sp.updates import parallel_by_default, update_groups

ALGO = dict(
    frames_per_batch=40,
    rollout_fragment=20,
    num_epochs=2,
    minibatch_size=64,
    lr=1e-3,
    value_clip=10.0,
    kl_coeff=0.2,
    entropy_coeff=0.05,
    normalize_advantage=True,
)


def pursuit_learners(seed: int = 0, **env_and_algo):
    """Learners of both groups on map 20 (2 worlds x 20 steps) and one batch they collected."""
    torch.manual_seed(seed)
    algo_keys = {k: env_and_algo.pop(k) for k in list(env_and_algo) if k in PPOSettings.__dataclass_fields__}
    env = make_env("adversarial_pursuit", num_envs=2, seed=seed, map_size=20, **env_and_algo)
    algo = PPOSettings(**{**ALGO, **algo_keys})
    learners = {g: GroupLearner(env, g, MLP(hidden=[32, 32]), algo) for g in env.group_map}
    policy = TensorDictSequential(*[learner.actor for learner in learners.values()])
    collector = Collector(
        env, policy, frames_per_batch=40, total_frames=-1, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    return learners, batch


def perturb(learner: GroupLearner, seed: int = 1) -> None:
    """Move the policy and value away from the batch's, so that ratios clip and the KL is not 0."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in learner.parameters:
            p.add_(torch.randn(p.shape, generator=generator) * 0.3)


def assert_loss_equals_torchrl(learner: GroupLearner, minibatch) -> None:
    outputs, grads = [], []
    for forward in (learner.loss.forward, learner.loss.reference_forward):
        torch.manual_seed(7)  # a TanhNormal's entropy is sampled: the same sample for both
        out = forward(minibatch.clone())
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        learner.optimizer.zero_grad()
        loss.backward()
        outputs.append(out)
        grads.append([p.grad.clone() for p in learner.parameters])
    ours, torchrl = outputs
    for key in ("loss_objective", "loss_critic", "loss_entropy", "loss_kl", "clip_fraction", "entropy", "kl"):
        if key in torchrl.keys():
            torch.testing.assert_close(ours[key], torchrl[key], msg=f"{key} differs from TorchRL's")
    for ours_grad, torchrl_grad in zip(*grads, strict=True):
        torch.testing.assert_close(ours_grad, torchrl_grad)
    assert float(torchrl["clip_fraction"]) > 0, "the comparison must cover clipped ratios"


def test_the_lean_loss_equals_torchrls_clipped_ppo_loss_with_the_kl_term():
    learners, batch = pursuit_learners()
    learner = learners["predator"]
    learner.prepare(batch)
    perturb(learner)
    assert_loss_equals_torchrl(learner, learner.training_view(batch)[:64])


def test_the_kl_term_is_torchs_categorical_kl_from_the_stored_logits():
    learners, batch = pursuit_learners()
    learner = learners["predator"]
    learner.prepare(batch)
    perturb(learner)
    minibatch = learner.training_view(batch)[:64]
    with torch.no_grad():
        new = learner.policy.network(minibatch.clone())["predator", "logits"]
        expected = kl_divergence(Categorical(logits=minibatch["predator", "logits"]), Categorical(logits=new))
        assert expected.mean() > 1e-3
        torch.testing.assert_close(learner.loss(minibatch)["kl"], expected.mean())


def test_the_lean_loss_equals_torchrls_for_a_tanh_normal_policy():
    env, learner, batch = continuous_batch()
    learner.prepare(batch)
    perturb(learner)
    assert_loss_equals_torchrl(learner, learner.training_view(batch)[:60])


def test_side_by_side_updates_equal_sequential_ones():
    results = {}
    for parallel in (False, True):
        learners, batch = pursuit_learners()
        generators = {g: torch.Generator().manual_seed(i) for i, g in enumerate(learners)}
        stats = update_groups(learners, batch, generators, parallel=parallel)
        results[parallel] = (learners, generators, stats)
    (seq, seq_gen, seq_stats), (par, par_gen, par_stats) = results[False], results[True]
    for group in seq:
        before = pursuit_learners()[0][group]
        moved = [not torch.equal(a, b) for a, b in zip(seq[group].parameters, before.parameters, strict=True)]
        assert all(moved), f"{group}: the sequential update changed every parameter"
        for a, b in zip(seq[group].parameters, par[group].parameters, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        assert torch.equal(seq_gen[group].get_state(), par_gen[group].get_state())
        assert seq_stats[group]["sgd_steps"] == par_stats[group]["sgd_steps"] > 0
        assert seq_stats[group]["loss_objective"] == pytest.approx(
            par_stats[group]["loss_objective"], rel=1e-3
        )
        # the forked group's optimizer came back too: its Adam moments are those of the sequential run
        seq_state, par_state = seq[group].optimizer.state_dict(), par[group].optimizer.state_dict()
        torch.testing.assert_close(seq_state["state"][0]["exp_avg"], par_state["state"][0]["exp_avg"])


def test_a_failed_update_in_the_forked_process_is_raised_here(monkeypatch):
    learners, batch = pursuit_learners()
    original = GroupLearner.update

    def fail_for_predators(self, batch, generator=None):
        if self.group == "predator":  # the smaller group: the one that is forked
            raise FloatingPointError("non-finite PPO loss (test)")
        return original(self, batch, generator)

    monkeypatch.setattr(GroupLearner, "update", fail_for_predators)
    before = [p.clone() for p in learners["predator"].parameters]
    generators = {g: torch.Generator().manual_seed(0) for g in learners}
    with pytest.raises(FloatingPointError, match="group 'predator'"):
        update_groups(learners, batch, generators, parallel=True)
    assert all(torch.equal(a, b) for a, b in zip(before, learners["predator"].parameters, strict=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_training_runs_on_cuda_with_the_updates_in_this_process(make_cfg, tmp_path):
    from conftest import TINY

    from marl_sp.train import train

    row = train(make_cfg(*TINY, "device=cuda", "total_env_steps=400"), tmp_path)
    assert row["env_steps"] == 400 and row["predator/sgd_steps"] > 0


def test_parallel_updates_true_is_refused_on_cuda_and_a_bad_value_named(make_cfg):
    from marl_sp.config import RunSettings

    with pytest.raises(ValueError, match="parallel_updates='sometimes': choices are auto, true, false"):
        RunSettings(parallel_updates="sometimes")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert parallel_by_default("cpu", 2) and not parallel_by_default("cpu", 1)
        assert not parallel_by_default("cuda", 2)
        torch.set_num_threads(1)
        assert not parallel_by_default("cpu", 2), "torch_threads=1 keeps a run to its one core"
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("time_limit", ["bootstrap", "terminal"])
def test_the_time_limit_is_bootstrapped_or_terminal_as_asked(time_limit):
    learners, batch = pursuit_learners(max_cycles=8, time_limit=time_limit)
    learner = learners["predator"]
    learner.prepare(batch)
    cut = batch["next", "predator", "truncated"].squeeze(-1) & ~batch[
        "next", "predator", "terminated"
    ].squeeze(-1)
    assert cut.any(), "the batch holds episodes cut by the time limit"
    reward = batch["next", "predator", "reward"][cut]
    target = batch["predator", "value_target"][cut]
    if time_limit == "terminal":  # RLlib of the paper's era: the return ends at the limit
        torch.testing.assert_close(target, reward)
    else:  # the critic's value of the state the limit cut is added, discounted
        assert (target - reward).abs().min() > 1e-6
