"""A run dir from someone else is read within bounds (issue 20, cases 5-7): files that would hang a reader or
exhaust its memory, and malformed files, leave their run out of ``report`` with one message naming the file
(the other runs are reported) and make resume fail with that message; nothing in a stored config is
resolved, so no environment variable reaches a report.

Whatever could hang or allocate without bound on code that lacks the bounds runs in a subprocess with a
time limit and an address-space limit."""

from __future__ import annotations

import csv
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
from conftest import TINY, compose_config
from omegaconf import OmegaConf

from marl_sp.report import main as report_main
from marl_sp.run import CheckpointError, RunDir, markdown_text
from marl_sp.runs import find_runs
from marl_sp.train import train

ROOT = Path(__file__).resolve().parents[1]
#: the address space a reader in a subprocess may take: its imports need ~1 GiB; a 20 GiB allocation fails
MEMORY_LIMIT = 4 * 2**30
DEEP = 1500  # nesting deeper than Python's recursion limit (1000) lets a recursive reader go


def write_job(job: Path, seed: int) -> Path:
    """A complete naive self-play job of 5 iterations as a Hydra sweep writes it, with a gate log."""
    config = {
        "seed": seed,
        "total_env_steps": 5000,
        "env": {"name": "adversarial_pursuit", "seed": "${seed}"},
        "algo": {"name": "ppo_rllib", "frames_per_batch": 1000},
        "selfplay": {"name": "naive", "groups": ["predator"], "size": 3, "role": {"name": "teammates"}},
    }
    (job / ".hydra").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(config), job / ".hydra" / "config.yaml")
    with (job / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["iteration", "env_steps", "episode_reward_mean", "episodes_this_iteration"])
        writer.writerows([i, 1000 * i, -1000 + 10 * i + seed, 4] for i in range(1, 6))
    events = [{"iteration": i, "group": "predator", "event": "admit", "id": i} for i in range(3)]
    (job / "menagerie.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    return job


def sweep_with(tmp_path: Path) -> tuple[Path, Path]:
    """A sweep of two good jobs and a third (the bad one, to be spoilt by the test)."""
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        write_job(sweep / f"seed={seed}", seed)
    return sweep, write_job(sweep / "seed=2", 2)


def bounded(code: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -c code args`` with ``MEMORY_LIMIT`` and ``timeout``: a reader without bounds fails (or is
    killed) instead of taking the machine."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))

    return subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=limit,
    )


SELFPLAY = ["selfplay=naive", "selfplay.size=3"]


@pytest.fixture(scope="module")
def trained_once(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    train(compose_config(*TINY, "total_env_steps=200", *SELFPLAY), run_dir)
    return run_dir


@pytest.fixture
def trained(trained_once, tmp_path) -> Path:
    """A naive self-play run of one iteration, its checkpoint and snapshots written: a copy of the module's
    one run for each test, which may spoil it."""
    return Path(shutil.copytree(trained_once, tmp_path / "run", symlinks=True))


MORE = "total_env_steps=400"  # what a resume of ``trained`` asks for


def resume(make_cfg, run_dir: Path) -> None:
    train(make_cfg(*TINY, *SELFPLAY, MORE), run_dir, resume_overrides=[MORE])


FIND_RUNS = """
import json, sys
from marl_sp.runs import find_runs
print(json.dumps({r.path.name: [r.status, r.detail] for r in find_runs([sys.argv[1]])}))
"""


def assert_left_out(sweep: Path, bad: Path, err: str, why: str) -> None:
    """The report has the two good runs, and names the bad one and ``why`` in stderr and summary.md."""
    summary = (sweep / "report" / "summary.md").read_text()
    assert "- runs: 2 in 1 groups" in summary
    assert f"warning: {bad}: unreadable: " in err and why in err
    left_out = [line for line in summary.splitlines() if line.startswith(f"- left out: `{bad}`")]
    assert len(left_out) == 1 and markdown_text(why) in left_out[0], summary  # escaped as Markdown


# ---------------------------------------------------------------- case 5: files that hang or exhaust memory


def sparse(path: Path, size: int = 20 * 2**30) -> None:
    with path.open("wb") as f:
        f.truncate(size)  # a hole: no disk taken


def fifo(path: Path) -> None:
    path.unlink()
    os.mkfifo(path)


def link(target: str):
    def make(path: Path) -> None:
        path.unlink()
        path.symlink_to(target)

    return make


@pytest.mark.parametrize(
    "name, spoil, why",
    [
        ("metrics.csv", link("/dev/zero"), "metrics.csv is a link out of"),
        # two in the slow set (make test at most 90 s): a link out and a non-regular file stay fast
        pytest.param(
            "metrics.csv", sparse, f"metrics.csv holds {20 * 2**30} bytes, more than", marks=pytest.mark.slow
        ),
        pytest.param(
            "menagerie.jsonl",
            link("/dev/urandom"),
            "menagerie.jsonl is a link out of",
            marks=pytest.mark.slow,
        ),
        ("menagerie.jsonl", fifo, "menagerie.jsonl is not a regular file"),
    ],
    ids=["metrics_dev_zero", "metrics_sparse_20GB", "menagerie_dev_urandom", "menagerie_fifo"],
)
def test_a_log_that_would_hang_or_exhaust_memory_makes_its_run_unreadable(tmp_path, name, spoil, why):
    sweep, bad = sweep_with(tmp_path)
    spoil(bad / name)
    done = bounded(FIND_RUNS, str(sweep))
    assert done.returncode == 0, done.stderr[-2000:]
    runs = json.loads(done.stdout)
    status, detail = runs.pop(bad.name)
    assert status == "unreadable" and detail.startswith(f"unreadable: {bad}/{why}"), detail
    assert [status for status, _ in runs.values()] == ["complete", "complete"]


def test_find_runs_follows_no_link_out_of_the_sweep_and_skips_folders_it_cannot_list(tmp_path, monkeypatch):
    sweep, inside = sweep_with(tmp_path)
    outside = write_job(tmp_path / "elsewhere" / "job", 7)
    (sweep / "to_root").symlink_to("/")
    (sweep / "to_elsewhere").symlink_to(outside.parent)
    (sweep / "again").symlink_to(inside)  # a link within the sweep: the same run, read once
    locked = sweep / "locked"
    locked.mkdir()
    listing = Path.iterdir

    def iterdir(self):
        if self == locked:  # what a folder of another user's gives (the tests run as root)
            raise PermissionError(13, "Permission denied", str(self))
        return listing(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    runs = find_runs([sweep])
    assert sorted(r.path.resolve() for r in runs) == sorted(p.resolve() for p in sweep.glob("seed=*"))


RESUME = """
import sys
from hydra import compose, initialize_config_dir
from marl_sp.train import train
run_dir, conf, more, *overrides = sys.argv[1:]
with initialize_config_dir(config_dir=conf, version_base=None):
    train(compose(config_name="config", overrides=[*overrides, more]), run_dir, resume_overrides=[more])
"""


def test_a_snapshot_declaring_a_shape_the_model_lacks_is_refused_before_allocating(trained):
    folder = trained / "menagerie" / "predator" / "snapshot_000000" / "module" / "0" / "module" / "net" / "1"
    meta = json.loads((folder / "meta.json").read_text())
    meta["weight"]["shape"] = [5, 2**30]  # 20 GiB of float32, in a 2 MB run dir
    (folder / "meta.json").write_text(json.dumps(meta))
    sparse(folder / "weight.memmap")
    done = bounded(RESUME, str(trained), str(ROOT / "conf"), MORE, *TINY, *SELFPLAY)
    assert done.returncode != 0
    last = done.stderr.strip().splitlines()[-1]
    assert "MemoryError" not in done.stderr and "CheckpointError" in last, done.stderr[-2000:]
    assert f"snapshot folder {folder}: field 'weight' is torch.float32 [5, {2**30}]; the model's is" in last


def test_a_checkpoint_of_compressed_entries_is_refused_before_unpacking(make_cfg, trained):
    checkpoint = RunDir(trained).checkpoint
    original = zipfile.ZipFile(checkpoint)
    deflated = checkpoint.with_name("deflated.pt")
    # compressed entries: a zip bomb's form, which torch.load would unpack
    with zipfile.ZipFile(deflated, "w", zipfile.ZIP_DEFLATED) as archive:
        for entry in original.infolist():
            archive.writestr(entry.filename, original.read(entry))
    deflated.replace(checkpoint)
    why = f"^{re.escape(str(checkpoint))} is not a checkpoint .*: its entries are compressed"
    with pytest.raises(CheckpointError, match=why):
        resume(make_cfg, trained)


# ---------------------------------------------------------------- case 6: malformed files, one clear error


def nested(depth: int) -> str:
    """JSON text of mappings ``depth`` levels deep (more than ``json.dumps`` itself could write)."""
    return '{"a": ' * depth + "{}" + "}" * depth


def deep_run_json(job: Path) -> None:
    config = json.dumps(OmegaConf.to_container(OmegaConf.load(job / ".hydra" / "config.yaml")))
    (job / "run.json").write_text(f'{{"state": "complete", "config": {config[:-1]}, "x": {nested(DEEP)}}}}}')


def deep_yaml(job: Path) -> None:
    path = job / ".hydra" / "config.yaml"
    path.write_text(path.read_text() + "x: " + "[" * DEEP + "]" * DEEP + "\n")


def deep_event(job: Path) -> None:
    with (job / "menagerie.jsonl").open("a") as f:
        f.write(f'{{"iteration": 3, "group": "predator", "event": "admit", "x": {nested(DEEP)}}}\n')


def only_a_foreign_checkpoint(job: Path) -> None:
    shutil.rmtree(job / ".hydra")
    checkpoint = RunDir(job).checkpoint
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"not a checkpoint" * 64)


def config_edit(**changes):
    def edit(job: Path) -> None:
        path = job / ".hydra" / "config.yaml"
        OmegaConf.save(OmegaConf.create(OmegaConf.to_container(OmegaConf.load(path)) | changes), path)

    return edit


@pytest.mark.parametrize(
    "spoil, why",
    [
        (deep_run_json, "run.json nests mappings or lists deeper than"),
        (deep_yaml, "config.yaml nests mappings or lists deeper than"),
        (deep_event, "menagerie.jsonl nests mappings or lists deeper than"),
        (config_edit(selfplay=[1, 2]), "config.yaml: selfplay=[1, 2]: must be a mapping or null"),
        (config_edit(seed="x"), "config.yaml: seed='x': must be an integer"),
        (config_edit(env="abc"), "config.yaml: env='abc': must be a mapping or null"),
        (only_a_foreign_checkpoint, "checkpoints/last.pt cannot be read as a checkpoint"),
    ],
    ids=[
        "deep_run_json",
        "deep_hydra_config",
        "deep_menagerie_line",
        "list_for_mapping",
        "seed_x",
        "env_str",
        "foreign_checkpoint_only",
    ],
)
def test_a_malformed_file_leaves_its_run_out_with_one_message_naming_it(tmp_path, capsys, spoil, why):
    sweep, bad = sweep_with(tmp_path)
    spoil(bad)
    report_main([str(sweep), "--reps", "20"])
    assert_left_out(sweep, bad, capsys.readouterr().err, why)


def spoil_checkpoint_config(run_dir: Path, **changes) -> Path:
    checkpoint = RunDir(run_dir).checkpoint
    saved = torch.load(checkpoint, weights_only=True)
    saved["config"] |= changes
    torch.save(saved, checkpoint)
    return checkpoint


@pytest.mark.parametrize(
    "changes, why",
    [
        ({"env": "abc"}, "env='abc': must be a mapping or null"),
        ({"selfplay": [1]}, "selfplay=[1]: must be a mapping or null"),
        ({"seed": "x"}, "seed='x': must be an integer"),
    ],
    ids=["env_str", "list_for_mapping", "seed_x"],
)
def test_resume_of_a_malformed_checkpoint_config_fails_with_one_message_naming_it(
    make_cfg, trained, changes, why
):
    checkpoint = spoil_checkpoint_config(trained, **changes)
    with pytest.raises(ValueError) as err:
        resume(make_cfg, trained)
    assert str(err.value) == f"{checkpoint}: its stored configuration: {why}"


# ---------------------------------------------------------------- case 7: nothing stored is resolved

SECRET = "hunter2-not-for-reports"


def test_report_writes_a_stored_interpolation_as_written_never_resolved(tmp_path, monkeypatch):
    monkeypatch.setenv("MARL_SP_TEST_SECRET", SECRET)
    sweep, job = sweep_with(tmp_path)
    shutil.rmtree(sweep / "seed=0")
    shutil.rmtree(job)
    interpolation = "${oc.env:MARL_SP_TEST_SECRET}"
    config_edit(
        selfplay={"name": interpolation, "groups": ["predator"], "size": 3, "role": {"name": "teammates"}},
    )(sweep / "seed=1")
    written = report_main([str(sweep), "--reps", "20"])
    outputs = {p.name: p.read_text() for p in written if p.suffix in (".md", ".csv")}
    assert {"summary.md", "summary.csv", "gate.csv"} <= set(outputs)
    assert not [name for name, text in outputs.items() if SECRET in text]
    assert interpolation in outputs["summary.md"] and interpolation in outputs["gate.csv"]


def test_resume_and_evaluate_refuse_a_stored_interpolation_naming_the_key(make_cfg, trained, monkeypatch):
    from marl_sp.evaluate import main as evaluate_main

    monkeypatch.setenv("MARL_SP_TEST_SECRET", SECRET)
    saved = torch.load(RunDir(trained).checkpoint, weights_only=True)
    checkpoint = spoil_checkpoint_config(
        trained, logger=saved["config"]["logger"] | {"note": "${oc.env:MARL_SP_TEST_SECRET}"}
    )
    why = f"{checkpoint}: its stored configuration: logger.note='${{oc.env:MARL_SP_TEST_SECRET}}': a stored"
    with pytest.raises(ValueError, match="^" + re.escape(why)):
        resume(make_cfg, trained)
    with pytest.raises(ValueError, match="^" + re.escape(why)):
        evaluate_main([str(trained), "--episodes", "1", "--worlds", "1", "--no-references"])
    assert SECRET not in (trained / "run.json").read_text()
