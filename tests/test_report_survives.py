"""One bad run does not stop ``report`` or ``evaluate`` (issue 33, item 4): a run they cannot read or use,
whatever is wrong in it, is left out and named, and the others are reported or played; a non-finite or
empty metrics cell is a missing value. Their figures are written by a rename, so a hard link planted in
their place keeps its content (item 1); evaluate on a folder it cannot write there stops before any game
(item 7).

The report's runs are written here as a sweep writes them; evaluate's are copies of one tiny trained run.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import shutil
from pathlib import Path

import pytest
from conftest import TINY, compose_config
from omegaconf import OmegaConf

from marl_sp.evaluate import main as evaluate_main
from marl_sp.report import main as report_main
from marl_sp.run import RunDir, markdown_text
from marl_sp.train import train

ITERATIONS = 20
EMPTY_FIRST = 2  # no episode ends in the first iterations: their value cells are empty
REWARD, ENDED = "episode_reward_mean_iter", "episodes_this_iteration"
REPS = ["--reps", "20"]


def reward(seed: int, iteration: int) -> float:
    return -1000.0 + 20 * iteration + 30 * seed


def write_job(job: Path, scheme: str, seed: int, iterations: int = ITERATIONS) -> Path:
    """A complete job of ``iterations`` as a Hydra sweep writes it, with the gate's log of a self-play run."""
    config = {
        "seed": seed,
        "total_env_steps": 1000 * iterations,
        "env": {"name": "adversarial_pursuit"},
        "algo": {"name": "ppo_rllib", "frames_per_batch": 1000},
        "selfplay": {"name": scheme, "groups": ["predator"], "size": 3, "role": {"name": "teammates"}},
    }
    (job / ".hydra").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(config), job / ".hydra" / "config.yaml")
    with (job / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["iteration", "env_steps", REWARD, ENDED])
        for i in range(1, iterations + 1):
            ended = i > EMPTY_FIRST
            writer.writerow([i, 1000 * i, reward(seed, i) if ended else "", 2 if ended else 0])
    events = [{"iteration": i, "group": "predator", "event": "admit", "id": i} for i in range(3)]
    (job / "menagerie.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    return job


def spoil_cell(job: Path, row: int, column: str, cell: str) -> None:
    """Row ``row`` (1: the first after the header) of a job's metrics.csv holds ``cell`` in ``column``."""
    path = job / "metrics.csv"
    rows = list(csv.reader(path.open()))
    rows[row][rows[0].index(column)] = cell
    with path.open("w", newline="") as f:
        csv.writer(f).writerows(rows)


def summary_rows(out: Path) -> dict[tuple[str, str], dict[str, str]]:
    with (out / "summary.csv").open() as f:
        return {(r["label"], r["metric"]): r for r in csv.DictReader(f)}


# ---------------------------------------------------------------- a non-finite cell: a missing value


@pytest.mark.parametrize(
    "column, cell",
    [
        pytest.param("env_steps", "nan", id="steps_nan"),
        # slow (make test at most 90 s): the same reading of a cell as the one above
        pytest.param(REWARD, "inf", id="reward_inf", marks=pytest.mark.slow),
        pytest.param("env_steps", "inf", id="steps_inf", marks=pytest.mark.slow),
        pytest.param("env_steps", "", id="steps_empty", marks=pytest.mark.slow),
        pytest.param(ENDED, "inf", id="episodes_inf", marks=pytest.mark.slow),
    ],
)
def test_a_non_finite_or_empty_cell_is_a_missing_value(tmp_path, column, cell):
    """The issue's case: row 3 of a short run (the first with an episode) beside a good one; the row is
    left out of the curve, the rest of the run is reported."""
    sweep = tmp_path / "sweep"
    write_job(sweep / "naive", "naive", 0)
    short = write_job(sweep / "max_reward", "max_reward", 1, iterations=EMPTY_FIRST + 2)
    spoil_cell(short, EMPTY_FIRST + 1, column, cell)
    report_main([str(sweep), *REPS])
    summary = (sweep / "report" / "summary.md").read_text()
    assert "- runs: 2 in 2 groups" in summary and "- left out" not in summary
    row = summary_rows(sweep / "report")["max_reward", "episode_reward_mean"]
    last = reward(1, EMPTY_FIRST + 2)  # the one iteration left with a value
    assert (row["seeds"], float(row["final_mean"]), float(row["auc_mean"])) == ("1", last, last)


# ---------------------------------------------------------------- whatever is wrong in a run: left out


def assert_left_out(sweep: Path, bad: Path, err: str, why: str) -> None:
    """The report has the two good runs and names the bad one, and ``why``, in stderr and summary.md."""
    summary = (sweep / "report" / "summary.md").read_text()
    assert "- runs: 2 in 1 groups" in summary
    assert f"warning: {bad}: unreadable: " in err and why in err, err
    left_out = [line for line in summary.splitlines() if line.startswith(f"- left out: `{bad}`")]
    assert len(left_out) == 1 and markdown_text(why) in left_out[0], summary


def test_a_run_the_report_fails_on_is_left_out_and_named(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        write_job(sweep / f"seed={seed}", "naive", seed)
    bad = write_job(sweep / "seed=2", "naive", 2)
    with (bad / "menagerie.jsonl").open("a") as f:  # an event the gate's tables read, without its snapshot
        f.write(json.dumps({"iteration": 4, "group": "predator", "event": "admit"}) + "\n")
    report_main([str(sweep), *REPS])
    assert_left_out(sweep, bad, capsys.readouterr().err, "KeyError: 'id'")


@pytest.mark.slow  # make test <= 90 s; fast sibling: test_a_run_the_report_fails_on_is_left_out_and_named
def test_a_run_whose_file_fails_to_read_is_left_out_and_named(tmp_path, capsys, monkeypatch):
    """Any error reading a run, not only a malformed file's: here the disk's, for one run's log."""
    import marl_sp.runs

    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        write_job(sweep / f"seed={seed}", "naive", seed)
    bad = write_job(sweep / "seed=2", "naive", 2)
    read_events = marl_sp.runs.read_events

    def failing_disk(path, root=None):
        if Path(path).parent == bad:
            raise OSError(errno.EIO, "Input/output error", str(path))
        return read_events(path, root)

    monkeypatch.setattr(marl_sp.runs, "read_events", failing_disk)
    report_main([str(sweep), *REPS])
    assert_left_out(sweep, bad, capsys.readouterr().err, "Input/output error")


# ---------------------------------------------------------------- hard links keep their content


def plant_hard_links(folder: Path, names: list[str], victims: Path) -> dict[Path, bytes]:
    """A hard link at ``folder/name`` to a victim file of its own for each name; the victims' contents."""
    folder.mkdir(parents=True, exist_ok=True)
    victims.mkdir(parents=True, exist_ok=True)
    planted = {}
    for name in names:
        victim = victims / name
        victim.write_bytes(f"the victim's own {name}".encode())
        os.link(victim, folder / name)
        planted[victim] = victim.read_bytes()
    return planted


def assert_kept(planted: dict[Path, bytes], folder: Path, magic: dict[str, bytes]) -> None:
    """Each victim holds what it held, alone; the tool's file took the name, in its format."""
    for victim, content in planted.items():
        assert victim.read_bytes() == content and victim.stat().st_nlink == 1, victim
        assert (folder / victim.name).read_bytes().startswith(magic[victim.suffix]), victim.name


FIGURE_MAGIC = {".png": b"\x89PNG", ".gif": b"GIF8"}


def test_the_reports_figures_leave_a_hard_linked_file_as_it_was(tmp_path):
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        write_job(sweep / f"seed={seed}", "naive", seed)
    figures = ["fig2.png", "fig3.png", "profiles.png", "gate.png"]
    planted = plant_hard_links(sweep / "report", figures, tmp_path / "victims")
    written = report_main([str(sweep), *REPS])
    assert {p.name for p in written} >= set(figures)
    assert_kept(planted, sweep / "report", FIGURE_MAGIC)


# ---------------------------------------------------------------- evaluate

EVALUATE = ["--episodes", "1", "--worlds", "1", "--no-references"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny baseline run (an iteration of two short episodes), its checkpoint written."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    train(compose_config(*TINY, "total_env_steps=200", "env.max_cycles=25"), run_dir)
    return run_dir


def copy_run(trained: Path, to: Path) -> Path:
    return Path(shutil.copytree(trained, to, symlinks=True))


def test_evaluate_leaves_out_a_run_whose_checkpoint_is_truncated_and_plays_the_others(
    trained, tmp_path, capsys
):
    sweep = tmp_path / "sweep"
    copy_run(trained, sweep / "good")
    bad = copy_run(trained, sweep / "bad")
    checkpoint = RunDir(bad).checkpoint
    checkpoint.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])
    out = tmp_path / "evaluation"
    evaluate_main([str(sweep), *EVALUATE, "--out", str(out)])
    err = capsys.readouterr().err
    assert f"warning: {bad}: unreadable: {checkpoint} cannot be read as a checkpoint" in err, err
    played = (out / "crossplay.csv").read_text()
    assert "(good)" in played and "(bad)" not in played  # the two runs' names, told apart by folder


def test_evaluates_figure_and_gif_leave_a_hard_linked_file_as_it_was(trained, tmp_path):
    run_dir = copy_run(trained, tmp_path / "run")
    out = run_dir / "evaluation"  # evaluate's default, in the run dir
    planted = plant_hard_links(out, ["crossplay.png", "episode.gif"], tmp_path / "victims")
    written = evaluate_main([str(run_dir), *EVALUATE, "--gif", str(run_dir)])
    assert {out / "crossplay.png", out / "episode.gif"} <= set(written)
    assert_kept(planted, out, FIGURE_MAGIC)


def test_evaluate_on_a_folder_it_cannot_write_stops_before_any_game(trained, tmp_path, monkeypatch):
    import marl_sp.evaluate

    def play(*args, **kwargs):
        raise AssertionError("a game was played before the output folder was checked")

    monkeypatch.setattr(marl_sp.evaluate, "play", play)
    (tmp_path / "a_file").write_text("")
    out = tmp_path / "a_file" / "evaluation"  # what no one, root included, can make
    with pytest.raises(SystemExit) as stop:
        evaluate_main([str(trained), *EVALUATE, "--out", str(out)])
    message = str(stop.value.code)
    assert "\n" not in message and f"cannot write in the output folder {out}" in message


def test_report_on_a_folder_it_cannot_write_stops_with_one_line_naming_it(tmp_path):
    sweep = tmp_path / "sweep"
    write_job(sweep / "seed=0", "naive", 0)
    (tmp_path / "a_file").write_text("")
    out = tmp_path / "a_file" / "report"
    with pytest.raises(SystemExit) as stop:
        report_main([str(sweep), *REPS, "--out", str(out)])
    message = str(stop.value.code)
    assert "\n" not in message and f"cannot write in the output folder {out}" in message
