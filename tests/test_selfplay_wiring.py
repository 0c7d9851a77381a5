"""The self-play wiring: what ``make_selfplay`` returns composes the collection policy, nothing is changed in
place, roles are chosen by their config's ``_target_``, and the scheme's own keys are checked at start-up."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY
from tensordict.nn import TensorDictSequential

from marl_sp.building import build
from marl_sp.config import check_config, check_selfplay_groups
from marl_sp.envs import make_env
from marl_sp.models import MLP
from marl_sp.ppo import GroupLearner, PPOSettings
from marl_sp.selfplay import (
    Opponents,
    Restart,
    SelfPlayActor,
    SelfPlayContext,
    SelfPlaySettings,
    Teammates,
    collection_policy,
    make_selfplay,
)

NUM_ENVS, T = 4, 10


def build_selfplay(make_cfg, tmp_path, *overrides: str):
    torch.manual_seed(0)
    cfg = make_cfg(*TINY, "selfplay=naive", *overrides)
    env = make_env("adversarial_pursuit", num_envs=NUM_ENVS, map_size=20, max_cycles=100)
    algo = PPOSettings(frames_per_batch=NUM_ENVS * T, rollout_fragment=T, minibatch_size=64, num_epochs=1)
    learners = {g: GroupLearner(env, g, MLP(hidden=[8]), algo) for g in env.group_map}
    policies = {g: learner.policy for g, learner in learners.items()}
    early = TensorDictSequential(*(p.actor for p in policies.values()))  # the order that used to break
    before = dict(policies)
    group_sizes = {g: len(agents) for g, agents in env.group_map.items()}
    context = SelfPlayContext(group_sizes, num_envs=NUM_ENVS, episode_length=100, run_dir=tmp_path)
    selfplay = make_selfplay(SelfPlaySettings.from_config(cfg.selfplay), policies, context)
    return cfg, env, learners, policies, before, early, selfplay


def test_make_selfplay_changes_nothing_in_place_and_the_composed_policy_freezes(make_cfg, tmp_path):
    cfg, env, learners, policies, before, early, selfplay = build_selfplay(make_cfg, tmp_path)
    assert policies == before and all(policies[g] is before[g] for g in before), "its input is left alone"
    assert [type(m) for m in early.module] == [type(learners[g].actor) for g in env.group_map]
    assert not isinstance(learners["predator"].actor, SelfPlayActor)

    selfplay["predator"].start(iteration=0)  # draws the initial policy for the teammates
    batch = env.rollout(T, collection_policy(policies, selfplay))
    frozen = batch["predator", "frozen"]
    assert (frozen.sum(-1) == 1).all(), "round(0.2 x 5) = 1 predator of every world plays the snapshot"
    assert "frozen" not in batch["prey"].keys(), "the prey keep their own actor"


def test_collection_policy_refuses_a_selfplay_built_over_other_policies(make_cfg, tmp_path):
    *_, selfplay = build_selfplay(make_cfg, tmp_path)
    _, _, _, other, *_ = build_selfplay(make_cfg, tmp_path / "other")
    with pytest.raises(ValueError, match="another policy"):
        collection_policy(other, selfplay)


@pytest.mark.parametrize(
    "role, cls", [("teammates", Teammates), ("opponents", Opponents), ("restart", Restart)]
)
def test_each_role_is_its_own_class_chosen_by_target(make_cfg, tmp_path, role, cls):
    cfg, *_, selfplay = build_selfplay(make_cfg, tmp_path, f"selfplay/role={role}", "collector.num_workers=2")
    assert type(build(cfg.selfplay.role)) is cls and type(selfplay["predator"].role) is cls
    check_selfplay_groups(list(selfplay), ["predator", "prey"])  # every role works with collector workers


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["selfplay.reward_window=0"], r"selfplay\.reward_window=0: must be an integer >= 1"),
        (["selfplay.size=ten"], r"selfplay\.size='ten': must be an integer or null"),
        (["+selfplay.menagerie_size=3"], r"selfplay\.menagerie_size: unknown key; choices: \[.*'gate'"),
        (["selfplay.groups=[predator,predator]"], r"must name each group once"),
        (["selfplay.role.name=restart"], r"selfplay\.role\.name='restart': Teammates is role 'teammates'"),
        (
            ["selfplay.reward=best"],
            r"selfplay\.reward='best': must be one of \['batch', 'evaluation', 'smoothed', 'window'\]",
        ),
        (["selfplay.gate_every=0"], r"selfplay\.gate_every=0: must be an integer >= 1"),
        (["selfplay/reward=evaluation", "selfplay.reward.episodes=0"], r"selfplay\.reward\.episodes=0"),
    ],
)
def test_the_schemes_own_keys_are_checked_at_start_up(make_cfg, overrides, message):
    with pytest.raises(ValueError, match=message):
        cfg = make_cfg(*TINY, "selfplay=naive", *overrides)
        check_config(cfg)
        build(cfg.selfplay.role)
        build(cfg.selfplay.reward)


@pytest.mark.parametrize(
    "role, cls", [("teammates", Teammates), ("opponents", Opponents), ("restart", Restart)]
)
def test_a_checkpoint_from_before_roles_were_classes_resumes_with_its_role(make_cfg, role, cls):
    from omegaconf import OmegaConf

    from marl_sp.resume import resumed_config

    saved = OmegaConf.to_container(make_cfg(*TINY, "selfplay=naive"), resolve=True)
    saved["selfplay"]["role"] = {
        "_target_": "marl_sp.selfplay.Role",
        "name": role,
        "frozen_share": 0.0 if role == "restart" else 0.4,
        "resample_every": 3,
    }
    cfg = resumed_config(saved, make_cfg(*TINY), [])
    check_config(cfg)
    built = build(cfg.selfplay.role)
    assert type(built) is cls and built.resample_every == 3
    assert role == "restart" or built.frozen_share == 0.4


def test_the_evaluation_reward_gates_every_gate_every_iterations(make_cfg, tmp_path):
    import csv
    import json

    from marl_sp.train import train

    # smoke: 5 iterations; the initial policy is scored at iteration 1, then the gate acts at 2 and 4 only
    cfg = make_cfg(
        *TINY,
        "selfplay=max_reward",
        "selfplay.reward=evaluation",
        "selfplay.gate_every=2",
        "selfplay.size=2",
    )
    train(cfg, tmp_path)
    events = [json.loads(line) for line in (tmp_path / "menagerie.jsonl").read_text().splitlines()]
    decisions = [e for e in events if e["event"] in ("score", "admit", "reject") and e["iteration"] > 0]
    assert sorted({e["iteration"] for e in decisions}) == [1, 2, 4], decisions
    # whole evaluation episodes: a number every time
    assert all(isinstance(e["reward"], float) for e in decisions)
    assert not (tmp_path / "candidates").exists(), "selfplay.keep_candidates is off by default"
    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    # the snapshot's agents are counted apart from the current policy's
    assert "predator/frozen_reward_per_agent" in rows[-1] and "prey/frozen_reward_per_agent" not in rows[-1]


def test_a_checkpoint_from_before_stagger_smoothing_and_gate_rewards_resumes_as_it_ran(make_cfg):
    from omegaconf import OmegaConf

    from marl_sp.resume import resumed_config

    saved = OmegaConf.to_container(make_cfg(*TINY, "selfplay=max_reward"), resolve=True)
    for node, key in ((saved, "metrics_smoothing_episodes"), (saved["env"], "stagger")):
        del node[key]
    for key in ("reward", "gate_every"):
        del saved["selfplay"][key]
    saved["env"]["num_envs"] = 4
    cfg = resumed_config(saved, make_cfg(*TINY), [])
    check_config(cfg)
    assert cfg.metrics_smoothing_episodes == 4  # it smoothed over its worlds
    assert "stagger" not in cfg.env  # make_env's default: lockstep, as it ran
    settings = SelfPlaySettings.from_config(OmegaConf.to_container(cfg.selfplay))
    assert settings.reward == {"_target_": "marl_sp.selfplay.BatchReward"} and settings.gate_every == 1
