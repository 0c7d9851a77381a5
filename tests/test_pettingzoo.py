"""The PettingZoo backend through the whole pipeline: MPE envs, continuous actions, self-play, learning."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.modules import TanhNormal

from marl_sp.building import build
from marl_sp.envs import make_env
from marl_sp.envs.stats import mean_records
from marl_sp.envs.tasks import make_task
from marl_sp.evaluate import load_policies, play
from marl_sp.models import MLP
from marl_sp.ppo import GroupLearner, PPOSettings
from marl_sp.run import load_checkpoint
from marl_sp.scripted import UniformRandomPolicy
from marl_sp.selfplay import SelfPlayActor
from marl_sp.train import train

# Two iterations of 4 worlds x 25 steps (one MPE episode each), tiny networks: seconds per env.
TINY_MPE = [
    "algo.frames_per_batch=100",
    "algo.rollout_fragment=25",
    "algo.minibatch_size=50",
    "algo.num_epochs=1",
    "model.hidden=[16]",
    "total_env_steps=200",
    "checkpoint_every=1",
    "progress=false",
]
MPE_CONFIGS = [
    "simple_tag",
    "simple_tag_continuous",
    "simple_spread",
    "simple_spread_continuous",
    "simple_adversary",
]


def test_pettingzoo_batch_answers_for_the_batch_like_the_native_env():
    native = make_env("adversarial_pursuit", num_envs=2, map_size=20)
    stock = make_env("adversarial_pursuit", backend="pettingzoo", num_envs=2, map_size=20)
    assert stock.group_map == native.group_map
    assert stock.max_cycles == native.max_cycles == 500
    tag = make_env("simple_tag", backend="pettingzoo", num_envs=3)
    assert tag.group_map == {"adversary": ["adversary_0", "adversary_1", "adversary_2"], "agent": ["agent_0"]}
    assert tag.max_cycles == 25


@pytest.mark.parametrize("env_config", MPE_CONFIGS)
def test_each_mpe_config_trains_and_its_policies_play(make_cfg, tmp_path, env_config):
    cfg = make_cfg(f"env={env_config}", *TINY_MPE)
    preset = "ppo_mpe_spread" if env_config.startswith("simple_spread") else "ppo_mpe"
    assert cfg.algo.name == preset, "an MPE env config brings its PPO preset"
    row = train(cfg, tmp_path)
    assert row["env_steps"] == 200 and row["episodes"] > 0
    env = build(cfg.env, num_envs=2, seed=5)
    policies = load_policies(tmp_path, env)
    records = play(env, policies, make_task(cfg.env))
    assert len(records) == 2 and set(records[0]) >= {f"{g}/team_return" for g in env.group_map}


@pytest.mark.slow  # make test at most 90 s; the step-by-step agreement (test_envs.py) stays fast
def test_adversarial_pursuit_trains_the_same_through_either_backend(make_cfg, tmp_path):
    # same env step for step, same seeds: the same training run, metric for metric (in lockstep: the
    # PettingZoo backend does not stagger its worlds); two iterations of 2 worlds x 50 steps, half smoke's
    rows = {}
    for config in ("adversarial_pursuit", "adversarial_pursuit_pettingzoo"):
        half = ("algo.frames_per_batch=100", "algo.minibatch_size=256", "total_env_steps=200")
        overrides = ("experiment=smoke", *half, "env.stagger=false")
        cfg = make_cfg(f"env={config}", *overrides)
        train(cfg, tmp_path / config)
        with (tmp_path / config / "metrics.csv").open() as f:
            rows[config] = [
                {k: v for k, v in row.items() if not k.endswith(("_s", "per_s"))} for row in csv.DictReader(f)
            ]
    assert make_cfg("env=adversarial_pursuit_pettingzoo").env.backend == "pettingzoo"
    assert (
        len(rows["adversarial_pursuit"]) == 2 and "predator/loss_objective" in rows["adversarial_pursuit"][0]
    )
    assert rows["adversarial_pursuit_pettingzoo"] == rows["adversarial_pursuit"]


def continuous_batch(num_envs: int = 4, steps: int = 25):
    torch.manual_seed(0)
    env = make_env("simple_spread", backend="pettingzoo", num_envs=num_envs, continuous_actions=True)
    algo = PPOSettings(frames_per_batch=num_envs * steps, rollout_fragment=steps, minibatch_size=30)
    learner = GroupLearner(env, "agent", MLP(hidden=[16]), algo)
    collector = Collector(
        env,
        learner.actor,
        frames_per_batch=num_envs * steps,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    return env, learner, batch


def test_box_actions_get_a_tanh_normal_policy_within_the_bounds():
    env, learner, batch = continuous_batch()
    assert isinstance(learner.actor.get_dist(batch[:, 0]), TanhNormal)
    action = batch["agent", "action"]
    assert action.shape == (4, 25, 3, 5)
    assert (action >= 0).all() and (action <= 1).all(), "MPE's Box(0, 1)"
    assert action.std() > 0.1, "sampled, not the mean"
    # the loss recomputes the behaviour policy's log-probabilities: before any update, ratio 1 and KL 0
    learner.prepare(batch)
    out = learner.loss(learner.training_view(batch))
    assert float(out["clip_fraction"]) == 0.0
    assert float(out["kl"]) == pytest.approx(0.0, abs=1e-6)
    stats = learner.update(batch)
    assert stats["kl"] > 0, "after updates the new policy differs: the KL sees it"
    assert stats["entropy"] == stats["entropy"]


def test_a_frozen_snapshot_sets_the_gaussian_of_its_own_agents_only():
    env, learner, batch = continuous_batch(num_envs=2, steps=5)
    actor = SelfPlayActor("agent", learner.policy)
    with torch.no_grad():
        for p in actor.frozen_actor.parameters():
            p.zero_()  # the snapshot: loc 0, scale 1 whatever the observation
    actor.frozen = torch.tensor([[True, False, False], [False, False, True]])
    start = env.reset()
    td = actor(start.clone())
    loc, scale, frozen = td["agent", "loc"], td["agent", "scale"], td["agent", "frozen"]
    assert torch.equal(frozen, actor.frozen)
    assert (loc[frozen] == 0).all() and torch.allclose(scale[frozen], torch.ones(2, 5))
    current = learner.policy.network(start.clone())
    torch.testing.assert_close(loc[~frozen], current["agent", "loc"][~frozen])


def replay(events: list[dict]) -> list[int]:
    """The members a menagerie log's admissions and evictions give, checked against each event's own list."""
    members: list[int] = []
    for event in events:
        if event["event"] == "admit":
            members.append(event["id"])
        elif event["event"] == "evict":
            members.remove(event["id"])  # logged with the members between eviction and admission
        elif event["event"] == "sample":
            assert event["id"] is None or event["id"] in members, f"drew a non-member: {event}"
        assert [m["id"] for m in event["members"]] == members, f"the log disagrees with itself at {event}"
    return members


@pytest.mark.parametrize(
    "env_config, group",
    # in the slow set (make test at most 90 s); each MPE config's own training test stays fast
    [pytest.param("simple_tag", "adversary"), pytest.param("simple_spread_continuous", "agent")],
)
@pytest.mark.slow
def test_max_reward_selfplay_trains_on_mpe_and_its_menagerie_log_replays(
    make_cfg, tmp_path, env_config, group
):
    cfg = make_cfg(
        f"env={env_config}",
        *TINY_MPE,
        "total_env_steps=500",
        "selfplay=max_reward",
        f"selfplay.groups=[{group}]",
        "selfplay.size=2",
    )
    row = train(cfg, tmp_path)
    assert row[f"{group}/menagerie_size"] == 2
    events = [json.loads(line) for line in (tmp_path / "menagerie.jsonl").read_text().splitlines()]
    kinds = {e["event"] for e in events}
    assert kinds >= {"admit", "sample"} and kinds & {"evict", "reject"}, "the full menagerie was gated"
    members = replay(events)
    saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")["selfplay"][group]["menagerie"]
    assert members == [m["id"] for m in saved["members"]], (
        "replaying the log gives the checkpoint's menagerie"
    )


# ---------------------------------------------------------------------------------------------- learning
def evaluate_against_random(run_dir, cfg, group: str, episodes_per_world: int = 4) -> tuple[dict, dict]:
    """Seeded evaluation episodes of a run's policies, and the same with ``group`` playing at random."""
    env = build(cfg.env, num_envs=10, seed=123)
    trained = load_policies(run_dir, env)
    results = []
    for policies in (trained, {**trained, group: UniformRandomPolicy.for_env(env, group)}):
        torch.manual_seed(0)
        env.set_seed(123)
        results.append(mean_records(play(env, policies, make_task(cfg.env), episodes_per_world)))
    return results[0], results[1]


@pytest.mark.slow
@pytest.mark.parametrize(
    "env_config, env_steps, floor", [("simple_tag", 30000, 12.0), ("simple_tag_continuous", 40000, 7.5)]
)
def test_trained_adversaries_beat_random_ones_against_the_same_trained_prey(
    make_cfg, tmp_path, env_config, env_steps, floor
):
    """ppo_mpe, both groups learning (one torch thread: the same arithmetic on any number of cores), then
    40 seeded evaluation episodes; each collision with the prey gives every adversary +10, so the team
    return counts 30 per catch. The floor is on the gain over random adversaries against the same trained
    prey, set below the worst of seeds 0, 1, 2 by a quarter of their mean gain (trained - random; one
    torch thread; 76-93 s a run on an idle core of a 2-core machine, up to 13 minutes under load):

    - simple_tag, 30k env steps: 38.25 - 15.75 = 22.5, 40.5 - 14.25 = 26.25, 36.0 - 18.0 = 18.0 (mean
      22.25): floor 18.0 - 5.6 = 12;
    - simple_tag_continuous, 40k: 28.5 - 8.25 = 20.25, 33.0 - 10.5 = 22.5, 36.0 - 12.75 = 23.25, and a CI
      run of seed 0 with torch's default threads on 2 cores, 12.75 (mean 19.7): floor 12.75 - 4.9 = 7.5.
      The 40 episodes are a noisy measure here: 160 of seed 0's gave 27.4 - 13.9 = 13.5.

    (A ratio to the random adversaries' return, asserted before, left no margin: 36.0 / 18.0 on seed 2.)
    """
    cfg = make_cfg(
        f"env={env_config}",
        f"total_env_steps={env_steps}",
        "checkpoint_every=100",
        "progress=false",
        "torch_threads=1",
    )
    train(cfg, tmp_path)
    trained, random = evaluate_against_random(tmp_path, cfg, "adversary")
    print(f"{env_config}: trained {trained}\nrandom adversaries: {random}")
    gain = trained["adversary/team_return"] - random["adversary/team_return"]
    assert gain >= floor, "trained adversaries catch the trained prey clearly more often than random ones"


def test_an_action_spec_without_a_policy_is_named_with_the_choices():
    from types import SimpleNamespace

    from torchrl.data import Composite, Unbounded

    from marl_sp.ppo import make_actor

    def group(**specs):
        return Composite({"g": Composite(specs, shape=(1, 2))}, shape=(1,))

    env = SimpleNamespace(
        batch_size=torch.Size([1]),
        observation_spec=group(observation=Unbounded(shape=(1, 2, 3))),
        full_action_spec=group(action=Unbounded(shape=(1, 2, 4))),  # a Box without bounds
    )
    with pytest.raises(ValueError, match=r"'g'.*UnboundedContinuous.*choices: Categorical"):
        make_actor(env, "g", MLP(hidden=[8]))
