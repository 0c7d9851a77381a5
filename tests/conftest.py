"""Shared fixtures: composing the project's Hydra config in-process."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

CONF = str(Path(__file__).resolve().parents[1] / "conf")

# A tiny, fast training setup: map 20 (5 predators, 10 prey), 4 worlds of 50 steps per iteration.
TINY = [
    "env.map_size=20",
    "env.max_cycles=100",
    "algo.frames_per_batch=200",
    "algo.rollout_fragment=50",
    "algo.minibatch_size=512",
    "algo.num_epochs=2",
    "model.hidden=[64,64]",
    "total_env_steps=1000",
    "checkpoint_every=2",
    "progress=false",
]


@pytest.fixture
def make_cfg():
    def _make(*overrides: str):
        with initialize_config_dir(config_dir=CONF, version_base=None):
            return compose(config_name="config", overrides=list(overrides))

    return _make
