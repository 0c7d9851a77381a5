"""marl_sp: self-play with parameter sharing for n-player mixed games, on TorchRL."""

from pathlib import Path

__version__ = "0.1.0"


def find_conf_dir(package_dir: Path) -> Path:
    """The Hydra config tree for the package at ``package_dir``: ``conf/`` inside it where a wheel put it
    (pyproject.toml maps the checkout's ``conf/`` there), else ``conf/`` beside it in the checkout (an
    editable install or ``python -m`` from the repository). Inside first: an installed package's parent is
    site-packages, whose ``conf/`` would be some other distribution's."""
    packaged = package_dir / "conf"
    return packaged if (packaged / "config.yaml").is_file() else package_dir.parent / "conf"


#: The Hydra config tree as an absolute path, so that the apps find it however they are started:
#: ``python -m marl_sp.train`` or the ``marl-sp-train`` console script, from a checkout or a wheel.
CONF_DIR = str(find_conf_dir(Path(__file__).resolve().parent))
