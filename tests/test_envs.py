"""The environment layer: specs, backend equivalence, auto-reset, episode statistics, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from marl_sp.envs import MAGENT_ENVS, PETTINGZOO_ENVS, make_env, make_parallel_env
from marl_sp.envs.pettingzoo import resolve_module
from marl_sp.envs.stats import EpisodeStats, mean_records
from marl_sp.envs.tasks import AdversarialPursuit, make_task
from marl_sp.evaluate import cross_play

# Small maps keep every env fast; each still has agents of every group.
SMALL = {
    "adversarial_pursuit": dict(map_size=20),
    "battle": dict(map_size=20),
    "battlefield": dict(map_size=46),
    "combined_arms": dict(map_size=16),
    "gather": {},
    "tiger_deer": dict(map_size=20),
}


def random_actions(env, generator: torch.Generator):
    actions = env.full_action_spec.zero()
    for key in actions.keys(True, True):
        spec = env.full_action_spec[key]
        actions.set(key, torch.randint(0, spec.space.n, spec.shape, generator=generator))
    return actions


@pytest.mark.parametrize("name", sorted(MAGENT_ENVS))
def test_native_backend_passes_check_env_specs(name):
    env = make_env(name, num_envs=2, return_state=name != "gather", **SMALL[name])
    check_env_specs(env, seed=0)
    assert env.batch_size == torch.Size([2])
    for group, agents in env.group_map.items():
        assert env.full_action_spec[group, "action"].shape == torch.Size([2, len(agents)])


@pytest.mark.parametrize("name", ["adversarial_pursuit", "simple_tag"])
def test_pettingzoo_backend_passes_check_env_specs(name):
    kwargs = SMALL.get(name, {})
    check_env_specs(make_env(name, backend="pettingzoo", num_envs=2, **kwargs), seed=0)


@pytest.mark.parametrize("name", sorted(PETTINGZOO_ENVS))
def test_short_names_resolve_to_the_installed_module_and_build(name):
    import importlib
    import pkgutil

    package, stem = PETTINGZOO_ENVS[name]
    module = resolve_module(name)
    installed = [m.name for m in pkgutil.iter_modules(importlib.import_module(package).__path__)]
    versions = [int(m.rsplit("_v", 1)[1]) for m in installed if m.rsplit("_v", 1)[0] == stem]
    assert module == f"{package}.{stem}_v{max(versions)}"
    env = make_parallel_env(name)
    env.reset(seed=0)
    assert len(env.agents) > 1
    env.close()


def test_short_name_without_a_module_names_the_modules_that_exist(monkeypatch):
    monkeypatch.setitem(PETTINGZOO_ENVS, "simple_gone", ("mpe2", "simple_gone"))
    with pytest.raises(ValueError, match=r"no module simple_gone_vN; it has \[.*simple_tag_v\d+"):
        make_parallel_env("simple_gone")


def test_groups_follow_agent_name_prefixes():
    env = make_env("adversarial_pursuit", map_size=20)
    assert list(env.group_map) == ["predator", "prey"]
    assert env.group_map["predator"] == [f"predator_{i}" for i in range(5)]
    assert len(env.group_map["prey"]) == 10
    obs = env.reset()
    assert obs["predator", "observation"].shape == (1, 5, 10, 10, 5)
    assert obs["prey", "observation"].shape == (1, 10, 9, 9, 5)
    assert obs["predator", "observation"].dtype == torch.float32


@pytest.mark.parametrize(
    "name, kwargs, steps, return_state",
    [
        # 250 steps on 100-step episodes: two auto-resets, state included
        ("adversarial_pursuit", dict(map_size=20, max_cycles=100), 250, True),
        # agents die one by one here (masks, dead agents' zero observations, ids that shift)
        pytest.param("combined_arms", dict(map_size=16, max_cycles=200), 450, False, marks=pytest.mark.slow),
    ],
)
def test_native_and_pettingzoo_backends_agree_step_by_step(name, kwargs, steps, return_state):
    native = make_env(name, num_envs=2, seed=3, return_state=return_state, **kwargs)
    stock = make_env(name, backend="pettingzoo", num_envs=2, seed=3, return_state=return_state, **kwargs)
    td_native, td_stock = native.reset(), stock.reset()
    assert set(td_native.keys(True, True)) == set(td_stock.keys(True, True))
    generator = torch.Generator().manual_seed(0)
    resets = deaths = 0
    for _ in range(steps):
        actions = random_actions(native, generator)
        td_native.update(actions)
        td_stock.update(actions.clone())
        out_native, td_native = native.step_and_maybe_reset(td_native)
        out_stock, td_stock = stock.step_and_maybe_reset(td_stock)
        for key in out_stock.keys(True, True):
            a, b = out_native.get(key), out_stock.get(key)
            assert a.dtype == b.dtype and a.shape == b.shape, key
            assert torch.equal(a, b), f"{key} differs"
        for key in td_stock.keys(True, True):
            assert torch.equal(td_native.get(key), td_stock.get(key)), f"after reset: {key} differs"
        resets += int(out_native["next", "done"].sum())
        for group in native.group_map:
            died = out_native["next", group, "terminated"] & ~out_native["next", group, "truncated"]
            deaths += int(died.sum())
    assert resets >= 2
    if name == "combined_arms":
        assert deaths > 0, "the equivalence run must include agents that die"


def test_global_state_matches_magent_with_agents_dying():
    # MAgent2's own state() fails once a team is empty, so compare while every team has agents.
    native = make_env("combined_arms", num_envs=1, seed=5, map_size=16, max_cycles=400, return_state=True)
    world = make_parallel_env("combined_arms", map_size=16, max_cycles=400)
    world.reset(seed=5)
    td = native.reset()
    world.reset()
    rng = np.random.default_rng(0)
    compared, deaths_seen = 0, False
    for _ in range(300):
        actions = {
            g: rng.integers(0, native.full_action_spec[g, "action"].space.n, len(a))
            for g, a in native.group_map.items()
        }
        for g, a in actions.items():
            td[g, "action"] = torch.as_tensor(a)[None]
        out = native.step(td)["next"]
        world.step(
            {
                agent: int(actions[agent.rsplit("_", 1)[0]][int(agent.rsplit("_", 1)[1])])
                for agent in world.agents
            }
        )
        if not all(world.env.get_num(h) for h in world.handles):
            break
        assert np.array_equal(world.state(), out["state"][0].numpy())
        compared += 1
        deaths_seen |= any(not bool(out[g, "mask"].all()) for g in native.group_map)
        td = out
    assert compared > 100
    assert deaths_seen, "some agent must have died during the comparison"


def test_collector_auto_resets_finished_worlds():
    env = make_env("adversarial_pursuit", num_envs=3, map_size=20, max_cycles=40)
    collector = Collector(env, None, frames_per_batch=3 * 100, total_frames=3 * 100)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (3, 100)
    done = batch["next", "done"].squeeze(-1)
    assert done.sum(1).tolist() == [2, 2, 2]  # steps 40 and 80 end episodes in every world
    # after each episode end the next step starts a fresh episode (all agents un-done)
    assert not batch["predator", "done"][:, 40].any()


def test_episode_statistics_hold_adversarial_pursuit_identities():
    env = make_env("adversarial_pursuit", num_envs=2, map_size=20, max_cycles=100)
    stats = EpisodeStats.for_env(env, make_task({"name": "adversarial_pursuit", "tag_penalty": -0.2}))
    collector = Collector(
        env, None, frames_per_batch=2 * 70, total_frames=2 * 70 * 5
    )  # episodes straddle batches
    records = [r for batch in collector for r in stats.update(batch)]
    collector.shutdown()
    assert len(records) == 6  # 350 steps per world, 100 per episode
    for r in records:
        assert r["predator/attacks"] > 0 and r["predator/hits"] >= 0
        assert r["predator/team_return"] == pytest.approx(
            r["predator/hits"] - 0.2 * r["predator/attacks"], abs=1e-3
        )
        assert r["prey/team_return"] == pytest.approx(-r["predator/hits"], abs=1e-6)
        assert r["episode_reward"] == pytest.approx(-0.2 * r["predator/attacks"], abs=1e-3)
        assert r["predator/reward_per_agent"] == pytest.approx(r["predator/team_return"] / 5)
    means = mean_records(records)
    assert means["episodes"] == 6
    assert means["episode_reward_mean"] == pytest.approx(np.mean([r["episode_reward"] for r in records]))


def test_uniform_random_play_matches_reference_hit_rate():
    # measured reference (docs/findings.md): random predators land about 3% of their attacks
    env = make_env("adversarial_pursuit", num_envs=2, map_size=20, max_cycles=500, seed=1)
    stats = EpisodeStats.for_env(env, make_task({"name": "adversarial_pursuit"}))
    collector = Collector(env, None, frames_per_batch=2 * 500, total_frames=2 * 500)
    means = mean_records([r for batch in collector for r in stats.update(batch)])
    collector.shutdown()
    assert 0.01 < means["predator/hit_rate"] < 0.06
    assert 1200 < means["predator/attacks"] < 1900


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: make_env("pursuit_of_happiness"), "pursuit_of_happiness"),
        (lambda: make_env("adversarial_pursuit", backend="gym"), "'gym'"),
        (lambda: make_env("adversarial_pursuit", map_size=20, tag_penaltyy=-0.2), "tag_penaltyy"),
        (lambda: make_env("adversarial_pursuit", backend="pettingzoo", colour="red"), "colour"),
        (lambda: make_env("adversarial_pursuit", num_envs=0), "num_envs"),
        (lambda: make_env("simple_tag"), "env.backend=pettingzoo"),
    ],
)
def test_bad_input_names_the_value_and_the_choices(call, message):
    with pytest.raises(ValueError, match="choices|must be") as err:
        call()
    assert message in str(err.value)


def test_attack_base_of_adversarial_pursuit_task_is_the_engines():
    env = make_env("adversarial_pursuit", map_size=20)
    handle = next(g.handle for g in env.groups if g.name == "predator")
    base, _ = env.worlds[0].env.get_view2attack(handle)
    assert int(base) == AdversarialPursuit.ATTACK_BASE


def test_a_generic_task_adds_no_statistics_and_crossplays_its_two_groups():
    env = make_env("simple_tag", backend="pettingzoo", num_envs=2, max_cycles=10)
    task = make_task({"name": "simple_tag"})
    collector = Collector(env, None, frames_per_batch=2 * 10, total_frames=2 * 10)
    records = [r for batch in collector for r in EpisodeStats.for_env(env, task).update(batch)]
    collector.shutdown()
    assert len(records) == 2
    groups = sorted(env.group_map)
    assert set(records[0]) == {"episode_reward"} | {
        f"{g}/{k}" for g in groups for k in ("reward_per_agent", "team_return")
    }
    assert [m.key for m in task.metrics] == ["episode_reward_mean"]
    setup = task.crossplay(env)
    assert sorted(setup.groups) == groups and setup.scores[0][1] == f"{setup.groups[0]}/team_return"
    assert all(set(refs) == {"random"} for refs in setup.references.values())
    rows, columns = (setup.references[g] for g in setup.groups)
    (result,) = cross_play(env, rows, columns, task=task, setup=setup, episodes_per_world=1, seed=0)
    assert result["episodes"] == 2
    assert result["team_return_mean"] == pytest.approx(np.mean(result["per_episode_team_return"]))


def test_staggered_worlds_cover_every_phase_of_the_episode_in_one_batch():
    # ppo_fast's layout: 8 worlds x 125 steps of 500-step episodes. In lockstep the batch would hold steps
    # 0-124 only; staggered, each quarter of the episode holds a quarter of its steps (within +-10%).
    env = make_env("adversarial_pursuit", num_envs=8, map_size=20, max_cycles=500, stagger=True)
    assert [env.stagger_offset(i) for i in range(8)] == [0, 62, 125, 187, 250, 312, 375, 437]
    collector = Collector(env, None, frames_per_batch=1000, total_frames=1000)
    batch = next(iter(collector))
    collector.shutdown()
    phase = batch["episode_step"].flatten()  # each step's index within its episode
    assert phase.min() >= 0 and phase.max() < 500
    counts = torch.bincount(phase // 125, minlength=4).tolist()
    assert all(abs(c - 250) <= 25 for c in counts), counts
    lockstep = make_env("adversarial_pursuit", num_envs=2, map_size=20)
    assert "episode_step" not in lockstep.observation_spec.keys()  # the default layout is unchanged


def test_the_statistics_leave_out_the_shortened_first_episodes():
    env = make_env("adversarial_pursuit", num_envs=4, map_size=20, max_cycles=40, stagger=True)
    stats = EpisodeStats.for_env(env, make_task({"name": "adversarial_pursuit"}))
    collector = Collector(env, None, frames_per_batch=4 * 30, total_frames=4 * 30 * 4)
    per_batch = [stats.update(batch) for batch in collector]
    collector.shutdown()
    # worlds start at steps 0, 10, 20, 30: the three shortened episodes end in the first batch, left out;
    # world 0's whole first episode ends at step 40, in the second
    assert stats.shortened == 3 and len(per_batch[0]) == 0
    # over 120 steps: world 0 ends whole episodes at 40, 80, 120; the others two each after their short one
    assert sum(map(len, per_batch)) == 3 + 2 + 2 + 2


def test_reward_per_agent_counts_the_current_policys_agents_and_the_snapshots_apart():
    # one world, two predators over a 4-step episode: predator 0 always the current policy's (reward 1 a
    # step), predator 1 the snapshot's for the first two steps and the current's for the last two (3 a step)
    from tensordict import TensorDict

    from marl_sp.envs.tasks import Task

    frozen = torch.tensor([[False, True], [False, True], [False, False], [False, False]])
    reward = torch.tensor([[1.0, 3.0]] * 4).unsqueeze(-1)
    done = torch.tensor([False, False, False, True]).unsqueeze(-1)
    batch = TensorDict(
        {
            "predator": {"frozen": frozen},
            "next": {"done": done, "predator": {"reward": reward}},
        },
        batch_size=[4],
    )
    stats = EpisodeStats({"predator": 2}, 1, Task({"name": "x"}))
    (record,) = stats.update(batch)
    # current: 4 + 6 over 1.5 agents' worth of steps; snapshot: 6 over half an agent's
    assert record["predator/reward_per_agent"] == pytest.approx(10 / 1.5)
    assert record["predator/frozen_reward_per_agent"] == pytest.approx(6 / 0.5)
    assert record["predator/team_return"] == pytest.approx(16.0)  # the team's return stays everyone's
    # an episode the snapshot did not play leaves its column NaN, and the means skip it
    (unfrozen,) = stats.update(batch.set(("predator", "frozen"), torch.zeros(4, 2, dtype=torch.bool)))
    assert math.isnan(unfrozen["predator/frozen_reward_per_agent"])
    assert mean_records([record, unfrozen])["predator/frozen_reward_per_agent"] == pytest.approx(12.0)


def test_stagger_needs_the_native_backend():
    with pytest.raises(ValueError, match="stagger=true needs backend 'magent'"):
        make_env("simple_tag", backend="pettingzoo", stagger=True)


def test_hits_are_counted_for_the_current_policys_agents_and_the_snapshots_apart():
    """Two predators over a 4-step episode: predator 0 the current policy's, attacking every step and
    hitting twice; predator 1 the snapshot's for the first two steps (one attack, one hit there) and the
    current's for the last two (two attacks, no hit). The team's hits are everyone's; hits per agent and
    the hit rate of the current policy count its 1.5 agents' worth of steps alone."""
    from tensordict import TensorDict

    task = make_task({"name": "adversarial_pursuit"})
    attack, move = task.ATTACK_BASE, 0
    action = torch.tensor([[attack, attack], [attack, move], [attack, attack], [attack, attack]])
    hit = torch.tensor([[1.0, 1.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    reward = (hit + task.tag_penalty * (action >= attack)).unsqueeze(-1)
    frozen = torch.tensor([[False, True], [False, True], [False, False], [False, False]])
    batch = TensorDict(
        {
            "predator": {"frozen": frozen, "action": action},
            "next": {
                "done": torch.tensor([False, False, False, True]).unsqueeze(-1),
                "predator": {"reward": reward},
            },
        },
        batch_size=[4],
    )
    (record,) = EpisodeStats({"predator": 2}, 1, task).update(batch)
    assert record["predator/hits"] == 3 and record["predator/attacks"] == 7
    assert record["predator/hits_per_agent"] == pytest.approx(2 / 1.5)
    assert record["predator/current_hit_rate"] == pytest.approx(2 / 6)
    assert record["predator/frozen_hits_per_agent"] == pytest.approx(1 / 0.5)
    assert record["predator/frozen_hit_rate"] == pytest.approx(1 / 1)
    # without self-play every agent is the current policy's
    (plain,) = EpisodeStats({"predator": 2}, 1, task).update(batch.exclude(("predator", "frozen")))
    assert (
        plain["predator/hits_per_agent"] == pytest.approx(3 / 2) and "predator/frozen_hit_rate" not in plain
    )
