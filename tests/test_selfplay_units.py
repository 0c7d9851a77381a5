"""Gates, samplers and the menagerie held to their definitions."""

from __future__ import annotations

import math
import random

import pytest
import torch
from torch import nn

from marl_sp.selfplay import (
    BatchReward,
    DeltaUniformSampler,
    FIFOGate,
    LatestRatioSampler,
    LatestSampler,
    MaxRewardGate,
    Menagerie,
    PFSPSampler,
    RewardMarginGate,
    SmoothedReward,
    UniformSampler,
)


def make_snapshot(menagerie: Menagerie, reward: float, iteration: int = 0):
    return menagerie.snapshot(nn.Linear(2, 2), iteration, reward)


def test_snapshots_are_detached_clones_of_the_parameters():
    net = nn.Linear(3, 2)
    menagerie = Menagerie(3)
    snap = menagerie.snapshot(net, 0, 1.0)
    before = snap.params.clone()
    with torch.no_grad():
        net.weight.add_(1.0)
    assert torch.equal(snap.params["weight"], before["weight"])
    assert not snap.params["weight"].requires_grad
    assert snap.params.is_locked


def test_menagerie_rejects_a_capacity_below_one():
    with pytest.raises(ValueError, match="selfplay.size"):
        Menagerie(0)


def test_fifo_always_admits_and_evicts_the_oldest():
    menagerie, gate = Menagerie(3), FIFOGate()
    rng = random.Random(0)
    for i in range(20):
        oldest = menagerie.members[0] if menagerie.full else None
        candidate = make_snapshot(menagerie, rng.uniform(-10, 10), i)
        events = gate.curate(menagerie, candidate)
        assert ("admit", candidate) in events
        if oldest is not None:
            assert events[0] == ("evict", oldest)
        assert len(menagerie) == min(i + 1, 3)
        assert [m.iteration for m in menagerie] == sorted(m.iteration for m in menagerie)


def test_max_reward_admits_only_above_the_lowest_and_evicts_exactly_it():
    menagerie, gate = Menagerie(4), MaxRewardGate()
    rng = random.Random(1)
    for i in range(200):
        members_before = list(menagerie.members)
        candidate = make_snapshot(menagerie, round(rng.uniform(-5, 5), 1), i)
        events = gate.curate(menagerie, candidate)
        if len(members_before) < 4:
            assert events == [("admit", candidate)]
            continue
        lowest = min(members_before, key=lambda m: m.reward)
        if candidate.reward > lowest.reward:
            assert events == [("evict", lowest), ("admit", candidate)]
            assert lowest not in menagerie.members and candidate in menagerie.members
        else:
            assert events == [("reject", candidate)]
            assert menagerie.members == members_before
        assert len(menagerie) == 4
    assert min(m.reward for m in menagerie) >= 4.0  # only the best rewards survive 200 draws


def test_max_reward_ranks_unknown_rewards_lowest():
    menagerie, gate = Menagerie(2), MaxRewardGate()
    first = make_snapshot(menagerie, math.nan)
    gate.curate(menagerie, first)
    gate.curate(menagerie, make_snapshot(menagerie, -100.0))
    candidate = make_snapshot(menagerie, -200.0)
    assert gate.curate(menagerie, candidate) == [("evict", first), ("admit", candidate)]


def test_reward_margin_admits_only_past_the_newest_by_the_margin():
    menagerie, gate = Menagerie(3), RewardMarginGate(margin=1.0)
    gate.curate(menagerie, make_snapshot(menagerie, 0.0))
    assert gate.curate(menagerie, make_snapshot(menagerie, 0.5))[0][0] == "reject"
    assert gate.curate(menagerie, make_snapshot(menagerie, 1.5))[-1][0] == "admit"
    assert gate.curate(menagerie, make_snapshot(menagerie, 3.0))[-1][0] == "admit"
    oldest = menagerie.members[0]
    events = gate.curate(menagerie, make_snapshot(menagerie, 4.5))
    assert events[0] == ("evict", oldest)


def empirical(sampler, menagerie, draws=20000, seed=0):
    generator = torch.Generator().manual_seed(seed)
    counts: dict = {}
    for _ in range(draws):
        choice = sampler.sample(menagerie, generator)
        key = None if choice is None else choice.id
        counts[key] = counts.get(key, 0) + 1
    return {k: v / draws for k, v in counts.items()}


def filled(n):
    menagerie = Menagerie(n)
    for i in range(n):
        menagerie.add(make_snapshot(menagerie, float(i), i))
    return menagerie


@pytest.mark.parametrize(
    "sampler, expected",
    [
        (UniformSampler(), {0: 0.2, 1: 0.2, 2: 0.2, 3: 0.2, 4: 0.2}),
        (LatestSampler(), {4: 1.0}),
        (LatestRatioSampler(p=0.5), {None: 0.5, 0: 0.1, 1: 0.1, 2: 0.1, 3: 0.1, 4: 0.1}),
        (DeltaUniformSampler(delta=0.6), {3: 0.5, 4: 0.5}),  # newest ceil(0.4 * 5) = 2
    ],
)
def test_sampler_frequencies_match_their_distribution(sampler, expected):
    frequencies = empirical(sampler, filled(5))
    assert set(frequencies) == set(expected)
    for key, p in expected.items():
        assert frequencies[key] == pytest.approx(p, abs=0.015)


@pytest.mark.parametrize(
    "weighting, f", [("hard", lambda x: (1 - x) ** 2), ("variance", lambda x: x * (1 - x))]
)
def test_pfsp_weights_members_by_f_of_the_win_rate(weighting, f):
    menagerie = filled(3)
    rates = [0.1, 0.5, 0.9]
    for member, x in zip(menagerie, rates, strict=True):
        member.ratings["win_rate"] = x
    weights = [f(x) for x in rates]
    expected = {m.id: w / sum(weights) for m, w in zip(menagerie, weights, strict=True)}
    frequencies = empirical(PFSPSampler(weighting=weighting), menagerie)
    for key, p in expected.items():
        assert frequencies.get(key, 0.0) == pytest.approx(p, abs=0.015)


def test_pfsp_win_rate_follows_the_current_policys_results():
    menagerie = filled(1)
    member = menagerie.members[0]  # reward 0.0
    sampler = PFSPSampler(ema=0.5)
    sampler.observe(member, current_reward=1.0)  # a win: 0.5 -> 0.75
    assert member.ratings["win_rate"] == pytest.approx(0.75)
    sampler.observe(member, current_reward=-1.0)  # a loss: 0.75 -> 0.375
    assert member.ratings["win_rate"] == pytest.approx(0.375)


def test_empty_menagerie_samples_the_current_policy():
    assert UniformSampler().sample(Menagerie(2)) is None


def test_menagerie_round_trips_through_its_folder(tmp_path):
    menagerie = Menagerie(3, tmp_path)
    for i in range(3):
        menagerie.add(make_snapshot(menagerie, float(i), i))
    menagerie.members[1].ratings["win_rate"] = 0.25
    state = menagerie.state_dict()
    restored = Menagerie(3, tmp_path)
    restored.load_state_dict(state)
    assert [m.meta() for m in restored] == [m.meta() for m in menagerie]
    for a, b in zip(restored, menagerie, strict=True):
        assert (a.params == b.params).all()


def test_resumed_menagerie_drops_snapshots_a_killed_run_wrote_after_its_checkpoint(tmp_path):
    menagerie = Menagerie(4, tmp_path)
    for i in range(2):
        menagerie.add(make_snapshot(menagerie, float(i), i))
    checkpointed = menagerie.state_dict()
    menagerie.add(make_snapshot(menagerie, 9.0, 2))  # written after the checkpoint, then the run dies
    assert (tmp_path / "snapshot_000002").exists()

    resumed = Menagerie(4, tmp_path)
    resumed.load_state_dict(checkpointed)
    assert not (tmp_path / "snapshot_000002").exists()
    again = make_snapshot(resumed, 5.0, 2)  # the resumed run takes id 2 with other parameters
    assert again.id == 2
    resumed.add(again)
    reloaded = Menagerie(4, tmp_path)
    reloaded.load_state_dict(resumed.state_dict())
    assert (reloaded.get(2).params == again.params).all()


def test_gate_rewards_read_the_batch_the_smoothed_episodes_or_fail_naming_the_choices():
    from marl_sp.selfplay.rewards import RewardContext, WindowReward, reward_node

    batch = BatchReward()
    batch.bind(RewardContext("predator", reward_window=2))
    smoothed = SmoothedReward()
    smoothed.bind(RewardContext("predator", smoothing_episodes=3))
    net = nn.Linear(2, 2)
    smoothed.observe(5.0, [])
    assert smoothed.score(net) == 5.0  # no episode ended yet: the batch's
    for batch_reward, episodes in ((1.0, [10.0, 20.0]), (2.0, []), (3.0, [30.0, 40.0, math.nan])):
        batch.observe(batch_reward, episodes)
        smoothed.observe(batch_reward, episodes)
    assert batch.score(net) == 2.5  # the last reward_window batches
    assert smoothed.score(net) == 30.0  # the last 3 episodes, as RLlib's policy_reward_mean
    restored = SmoothedReward()
    restored.bind(RewardContext("predator", smoothing_episodes=3))
    restored.load_state_dict(smoothed.state_dict())
    assert restored.score(net) == 30.0
    assert reward_node("smoothed")["_target_"] == "marl_sp.selfplay.SmoothedReward"
    with pytest.raises(ValueError, match=r"selfplay.reward='latest': must be one of"):
        reward_node("latest")
    # a window of 2 iterations: the episodes of the last two, however many each held
    window = WindowReward(iterations=2)
    window.bind(RewardContext("predator"))
    window.observe(5.0, [])
    assert window.score(net) == 5.0
    for batch_reward, episodes in ((1.0, [10.0, 20.0]), (2.0, []), (3.0, [30.0, 40.0, math.nan])):
        window.observe(batch_reward, episodes)
    assert window.score(net) == 35.0
    again = WindowReward(iterations=2)
    again.bind(RewardContext("predator"))
    again.load_state_dict(window.state_dict())
    assert again.score(net) == 35.0 and reward_node("window")["_target_"] == "marl_sp.selfplay.WindowReward"
    with pytest.raises(ValueError, match=r"selfplay.reward.iterations=0: must be an integer >= 1"):
        WindowReward(iterations=0)


def test_selfplay_none_is_an_empty_selfplays_whose_calls_do_nothing(tmp_path):
    from marl_sp.selfplay import SelfPlayContext, SelfPlaySettings, make_selfplay

    context = SelfPlayContext({"predator": 5, "prey": 10}, num_envs=4, episode_length=None, run_dir=tmp_path)
    selfplay = make_selfplay(SelfPlaySettings(), {}, context)  # no policies, no episode length: none needed
    assert len(selfplay) == 0
    selfplay.start(0)
    assert selfplay.observe(1, None, []) == {} and selfplay.state_dict() == {}
    selfplay.after_update(1)
    selfplay.load_state_dict({})
    selfplay.after_checkpoint()
    assert list(tmp_path.iterdir()) == [], "nothing written"
