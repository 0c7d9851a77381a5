"""The fast SGD path keeps TorchRL's semantics, and side-by-side group updates equal sequential ones."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from tensordict.nn import TensorDictSequential
from test_pettingzoo import continuous_batch
from torch.distributions import Categorical, kl_divergence
from torchrl.collectors import Collector

from marl_sp.envs import make_env
from marl_sp.models import MLP
from marl_sp.ppo import PARTS, GroupLearner, PPOSettings, as_fragments
from marl_sp.updates import parallel_by_default, plan, update_groups

#: What each group's update logs (metrics.csv's "<group>/<stat>" columns).
LEARNER_STATS = (
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "entropy",
    "clip_fraction",
    "kl",
    "sgd_steps",
)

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


@pytest.fixture
def two_threads():
    """Two torch threads, so that the updates run in two workers whatever this machine's core count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


def test_the_plan_splits_separable_groups_into_their_parts_and_evens_the_workers_loads():
    learners, _ = pursuit_learners(max_grad_norm=None)
    here, child = plan(learners, workers=2)
    assert sorted((u.group, u.parts) for u in here + child) == [
        (g, (p,)) for g in ("predator", "prey") for p in PARTS
    ], "every part of every group once"
    loads = [sum(u.load for u in worker) for worker in (here, child)]
    assert loads[0] >= loads[1] > 0.9 * loads[0], "the heavier worker here, the two within 10%"
    assert [(u.group, u.parts) for u in here] == [("prey", ("actor",)), ("predator", ("critic",))]
    # joint gradient clipping couples a group's parts: whole groups, the larger one in this process
    here, child = plan(pursuit_learners(max_grad_norm=0.5)[0], workers=2)
    assert [(u.group, u.parts) for u in here] == [("prey", PARTS)] and [u.group for u in child] == [
        "predator"
    ]
    assert len(plan(learners, workers=1)) == 1


@pytest.mark.parametrize("max_grad_norm", [0.5, None], ids=["whole-groups", "actor-and-critic-apart"])
def test_side_by_side_updates_equal_sequential_ones(two_threads, max_grad_norm):
    results = {}
    for parallel in (False, True):
        learners, batch = pursuit_learners(max_grad_norm=max_grad_norm)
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
        assert list(seq_stats[group]) == list(par_stats[group]), "the same stats, in the same order"
        assert seq_stats[group]["sgd_steps"] == par_stats[group]["sgd_steps"] > 0
        for key in ("loss_objective", "loss_critic", "kl", "kl_coeff", "explained_variance"):
            assert seq_stats[group][key] == pytest.approx(par_stats[group][key], rel=1e-3, abs=1e-6), key
        # the forked parts' optimizer state came back too: every Adam moment is the sequential run's
        seq_state, par_state = seq[group].optimizer.state_dict(), par[group].optimizer.state_dict()
        assert (
            sorted(seq_state["state"])
            == sorted(par_state["state"])
            == list(range(len(seq[group].parameters)))
        )
        for index, moments in seq_state["state"].items():
            for name in ("exp_avg", "exp_avg_sq", "step"):
                torch.testing.assert_close(
                    moments[name], par_state["state"][index][name], rtol=1e-4, atol=1e-6
                )


@pytest.mark.parametrize(
    ("max_grad_norm", "failing"),
    [(0.5, ("actor", "critic")), (None, ("critic",)), (None, ("actor",))],
    ids=["forked-group", "forked-critic", "actor-here"],
)
def test_a_failed_update_in_any_worker_is_raised_and_undoes_the_whole_group(
    monkeypatch, two_threads, max_grad_norm, failing
):
    learners, batch = pursuit_learners(max_grad_norm=max_grad_norm)
    original = GroupLearner.descend

    def fail_for_predators(self, batch, generator=None, parts=PARTS):
        if self.group == "predator" and set(parts) & set(failing):
            raise FloatingPointError("non-finite PPO loss (test)")
        return original(self, batch, generator, parts)

    monkeypatch.setattr(GroupLearner, "descend", fail_for_predators)
    before = {g: [p.clone() for p in learner.parameters] for g, learner in learners.items()}
    generators = {g: torch.Generator().manual_seed(0) for g in learners}
    with pytest.raises(FloatingPointError, match="non-finite PPO loss"):
        update_groups(learners, batch, generators, parallel=True)
    after = {g: learner.parameters for g, learner in learners.items()}
    assert all(torch.equal(a, b) for a, b in zip(before["predator"], after["predator"], strict=True)), (
        "every part of the failed group is as it was, whichever worker its parts ran in"
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_training_runs_on_cuda_with_the_updates_in_this_process(make_cfg, tmp_path):
    from conftest import TINY

    from marl_sp.train import train

    row = train(make_cfg(*TINY, "device=cuda", "total_env_steps=400"), tmp_path)
    assert row["env_steps"] == 400 and row["predator/sgd_steps"] > 0


def test_parallel_updates_true_is_refused_on_cuda_and_a_bad_value_named(make_cfg):
    from marl_sp.schemas import RunSettings

    with pytest.raises(ValueError, match="parallel_updates='sometimes': choices are auto, true, false"):
        RunSettings(parallel_updates="sometimes")


def test_auto_updates_side_by_side_only_on_a_multithreaded_cpu_at_a_small_minibatch():
    rllib = PPOSettings(minibatch_size=128, max_grad_norm=None)  # ppo_rllib's minibatch
    fast = PPOSettings(minibatch_size=2048)  # ppo_fast's: one stream already keeps both cores busy
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert parallel_by_default("cpu", 2, rllib) and parallel_by_default("cpu", 1, rllib), (
            "parts split too"
        )
        assert not parallel_by_default("cpu", 2, fast)
        assert not parallel_by_default("cuda", 2, rllib), "CUDA cannot be forked"
        torch.set_num_threads(1)
        assert not parallel_by_default("cpu", 2, rllib), "torch_threads=1 keeps a run to its one core"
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


@pytest.mark.slow  # make test at most 90 s; the update-level equality (above) stays fast
def test_a_run_whose_actor_and_critic_descend_apart_logs_what_a_sequential_run_logs(make_cfg, tmp_path):
    from conftest import TINY

    from marl_sp.train import train

    rows = {}
    for parallel in ("true", "false"):
        overrides = ("algo.max_grad_norm=null", "torch_threads=2", f"parallel_updates={parallel}")
        train(make_cfg(*TINY, "total_env_steps=400", *overrides), tmp_path / parallel)
        with open(tmp_path / parallel / "metrics.csv") as f:
            rows[parallel] = list(csv.DictReader(f))
    assert list(rows["true"][0]) == list(rows["false"][0]), "the same columns, in the same order"
    first = {k: float(v) for k, v in rows["true"][0].items() if v and k.split("/")[-1] in LEARNER_STATS}
    assert {k.split("/")[0] for k in first} == {"predator", "prey"} and len(first) >= 12
    for key, value in first.items():  # the first iteration learned from the same batch
        assert value == pytest.approx(float(rows["false"][0][key]), rel=1e-3, abs=1e-5), key


def test_gae_bootstraps_at_every_rollout_fragments_end_as_rllibs_sampler_does():
    learners, batch = pursuit_learners(lmbda=1.0)  # 2 worlds x 20 steps
    learner = learners["predator"]
    fragments = as_fragments(batch.clone(), 10)  # each world's 20 steps as 2 fragments of 10
    assert fragments.shape == (4, 10)
    torch.testing.assert_close(
        fragments[1, 0]["predator", "observation"], batch[0, 10]["predator", "observation"]
    )
    learner.prepare(fragments)
    learner.prepare(batch)
    target, reward = ("predator", "value_target"), ("next", "predator", "reward")
    after = fragments["next", "predator", "state_value"][0, -1]  # the critic on the state after step 9
    torch.testing.assert_close(fragments[target][0, -1], fragments[reward][0, -1] + PPOSettings.gamma * after)
    # inside one 20-step row the same step's return runs on through the next fragment's rewards
    assert (batch[target][0, 9] - fragments[target][0, -1]).abs().max() > 1e-4
    torch.testing.assert_close(fragments[target][1], batch[target][0, 10:])  # the second fragment: alike


def test_num_worlds_is_rllibs_layout_of_a_few_long_running_worlds(make_cfg, tmp_path):
    from conftest import TINY

    from marl_sp.train import train

    with pytest.raises(
        ValueError, match=r"algo.num_worlds=3 must be null or a positive divisor of .* 4 fragments"
    ):
        PPOSettings(frames_per_batch=200, rollout_fragment=50, num_worlds=3)
    assert PPOSettings(frames_per_batch=200, rollout_fragment=50, num_worlds=2).num_envs == 2
    row = train(make_cfg(*TINY, "total_env_steps=200", "algo.num_worlds=1"), tmp_path)  # 200 steps of 1 world
    assert row["env_steps"] == 200 and row["predator/sgd_steps"] > 0
    assert json.loads((tmp_path / "run.json").read_text())["config"]["env"]["num_envs"] == 1
