"""Shared fixtures: composing the project's Hydra config in-process (its schemas registered)."""

from __future__ import annotations

import pytest

from marl_sp.schemas import compose, register

register()  # for the tests that compose with Hydra's own API

# The tests' training setup is the project's own smoke preset (conf/experiment/smoke.yaml: map 20 with 5
# predators and 10 prey, 4 worlds of 50 steps per iteration, tiny networks, 1,000 env steps), so a user's
# `experiment=smoke` and the tests run the same thing.
TINY = ["experiment=smoke"]


@pytest.fixture
def make_cfg():
    def _make(*overrides: str):
        return compose("config", list(overrides))  # a refused setting: a ValueError naming the key

    return _make
