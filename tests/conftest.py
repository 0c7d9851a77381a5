"""Shared fixtures: composing the project's Hydra config in-process (its schemas registered)."""

from __future__ import annotations

import os

import pytest
import torch
from omegaconf import DictConfig

from marl_sp.schemas import compose, register

register()  # for the tests that compose with Hydra's own API

# The tests' training setup is the project's own smoke preset (conf/experiment/smoke.yaml: map 20 with 5
# predators and 10 prey, 4 worlds of 50 steps per iteration, tiny networks, 1,000 env steps), so a user's
# `experiment=smoke` and the tests run the same thing.
TINY = ["experiment=smoke"]

# Under pytest-xdist (`make test` runs `-n 2`) each worker takes its share of torch's threads: two workers
# of two threads each on two cores would oversubscribe them.
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    torch.set_num_threads(max(1, torch.get_num_threads() // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))


def compose_config(*overrides: str) -> DictConfig:
    """The project's config with ``overrides``, as the command line composes it (a refused setting: a
    ``ValueError`` naming the key)."""
    return compose("config", list(overrides))


@pytest.fixture
def make_cfg():
    return compose_config
