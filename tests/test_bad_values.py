"""Bad values are refused in one line, naming what is wrong (issue 33): a crafted checkpoint or snapshot on
resume (the file and the key), settings past the engine's limits (the key, the value and the range),
non-finite numbers as a run goes (the group, the source and the iteration, ``EXIT_NON_FINITE``, its last
checkpoint kept), and the command line's refusals and signals at start-up (one line, no traceback).

``trained`` trains one tiny self-play run per module (one iteration, a checkpoint and a menagerie);
``received`` hands each test a copy to craft; ``command`` runs ``python -m marl_sp.train``'s ``main`` in
this process (a fresh interpreter takes seconds to import), giving its exit status and stderr.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from conftest import TINY

from marl_sp import signals
from marl_sp import train as trainer
from marl_sp.config import check_config
from marl_sp.envs.magent import MAgentEnv
from marl_sp.run import EXIT_STOPPED
from marl_sp.schemas import compose
from marl_sp.selfplay.selfplay import SelfPlay
from marl_sp.train import EXIT_REJECTED, Training, main, train

TRAIN = [*TINY, "total_env_steps=200", "env.max_cycles=25", "selfplay=naive"]  # 1 iteration, 2 episodes
MORE = "total_env_steps=400"
DELETE = object()  # what ``setting`` puts at a key to remove it


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    train(compose("config", TRAIN), run_dir)
    return run_dir


@pytest.fixture
def received(trained: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(trained, tmp_path / "run", symlinks=True))


@pytest.fixture
def command(tmp_path: Path, monkeypatch, capsys) -> Callable[..., tuple[int, str]]:
    """``main()`` on these command-line arguments, in ``tmp_path`` (where Hydra puts a resume job's own
    folder): its exit status and its stderr. Hydra leaves this process's logging as it is (configuring it
    would close the handlers other modules installed, absl's among them, whose stream is pytest's capture)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HYDRA_FULL_ERROR", "0")
    keep_logging = ["hydra/job_logging=none", "hydra/hydra_logging=none"]

    def run(*args: str) -> tuple[int, str]:
        monkeypatch.setattr(sys, "argv", ["marl_sp.train", *args, *keep_logging])
        capsys.readouterr()
        try:
            main()
            code = 0
        except SystemExit as exit_:
            code = exit_.code
        return code, capsys.readouterr().err

    return run


def one_line(stderr: str) -> str:
    """The one line a refusal prints, asserted to be all of stderr (no traceback)."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def edit_checkpoint(run_dir: Path, edit: Callable[[dict], None]) -> None:
    checkpoint = run_dir / "checkpoints" / "last.pt"
    saved = torch.load(checkpoint, weights_only=True)
    edit(saved)
    torch.save(saved, checkpoint)


def member_folder(run_dir: Path) -> Path:
    """The folder of the first menagerie member the checkpoint lists."""
    saved = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    first = saved["selfplay"]["predator"]["menagerie"]["members"][0]["id"]
    return run_dir / "menagerie" / "predator" / f"snapshot_{first:06d}"


# ---------------------------------------------------------------- a checkpoint's inner structure


def setting(path: str, value) -> Callable[[dict], None]:
    """An edit of a checkpoint: the value at ``path`` (keys and list indices, ``a/b/0/c``) set to ``value``,
    or removed (``DELETE``)."""

    def edit(saved: dict) -> None:
        *parents, last = path.split("/")
        node = saved
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if value is DELETE:
            del node[last]
        else:
            node[last] = value

    return edit


def nan_weight(saved: dict) -> None:
    """An edit of a checkpoint: the prey actor's first weight NaN."""
    actor = saved["learners"]["prey"]["actor"]
    actor[next(iter(actor))][0] = math.nan


@pytest.mark.parametrize(
    "edit, key",
    [
        pytest.param(setting("learners/prey", DELETE), "learners.prey: missing", id="no-prey-learner"),
        pytest.param(setting("iteration", "5"), "iteration='5': must be an integer", id="iteration-str"),
        # slow (make test at most 90 s): check_checkpoint's and the menagerie's checks, as the two above
        pytest.param(
            setting("rng", {}),
            "rng: holds [], not the random generators' state",
            id="rng-empty",
            marks=pytest.mark.slow,
        ),
        pytest.param(
            setting("selfplay/predator/menagerie/members/0/id", "x"),
            "selfplay.predator.menagerie.members[0].id='x': must be an integer",
            id="member-id-str",
            marks=pytest.mark.slow,
        ),
        # slow (make test at most 90 s): the same checks of the learners' and self-play's states as above
        pytest.param(
            nan_weight,
            "learners.prey.actor.module.0.module.net.1.weight: holds non-finite",
            id="nan",
            marks=pytest.mark.slow,
        ),
        pytest.param(
            setting("selfplay/predator/frozen", torch.ones(3, 3, dtype=torch.bool)),
            "selfplay.predator.frozen: must be a bool tensor of shape [4, 5], not a bool tensor",
            id="frozen-shape",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_a_crafted_checkpoint_is_refused_naming_the_file_and_the_key(received, command, edit, key):
    edit_checkpoint(received, edit)
    metrics = (received / "metrics.csv").read_bytes()
    code, stderr = command(f"resume={received}", MORE)
    assert one_line(stderr).startswith(f"error: {received / 'checkpoints' / 'last.pt'}: {key}")
    assert code == EXIT_REJECTED
    assert (received / "metrics.csv").read_bytes() == metrics, "nothing trained"


def test_a_snapshot_with_non_finite_weights_is_refused_when_read_naming_it(received, command):
    folder = member_folder(received)
    weight = next(folder.rglob("weight.memmap"))
    with open(weight, "r+b") as f:  # float32 weights: the first one NaN
        f.write(struct.pack("<f", math.nan))
    code, stderr = command(f"resume={received}", MORE)
    line = one_line(stderr)
    assert code == EXIT_REJECTED
    assert line.startswith(f"error: snapshot folder {folder}: its weights [")
    assert "non-finite numbers (NaN or infinite)" in line


def test_a_snapshot_folder_linked_out_of_the_run_dir_is_not_read(received, command, tmp_path):
    folder = member_folder(received)
    outside = tmp_path / "victim" / folder.name
    shutil.move(folder, outside)
    folder.symlink_to(outside, target_is_directory=True)
    code, stderr = command(f"resume={received}", MORE)
    line = one_line(stderr)
    assert code == EXIT_REJECTED
    assert line.startswith(f"error: {folder}") and "link out of" in line, line


# ---------------------------------------------------------------- upper bounds where the engine has them


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            [*TINY, "env.map_size=1000000"],
            r"env\.map_size=1000000: must be <= 400 \(the largest map the engine runs; at least 9: the "
            r"smallest map adversarial_pursuit's agents fit on\)",
        ),
        ([*TINY, "env.map_size=515"], r"env\.map_size=515: must be <= 400 "),
        (
            [*TINY, "algo.frames_per_batch=100000", "total_env_steps=100000"],
            r"algo\.frames_per_batch / rollout_fragment=2000: must be <= 1024 \(the most worlds one env "
            r"steps together; at least 1: a world at least\)",
        ),
        (
            [*TINY, "algo.frames_per_batch=100000", "algo.num_worlds=2000", "total_env_steps=100000"],
            r"algo\.num_worlds=2000: must be <= 1024 ",
        ),
        (
            [*TINY, "torch_threads=100000"],
            r"torch_threads=100000: must be <= 1024 \(torch's OpenMP runtime fails far above",
        ),
        (
            ["env=simple_spread", "env.N=100000"],
            r"env\.N=100000: must be <= 100 \(an MPE world's step grows with the square of its agents; at "
            r"least 1: the fewest the env takes\)",
        ),
        (
            [*TINY, "selfplay=naive", "selfplay/reward=evaluation", "selfplay.reward.worlds=100000"],
            r"selfplay\.reward\.worlds=100000: must be <= 1024 ",
        ),
    ],
)
def test_a_count_past_the_engines_limit_is_refused_naming_the_key_value_and_range(overrides, message):
    with pytest.raises(ValueError, match=message):
        check_config(compose("config", overrides))


@pytest.mark.slow  # a fresh interpreter (~8 s); the fast test above checks the same range
def test_a_map_the_engine_cannot_hold_is_one_line_not_an_abort(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "marl_sp.train", *TINY, "env.map_size=1000000", f"hydra.run.dir={tmp_path}"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HYDRA_FULL_ERROR": "0"},
    )
    assert result.returncode == EXIT_REJECTED, result.stderr[-2000:]
    assert one_line(result.stderr).startswith("error: env.map_size=1000000: must be <= 400 (the largest map")


# ---------------------------------------------------------------- non-finite numbers as the run goes


def poison_env(monkeypatch, key: tuple[str, str], value: float) -> None:
    """Every env step returns ``value`` at one agent's ``key`` (a group's observation or reward)."""
    step = MAgentEnv._step

    def poisoned(self, tensordict):
        out = step(self, tensordict)
        out.get(key).view(-1)[0] = value
        return out

    monkeypatch.setattr(MAgentEnv, "_step", poisoned)


def poison_learner(monkeypatch) -> None:
    """The prey learner's first actor weight NaN once the run is built (as NaN weights from anywhere)."""
    restore = Training.restore

    def poisoned(self, saved):
        restore(self, saved)
        with torch.no_grad():
            next(self.learners["prey"].actor.parameters()).view(-1)[0] = math.nan

    monkeypatch.setattr(Training, "restore", poisoned)


def poison_snapshot(monkeypatch) -> None:
    """The snapshot the predators' frozen agents play NaN once drawn (a snapshot read back is checked, so
    the draw itself is poisoned)."""
    resume = SelfPlay.load_state_dict

    def poisoned(self, state):
        resume(self, state)
        with torch.no_grad():
            next(self.actor.frozen_actor.parameters()).view(-1)[0] = math.nan

    monkeypatch.setattr(SelfPlay, "load_state_dict", poisoned)


@pytest.mark.parametrize(
    "poison, message",
    [
        pytest.param(
            lambda mp: poison_env(mp, ("prey", "observation"), math.nan),
            "non-finite observations of group 'prey' from the env",
            id="nan-observation",
        ),
        pytest.param(
            lambda mp: poison_env(mp, ("predator", "observation"), math.inf),
            "non-finite observations of group 'predator' from the env",
            id="inf-observation",
            marks=pytest.mark.slow,  # make test at most 90 s: the NaN observation above takes the same path
        ),
        pytest.param(
            lambda mp: poison_env(mp, ("prey", "reward"), math.nan),
            "non-finite rewards of group 'prey' from the env",
            id="nan-reward",
        ),
        pytest.param(poison_learner, "non-finite logits of group 'prey' from the learner", id="learner"),
        pytest.param(
            poison_snapshot, "non-finite logits of group 'predator' from the snapshot", id="snapshot"
        ),
    ],
)
def test_non_finite_data_stops_the_run_naming_group_source_and_iteration(
    received, command, monkeypatch, poison, message
):
    checkpoint = (received / "checkpoints" / "last.pt").read_bytes()
    poison(monkeypatch)
    code, stderr = command(f"resume={received}", MORE)
    assert one_line(stderr) == f"error: iteration 2: {message}"
    assert code == trainer.EXIT_NON_FINITE
    status = json.loads((received / "run.json").read_text())
    assert status["state"] == "crashed" and status["error"] == f"NonFiniteData: iteration 2: {message}"
    assert (received / "checkpoints" / "last.pt").read_bytes() == checkpoint, "the last checkpoint stays"


# ---------------------------------------------------------------- the command line's refusals


def test_resume_of_a_folder_without_a_checkpoint_is_one_line(command, tmp_path):
    code, stderr = command(f"resume={tmp_path / 'nonexistent'}", MORE)
    assert one_line(stderr) == (
        f"error: resume='{tmp_path / 'nonexistent'}': no checkpoint at "
        f"{tmp_path / 'nonexistent' / 'checkpoints' / 'last.pt'} to resume"
    )
    assert code == EXIT_REJECTED


def test_a_mandatory_value_left_unset_is_one_line(command, tmp_path):
    code, stderr = command(*TINY, "algo.lr=???", f"hydra.run.dir={tmp_path / 'run'}")
    assert one_line(stderr) == "error: algo.lr=???: no value given; set it, e.g. algo.lr=<value>"
    assert code == EXIT_REJECTED
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("key", ["hydra.run.dir", "resume"])
def test_a_path_with_a_newline_is_one_line(command, tmp_path, key):
    path = f"{tmp_path}/a\nb"
    code, stderr = command(*TINY, f"{key}={path}")
    line = one_line(stderr)  # the newline shown as \n: the line stays one
    assert code == EXIT_REJECTED
    assert line.startswith(f"error: {f'{key}={path}'!r}: Hydra's override grammar cannot read it"), line
    assert "quote" in line
    assert list(tmp_path.iterdir()) == [], "nothing written"


def test_a_read_only_run_dir_is_one_line(command, monkeypatch):
    # a folder every user can reach (tmp_path's parents are root's alone), its run dir read-only; root,
    # whom modes do not stop, trains in it as nobody (only that: the checkout, whose conf/ Hydra reads
    # first, may be root's alone)
    import marl_sp.train as train_module

    base = Path(tempfile.mkdtemp())
    try:
        base.chmod(0o755)
        run_dir = base / "run"
        run_dir.mkdir(mode=0o555)
        run_dir.chmod(0o555)
        if os.geteuid() == 0:
            real_train = train_module.train

            def train_as_nobody(*args, **kwargs):
                os.seteuid(65534)
                try:
                    return real_train(*args, **kwargs)
                finally:
                    os.seteuid(0)

            monkeypatch.setattr(train_module, "train", train_as_nobody)
        code, stderr = command(*TINY, f"hydra.run.dir={run_dir}")
        line = one_line(stderr)
        assert code == EXIT_REJECTED
        assert line.startswith(f"error: run dir {run_dir}: ") and "Permission denied" in line, line
        assert list(run_dir.iterdir()) == []
    finally:
        shutil.rmtree(base, ignore_errors=True)


def test_a_hydra_folder_linked_out_of_the_run_dir_writes_nothing_there(command, tmp_path):
    victim, run_dir = tmp_path / "V", tmp_path / "D"
    victim.mkdir()
    run_dir.mkdir()
    (run_dir / ".hydra").symlink_to(victim, target_is_directory=True)
    code, stderr = command(*TINY, f"hydra.run.dir={run_dir}")
    assert list(victim.iterdir()) == [], "nothing written through the link"
    assert one_line(stderr).startswith("error: ") and ".hydra" in stderr
    assert code == EXIT_REJECTED


# ---------------------------------------------------------------- signals at start-up


def _catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` (Linux: /proc's SigCgt mask)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc to see the handlers in place")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_start_up_stops_with_one_line_and_exit_75(tmp_path, sig):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "marl_sp.train", *TINY, f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "HYDRA_FULL_ERROR": "0"},
    )
    try:
        deadline = time.monotonic() + 3  # the handlers go in before the seconds of imports
        while time.monotonic() < deadline and not _catches(proc.pid, signal.SIGTERM):
            time.sleep(0.01)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert re.fullmatch(rf"stopped by {sig.name} outside the training loop .*", one_line(stderr))
    assert proc.returncode == EXIT_STOPPED == signals.EXIT_STOPPED
    assert not (run_dir / "checkpoints").exists()
