"""Self-play with collector workers: every role trains with ``collector.num_workers=2``, and the workers
play the frozen mask drawn in the main process with the snapshot's weights."""

from __future__ import annotations

import csv
import math

import pytest
import torch
from conftest import TINY
from tensordict.nn import TensorDictSequential
from test_selfplay_roles import set_policy_to_one_action

from marl_sp.collect import BatchCollector
from marl_sp.envs import make_env
from marl_sp.models import MLP
from marl_sp.ppo import GroupLearner, PPOSettings
from marl_sp.selfplay import SelfPlayActor
from marl_sp.train import train

NUM_ENVS, T = 4, 10


@pytest.mark.slow  # make test at most 90 s; the frozen mask in one process (test_selfplay_roles) stays fast
def test_workers_play_the_main_process_mask_with_the_snapshots_weights(make_cfg):
    torch.manual_seed(0)
    cfg = make_cfg(*TINY)
    env = make_env("adversarial_pursuit", num_envs=NUM_ENVS, map_size=20, max_cycles=100)
    algo = PPOSettings(frames_per_batch=NUM_ENVS * T, rollout_fragment=T, minibatch_size=64, num_epochs=1)
    learners = {g: GroupLearner(env, g, MLP(hidden=[8]), algo) for g in env.group_map}
    actor = SelfPlayActor("predator", learners["predator"].policy, num_envs=NUM_ENVS, n_agents=5)
    set_policy_to_one_action(actor.current, 0)
    set_policy_to_one_action(actor.frozen_actor, 2)
    collector = BatchCollector(
        env,
        cfg.env,
        TensorDictSequential(actor, learners["prey"].actor),
        frames_per_batch=NUM_ENVS * T,
        num_envs=NUM_ENVS,
        num_workers=2,
        env_seed=0,
        device="cpu",
    )
    try:
        batches = iter(collector)
        first = torch.tensor([[1, 0, 0, 0, 1], [0, 1, 0, 0, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]]).bool()
        second = first.flip(0)  # every worker's rows change: the worlds' own rows reach their worker
        for mask, frozen_action in ((None, 2), (first, 2), (second, 2), (second, 3)):
            actor.frozen = mask
            set_policy_to_one_action(actor.frozen_actor, frozen_action)  # a new snapshot
            collector.update_policy_weights_()
            batch = next(batches)
            assert batch.shape == (NUM_ENVS, T) and "world" not in batch.keys()
            frozen, actions = batch["predator", "frozen"], batch["predator", "action"]
            expected = torch.zeros(NUM_ENVS, 5, dtype=torch.bool) if mask is None else mask
            assert torch.equal(frozen, expected[:, None].expand(NUM_ENVS, T, 5))
            assert (actions[frozen] == frozen_action).all(), "the workers play the snapshot's weights"
            assert (actions[~frozen] == 0).all()
    finally:
        collector.shutdown()


@pytest.mark.slow  # three trainings with worker processes: about 40 s each
@pytest.mark.parametrize("role", ["teammates", "opponents", "restart"])
def test_every_role_trains_with_two_collector_workers(make_cfg, tmp_path, monkeypatch, role):
    flags = []  # each iteration's (predator, "frozen") flag, as the learner sees it
    update = GroupLearner.update

    def recording_update(self, batch, *args, **kwargs):
        if self.group == "predator":
            flags.append(batch["predator", "frozen"].clone())
        return update(self, batch, *args, **kwargs)

    monkeypatch.setattr(GroupLearner, "update", recording_update)
    # the recording sees the predators' update in this process: no forked update for them
    overrides = [
        *TINY,
        "selfplay=naive",
        f"selfplay/role={role}",
        "collector.num_workers=2",
        "parallel_updates=false",
    ]
    row = train(make_cfg(*overrides, "total_env_steps=600", "selfplay.role.resample_every=2"), tmp_path)
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert row["env_steps"] == 600 and row["predator/sgd_steps"] > 0
    for r in rows:
        for key in ("predator/own_reward", "predator/menagerie_size", "predator/sampled_id"):
            assert math.isfinite(float(r[key])), f"{key} at iteration {r['iteration']}"
    assert float(rows[-1]["predator/menagerie_size"]) >= 2
    assert len(flags) == 3 and all(f.shape == (4, 50, 5) for f in flags)
    for frozen in flags:  # the initial policy is drawn at start: frozen agents from the first batch on
        if role == "teammates":  # round(0.2 x 5) = 1 predator of every world, all the batch long
            assert (frozen.sum(-1) == 1).all() and (frozen == frozen[:, :1]).all()
        elif role == "opponents":  # round(0.25 x 4) = 1 world, the whole group
            assert frozen.all(-1).all(-1).sum() == 1 and frozen.any(-1).all(-1).sum() == 1
        else:
            assert not frozen.any(), "under restart nobody plays frozen"
