"""A run dir received from someone else is data (issue 20): opening it with ``evaluate``, ``report`` or
``train resume=`` runs none of its code, builds only the project's own classes, and writes or deletes
nothing outside it, whatever links it holds; its text cannot break the Markdown it enters.

``trained`` trains one tiny self-play run per module; ``received`` hands each test a copy of it to plant a
trap in, as a stranger would; ``edit_stored_config`` changes the configuration it stores.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from conftest import TINY
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from marl_sp import CONF_DIR
from marl_sp.envs.pettingzoo import make_parallel_env, resolve_module
from marl_sp.evaluate import main as evaluate_main
from marl_sp.report import main as report_main
from marl_sp.run import LinkLeavesRunDir
from marl_sp.train import train

TRAIN = [*TINY, "total_env_steps=200", "env.max_cycles=25", "selfplay=naive"]  # 1 iteration, 2 episodes
MORE = "total_env_steps=400"
EVALUATE = ["--episodes", "1", "--worlds", "1", "--no-references"]


def config(*overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    train(config(*TRAIN), run_dir)
    return run_dir


@pytest.fixture
def received(trained: Path, tmp_path: Path) -> Path:
    """A copy of the trained run dir, under ``outputs/`` of a project folder (``tmp_path/project``)."""
    return Path(shutil.copytree(trained, tmp_path / "project" / "outputs" / "day" / "run", symlinks=True))


def edit_stored_config(run_dir: Path, edit: Callable[[dict], None]) -> None:
    """Change the configuration a run dir stores, in its checkpoint and its run.json alike."""
    checkpoint = run_dir / "checkpoints" / "last.pt"
    saved = torch.load(checkpoint, weights_only=True)
    edit(saved["config"])
    torch.save(saved, checkpoint)
    status = json.loads((run_dir / "run.json").read_text())
    edit(status["config"])
    (run_dir / "run.json").write_text(json.dumps(status))


def resume(run_dir: Path) -> None:
    train(config(*TINY, MORE), run_dir, resume_overrides=[MORE])


def plant_module(path: Path, witness: Path) -> None:
    """A Python module that, imported, leaves ``witness`` behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"open({str(witness)!r}, 'w').close()\n")


def leaving(path: Path) -> str:
    """The error of a write or delete at ``path`` (or below it) through a link leaving its run dir."""
    return rf"^{re.escape(str(path))}\S* leads through a link leaving the run dir"


def precious(path: Path) -> Path:
    """A file outside the run dir that nothing should touch."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("precious\n")
    return path


# ---------------------------------------------------------------- 1. no code from the run dir


@pytest.mark.parametrize("opening", ["evaluate", "resume"])
def test_a_stored_env_module_in_the_run_dir_is_never_imported(received, tmp_path, monkeypatch, opening):
    witness = tmp_path / "executed"
    plant_module(received / "payload.py", witness)

    def pettingzoo_payload(cfg: dict) -> None:
        cfg["env"].update(backend="pettingzoo", name="outputs.day.run.payload", stagger=False)
        for key in ("map_size", "minimap_mode", "extra_features", "tag_penalty"):  # MAgent2's, refused first
            cfg["env"].pop(key, None)

    edit_stored_config(received, pettingzoo_payload)
    monkeypatch.chdir(tmp_path / "project")
    monkeypatch.syspath_prepend(str(tmp_path / "project"))  # as `python -m` puts the working directory
    with pytest.raises(ValueError, match=r"Unknown env 'outputs\.day\.run\.payload'.*installed package"):
        evaluate_main([str(received), *EVALUATE]) if opening == "evaluate" else resume(received)
    assert not witness.exists()


def test_an_env_package_shadowed_by_a_folder_of_the_working_directory_is_not_imported(tmp_path, monkeypatch):
    witness = tmp_path / "executed"
    plant_module(tmp_path / "mpe2" / "__init__.py", witness)  # e.g. in a run dir one works in
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in [m for m in sys.modules if m == "mpe2" or m.startswith("mpe2.")]:
        monkeypatch.delitem(sys.modules, name)  # as in a fresh process
    with pytest.raises(ValueError, match=r"'mpe2' would be imported from .*mpe2.*not from site-packages"):
        make_parallel_env("simple_tag")
    assert not witness.exists()


def test_a_module_path_in_an_installed_env_package_still_works():
    module_path = resolve_module("simple_tag")  # e.g. mpe2.simple_tag_v3
    env = make_parallel_env(module_path, max_cycles=5)
    assert type(env.unwrapped).__module__.startswith(module_path.split(".")[0])
    env.close()


# ---------------------------------------------------------------- 2. only the listed classes


def file_io(victim: Path) -> dict:
    return {"_target_": "marl_sp.run.io.FileIO", "_args_": [str(victim), "w"]}


@pytest.mark.parametrize("opening, group", [("resume", "algo"), ("evaluate", "model")])
def test_a_stored_target_reachable_under_marl_sp_builds_nothing(received, tmp_path, opening, group):
    victim = precious(tmp_path / "victim")
    edit_stored_config(received, lambda cfg: cfg[group].update(_args_=[file_io(victim)]))
    key = rf"{group}\._args_\[0\]\._target_='marl_sp\.run\.io\.FileIO'"
    with pytest.raises(ValueError, match=key + r".*'marl_sp\.selfplay\.FIFOGate'"):
        evaluate_main([str(received), *EVALUATE]) if opening == "evaluate" else resume(received)
    assert victim.read_text() == "precious\n"


@pytest.mark.parametrize(
    "target",
    [
        "marl_sp.report.matplotlib.logging.FileHandler",
        "marl_sp.envs.magent.ctypes.CDLL",
        "marl_sp.selfplay.gates.FIFOGate",  # the project's own, but not as conf/ names it
        "marl_sp.run.RunDir",  # the project's own class, not one a config builds
    ],
)
def test_only_the_listed_targets_may_be_built(target):
    from marl_sp.building import check_targets

    with pytest.raises(ValueError, match=rf"logger\._target_='{re.escape(target)}'.*TARGETS"):
        check_targets({"logger": {"_target_": target}})


def test_the_targets_list_holds_the_conf_trees_and_only_the_projects_own():
    from hydra.utils import get_object

    from marl_sp.building import TARGETS, check_targets
    from marl_sp.envs import make_env

    for yaml in Path(CONF_DIR).rglob("*.yaml"):
        node = OmegaConf.to_container(OmegaConf.load(yaml))
        node.pop("hydra", None)  # Hydra's own settings (its callbacks): Hydra builds them; no run stores them
        check_targets(node)
    for target in TARGETS:
        built = get_object(target)
        assert built.__module__.startswith("marl_sp.") and (isinstance(built, type) or built is make_env)


# ---------------------------------------------------------------- 3. outputs, and the Markdown they hold


@pytest.mark.parametrize("link", ["report", "report/summary.md"])
def test_report_writes_no_output_through_a_planted_link(received, tmp_path, link):
    victim = precious(tmp_path / "home" / "summary.md")  # as a shell start-up file
    edit_stored_config(received, lambda cfg: cfg["algo"].update(name="x\necho owned"))
    (received / link).parent.mkdir(parents=True, exist_ok=True)
    os.symlink(victim if link.endswith(".md") else victim.parent, received / link)
    with pytest.raises(LinkLeavesRunDir, match=leaving(received / link)):
        report_main([str(received), "--reps", "20"])
    assert os.listdir(victim.parent) == ["summary.md"] and victim.read_text() == "precious\n"


@pytest.mark.parametrize("link", ["evaluation", "evaluation/crossplay.md"])
def test_evaluate_writes_no_output_through_a_planted_link(received, tmp_path, link):
    victim = precious(tmp_path / "home" / "crossplay.md")
    (received / link).parent.mkdir(parents=True, exist_ok=True)
    os.symlink(victim if link.endswith(".md") else victim.parent, received / link)
    with pytest.raises(LinkLeavesRunDir, match=leaving(received / link)):
        evaluate_main([str(received), *EVALUATE])
    assert os.listdir(victim.parent) == ["crossplay.md"] and victim.read_text() == "precious\n"


HOSTILE = "evil | cell\n# heading <script>x</script> [link](javascript:x)"


def assert_escaped(markdown: str) -> None:
    """The hostile text starts no line, ends no cell and opens no tag or link."""
    assert not any(line.startswith(("# heading", "<script")) for line in markdown.splitlines())
    assert "evil \\| cell # heading \\<script\\>x\\</script\\> \\[link\\](javascript:x)" in markdown


def test_config_text_is_escaped_in_summary_md(received, tmp_path):
    edit_stored_config(received, lambda cfg: cfg["selfplay"].update(name=HOSTILE))
    edit_stored_config(received, lambda cfg: cfg["algo"].update(name=HOSTILE))
    report_main([str(received), "--out", str(tmp_path / "out"), "--reps", "20"])
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert_escaped(summary)
    header = next(line for line in summary.splitlines() if line.startswith("| label"))
    row = next(line for line in summary.splitlines() if line.startswith("| evil"))
    assert row.replace("\\|", "").count("|") == header.count("|"), "the label stays in its cell"


@pytest.mark.filterwarnings("ignore:Tight layout not applied")  # the long hostile name
def test_config_text_is_escaped_in_crossplay_md(received, tmp_path):
    edit_stored_config(received, lambda cfg: cfg["selfplay"].update(name=HOSTILE))
    evaluate_main([str(received), *EVALUATE, "--out", str(tmp_path / "out")])
    assert_escaped((tmp_path / "out" / "crossplay.md").read_text())


# ---------------------------------------------------------------- 4. the run dir's own parts


def link_menagerie(run_dir: Path, elsewhere: Path) -> Path:
    """``menagerie/predator`` as a link to another run's snapshots (one more than this run knows of)."""
    shutil.copytree(run_dir / "menagerie" / "predator", elsewhere)
    shutil.copytree(next(elsewhere.glob("snapshot_*")), elsewhere / "snapshot_000099")
    shutil.rmtree(run_dir / "menagerie" / "predator")
    os.symlink(elsewhere, run_dir / "menagerie" / "predator")
    return run_dir / "menagerie" / "predator"


def link_checkpoints(run_dir: Path, elsewhere: Path) -> Path:
    """``checkpoints/`` as a link to an outside folder holding a ``last.pt``."""
    shutil.move(run_dir / "checkpoints", elsewhere)
    os.symlink(elsewhere, run_dir / "checkpoints")
    return run_dir / "checkpoints"


def link_menagerie_log(run_dir: Path, elsewhere: Path) -> Path:
    """``menagerie.jsonl`` as a dangling link to a file outside."""
    (run_dir / "menagerie.jsonl").unlink()
    os.symlink(elsewhere, run_dir / "menagerie.jsonl")
    return run_dir / "menagerie.jsonl"


def contents(path: Path) -> dict[str, bytes]:
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(p): p.read_bytes() for p in files}


@pytest.mark.parametrize("plant", [link_menagerie, link_checkpoints, link_menagerie_log])
def test_resume_writes_and_deletes_nothing_through_a_linked_part(received, tmp_path, plant):
    elsewhere = tmp_path / "elsewhere"
    link = plant(received, elsewhere)
    before = contents(elsewhere) if elsewhere.exists() else None
    with pytest.raises(LinkLeavesRunDir, match=leaving(link)):
        resume(received)
    assert (contents(elsewhere) if elsewhere.exists() else None) == before


def test_the_wandb_folder_cannot_be_a_link_out_of_the_run_dir(tmp_path):
    from marl_sp.loggers import WandbLogger

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    os.symlink(tmp_path, run_dir / "wandb")
    with pytest.raises(LinkLeavesRunDir, match=leaving(run_dir / "wandb")):
        WandbLogger(run_dir, {}, mode="disabled")
    assert sorted(os.listdir(tmp_path)) == ["run"]
