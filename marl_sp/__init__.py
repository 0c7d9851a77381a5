"""marl_sp: self-play with parameter sharing for n-player mixed games, on TorchRL."""

from pathlib import Path

__version__ = "0.1.0"

#: The Hydra config tree (``conf/`` beside the package), as an absolute path so that the apps find it
#: however they are started: ``python -m marl_sp.train`` or the ``marl-sp-train`` console script.
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
