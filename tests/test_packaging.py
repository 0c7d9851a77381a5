"""marl_sp as a built wheel: it carries every module, the config tree and the license, and finds its configs.

``make wheel-test`` goes further: it installs the wheel in a throw-away venv and trains from outside the
checkout.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from marl_sp import find_conf_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory) -> set[str]:
    """The file names in a wheel built offline from a copy of the sources (so no build/ in the checkout)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__")
    for name in ("marl_sp", "conf"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    command = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    result = subprocess.run(
        [*command, "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]
    (wheel,) = (tmp / "dist").glob("marl_sp-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        return set(archive.namelist())


def test_wheel_holds_every_module_every_config_and_the_license(wheel_names):
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "marl_sp").rglob("*.py")}
    configs = {f"marl_sp/{p.relative_to(ROOT).as_posix()}" for p in (ROOT / "conf").rglob("*.yaml")}
    assert "marl_sp/conf/hydra/launcher/slurm.yaml" in configs
    assert modules - wheel_names == set(), "a subpackage missing from pyproject's [tool.setuptools] packages"
    assert configs - wheel_names == set()
    assert "marl_sp-0.1.0.dist-info/licenses/LICENSE" in wheel_names


def test_license_is_the_mit_license_pyproject_names():
    assert 'license = "MIT"' in (ROOT / "pyproject.toml").read_text()
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the marl_sp authors" in text


def test_conf_dir_is_the_packaged_tree_in_an_install_and_the_top_level_one_in_a_checkout(tmp_path):
    site = tmp_path / "site-packages"
    for tree in (site / "marl_sp" / "conf", site / "conf"):  # site-packages/conf: another distribution's
        tree.mkdir(parents=True)
        (tree / "config.yaml").write_text("seed: 0\n")
    assert find_conf_dir(site / "marl_sp") == site / "marl_sp" / "conf"

    checkout = tmp_path / "checkout"
    (checkout / "marl_sp").mkdir(parents=True)
    (checkout / "conf").mkdir()
    assert find_conf_dir(checkout / "marl_sp") == checkout / "conf"
    assert find_conf_dir(ROOT / "marl_sp") == ROOT / "conf"
