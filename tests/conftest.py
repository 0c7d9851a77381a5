"""Shared fixtures: composing the project's Hydra config in-process."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir

from marl_sp import CONF_DIR

# The tests' training setup is the project's own smoke preset (conf/experiment/smoke.yaml: map 20 with 5
# predators and 10 prey, 4 worlds of 50 steps per iteration, tiny networks, 1,000 env steps), so a user's
# `experiment=smoke` and the tests run the same thing.
TINY = ["experiment=smoke"]


@pytest.fixture
def make_cfg():
    def _make(*overrides: str):
        with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
            return compose(config_name="config", overrides=list(overrides))

    return _make
