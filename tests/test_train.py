"""The trainer: learning for real, faithful GAE, checkpoints that survive SIGKILL, clear start-up errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY
from hydra.utils import instantiate
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.objectives.value import GAE

from marl_sp.config import check_config
from marl_sp.envs import make_env
from marl_sp.envs.stats import mean_records
from marl_sp.envs.tasks import make_task
from marl_sp.evaluate import load_policies, play
from marl_sp.models import MLP
from marl_sp.ppo import PARTS, GroupLearner, PPOSettings, RLlibClipPPOLoss
from marl_sp.run import load_checkpoint
from marl_sp.scripted import UniformRandomPolicy
from marl_sp.train import EXIT_REJECTED, progress_fields, train

ROOT = Path(__file__).resolve().parents[1]


def read_rows(run_dir: Path) -> list[dict]:
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_predators_learn_to_hunt_on_map_20(make_cfg, tmp_path):
    """80,000 env steps of ppo_fast (one torch thread: the same arithmetic on any number of cores), then
    seeded evaluation episodes of the final policies, and of random predators against the same prey.

    Seeds 0, 1, 2 (5-15 minutes a run on a loaded 2-core machine): 433.5, 487.25 and 328.5 hits per
    episode on 87%, 86% and 84% of attacks; random predators 1.75-2.25 hits on 0.1%. Each floor lies below
    the worst seed by a quarter of the spread between it and random predators: 328.5 - 0.25 * 326.5 = 247
    hits (floor 240), 0.84 - 0.25 * 0.84 = 0.63 (floor 0.6).
    """
    cfg = make_cfg(
        "env.map_size=20",
        "total_env_steps=80000",
        "algo.minibatch_size=2048",
        "checkpoint_every=100",
        "progress=false",
        "torch_threads=1",
    )
    train(cfg, tmp_path)
    env = make_env("adversarial_pursuit", num_envs=4, seed=123, map_size=20)
    trained = load_policies(tmp_path, env)
    task = make_task({"name": "adversarial_pursuit"})
    hunt = mean_records(play(env, trained, task))
    random_predators = {**trained, "predator": UniformRandomPolicy.for_env(env, "predator")}
    env.set_seed(123)
    baseline = mean_records(play(env, random_predators, task))
    print(f"trained: {hunt}\nrandom predators: {baseline}")
    assert hunt["predator/hit_rate"] >= 0.6, "predators must land at least 60% of their attacks"
    assert hunt["predator/hits"] >= 240 > baseline["predator/hits"], "and hit far more than random predators"


def test_value_trick_matches_torchrl_gae_with_the_critic():
    # GroupLearner evaluates the critic once per step (plus the steps after a reset); TorchRL's GAE
    # with the value network evaluates it on obs and next obs. Both must give the same advantages.
    torch.manual_seed(0)
    algo = PPOSettings(frames_per_batch=300, rollout_fragment=100, minibatch_size=64)
    env = make_env("adversarial_pursuit", num_envs=3, map_size=20, max_cycles=40)
    learners = {g: GroupLearner(env, g, MLP(hidden=[32, 32]), algo) for g in env.group_map}
    policy = TensorDictSequential(*[lr.actor for lr in learners.values()])
    collector = Collector(
        env, policy, frames_per_batch=300, total_frames=300, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    reference = batch.clone()
    learners["prey"].values(batch)
    learners["prey"].gae(batch)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=learners["prey"].critic, differentiable=False)
    gae.set_keys(
        **{
            k: ("prey", v)
            for k, v in [
                ("reward", "reward"),
                ("done", "done"),
                ("terminated", "terminated"),
                ("value", "state_value"),
                ("advantage", "advantage"),
                ("value_target", "value_target"),
            ]
        }
    )
    with torch.no_grad():
        gae(reference)
    assert batch["next", "done"].any(), "the batch must cross episode ends"
    torch.testing.assert_close(batch["prey", "advantage"], reference["prey", "advantage"])
    torch.testing.assert_close(batch["prey", "value_target"], reference["prey", "value_target"])


def test_rllib_kl_coefficient_adapts_like_rllib():
    env = make_env("adversarial_pursuit", map_size=20)
    learner = GroupLearner(env, "predator", MLP(hidden=[8]), PPOSettings(kl_coeff=0.2, minibatch_size=8))
    loss: RLlibClipPPOLoss = learner.loss
    loss.update_kl_coeff(0.03)  # > 2 x 0.01
    assert float(loss.kl_coeff) == pytest.approx(0.3)
    loss.update_kl_coeff(0.004)  # < 0.5 x 0.01
    assert float(loss.kl_coeff) == pytest.approx(0.15)
    loss.update_kl_coeff(0.01)
    assert float(loss.kl_coeff) == pytest.approx(0.15)


def test_ppo_rllib_preset_is_the_papers_table_1(make_cfg):
    algo = instantiate(make_cfg("algo=ppo_rllib").algo, _convert_="object")
    assert (algo.frames_per_batch, algo.rollout_fragment, algo.minibatch_size, algo.num_epochs) == (
        4000,
        200,
        128,
        30,
    )
    assert (algo.lmbda, algo.gamma, algo.clip_epsilon, algo.value_clip, algo.entropy_coeff) == (
        1.0,
        0.99,
        0.3,
        10.0,
        0.0,
    )
    assert (algo.lr, algo.kl_coeff, algo.kl_target, algo.max_grad_norm) == (5e-5, 0.2, 0.01, None)
    assert algo.normalize_advantage


def test_a_run_writes_metrics_and_a_checkpoint(make_cfg, tmp_path):
    row = train(make_cfg(*TINY), tmp_path)
    rows = read_rows(tmp_path)
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 5]
    assert int(rows[-1]["env_steps"]) == 1000 and int(rows[-1]["agent_steps"]) == 1000 * 15
    for key in (
        "episode_reward_mean",
        "predator/reward_per_agent",
        "prey/team_return",
        "predator/attacks",
        "predator/hits",
        "predator/loss_objective",
        "prey/entropy",
        "predator/kl",
        "predator/explained_variance",
        "agent_steps_per_s",
        "episodes_this_iteration",
        "predator/sgd_steps",
        "episode_reward_mean_iter",
        "predator/hits_iter",
    ):
        assert key in row, key
    # smoke: 4 staggered worlds (first episodes start at steps 0, 25, 50, 75), 100-step episodes, 50 steps
    # per iteration: the shortened first episodes are left out, then every row sees whole episodes end
    ended = [int(r["episodes_this_iteration"]) for r in rows]
    assert ended == [0, 1, 2, 2, 2]
    assert all(n >= 1 for n in ended[1:])
    # the smoothed means cover every episode so far (fewer than metrics_smoothing_episodes), _iter this row's
    assert [float(r["episodes"]) for r in rows[1:]] == [1, 3, 5, 7]
    assert float(rows[1]["predator/hits"]) == float(rows[1]["predator/hits_iter"])
    assert rows[0]["predator/hits_iter"] == ""  # no whole episode ended in the first iteration
    # SGD steps per group are logged (the prey field twice the agents: twice the minibatches)
    assert float(row["prey/sgd_steps"]) == 2 * float(row["predator/sgd_steps"]) > 0
    saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert saved["iteration"] == 5 and set(saved["learners"]) == {"predator", "prey"}


def test_only_train_groups_learn(make_cfg, tmp_path):
    train(make_cfg(*TINY, "total_env_steps=200", "train_groups=[predator]"), tmp_path)
    saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    env = make_env("adversarial_pursuit", map_size=20)
    torch.manual_seed(0)  # the run's initial weights: same seed, same construction order
    learners = {
        g: GroupLearner(env, g, MLP(hidden=[64, 64]), PPOSettings(minibatch_size=8)) for g in env.group_map
    }
    fresh = learners["prey"].actor.state_dict()
    for key, value in saved["learners"]["prey"]["actor"].items():
        assert torch.equal(value, fresh[key]), f"prey parameter {key} changed though prey do not learn"
    assert any(
        not torch.equal(v, learners["predator"].actor.state_dict()[k])
        for k, v in saved["learners"]["predator"]["actor"].items()
    )


def run_cli(*args: str, timeout: float = 300, **env_vars: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "PYTHONUNBUFFERED": "1", **env_vars}
    return subprocess.run(
        [sys.executable, "-m", "marl_sp.train", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


@pytest.mark.slow
def test_resume_after_sigkill_loses_and_repeats_no_iteration(tmp_path):
    run_dir = tmp_path / "run"
    args = [
        *TINY,
        "total_env_steps=2400",
        "selfplay=max_reward",
        "selfplay.size=3",
        f"hydra.run.dir={run_dir}",
    ]
    env = {**os.environ, "WANDB_MODE": "offline"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "marl_sp.train", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    checkpoint = run_dir / "checkpoints" / "last.pt"
    deadline = time.time() + 240
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        if checkpoint.exists() and (run_dir / "metrics.csv").exists():
            rows = read_rows(run_dir)
            if len(rows) >= 5 and len(rows) % 2 == 1:  # a row past the last checkpoint (every 2)
                os.kill(proc.pid, signal.SIGKILL)
                killed_at = len(rows)
                break
        time.sleep(0.05)
    proc.wait(timeout=30)
    assert killed_at is not None, (
        f"the run ended or stalled before it could be killed: {proc.stderr.read()[-2000:]}"
    )
    saved = load_checkpoint(checkpoint)
    assert saved["iteration"] < 12
    members = saved["selfplay"]["predator"]["menagerie"]["members"]

    result = run_cli(f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'resume_logs'}")
    assert result.returncode == 0, result.stderr[-3000:]
    rows = read_rows(run_dir)
    assert [int(r["iteration"]) for r in rows] == list(range(1, 13)), "every iteration exactly once"
    assert int(rows[-1]["env_steps"]) == 2400
    assert load_checkpoint(checkpoint)["iteration"] == 12
    # the resumed run started from the checkpoint's menagerie: its log agrees with it at that point
    import json

    events = [json.loads(line) for line in (run_dir / "menagerie.jsonl").read_text().splitlines()]
    at_checkpoint = [e for e in events if e["iteration"] <= saved["iteration"] and e["event"] != "sample"]
    assert [m["id"] for m in at_checkpoint[-1]["members"]] == [m["id"] for m in members]
    decisions = [(e["iteration"], e["event"], e["id"]) for e in events]
    assert len(decisions) == len(set(decisions)), "no gate decision is logged twice"


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(make_cfg, tmp_path, monkeypatch):
    train(make_cfg(*TINY, "total_env_steps=200"), tmp_path)
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    good = checkpoint.read_bytes()
    original = RLlibClipPPOLoss.part_losses

    def poisoned(self, td, parts=PARTS):
        out = original(self, td, parts)
        if "loss_objective" in out.keys():
            out.set("loss_objective", out.get("loss_objective") * float("nan"))
        return out

    monkeypatch.setattr(RLlibClipPPOLoss, "part_losses", poisoned)
    with pytest.raises(FloatingPointError, match="non-finite PPO loss"):
        train(make_cfg(*TINY, "total_env_steps=400"), tmp_path, resume_overrides=["total_env_steps=400"])
    assert checkpoint.read_bytes() == good


def test_a_non_finite_sgd_step_undoes_the_whole_update(monkeypatch):
    env = make_env("adversarial_pursuit", num_envs=2, map_size=20, max_cycles=40)
    algo = PPOSettings(frames_per_batch=80, rollout_fragment=40, minibatch_size=40, num_epochs=2)
    torch.manual_seed(0)
    learner = GroupLearner(env, "predator", MLP(hidden=[16]), algo)
    prey = GroupLearner(env, "prey", MLP(hidden=[8]), algo)
    with torch.no_grad():
        batch = env.rollout(40, TensorDictSequential(learner.actor, prey.actor))
    learner.update(batch.clone())  # a healthy update first, so Adam has moments to keep
    before = {k: v.clone() for k, v in learner.state_dict()["actor"].items()}
    steps_before = [s["step"].clone() for s in learner.optimizer.state.values()]
    original, calls = RLlibClipPPOLoss.part_losses, []

    def poisoned_third_step(self, td, parts=PARTS):
        out = original(self, td, parts)
        calls.append(1)
        if len(calls) == 3:
            out.set("loss_critic", out.get("loss_critic") * float("inf"))
        return out

    monkeypatch.setattr(RLlibClipPPOLoss, "part_losses", poisoned_third_step)
    with pytest.raises(FloatingPointError, match=r"group 'predator' at SGD step 2 .*loss_critic=inf"):
        learner.update(batch.clone())
    for key, value in learner.state_dict()["actor"].items():
        assert torch.equal(value, before[key]), key
    assert [s["step"] for s in learner.optimizer.state.values()] == steps_before


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["algo.frames_per_batch=-200"], "frames_per_batch"),
        (["algo.minibatch_size=100000"], "minibatch_size"),
        (["train_groups=[wolf]"], "wolf"),
        (["algo.rollout_fragment=30"], "rollout_fragment"),
        (["total_env_steps=0"], "total_env_steps"),
        (["env.tag_penalty=abc"], r"env\.tag_penalty='abc': must be a finite number"),
        (["env.map_size=5"], r"env\.map_size=5: must be >= 9 \(the smallest map adversarial_pursuit"),
        (["env.map_size=7"], r"env\.map_size=7: must be >= 9"),
        (["env=battle", "env.map_size=11"], r"env\.map_size=11: must be >= 12 \(the smallest map battle"),
        (["seed=abc"], r"seed='abc': must be an integer"),
        (["seed=-1"], r"seed=-1: must be >= 0"),
        (["algo.lr=abc"], r"algo\.lr='abc': must be a finite number"),
        (["torch_threads=-1"], r"torch_threads=-1: must be >= 1"),
        (["device=meta"], r"device='meta': must be cpu or cuda"),
        (["env.max_cycles=0"], r"env\.max_cycles=0: must be >= 1"),
        (["env.max_cycles=-5"], r"env\.max_cycles=-5: must be >= 1"),
        (["train_groups=[]"], r"train_groups=\[\]: must name at least one group"),
        (["train_groups=[predator,predator]"], r"train_groups=\['predator', 'predator'\]: must name each"),
        (["selfplay=naive", "selfplay.groups=[]"], r"selfplay\.groups=\[\] under selfplay=naive"),
        (["model.hidden=abc"], r"model\.hidden='abc': must be a list of integers"),
        (["progress=maybe"], r"progress='maybe': must be true or false"),
        (["collector.num_workers=0"], r"collector\.num_workers=0: must be >= 1"),
        (
            ["selfplay=naive", "selfplay/sampler=pfsp", "selfplay.sampler.ema=x"],
            r"selfplay\.sampler\.ema='x'",
        ),
        (["algo._target_=os.system"], r"algo\._target_='os\.system': only this project's classes"),
        # ranges (issue 20, case 12)
        (["algo.max_grad_norm=-0.5"], r"algo\.max_grad_norm=-0\.5: must be > 0 \(or null: no clipping\)"),
        (["algo.kl_target=-0.01"], r"algo\.kl_target=-0\.01: must be > 0"),
        (["algo.critic_coeff=-1"], r"algo\.critic_coeff=-1\.0: must be >= 0"),  # the schema holds a float
        (["algo.value_clip=-1"], r"algo\.value_clip=-1\.0: must be > 0 \(or null"),
        (["algo.clip_epsilon=1.5"], r"algo\.clip_epsilon=1\.5: must lie in \(0, 1\)"),
        (["algo.gamma=1.5"], r"algo\.gamma=1\.5: must lie in \(0, 1\]"),
        (["algo.lmbda=-0.1"], r"algo\.lmbda=-0\.1: must lie in \[0, 1\]"),
        (["algo.lr=1e10"], r"algo\.lr=10000000000\.0: must lie in \(0, 1\] \(Adam moves each weight"),
        (["algo.clip_epsilon=inf"], r"algo\.clip_epsilon=inf: must be a finite number"),
        (["algo.entropy_coeff=inf"], r"algo\.entropy_coeff=inf: must be a finite number"),
        (["env.tag_penalty=-inf"], r"env\.tag_penalty=-inf: must be a finite number"),
        (["total_env_steps=100"], r"total_env_steps=100: must be >= algo\.frames_per_batch=200"),
        (
            ["selfplay=naive", "selfplay/sampler=pfsp", "selfplay.sampler.ema=5"],
            r"sampler\.ema=5\.0: must lie in \(0, 1\]",
        ),
        (
            ["selfplay=naive", "selfplay/sampler=pfsp", "selfplay.sampler.floor=0"],  # a key of its schema
            r"sampler\.floor=0\.0: must lie in",
        ),
        (
            ["selfplay=naive", "selfplay.role.frozen_share=1.5"],
            r"role\.frozen_share=1\.5: must lie in \(0, 1\)",
        ),
        (
            ["env=simple_tag", "~env.map_size", "env.continuous_actions=maybe"],
            r"continuous_actions='maybe': must be true or false",
        ),
        (
            ["env=simple_tag", "~env.map_size", "env.num_adversaries=0"],
            r"env\.num_adversaries=0: must be >= 1",
        ),
        # messages that name the key and the cause (case 13)
        (
            ["env=simple_tag"],
            r"env\.map_size=20: a MAgent2 key.*experiment=smoke sets it: that preset is for MAgent2",
        ),
        (["+algo.unknown_key=1"], r"algo\.unknown_key: unknown key; choices: \[.*'clip_epsilon'"),
        (
            ["env=simple_tag", "~env.map_size", "+env.colour=red"],
            r"env\.colour: unknown key; choices: \[.*'num_good'",
        ),
        (
            ["selfplay=naive", "+selfplay.gate.margin=1"],
            r"selfplay\.gate\.margin: unknown key; choices: \[\]",
        ),
        (["model.critic=oracle"], r"model\.critic='oracle': must be one of \['local', 'centralised'\]"),
        (["model.activation=gelu"], r"model\.activation='gelu': must be one of"),
        (
            ["selfplay=naive", "selfplay/sampler=pfsp", "selfplay.sampler.weighting=easy"],
            r"sampler\.weighting='easy': must be one of",
        ),
        (["env.name=pursuit"], r"env\.name='pursuit': must be one of \['adversarial_pursuit'"),
        (["env.backend=gym"], r"env\.backend='gym': must be one of \['magent', 'pettingzoo'\]"),
    ],
)
def test_bad_overrides_fail_at_start_up_naming_the_value(make_cfg, tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        train(make_cfg(*TINY, *overrides), tmp_path)
    assert not (tmp_path / "metrics.csv").exists()


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("algo.normalize_advantage", "maybe", r"algo\.normalize_advantage='maybe': must be true or false"),
        ("model.hidden", "wide", r"model\.hidden='wide': must be a list of integers"),
        ("selfplay.role.frozen_share", "half", r"role\.frozen_share='half': must be a finite number"),
    ],
)
def test_a_stored_config_is_held_to_the_schemas_on_resume(make_cfg, key, value, message):
    from omegaconf import OmegaConf

    from marl_sp.resume import resumed_config

    saved = OmegaConf.create(OmegaConf.to_container(make_cfg(*TINY, "selfplay=naive"), resolve=True))
    OmegaConf.update(saved, key, value)  # Hydra never composed it: the start-up checks apply the schemas
    with pytest.raises(ValueError, match=message):
        check_config(resumed_config(OmegaConf.to_container(saved), make_cfg(*TINY), []))


def test_a_key_added_with_plus_is_held_to_its_schema(make_cfg):
    # Hydra adds a key given with + whatever the schema says
    cfg = make_cfg(*TINY, "selfplay=naive", "+selfplay.sampler.nonsense=1")
    with pytest.raises(ValueError, match=r"selfplay\.sampler\.nonsense: unknown key; choices: \[\]"):
        check_config(cfg)


def test_a_budget_of_part_of_an_iteration_is_rounded_up_with_a_warning(make_cfg):
    with pytest.warns(
        UserWarning,
        match=r"total_env_steps=300 is no multiple of algo\.frames_per_batch=200: "
        r"the run does 2 iterations, 400 env steps",
    ):
        check_config(make_cfg(*TINY, "total_env_steps=300"))


@pytest.mark.slow  # make test at most 90 s; the schema's refusal below runs the same path in the fast set
def test_a_refused_setting_prints_its_one_line_not_a_traceback(tmp_path):
    args = (*TINY, "algo.max_grad_norm=-0.5", f"hydra.run.dir={tmp_path}")
    result = run_cli(*args, HYDRA_FULL_ERROR="0")
    assert result.returncode == EXIT_REJECTED
    assert result.stderr.strip() == "error: algo.max_grad_norm=-0.5: must be > 0 (or null: no clipping)"
    full = run_cli(*args, HYDRA_FULL_ERROR="1")
    assert full.returncode not in (0, EXIT_REJECTED)
    assert "Traceback" in full.stderr and full.stderr.strip().endswith("must be > 0 (or null: no clipping)")


def test_a_setting_hydra_refuses_as_it_composes_prints_its_one_line_too(tmp_path):
    # a wrong type: refused by the schema while Hydra composes, before the run's own checks
    result = run_cli(*TINY, "algo.num_epochs=abc", f"hydra.run.dir={tmp_path}", HYDRA_FULL_ERROR="0")
    assert result.returncode == EXIT_REJECTED
    assert result.stderr.strip() == "error: algo.num_epochs='abc': must be an integer"
    assert not any(tmp_path.iterdir())


@pytest.mark.slow  # make test at most 90 s; the one-line refusal above runs the same path in the fast set
def test_with_hydra_full_error_a_refusal_as_hydra_composes_shows_its_traceback(tmp_path):
    full = run_cli(*TINY, "algo.num_epochs=abc", f"hydra.run.dir={tmp_path}", HYDRA_FULL_ERROR="1")
    assert full.returncode not in (0, EXIT_REJECTED) and "Traceback" in full.stderr
    assert "num_epochs" in full.stderr and not any(tmp_path.iterdir())


def test_unknown_config_group_choice_lists_the_choices():
    # composing as the command line does (the slow test below runs it): one error naming the choices
    from marl_sp.schemas import compose

    with pytest.raises(ValueError) as refused:
        compose("config", ["algo=ppo_turbo"])
    message = str(refused.value)
    assert "ppo_turbo" in message and "ppo_fast" in message and "ppo_rllib" in message


@pytest.mark.slow  # make test at most 90 s; the composition above gives the same message in the fast set
def test_unknown_config_group_choice_on_the_command_line_lists_the_choices():
    result = run_cli("algo=ppo_turbo", "hydra.run.dir=/tmp/marl_sp_never")
    assert result.returncode != 0
    assert "ppo_turbo" in result.stderr and "ppo_fast" in result.stderr and "ppo_rllib" in result.stderr


def test_wandb_logger_runs_offline_without_a_network(make_cfg, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    start = time.time()
    train(make_cfg(*TINY, "total_env_steps=200", "logger=wandb"), tmp_path)
    assert time.time() - start < 120
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and any(runs[0].glob("*.wandb"))
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["wandb_id"]


def test_wandb_groups_tell_env_map_algo_scheme_role_and_size_apart(make_cfg):
    def group(*overrides):
        return make_cfg("logger=wandb", *overrides).logger.group

    assert group("selfplay=max_reward") == "adversarial_pursuit-map45-ppo_fast-max_reward-teammates-size10"
    assert group("selfplay=none", "env.map_size=20", "algo=ppo_rllib") == (
        "adversarial_pursuit-map20-ppo_rllib-none-none-size0"
    )
    assert group("selfplay=naive", "selfplay/role=restart", "selfplay.size=5") == (
        "adversarial_pursuit-map45-ppo_fast-naive-restart-size5"
    )


def test_the_saved_config_records_the_worlds_that_ran(make_cfg, tmp_path):
    # one iteration of 8 worlds (200 / 25) in lockstep, each playing one 25-step episode
    cfg = make_cfg(
        *TINY, "algo.rollout_fragment=25", "env.max_cycles=25", "total_env_steps=200", "env.stagger=false"
    )
    assert "num_envs" not in cfg.env  # no knob the trainer would override
    row = train(cfg, tmp_path)
    assert row["episodes"] == 8  # the last row's means are over one episode per world
    saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")["config"]
    status = json.loads((tmp_path / "run.json").read_text())
    for config in (saved, status["config"]):
        assert config["env"]["num_envs"] == 8 and config["env"]["return_state"] is False


def test_progress_bar_shows_the_tasks_metrics():
    row = {
        "env_steps_per_s": 1234.4,
        "episode_reward_mean": -5.24,
        "predator/hits": 7.0,
        "predator/hit_rate": 0.25,
    }
    shown = progress_fields(row, make_task({"name": "adversarial_pursuit"}))
    assert shown == {"steps/s": "1,234", "reward": "-5.2", "hits": "7", "hit-rate": "0.25"}
    assert progress_fields(row, make_task({"name": "battle"})) == {"steps/s": "1,234", "reward": "-5.2"}
