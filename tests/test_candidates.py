"""The gate's candidates kept (``selfplay.keep_candidates``), evaluated again in episodes disjoint from the
gate's (``marl_sp.evaluate candidates``), and the rank correlation the report gives of the two."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from marl_sp import CONF_DIR, evidence
from marl_sp.evaluate import candidates_main, evaluate_candidates, independent_evaluation, world_seeds
from marl_sp.run import CANDIDATE_FIELDS, RunDir, RunDirError, read_candidates, read_tensors
from marl_sp.runs import find_runs
from marl_sp.selfplay import CandidateArchive, EvaluationReward

GATE = {"episodes": 2, "worlds": 2, "seed": 1234}


@pytest.fixture(scope="module")
def kept(tmp_path_factory) -> Path:
    """A tiny max-reward run (map 20, 5 iterations) that gates every second iteration, by 2 evaluation
    episodes in 2 worlds, into a menagerie of 2, and keeps its candidates."""
    from marl_sp.train import train

    run_dir = tmp_path_factory.mktemp("kept")
    overrides = [
        *TINY,
        "selfplay=max_reward",
        "selfplay/reward=evaluation",
        *(f"selfplay.reward.{k}={v}" for k, v in GATE.items()),
        "selfplay.gate_every=2",
        "selfplay.size=2",
        "selfplay.keep_candidates=true",
    ]
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        train(compose(config_name="config", overrides=overrides), run_dir)
    return run_dir


@pytest.mark.parametrize(
    "overrides, keeps",
    [(["selfplay=max_reward"], False), (["experiment=cpu_repro"], True), (["experiment=size_study"], True)],
)
def test_the_studies_keep_their_candidates_and_the_schemes_do_not_by_default(make_cfg, overrides, keeps):
    assert make_cfg(*overrides).selfplay.keep_candidates is keeps


def gated(run_dir: Path) -> list[dict]:
    events = [json.loads(line) for line in (run_dir / "menagerie.jsonl").read_text().splitlines()]
    return [e for e in events if e["event"] in ("admit", "reject") and e["iteration"] > 0]


def test_a_run_keeps_every_gated_candidate_with_the_prey_it_met(kept):
    candidates = gated(kept)
    assert [e["iteration"] for e in candidates] == [2, 4]
    archive = CandidateArchive(RunDir(kept).kept_candidates("predator"), kept)
    assert sorted(p.name for p in archive.directory.iterdir()) == [
        archive.folder(e["id"]).name for e in candidates
    ]
    # the newest admitted candidate is a member: its kept parameters are the member's
    member = next(e for e in reversed(candidates) if e["event"] == "admit")
    snapshot = read_tensors(RunDir(kept).menagerie("predator") / f"snapshot_{member['id']:06d}", root=kept)
    match = read_tensors(archive.folder(member["id"]), root=kept)
    assert set(match.keys()) == {"predator", "prey"}
    assert (match["predator"] == snapshot).all()


def test_rejected_candidates_are_kept_and_a_resume_drops_those_after_its_checkpoint(tmp_path):
    """Through the gate's hooks, batch rewards chosen so that max-reward (size 1) admits, rejects, admits."""
    import torch

    from marl_sp.envs import make_env
    from marl_sp.models import MLP
    from marl_sp.ppo import GroupLearner, PPOSettings
    from marl_sp.selfplay import SelfPlay, SelfPlayActor
    from marl_sp.selfplay.selfplay import SelfPlayContext, SelfPlaySettings

    torch.manual_seed(0)
    env = make_env("adversarial_pursuit", num_envs=1, map_size=20, max_cycles=100)
    algo = PPOSettings(frames_per_batch=10, rollout_fragment=10, minibatch_size=10, num_epochs=1)
    policies = {g: GroupLearner(env, g, MLP(hidden=[8]), algo).policy for g in env.group_map}
    actors = {g: p.actor for g, p in policies.items()}

    def selfplay() -> SelfPlay:
        settings = SelfPlaySettings(
            name="test",
            groups=["predator"],
            size=1,
            gate={"_target_": "marl_sp.selfplay.MaxRewardGate"},
            sampler={"_target_": "marl_sp.selfplay.UniformSampler"},
            role={"_target_": "marl_sp.selfplay.Teammates"},
            keep_candidates=True,
        )
        sizes = {g: len(agents) for g, agents in env.group_map.items()}
        context = SelfPlayContext(sizes, num_envs=1, episode_length=100, run_dir=tmp_path, actors=actors)
        return SelfPlay("predator", SelfPlayActor("predator", policies["predator"]), settings, context)

    def batch(reward: float) -> TensorDict:
        rewards = TensorDict({"reward": torch.full((2, 5, 1), reward / 100)}, [2, 5])
        return TensorDict({"predator": TensorDict({}, [2, 5]), "next": {"predator": rewards}}, [2])

    sp = selfplay()
    sp.start(iteration=0)
    sp.after_collection(1, batch(1.0))  # scores the initial policy
    kept = {}
    for iteration, reward in ((2, 2.0), (3, 0.0), (4, 3.0)):
        for actor in actors.values():  # the parameters of this iteration, told apart
            TensorDict.from_module(actor).data.add_(1.0)
        kept[iteration] = {g: TensorDict.from_module(a).detach().clone() for g, a in actors.items()}
        sp.after_collection(iteration, batch(reward))
        if iteration == 2:
            state = sp.state_dict()
    events = [json.loads(line) for line in (tmp_path / "menagerie.jsonl").read_text().splitlines()]
    assert [(e["iteration"], e["event"], e["id"]) for e in events if e["event"] in ("admit", "reject")] == [
        (0, "admit", 0),
        (2, "admit", 1),
        (3, "reject", 2),
        (4, "admit", 3),
    ]
    archive = sp.candidates
    like = TensorDict({g: TensorDict.from_module(a) for g, a in actors.items()})
    for snapshot_id, iteration in ((1, 2), (2, 3), (3, 4)):
        match = archive.read(snapshot_id, like)
        assert all((match[g] == kept[iteration][g]).all() for g in actors), f"candidate {snapshot_id}"
    assert not (tmp_path / "menagerie" / "predator" / "snapshot_000002").exists(), "not a member"
    selfplay().load_state_dict(state)  # resumed from the checkpoint of iteration 2
    assert sorted(p.name for p in archive.directory.iterdir()) == ["candidate_000001"]


def test_the_evaluation_with_the_gates_seed_is_the_gates_score(kept):
    """The kept match is what the gate played: evaluated from the gate's own seed it gives the gate's
    scores, so the independent evaluation differs from the gate's only by its episodes."""
    run = find_runs([kept])[0]
    rows = evaluate_candidates(run, EvaluationReward(**GATE))
    assert [r["reward_per_agent"] for r in rows] == pytest.approx([r["gate_score"] for r in rows], rel=1e-6)


def test_candidates_csv_has_a_row_per_candidate_and_a_second_call_skips_it(kept, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(kept, run_dir)
    assert candidates_main([str(run_dir), "--episodes", "3"]) == [run_dir / "candidates.csv"]
    rows = read_candidates(run_dir / "candidates.csv", run_dir)
    assert [(r["id"], r["iteration"], r["event"]) for r in rows] == [
        (e["id"], e["iteration"], e["event"]) for e in gated(run_dir)
    ]
    assert [r["gate_score"] for r in rows] == [e["reward"] for e in gated(run_dir)]
    independent = independent_evaluation(find_runs([run_dir])[0].config)
    assert {r["episodes"] for r in rows} == {3} and {r["seed"] for r in rows} == {independent.seed}
    assert all(math.isfinite(r["reward_per_agent"]) and r["hits_per_agent"] >= 0 for r in rows)
    assert [r["reward_per_agent"] for r in rows] != [r["gate_score"] for r in rows], "other episodes"
    before = (run_dir / "candidates.csv").read_bytes()
    assert candidates_main([str(run_dir), "--episodes", "3"]) == []  # complete: skipped
    assert (run_dir / "candidates.csv").read_bytes() == before


def test_the_independent_seeds_continue_the_envs_chain_past_the_gates(kept):
    from marl_sp.envs import make_env

    config = find_runs([kept])[0].config
    evaluation = independent_evaluation(config)
    env = make_env("adversarial_pursuit", num_envs=GATE["worlds"], map_size=20, seed=None)
    assert evaluation.seed == env.set_seed(GATE["seed"])  # the env's own next seed after its worlds
    assert set(world_seeds(evaluation.seed, 8)).isdisjoint(world_seeds(GATE["seed"], GATE["worlds"]))
    assert (evaluation.episodes, evaluation.worlds) == (GATE["episodes"], GATE["worlds"])
    gates_second_world = world_seeds(GATE["seed"], 2)[1]
    with pytest.raises(
        ValueError, match=rf"--seed {gates_second_world}: its worlds' seeds .* are the gate's"
    ):
        independent_evaluation(config, seed=gates_second_world)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--episodes", "0"], r"argument --episodes: '0': must be an integer >= 1"),
        (["--seed", "1234"], r"--seed 1234: its worlds' seeds \[1234, \d+\] are the gate's"),
    ],
)
def test_bad_flags_are_one_line_naming_the_value(kept, flags, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        candidates_main([str(kept), *flags])
    assert exit_.value.code == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (kept / "candidates.csv").exists()


def test_a_run_without_its_candidates_is_refused_naming_what_is_missing(kept, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(kept, run_dir)
    first = gated(run_dir)[0]["id"]
    shutil.rmtree(CandidateArchive(RunDir(run_dir).kept_candidates("predator"), run_dir).folder(first))
    with pytest.raises(FileNotFoundError, match=rf"candidate_{first:06d}: candidate {first} of predator"):
        candidates_main([str(run_dir)])
    status = json.loads((run_dir / "run.json").read_text())
    status["config"]["selfplay"]["keep_candidates"] = False
    (run_dir / "run.json").write_text(json.dumps(status))
    with pytest.raises(FileNotFoundError, match=r"kept its candidates \(selfplay.keep_candidates=true\)"):
        candidates_main([str(run_dir)])


def test_a_malformed_candidates_csv_is_an_error_naming_the_file_row_and_column(tmp_path):
    path = tmp_path / "candidates.csv"
    row = ["predator", "3", "4", "admit", "-1.5", "-2.0", "", "16", "99"]
    path.write_text(",".join(CANDIDATE_FIELDS) + "\n" + ",".join(row) + "\n")
    (got,) = read_candidates(path, tmp_path)
    assert got["id"] == 3 and got["gate_score"] == -1.5 and math.isnan(got["hits_per_agent"])
    path.write_text(",".join(CANDIDATE_FIELDS) + "\n" + ",".join([*row[:2], "four", *row[3:]]) + "\n")
    with pytest.raises(RunDirError, match=r"candidates.csv: row 1, column iteration: 'four' is not int"):
        read_candidates(path, tmp_path)
    path.write_text("group,id\npredator,3\n")
    with pytest.raises(RunDirError, match=r"candidates.csv is no candidates table"):
        read_candidates(path, tmp_path)


def test_a_kept_candidate_of_another_model_is_refused_naming_the_field(tmp_path):
    from torch import nn

    archive = CandidateArchive(tmp_path / "candidates" / "predator", tmp_path)
    archive.keep(2, {"predator": nn.Linear(2, 1)})
    refused = r"candidate_000002/predator: field 'weight' is torch.float32 \[1, 2\]; the model's is"
    with pytest.raises(RunDirError, match=refused):
        archive.read(2, TensorDict({"predator": TensorDict.from_module(nn.Linear(3, 1))}))


def test_the_rank_correlation_is_spearmans_and_its_interval_covers_it():
    from scipy.stats import spearmanr

    rng = np.random.default_rng(0)
    gate = rng.normal(size=30).round(1)  # rounded: ties
    truth = gate + rng.normal(scale=0.8, size=30)
    truth[4] = np.nan  # a pair with a NaN is left out
    rho = evidence.rank_correlation(gate, truth, reps=500, seed=1)
    keep = ~np.isnan(truth)
    assert rho.point == pytest.approx(spearmanr(gate[keep], truth[keep]).statistic, abs=1e-12)
    assert rho.low < rho.point < rho.high
    assert evidence.rank_correlation(gate, truth, reps=500, seed=1) == rho, "seeded"
    assert evidence.rank_correlation([1, 2, 3, 4], [10, 20, 30, 40]).point == 1.0
    assert math.isnan(evidence.rank_correlation([1, 2], [2, 1]).point), "fewer than 3 pairs: NaN"
