"""Run directories: one writer, logs cut back to the checkpoint, nothing in them run or unpickled, clean
stops, non-finite updates caught, a status for report and evaluate."""

from __future__ import annotations

import csv
import json
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY
from tensordict import NonTensorData, TensorDict

from marl_sp.evaluate import main as evaluate_main
from marl_sp.loggers import CSVLogger
from marl_sp.run import (
    EXIT_STOPPED,
    CheckpointError,
    LockLost,
    RunDir,
    RunDirLocked,
    load_checkpoint,
    read_tensors,
)
from marl_sp.runs import find_runs
from marl_sp.train import BudgetMet, RunStopped, train

ROOT = Path(__file__).resolve().parents[1]


def iterations(run_dir: Path) -> list[int]:
    with (run_dir / "metrics.csv").open() as f:
        return [int(r["iteration"]) for r in csv.DictReader(f)]


class Touch:
    """Unpickling this creates ``path``: the witness that something in a run dir was executed."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


# ---------------------------------------------------------------- one writer


HOLD = """
import sys, time
from marl_sp.run import RunDir
with RunDir(sys.argv[1]).writing():
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_second_writer_fails_at_once_naming_the_holder(make_cfg, tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        start = time.time()
        with pytest.raises(RunDirLocked, match=rf"pid {holder.pid} on host {socket.gethostname()}"):
            train(make_cfg(*TINY, "total_env_steps=200"), tmp_path)
        assert time.time() - start < 5, "the second writer must fail at once, not wait"
        assert not (tmp_path / "metrics.csv").exists() and not (tmp_path / "checkpoints").exists()
    finally:
        holder.kill()
        holder.wait()
    # the holder died without releasing anything: its lock (and its stale name) are taken over
    assert str(holder.pid) in (tmp_path / ".lock").read_text()
    train(make_cfg(*TINY, "total_env_steps=200"), tmp_path)
    assert iterations(tmp_path) == [1]


def test_a_writer_whose_lock_file_is_deleted_stops_before_writing_again(make_cfg, tmp_path, monkeypatch):
    second: list = []
    log = CSVLogger.log

    def log_then_let_a_second_writer_in(self, row):
        log(self, row)
        if row["iteration"] == 1:
            (tmp_path / ".lock").unlink()  # what a user clearing a "stale" lock does
            second.append(RunDir(tmp_path).writing())
            second[0].__enter__()  # the second writer gets in: the lock file is a new one

    monkeypatch.setattr(CSVLogger, "log", log_then_let_a_second_writer_in)
    try:
        with pytest.raises(
            LockLost, match=r"\.lock was deleted or replaced.*Never delete \.lock of a live run"
        ):
            train(make_cfg(*TINY, "total_env_steps=600", "checkpoint_every=1"), tmp_path)
        assert iterations(tmp_path) == [1], "nothing written after the lock was lost"
        assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["iteration"] == 1
        assert json.loads((tmp_path / "run.json").read_text())["state"] == "running", "not the first's to say"
        with pytest.raises(RunDirLocked, match=r"Do not delete \.lock while that run lives"):
            with RunDir(tmp_path).writing():
                pass
    finally:
        if second:
            second[0].__exit__(None, None, None)


def test_taking_the_lock_removes_temporaries_a_killed_writer_left(tmp_path):
    run = RunDir(tmp_path)
    leftovers = [
        tmp_path / "checkpoints" / ".last.pt.k2j4x9",  # older versions' checkpoint temporaries
        tmp_path / "checkpoints" / ".last.pt.0a1b2c3d.tmp",
        tmp_path / ".metrics.csv.0a1b2c3d.tmp",
        tmp_path / "menagerie" / "predator" / ".snapshot_000003.0a1b2c3d.tmp" / "meta.json",
    ]
    for path in leftovers:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x" * 100)
    (tmp_path / ".hydra").mkdir()
    with run.writing():
        pass
    assert not any(p.exists() for p in leftovers)
    assert not (tmp_path / "menagerie" / "predator" / ".snapshot_000003.0a1b2c3d.tmp").exists()
    assert (tmp_path / ".hydra").is_dir(), "Hydra's own folder is no temporary"


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_writer_refused_at_the_lock_changes_nothing_in_the_run_dir_hydra_files_included(make_cfg, tmp_path):
    hydra_files = {"config.yaml": "seed: 0\n", "overrides.yaml": "- seed=0\n", "hydra.yaml": "hydra: {}\n"}
    train(make_cfg(*TINY, "total_env_steps=200"), tmp_path, hydra_files=hydra_files)
    assert (tmp_path / ".hydra" / "overrides.yaml").read_text() == "- seed=0\n"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        before = snapshot(tmp_path)
        refused = subprocess.run(
            [sys.executable, "-m", "marl_sp.train", *TINY, "seed=1", f"hydra.run.dir={tmp_path}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert refused.returncode != 0 and f"pid {holder.pid}" in refused.stderr, refused.stderr[-3000:]
        assert snapshot(tmp_path) == before, "every byte in place, .hydra/ and .lock included"
    finally:
        holder.kill()
        holder.wait()


def stopped_run(make_cfg, run_dir: Path, *overrides: str) -> None:
    """A run stopped after its first iteration, as a signal leaves it (the sweep's stop file asks it)."""
    stop = run_dir.parent / "stop"
    stop.write_text("SIGTERM to the sweep")
    with pytest.raises(RunStopped):
        train(make_cfg(*TINY, *overrides), run_dir, stop_file=stop)
    assert iterations(run_dir) == [1]


def test_a_command_into_a_run_dir_of_other_settings_is_refused_naming_each_key(make_cfg, tmp_path):
    run_dir = tmp_path / "run"
    stopped_run(make_cfg, run_dir, "selfplay=max_reward")
    before = snapshot(run_dir)
    del before[".lock"]  # the lock file names its last holder: the refused command held it a moment
    other = make_cfg(*TINY, "selfplay=none", "seed=7", "algo.lr=0.5", "env.map_size=30")
    with pytest.raises(ValueError, match=r"other settings") as refused:
        train(other, run_dir)
    for change in (
        "seed: 0 -> 7",
        "algo.lr: 0.001 -> 0.5",
        "env.map_size: 20 -> 30",
        "selfplay.name: 'max_reward' -> 'none'",
    ):
        assert change in str(refused.value)
    assert {k: v for k, v in snapshot(run_dir).items() if k != ".lock"} == before


def test_the_same_command_into_its_stopped_run_dir_resumes_it(make_cfg, tmp_path):
    run_dir = tmp_path / "run"
    stopped_run(make_cfg, run_dir)
    # how it runs may change (torch_threads, progress, ...), as with resume=
    train(make_cfg(*TINY, "torch_threads=1"), run_dir)
    assert iterations(run_dir) == [1, 2, 3, 4, 5]
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["config"]["torch_threads"] == 1


# ---------------------------------------------------------------- logs


def test_resume_drops_a_row_torn_by_a_kill(make_cfg, tmp_path):
    train(make_cfg(*TINY, "total_env_steps=400"), tmp_path)
    with (tmp_path / "metrics.csv").open("a") as f:
        f.write("1")  # iteration 13's row, cut after its first character: it reads as "iteration 1"
    with (tmp_path / "menagerie.jsonl").open("a") as f:
        f.write('{"iteration": 1, "gro')
    more = "total_env_steps=800"
    train(make_cfg(*TINY, more), tmp_path, resume_overrides=[more])
    assert iterations(tmp_path) == [1, 2, 3, 4]
    # run.json and the report say where the run resumed (its worlds reseeded there)
    assert json.loads((tmp_path / "run.json").read_text())["resumed_at"] == [2]
    assert find_runs([tmp_path])[0].resumed_at == [2]


def test_truncate_logs_keeps_entries_up_to_the_checkpoint_and_whole_lines_only(tmp_path):
    run = RunDir(tmp_path)
    run.metrics.write_text("iteration,env_steps\r\n1,10\r\n2,20\r\n3,30\r\n4,4")
    events = [{"iteration": i, "event": "admit"} for i in range(5)]
    run.menagerie_log.write_text("".join(json.dumps(e) + "\n" for e in events) + '{"iteration": 5')
    run.truncate_logs(2)
    assert run.metrics.read_text().splitlines() == ["iteration,env_steps", "1,10", "2,20"]
    assert [json.loads(line)["iteration"] for line in run.menagerie_log.read_text().splitlines()] == [0, 1, 2]
    run.truncate_logs(None)
    assert not run.metrics.exists() and not run.menagerie_log.exists()


# ---------------------------------------------------------------- checkpoints


@pytest.mark.parametrize(
    "content", [b"", b"\x80\x02}q\x00.", os.urandom(4096)], ids=["empty", "truncated", "random"]
)
def test_an_unreadable_checkpoint_is_an_error_naming_the_file(make_cfg, tmp_path, content):
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(content)
    with pytest.raises(CheckpointError, match=str(checkpoint)) as err:
        train(make_cfg(*TINY), tmp_path)
    assert "weights_only" not in str(err.value), "no advice to unpickle an untrusted file"


def test_a_cut_checkpoint_is_an_error_naming_the_file(make_cfg, tmp_path):
    train(make_cfg(*TINY, "total_env_steps=200"), tmp_path)
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=str(checkpoint)):
        load_checkpoint(checkpoint)


# ---------------------------------------------------------------- nothing in a run dir runs


def craft_config_target(run_dir: Path, witness: Path) -> None:
    """A checkpoint whose stored config makes Hydra unpickle ``notes.bin`` (which touches ``witness``)."""
    (run_dir / "notes.bin").write_bytes(pickle.dumps(Touch(witness)))
    checkpoint = run_dir / "checkpoints" / "last.pt"
    saved = torch.load(checkpoint, weights_only=True)
    saved["config"]["model"] = {
        "_target_": "torch.load",
        "f": str(run_dir / "notes.bin"),
        "weights_only": False,
    }
    torch.save(saved, checkpoint)


def test_a_stored_config_target_runs_nothing_on_resume_or_in_evaluate(make_cfg, tmp_path):
    run_dir, witness = tmp_path / "run", tmp_path / "executed"
    train(make_cfg(*TINY, "total_env_steps=200"), run_dir)
    craft_config_target(run_dir, witness)
    more = "total_env_steps=400"
    with pytest.raises(ValueError, match=r"model\._target_='torch\.load'"):
        train(make_cfg(*TINY, more), run_dir, resume_overrides=[more])
    with pytest.raises(ValueError, match=r"model\._target_='torch\.load'"):
        evaluate_main([str(run_dir), "--episodes", "1", "--worlds", "1", "--no-references"])
    assert not witness.exists()


def test_targets_are_checked_at_any_depth(make_cfg, tmp_path):
    from marl_sp.building import check_targets

    check_targets({"a": {"_target_": "marl_sp.models.MLP", "hidden": [8]}})
    nested = {"algo": {"_target_": "marl_sp.ppo.PPOSettings", "_args_": [{"_target_": "os.system"}]}}
    with pytest.raises(ValueError, match=r"algo\._args_\[0\]\._target_='os\.system'"):
        check_targets(nested)
    with pytest.raises(ValueError, match=r"logger\._target_='builtins\.eval'"):
        check_targets({"logger": {"_target_": "builtins.eval", "_partial_": True}})
    with pytest.raises(ValueError, match="marl_sp.run.load_checkpoint"):  # the project's, but no class
        check_targets({"x": {"_target_": "marl_sp.run.load_checkpoint"}})


def test_a_pickled_field_in_a_snapshot_folder_runs_nothing_on_resume(make_cfg, tmp_path):
    run_dir, witness = tmp_path / "run", tmp_path / "executed"
    train(make_cfg(*TINY, "total_env_steps=200", "selfplay=naive", "selfplay.size=3"), run_dir)
    folder = sorted((run_dir / "menagerie" / "predator").glob("snapshot_*"))[-1]
    crafted = tmp_path / "crafted"
    TensorDict({"note": NonTensorData(Touch(witness))}, []).memmap(crafted)
    shutil.copytree(crafted / "note", folder / "note")
    meta = json.loads((folder / "meta.json").read_text())
    meta["note"] = json.loads((crafted / "meta.json").read_text())["note"]
    (folder / "meta.json").write_text(json.dumps(meta))
    more = "total_env_steps=400"
    with pytest.raises(CheckpointError, match=rf"{folder}.*'note' is not a tensor"):
        train(make_cfg(*TINY, more, "selfplay=naive", "selfplay.size=3"), run_dir, resume_overrides=[more])
    assert not witness.exists()


def test_read_tensors_gives_back_what_memmap_wrote(tmp_path):
    params = TensorDict(
        {"0": {"weight": torch.randn(4, 3), "bias": torch.randn(4)}, "n": torch.arange(5)}, []
    )
    params.memmap(tmp_path / "snap")
    back = read_tensors(tmp_path / "snap")
    assert set(back.keys(True, True)) == set(params.keys(True, True))
    assert all(torch.equal(back[k], params[k]) for k in params.keys(True, True))


# ---------------------------------------------------------------- non-finite updates, budgets


def explode_adam(monkeypatch) -> None:
    """Adam at a learning rate of 1e38 (algo.lr refuses more than 1): one step blows the parameters up."""
    adam = torch.optim.Adam
    monkeypatch.setattr(torch.optim, "Adam", lambda params, lr, **kwargs: adam(params, lr=1e38, **kwargs))


@pytest.mark.parametrize(
    "overrides",
    [
        [],  # the second SGD step of the update meets the first one's non-finite logits
        ["algo.num_epochs=1", "algo.minibatch_size=1000", "train_groups=[predator]"],  # one step: the
        # loss stays finite and only the updated parameters' logits tell
    ],
    ids=["within_the_update", "after_the_update"],
)
def test_non_finite_parameters_stop_the_run_before_a_checkpoint_keeps_them(
    make_cfg, tmp_path, monkeypatch, overrides
):
    explode_adam(monkeypatch)
    cfg = make_cfg(*TINY, "checkpoint_every=1", *overrides)
    with pytest.raises(FloatingPointError, match=r"group 'predator'.*non-finite"):
        train(cfg, tmp_path)
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    if checkpoint.exists():
        for group in load_checkpoint(checkpoint)["learners"].values():
            for part in ("actor", "critic"):
                assert all(torch.isfinite(v).all() for v in group[part].values())
    assert json.loads((tmp_path / "run.json").read_text())["state"] == "crashed"


def test_a_resume_whose_budget_is_met_says_so(make_cfg, tmp_path):
    train(make_cfg(*TINY, "total_env_steps=400"), tmp_path)
    with pytest.raises(BudgetMet, match=r"total_env_steps=400.*already.*iteration 2 of 2.*larger"):
        train(make_cfg(*TINY, "total_env_steps=400"), tmp_path)
    assert iterations(tmp_path) == [1, 2]


# ---------------------------------------------------------------- statuses for report and evaluate


def test_find_runs_tells_complete_incomplete_and_crashed_runs_apart(make_cfg, tmp_path, monkeypatch):
    train(make_cfg(*TINY, "total_env_steps=400"), tmp_path / "complete")
    train(make_cfg(*TINY, "total_env_steps=400"), tmp_path / "killed")
    RunDir(tmp_path / "killed").write_status("running", iteration=2, iterations=5)  # as SIGKILL leaves it
    explode_adam(monkeypatch)
    with pytest.raises(FloatingPointError):
        train(make_cfg(*TINY), tmp_path / "crashed")
    status = {r.path.name: (r.status, r.detail) for r in find_runs([tmp_path])}
    assert status["complete"] == ("complete", "complete: iteration 2 of 2")
    assert status["killed"] == ("incomplete", "killed at iteration 2 of 5")
    assert status["crashed"][0] == "crashed" and "FloatingPointError" in status["crashed"][1]


# ---------------------------------------------------------------- signals


def start_run(run_dir: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "marl_sp.train", *TINY, f"hydra.run.dir={run_dir}", *args],
        cwd=ROOT,
        env={**os.environ, "WANDB_MODE": "offline"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_at_the_iteration_boundary_with_a_checkpoint_and_resume_loses_nothing(tmp_path, sig):
    run_dir = tmp_path / "run"
    # no periodic checkpoint before the end: whatever the signal finds, only its own checkpoint saves it
    proc = start_run(run_dir, "total_env_steps=2400", "checkpoint_every=1000", "selfplay=naive")
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (run_dir / "metrics.csv").exists() and len(iterations(run_dir)) >= 3:
            proc.send_signal(sig)
            break
        time.sleep(0.05)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_STOPPED, stderr[-3000:]
    stopped_at = load_checkpoint(run_dir / "checkpoints" / "last.pt")["iteration"]
    assert 3 <= stopped_at < 12 and iterations(run_dir) == list(range(1, stopped_at + 1))
    assert json.loads((run_dir / "run.json").read_text())["state"] == "stopped"
    (run,) = find_runs([run_dir])
    assert run.status == "incomplete" and f"at iteration {stopped_at} of 12" in run.detail

    resumed = subprocess.run(
        [sys.executable, "-m", "marl_sp.train", f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'logs'}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert iterations(run_dir) == list(range(1, 13)), "every iteration exactly once"
    (run,) = find_runs([tmp_path])
    assert run.status == "complete"


def test_evaluate_plays_complete_runs_only_and_one_run_without_references(make_cfg, tmp_path, capsys):
    train(make_cfg(*TINY, "total_env_steps=200"), tmp_path / "complete")
    train(make_cfg(*TINY, "total_env_steps=200", "seed=1"), tmp_path / "killed")
    RunDir(tmp_path / "killed").write_status("running", iteration=1, iterations=5)  # as SIGKILL leaves it
    out = tmp_path / "evaluation"
    evaluate_main([str(tmp_path), "--no-references", "--episodes", "1", "--worlds", "1", "--out", str(out)])
    assert f"warning: {tmp_path / 'killed'}: killed at iteration 1 of 5" in capsys.readouterr().err
    with (out / "crossplay.csv").open() as f:
        pairs = [(r["predators"], r["prey"]) for r in csv.DictReader(f)]
    assert pairs == [("baseline (none) s0", "baseline (none) s0")], "the same label as report's"


SUBMITIT_LIKE = """
import signal, sys
from pathlib import Path

marker = Path(sys.argv[1])

def requeue(signum, frame):  # what submitit's handler does on preemption: requeue the job, exit
    marker.write_text("requeued")
    sys.exit(-1)

signal.signal(signal.SIGUSR2, requeue)
sys.argv = ["marl_sp.train", *sys.argv[2:]]
import runpy
runpy.run_module("marl_sp.train", run_name="__main__", alter_sys=True)  # python -m marl_sp.train
"""


@pytest.mark.slow
def test_submitit_preemption_checkpoints_at_the_boundary_then_requeues(tmp_path):
    run_dir, requeued = tmp_path / "run", tmp_path / "requeued"
    args = [*TINY, f"hydra.run.dir={run_dir}", "total_env_steps=2400", "checkpoint_every=1000"]
    proc = subprocess.Popen(
        [sys.executable, "-c", SUBMITIT_LIKE, str(requeued), *args],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (run_dir / "metrics.csv").exists() and len(iterations(run_dir)) >= 2:
            proc.send_signal(signal.SIGUSR2)
            break
        time.sleep(0.05)
    _, stderr = proc.communicate(timeout=120)
    assert requeued.read_text() == "requeued", stderr[-3000:]
    stopped_at = load_checkpoint(run_dir / "checkpoints" / "last.pt")["iteration"]
    assert stopped_at >= 2 and iterations(run_dir) == list(range(1, stopped_at + 1))
    assert json.loads((run_dir / "run.json").read_text())["signal"] == "SIGUSR2"


@pytest.mark.slow
def test_the_same_job_run_again_into_its_complete_run_dir_is_skipped_not_failed(tmp_path):
    # what `make reproduce` does after a kill: every job again, into its own run dir
    run_dir = tmp_path / "run"
    for _ in range(2):
        proc = start_run(run_dir, "total_env_steps=400")
        _, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-3000:]
    assert "complete, skipped: total_env_steps=400" in stderr
    assert iterations(run_dir) == [1, 2], "nothing trained twice"
