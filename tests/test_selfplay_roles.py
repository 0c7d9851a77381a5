"""Each role of a sampled snapshot does what it promises, inside real collection and training."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector

from marl_sp.envs import make_env
from marl_sp.models import MLP
from marl_sp.ppo import GroupLearner, PPOSettings
from marl_sp.selfplay import (
    MaxRewardGate,
    Opponents,
    Restart,
    SelfPlay,
    SelfPlayActor,
    SelfPlayContext,
    SelfPlaySettings,
    Teammates,
    UniformSampler,
)
from marl_sp.train import train

NUM_ENVS, T = 4, 50


def node(part: type, **settings) -> dict:
    """The config that builds ``part`` with ``settings``."""
    return {"_target_": f"marl_sp.selfplay.{part.__name__}", **settings}


def setup(role: dict, tmp_path):
    torch.manual_seed(0)
    env = make_env("adversarial_pursuit", num_envs=NUM_ENVS, map_size=20, max_cycles=100)
    algo = PPOSettings(frames_per_batch=NUM_ENVS * T, rollout_fragment=T, minibatch_size=64, num_epochs=1)
    learners = {g: GroupLearner(env, g, MLP(hidden=[32]), algo) for g in env.group_map}
    actor = SelfPlayActor("predator", learners["predator"].policy)
    settings = SelfPlaySettings(
        name="test",
        groups=["predator"],
        size=4,
        gate=node(MaxRewardGate),
        sampler=node(UniformSampler),
        role=role,
    )
    group_sizes = {g: len(agents) for g, agents in env.group_map.items()}
    context = SelfPlayContext(group_sizes, num_envs=NUM_ENVS, episode_length=100, run_dir=tmp_path)
    sp = SelfPlay("predator", actor, settings, context)
    policy = TensorDictSequential(actor, learners["prey"].actor)
    collector = Collector(
        env, policy, frames_per_batch=NUM_ENVS * T, total_frames=-1, auto_register_policy_transforms=False
    )
    return env, learners, actor, sp, iter(collector)


def set_policy_to_one_action(actor_module, action: int):
    """Make a policy (practically) always choose ``action``: zero weights, a large bias on it."""
    params = TensorDict.from_module(actor_module).data
    for value in params.values(True, True):
        value.zero_()
    last_bias = sorted(k for k in params.keys(True, True) if k[-1] == "bias")[-1]
    params[last_bias][action] = 50.0


def test_teammates_snapshot_plays_frozen_and_only_current_agents_train(tmp_path):
    env, learners, actor, sp, batches = setup(node(Teammates, frozen_share=0.4), tmp_path)
    sp.start(iteration=0)  # the menagerie holds the initial policy, sampled for the teammates
    set_policy_to_one_action(actor.frozen_actor, 2)  # frozen agents stay
    set_policy_to_one_action(actor.current, 0)  # current agents move up
    snapshot_before = actor.frozen_actor.state_dict()
    batch = next(batches)
    frozen = batch["predator", "frozen"]
    assert frozen.shape == (NUM_ENVS, T, 5)
    assert (frozen.sum(-1) == 2).all(), "round(0.4 x 5) = 2 agents of every world are frozen"
    actions = batch["predator", "action"]
    assert (actions[frozen] == 2).all() and (actions[~frozen] == 0).all()

    learner = learners["predator"]
    learner.prepare(batch)
    data = learner.training_view(batch)
    assert data.shape[0] == int((~frozen).sum()), "only the current policy's transitions are trained on"
    assert (data["predator", "action"] == 0).all()
    learner.update(batch)
    for key, value in actor.frozen_actor.state_dict().items():
        assert torch.equal(value, snapshot_before[key]), "training must never change the snapshot"
    member = sp.menagerie.members[0]
    assert not any(p.requires_grad for p in member.params.values(True, True))


def test_snapshot_parameters_stay_bit_identical_while_training_goes_on(tmp_path):
    env, learners, actor, sp, batches = setup(node(Teammates, frozen_share=0.4), tmp_path)
    sp.start(iteration=0)
    first_seen = {}
    for iteration in range(1, 5):
        for member in sp.menagerie:
            first_seen.setdefault(member.id, member.params.clone())
        batch = next(batches)
        sp.after_collection(iteration, batch)
        learners["predator"].update(batch)
        sp.resample(iteration)
    assert len(first_seen) >= 3
    for member in sp.menagerie:
        if member.id in first_seen:
            assert (member.params == first_seen[member.id]).all(), f"snapshot {member.id} changed"
    current = TensorDict.from_module(actor.current).data
    assert not (current == sp.menagerie.members[0].params).all(), "while the current policy moved on"


def test_restart_starts_the_iteration_from_exactly_the_sampled_snapshot(tmp_path):
    env, learners, actor, sp, batches = setup(node(Restart, resample_every=2), tmp_path)
    sp.start(iteration=0)
    for iteration in (1, 2):
        batch = next(batches)
        sp.after_collection(iteration, batch)
        learners["predator"].update(batch)
        sp.resample(iteration)
    assert sp.sampled is not None
    current = TensorDict.from_module(actor.current).data
    assert (current == sp.sampled.params).all(), "the current policy restarts from the snapshot itself"
    assert sp.actor.frozen is None, "under restart nobody plays frozen"
    size = len(sp.menagerie)
    sp.after_collection(3, next(batches))
    assert len(sp.menagerie) == size, "a policy that is exactly a member is not gated again"


def test_opponents_train_the_group_only_on_the_worlds_it_played(tmp_path):
    env, learners, actor, sp, batches = setup(node(Opponents, frozen_share=0.5), tmp_path)
    sp.start(iteration=0)
    batch = next(batches)
    frozen = batch["predator", "frozen"]  # [worlds, T, agents]
    per_world = frozen.all(-1).all(-1)
    assert int(per_world.sum()) == 2 and not frozen[~per_world].any(), "whole worlds play the snapshot"
    learner = learners["predator"]
    learner.prepare(batch)
    data = learner.training_view(batch)
    assert data.shape[0] == 2 * T * 5
    played = batch["predator", "observation"][~per_world].reshape(-1, 10, 10, 5)
    assert torch.equal(data["predator", "observation"], played)
    # the prey learn from every world, the snapshot's included
    learners["prey"].prepare(batch)
    assert learners["prey"].training_view(batch).shape[0] == NUM_ENVS * T * 10


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["selfplay=naive", "selfplay.size=0"], "selfplay.size"),
        (["selfplay=max_reward", "selfplay.groups=[wolf]"], "wolf"),
        (["selfplay=naive", "selfplay/role=restart", "selfplay.role.resample_every=1"], "resample_every"),
    ],
)
def test_bad_selfplay_config_fails_at_start_up(make_cfg, tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        train(make_cfg(*TINY, *overrides), tmp_path)


@pytest.mark.parametrize("group, choice", [("gate", "best_ever"), ("sampler", "softmax")])
def test_unknown_gate_or_sampler_names_the_choices(make_cfg, group, choice):
    with pytest.raises(ValueError) as err:  # Hydra's MissingConfigException in one line (schemas.compose)
        make_cfg("selfplay=naive", f"selfplay/{group}={choice}")
    assert choice in str(err.value) and "\n" not in str(err.value)
    assert ("max_reward" if group == "gate" else "uniform") in str(err.value)


@pytest.mark.parametrize("scheme", ["naive", "max_reward"])
def test_schemes_train_end_to_end_and_log_every_decision(make_cfg, tmp_path, scheme):
    import csv
    import json

    train(make_cfg(*TINY, f"selfplay={scheme}", "selfplay.size=2"), tmp_path)
    events = [json.loads(line) for line in (tmp_path / "menagerie.jsonl").read_text().splitlines()]
    assert {e["event"] for e in events} >= {"admit", "sample"}
    assert all(len(e["members"]) <= 2 for e in events)
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert {"predator/menagerie_size", "predator/sampled_id", "predator/menagerie_reward_mean"} <= set(
        rows[-1]
    )
    # the initial policy is admitted once: the first batch (its own) scores it instead of admitting a copy
    scored = [e for e in events if e["event"] == "score"]
    assert [(e["iteration"], e["id"]) for e in scored] == [(1, 0)] and scored[0]["reward"] is not None
    if scheme == "naive":  # fifo: one admission per iteration from the second on, plus the initial policy
        assert sum(e["event"] == "admit" for e in events) == len(rows)


def test_menagerie_snapshots_are_the_parameters_that_collected_and_survive_resume(make_cfg, tmp_path):
    # fifo admits every iteration the policy that collected that iteration's batch: the policy as it was
    # after the previous update, i.e. in the previous iteration's checkpoint.
    from marl_sp.run import load_checkpoint
    from marl_sp.selfplay import Menagerie

    cfg = make_cfg(*TINY, "selfplay=naive", "selfplay.size=5", "checkpoint_every=1", "total_env_steps=200")
    train(cfg, tmp_path)
    actors = {1: load_checkpoint(tmp_path / "checkpoints" / "last.pt")["learners"]["predator"]["actor"]}
    for iteration in (2, 3):  # each a resumed run: the menagerie must come back from disk intact
        more = f"total_env_steps={200 * iteration}"
        train(
            make_cfg(*TINY, "selfplay=naive", "selfplay.size=5", "checkpoint_every=1", more), tmp_path, [more]
        )
        saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
        actors[iteration] = saved["learners"]["predator"]["actor"]
    saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")["selfplay"]["predator"]["menagerie"]
    menagerie = Menagerie(5, tmp_path / "menagerie" / "predator")
    menagerie.load_state_dict(saved)
    by_iteration = {m.iteration: m for m in menagerie}
    assert sorted(by_iteration) == [0, 2, 3]  # iteration 1 collected with the initial policy, member 0
    for iteration in (2, 3):
        params = by_iteration[iteration].params.flatten_keys(".")
        for key, value in actors[iteration - 1].items():
            assert torch.equal(params[key], value), f"snapshot of iteration {iteration}: {key}"
    assert all(m.reward == m.reward for m in menagerie.members), "every member carries its reward"


def test_a_draw_evicted_before_the_checkpoint_still_plays_after_resume(tmp_path):
    role = node(Opponents, frozen_share=0.5, resample_every=100)
    env, learners, actor, sp, batches = setup(role, tmp_path)
    sp.start(iteration=0)  # draws the initial policy (id 0), which stays the draw for 100 iterations
    sp.menagerie.members[0].reward = -1e9  # ranked lowest, so the gate evicts it once the menagerie is full
    drawn = sp.sampled.params.clone()
    for iteration in range(1, 6):  # admissions at iterations 2-5 overfill the size-4 menagerie: id 0 goes
        batch = next(batches)
        sp.after_collection(iteration, batch)
        learners["predator"].update(batch)
    assert sp.sampled.id == 0 and 0 not in [m.id for m in sp.menagerie]
    state = sp.state_dict()
    sp.menagerie.collect_garbage(keep=sp.kept_snapshots())  # what a checkpoint does

    _, _, actor2, sp2, _ = setup(role, tmp_path)
    sp2.load_state_dict(state)
    assert sp2.sampled.id == 0 and (sp2.sampled.params == drawn).all()
    assert (TensorDict.from_module(actor2.frozen_actor).data == drawn).all()
    assert torch.equal(actor2.frozen, state["frozen"])


def test_the_checkpoint_keeps_the_gates_rewards_once_and_an_older_ones_rewards_still_load(tmp_path):
    env, learners, actor, sp, batches = setup(node(Teammates, frozen_share=0.4), tmp_path)
    sp.start(iteration=0)
    sp.after_collection(1, next(batches))
    state = sp.state_dict()
    assert "rewards" not in state and len(state["gate_reward"]["rewards"]) == 1
    # a checkpoint from before selfplay.reward: the batch rewards were the gate's, under "rewards"
    old = {**{k: v for k, v in state.items() if k != "gate_reward"}, "rewards": [1.5, 2.5]}
    *_, resumed, _ = setup(node(Teammates, frozen_share=0.4), tmp_path)
    resumed.load_state_dict(old)
    assert resumed.reward.score(actor.current) == 2.5  # reward_window=1: the last batch's


def test_equal_learning_worlds_give_the_current_policy_the_whole_groups_agent_steps():
    # map 45 with ppo_fast: 8 worlds of 25 predators; teammates freeze 5 a world, opponents 2 worlds of 10
    assert Teammates(frozen_share=0.2).equal_learning_worlds(8, 25) == 10  # 10 x 20 = 8 x 25
    assert Opponents(frozen_share=0.25).equal_learning_worlds(8, 25) == 10  # 8 current worlds of 10
    assert Teammates(frozen_share=0.3).equal_learning_worlds(4, 5) == 7  # 7 x 3 >= 4 x 5 > 6 x 3
    assert Restart().equal_learning_worlds(8, 25) == 8  # nobody plays frozen


@pytest.mark.parametrize("role", ["teammates", "opponents"])
def test_equal_learning_gives_selfplay_the_baselines_transitions_and_sgd_steps(make_cfg, tmp_path, role):
    import csv

    # minibatches of 200: the baseline's 1,000 predator transitions an iteration take 5 SGD steps an epoch,
    # the 800 (1 of 5 predators frozen) or 750 (1 of 4 worlds) that self-play leaves the current policy 4
    common = [*TINY, "algo.minibatch_size=200", "total_env_steps=600"]
    keys = ("predator/transitions", "predator/sgd_steps", "prey/transitions", "prey/sgd_steps", "env_steps")

    def counts(name: str, *overrides: str) -> list[dict]:
        train(make_cfg(*common, *overrides), tmp_path / name)
        rows = list(csv.DictReader((tmp_path / name / "metrics.csv").open()))
        return [{k: float(r[k]) for k in (*keys, "extra_env_steps")} for r in rows]

    baseline = counts("none", "selfplay=none")
    unequal = counts("unequal", "selfplay=naive", f"selfplay/role={role}")
    equal = counts("equal", "selfplay=naive", f"selfplay/role={role}", "selfplay.equal_learning=true")
    assert [r["predator/transitions"] for r in baseline] == [1000.0] * 3
    assert [r["predator/transitions"] for r in unequal] == [800.0 if role == "teammates" else 750.0] * 3
    assert all(
        u["predator/sgd_steps"] < b["predator/sgd_steps"] for u, b in zip(unequal, baseline, strict=True)
    )
    assert [{k: r[k] for k in keys} for r in equal] == [{k: r[k] for k in keys} for r in baseline]
    # one extra world of 50 steps an iteration, outside the budget's env steps
    assert [r["extra_env_steps"] for r in equal] == [50.0, 100.0, 150.0]
    assert [r["extra_env_steps"] for r in unequal] == [0.0] * 3
