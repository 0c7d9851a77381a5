"""No way out of a run dir (issue 33): nothing is written outside it through a link Hydra would follow, a
hard link, or a name swapped for a link while training or reporting runs; no log line is lost to a swap;
YAML from a run dir is read without aliases.

The swaps use ``renameat2(RENAME_EXCHANGE)``, which trades two names in one step, as an attacker sharing
the folder would: the real file and a link out change places, back and forth, with no moment at which
either name is missing.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from conftest import TINY, compose_config

from marl_sp.report import main as report_main
from marl_sp.run import LinkLeavesRunDir, RunDir, RunDirError, append_text, read_config, write_text
from marl_sp.runs import find_runs
from marl_sp.train import train

SELFPLAY = [*TINY, "selfplay=naive", "total_env_steps=1000"]  # 5 iterations, a snapshot each

_libc = ctypes.CDLL(None, use_errno=True)
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def exchange(a: Path, b: Path) -> None:
    """Trade the names ``a`` and ``b`` in one step (renameat2 RENAME_EXCHANGE)."""
    if _libc.renameat2(_AT_FDCWD, bytes(a), _AT_FDCWD, bytes(b), _RENAME_EXCHANGE) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()), str(a))


class Swapper(threading.Thread):
    """Trades ``real`` with a link out of its folder (``decoy``) as fast as it can, from the moment ``real``
    exists until stopped; then leaves ``real`` at its own name."""

    def __init__(self, real: Path, outside: Path) -> None:
        super().__init__(daemon=True)
        self.real, self.decoy = real, real.with_name(f"decoy-{real.name}")
        self.decoy.symlink_to(outside)
        self.halt, self.swaps, self.flipped = threading.Event(), 0, False

    def run(self) -> None:
        while not self.real.exists() and not self.halt.is_set():
            self.halt.wait(0.005)
        while not self.halt.is_set():
            exchange(self.real, self.decoy)
            self.flipped = not self.flipped
            self.swaps += 1

    def stop(self) -> int:
        self.halt.set()
        self.join()
        if self.flipped:
            exchange(self.real, self.decoy)
        assert not self.real.is_symlink() and self.decoy.is_symlink()
        return self.swaps


@pytest.fixture
def victim(tmp_path: Path) -> Path:
    """A file outside every run dir that nothing may change."""
    path = tmp_path / "victim.txt"
    path.write_text("the victim's own text\n")
    return path


@pytest.fixture
def outside(tmp_path: Path) -> Path:
    """A folder outside every run dir that nothing may be written in."""
    path = tmp_path / "outside"
    path.mkdir()
    return path


def test_a_hard_linked_lock_file_is_refused_and_its_other_file_kept(tmp_path, victim):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    os.link(victim, run_dir / ".lock")
    with pytest.raises(LinkLeavesRunDir, match=r"\.lock has 2 names"):
        with RunDir(run_dir).writing():
            pass
    assert victim.read_text() == "the victim's own text\n"


@pytest.mark.parametrize("name", ["metrics.csv", "menagerie.jsonl"])
def test_a_hard_linked_log_is_never_appended_to(tmp_path, victim, name):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    os.link(victim, run_dir / name)
    with RunDir(run_dir).writing():
        with pytest.raises(LinkLeavesRunDir, match="2 names"):
            append_text(run_dir / name, "a line\n", run_dir)
    with pytest.raises(LinkLeavesRunDir, match="2 names"):  # outside a writer's block too
        append_text(run_dir / name, "a line\n", run_dir)
    assert victim.read_text() == "the victim's own text\n"


def test_a_rewrite_replaces_a_hard_linked_name_and_keeps_its_other_file(tmp_path, victim):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    os.link(victim, run_dir / "run.json")
    write_text(run_dir / "run.json", "{}\n", run_dir)
    assert (run_dir / "run.json").read_text() == "{}\n"
    assert victim.read_text() == "the victim's own text\n"


def test_a_folder_swapped_for_a_link_after_the_check_takes_no_write_out(tmp_path, outside, monkeypatch):
    """The check (``inside``) passes on the real folder; the name is swapped for a link before the write
    opens it: the write fails, and nothing lands outside."""
    import marl_sp.run as run_module

    run_dir = tmp_path / "run"
    (run_dir / "menagerie").mkdir(parents=True)
    checked = run_module.inside

    def check_then_swap(root, path):
        checked_path = checked(root, path)
        (run_dir / "menagerie").rename(run_dir / "moved")
        (run_dir / "menagerie").symlink_to(outside)
        return checked_path

    monkeypatch.setattr(run_module, "inside", check_then_swap)
    with pytest.raises(LinkLeavesRunDir, match="changed into a link"):
        write_text(run_dir / "menagerie" / "meta.json", "{}", run_dir)
    assert list(outside.iterdir()) == []


@pytest.mark.slow  # a fast sibling: test_a_folder_swapped_for_a_link_after_the_check_takes_no_write_out
def test_a_log_swapped_with_a_link_while_training_loses_no_line_and_writes_nothing_out(tmp_path, victim):
    """``menagerie.jsonl`` trades places with a link to a victim file, over and over, while a self-play run
    writes its admit and evict lines: every line is in the run's own log, the same as a run left alone,
    and the victim is untouched."""
    alone, swapped = tmp_path / "alone", tmp_path / "swapped"
    train(compose_config(*SELFPLAY), alone)
    swapped.mkdir()
    swapper = Swapper(swapped / "menagerie.jsonl", victim)
    swapper.start()
    try:
        train(compose_config(*SELFPLAY), swapped)
    finally:
        swaps = swapper.stop()
    assert swaps > 100  # the swap really raced the writes
    assert victim.read_text() == "the victim's own text\n"
    lines = (swapped / "menagerie.jsonl").read_text().splitlines()
    assert lines == (alone / "menagerie.jsonl").read_text().splitlines()
    assert len(lines) >= 5 and all(json.loads(line)["event"] for line in lines)
    metrics = (swapped / "metrics.csv").read_text().splitlines()
    assert len(metrics) == 1 + 5  # a header and one row per iteration


@pytest.mark.slow
def test_the_report_folder_swapped_with_a_link_out_takes_no_figure_out(tmp_path, outside):
    """``<sweep>/report`` trades places with a link to a folder outside while the report writes its
    figures and tables, run after run: nothing lands outside (a write that meets the link fails, and so may
    the output folder's write test, whose rename can meet the folder mid-swap)."""
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        train(compose_config(*TINY, f"seed={seed}", "total_env_steps=400"), sweep / f"seed={seed}")
    (sweep / "report").mkdir()
    swapper = Swapper(sweep / "report", outside)
    swapper.start()
    outcomes = []
    try:
        for _ in range(3):
            try:
                report_main([str(sweep), "--reps", "50"])
                outcomes.append("written")
            except (OSError, SystemExit) as err:  # the link met (LinkLeavesRunDir), or the folder mid-rename
                outcomes.append(f"refused: {err}")
    finally:
        swaps = swapper.stop()
    assert swaps > 100
    assert list(outside.iterdir()) == [], outcomes


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline"}
    return subprocess.run(
        [sys.executable, "-m", "marl_sp.train", *args], cwd=cwd, env=env, capture_output=True, text=True
    )


def test_a_job_run_dir_reached_through_a_link_in_its_sweep_dir_is_refused(tmp_path, outside):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "job").symlink_to(outside)
    with pytest.raises(LinkLeavesRunDir, match="is reached through a link"):
        with RunDir(sweep / "job", within=sweep).writing():
            pass
    assert list(outside.iterdir()) == []


@pytest.mark.parametrize("plant", [Path.symlink_to, Path.hardlink_to], ids=["link", "hard-link"])
def test_the_sweep_writes_its_own_multirun_yaml_over_a_planted_link(tmp_path, victim, plant):
    """The sweep's start (the Hydra callback) puts a file of its own at ``multirun.yaml`` before Hydra
    writes it in place: the planted link is gone and the victim untouched."""
    import atexit

    from omegaconf import OmegaConf

    from marl_sp import sweep as sweep_module

    sweep = tmp_path / "sweep"
    sweep.mkdir()
    plant(sweep / "multirun.yaml", victim)
    sweep_module.SweepOutcomes().on_multirun_start(
        OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    )
    sweep_module._parent.pop("stop").__exit__(None, None, None)  # the sweep's signal handlers, put back
    atexit.unregister(sweep_module.summarize)
    multirun = sweep / "multirun.yaml"
    assert not multirun.is_symlink() and multirun.stat().st_nlink == 1
    assert str(sweep) in multirun.read_text()
    assert victim.read_text() == "the victim's own text\n"


@pytest.mark.slow  # fast siblings: the two tests above
def test_a_sweep_job_folder_that_links_out_and_a_linked_multirun_yaml_write_nothing_out(
    tmp_path, victim, outside
):
    """A stranger's sweep dir: the job's folder is a link out of it and ``multirun.yaml`` a link to a
    victim file. Running the sweep into it replaces the link with the sweep's own multirun.yaml, refuses
    the job, and writes nothing outside."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "multirun.yaml").symlink_to(victim)
    (sweep / "experiment=smoke,seed=0,total_env_steps=200").symlink_to(outside)
    done = run_cli(
        "-m", "experiment=smoke", "seed=0", f"hydra.sweep.dir={sweep}", "total_env_steps=200", cwd=tmp_path
    )
    assert done.returncode != 0
    assert "is reached through a link" in done.stderr
    assert victim.read_text() == "the victim's own text\n"
    assert list(outside.iterdir()) == []
    multirun = sweep / "multirun.yaml"
    assert not multirun.is_symlink() and "sweep" in multirun.read_text()


@pytest.mark.slow  # fast sibling: test_the_sweep_writes_its_own_multirun_yaml_over_a_planted_link
def test_a_hard_linked_multirun_yaml_keeps_its_other_file(tmp_path, victim):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    os.link(victim, sweep / "multirun.yaml")
    done = run_cli(
        "-m", "experiment=smoke", "seed=0", f"hydra.sweep.dir={sweep}", "total_env_steps=200", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert victim.read_text() == "the victim's own text\n"
    assert (sweep / "experiment=smoke,seed=0,total_env_steps=200" / "metrics.csv").is_file()


def test_a_hard_linked_job_log_is_never_appended_to(tmp_path, victim, capsys):
    """Hydra's ``<job>.log`` in a run dir (the handler conf/config.yaml names): a hard link planted at its
    name is refused, and logging says so on stderr, not written."""
    import logging

    from omegaconf import OmegaConf

    from marl_sp.run import LogFileHandler

    job_logging = OmegaConf.load(Path(__file__).parents[1] / "conf" / "config.yaml").hydra.job_logging
    assert job_logging.handlers.file["class"] == "marl_sp.run.LogFileHandler"
    os.link(victim, tmp_path / "train.log")
    handler = LogFileHandler(tmp_path / "train.log", delay=True)
    handler.emit(logging.LogRecord("marl_sp", logging.WARNING, __file__, 1, "a line", None, None))
    assert "2 names" in capsys.readouterr().err
    assert victim.read_text() == "the victim's own text\n"


def alias_bomb(levels: int, fan: int = 10) -> str:
    """YAML of ``levels`` anchors, each a list of ``fan`` aliases of the one before: ``fan**levels``
    strings once expanded, from a few hundred bytes."""
    lines = ["a0: &a0 [x]"]
    for level in range(1, levels + 1):
        lines.append(f"a{level}: &a{level} [" + ", ".join([f"*a{level - 1}"] * fan) + "]")
    return "\n".join(lines) + "\n"


def test_yaml_aliases_in_a_run_dirs_config_are_refused_before_expanding(tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "config.yaml").write_text(alias_bomb(4))
    (run_dir / "run.json").write_text(json.dumps({"state": "complete"}))
    with pytest.raises(RunDirError, match="YAML alias"):
        read_config(RunDir(run_dir))
    (found,) = find_runs([tmp_path])
    assert found.status == "unreadable" and "YAML alias" in found.detail
