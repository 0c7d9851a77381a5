"""The networks: one set of weights for every agent of a group, and the CNNs' sizes."""

from __future__ import annotations

import csv

import pytest
import torch
from conftest import TINY

from marl_sp.models import CNN, MLP
from marl_sp.train import train


@pytest.mark.parametrize(
    ("model", "features"),
    [(CNN(), 3 * 3 * 32), (CNN(channels=[32, 32], kernel=3, stride=1), 10 * 10 * 32), (MLP(), 500)],
    ids=["cnn", "cnn_padded", "mlp"],
)
def test_each_agent_gets_the_same_network_and_the_strided_cnn_is_small(model, features):
    torch.manual_seed(0)
    actor = model.actor((10, 10, 5), 13)
    assert actor.net[0](torch.zeros(1, 10, 10, 5)).shape[-1] == features
    obs = torch.rand(4, 25, 10, 10, 5)  # [worlds, agents, H, W, C]
    logits = actor(obs)
    assert logits.shape == (4, 25, 13)
    # parameter sharing: an agent's logits depend on its own view only, through the same weights
    torch.testing.assert_close(actor(obs[:, 7:8]), logits[:, 7:8])
    critic = model.value((10, 10, 5), n_agents=25)
    assert critic(obs).shape == (4, 25, 1)


def test_bad_cnn_settings_are_refused_naming_the_value():
    with pytest.raises(ValueError, match=r"model\.stride=0: must be a positive integer"):
        CNN(stride=0)
    with pytest.raises(ValueError, match="model=cnn needs \\(H, W, C\\) observations, got shape \\(18,\\)"):
        CNN().actor((18,), 5)


@pytest.mark.parametrize("model", ["cnn", pytest.param("cnn_padded", marks=pytest.mark.slow)])
def test_both_cnns_train(make_cfg, tmp_path, model):
    train(make_cfg(*TINY, f"model={model}", "total_env_steps=200"), tmp_path)
    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and all(
        float(r["predator/loss_critic"]) == float(r["predator/loss_critic"]) for r in rows
    )
