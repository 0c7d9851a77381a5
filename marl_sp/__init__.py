"""marl_sp: self-play with parameter sharing for n-player mixed games, on TorchRL."""

__version__ = "0.1.0"
