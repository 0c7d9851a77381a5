"""Shared-parameter actor and critic networks for a group of agents.

A network here takes a group's observations ``[..., n_agents, H, W, C]`` and applies the same weights to
every agent: parameter sharing by construction (the paper's one policy per team). The critic is ``local``
(each agent's value from its own observation) or ``centralised`` within the group (MAPPO: each agent's
value also sees the whole group's observations, or the env's global state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

CRITICS = ("local", "centralised")
CONTEXTS = ("observations", "state")
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def _activation(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(f"model.activation={name!r}: must be one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def _init_linear(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class _FlattenObs(nn.Module):
    """Flattens the trailing observation dims of ``[..., n_agents, *obs_shape]``."""

    def __init__(self, obs_ndim: int) -> None:
        super().__init__()
        self.obs_ndim = obs_ndim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.flatten(-self.obs_ndim)


class _ConvObs(nn.Module):
    """A small conv net over ``[..., H, W, C]`` image observations (MAgent2's layout), flattened.

    Each layer pads by ``kernel // 2``, so a stride of 1 keeps the view's size and a stride of 2 halves it
    (rounding up: 10x10 -> 5x5 -> 3x3; never below 1x1).
    """

    def __init__(
        self, obs_shape: tuple[int, ...], channels: tuple[int, ...], kernel: int, stride: int, act
    ) -> None:
        super().__init__()
        height, width, in_channels = obs_shape
        layers: list[nn.Module] = []
        for out_channels in channels:
            layers += [nn.Conv2d(in_channels, out_channels, kernel, stride, padding=kernel // 2), act()]
            in_channels = out_channels
            height, width = ((size + 2 * (kernel // 2) - kernel) // stride + 1 for size in (height, width))
        self.net = nn.Sequential(*layers, nn.Flatten(-3))
        self.out_features = in_channels * height * width

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).permute(0, 3, 1, 2)  # HWC -> CHW
        return self.net(x).reshape(*lead, self.out_features)


class SharedActor(nn.Module):
    """Observation -> action logits, the same weights for every agent of the group."""

    def __init__(
        self, encoder: nn.Module, features: int, hidden: tuple[int, ...], n_actions: int, act
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = [encoder]
        for width in hidden:
            layers += [_init_linear(nn.Linear(features, width), math.sqrt(2)), act()]
            features = width
        # near-uniform initial policy: small logits, as RLlib and CleanRL initialise them
        layers.append(_init_linear(nn.Linear(features, n_actions), 0.01))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class SharedCritic(nn.Module):
    """Observation (and, centralised, the group's context) -> one value per agent.

    The centralised critic sees, besides its own observation, a context shared by the whole group: the
    concatenated encodings of all its agents' observations, or the global state. It is added to the
    first hidden layer, which equals a linear layer over ``[own, context]`` but computes the context's
    share once per env step instead of once per agent.
    """

    def __init__(
        self,
        encoder: nn.Module,
        features: int,
        hidden: tuple[int, ...],
        act,
        *,
        n_agents: int,
        centralised: bool,
        context: str = "observations",
        state_shape: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        if context not in CONTEXTS:
            raise ValueError(f"Unknown critic context {context!r}; choices: {list(CONTEXTS)}")
        if centralised and context == "state" and not state_shape:
            raise ValueError(
                "critic context 'state' needs an env with a global state (env.return_state=true)"
            )
        self.encoder, self.centralised, self.context = encoder, centralised, context
        self.first = _init_linear(nn.Linear(features, hidden[0]), math.sqrt(2))
        if centralised:
            joint = n_agents * features if context == "observations" else math.prod(state_shape)
            self.joint = _init_linear(nn.Linear(joint, hidden[0]), math.sqrt(2))
        layers: list[nn.Module] = [act()]
        for width_in, width in zip(hidden, hidden[1:], strict=False):
            layers += [_init_linear(nn.Linear(width_in, width), math.sqrt(2)), act()]
        layers.append(_init_linear(nn.Linear(hidden[-1], 1), 1.0))
        self.rest = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        features = self.encoder(obs)  # [..., n_agents, F]
        hidden = self.first(features)
        if self.centralised:
            if self.context == "observations":
                joint = features.flatten(-2)
            else:
                joint = state.reshape(*features.shape[:-2], -1)
            hidden = hidden + self.joint(joint).unsqueeze(-2)
        return self.rest(hidden)


@dataclass
class ModelFactory:
    """Builds a group's actor and critic networks; subclasses choose the observation encoder."""

    hidden: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "tanh"
    critic: str = "local"
    critic_context: str = "observations"

    def __post_init__(self) -> None:
        if self.critic not in CRITICS:
            raise ValueError(f"model.critic={self.critic!r}: must be one of {list(CRITICS)}")
        if self.critic_context not in CONTEXTS:
            raise ValueError(f"model.critic_context={self.critic_context!r}: must be one of {list(CONTEXTS)}")
        _activation(self.activation)
        if not self.hidden or any(int(w) < 1 for w in self.hidden):
            raise ValueError(f"model.hidden={self.hidden}: must list positive layer widths")

    @property
    def uses_state(self) -> bool:
        return self.critic == "centralised" and self.critic_context == "state"

    def encoder(self, obs_shape: tuple[int, ...]) -> tuple[nn.Module, int]:
        raise NotImplementedError

    def actor(self, obs_shape: tuple[int, ...], n_actions: int) -> SharedActor:
        encoder, features = self.encoder(obs_shape)
        return SharedActor(encoder, features, tuple(self.hidden), n_actions, _activation(self.activation))

    def value(
        self, obs_shape: tuple[int, ...], n_agents: int, state_shape: tuple[int, ...] | None = None
    ) -> SharedCritic:
        encoder, features = self.encoder(obs_shape)
        return SharedCritic(
            encoder,
            features,
            tuple(self.hidden),
            _activation(self.activation),
            n_agents=n_agents,
            centralised=self.critic == "centralised",
            context=self.critic_context,
            state_shape=state_shape,
        )


@dataclass
class MLP(ModelFactory):
    """Flattened observations through ``hidden`` fully connected layers (the paper's 2x256 tanh)."""

    def encoder(self, obs_shape: tuple[int, ...]) -> tuple[nn.Module, int]:
        # The first hidden layer consumes the flat observation directly.
        return _FlattenObs(len(obs_shape)), math.prod(obs_shape)


@dataclass
class CNN(ModelFactory):
    """A conv stack over the (H, W, C) view, then ``hidden`` fully connected layers.

    The defaults are strided in the spirit of RLlib's filters for small views: 16 then 32 channels with
    stride 2, so a 10x10 view leaves 3x3x32 = 288 features; 3x3 kernels rather than RLlib's 5x5, which
    cost half as much again on a CPU (measured). ``stride: 1`` keeps the view's size through every layer
    (``model=cnn_padded``: 3,200 features, about ten times the cost).
    """

    hidden: list[int] = field(default_factory=lambda: [256])
    channels: list[int] = field(default_factory=lambda: [16, 32])
    kernel: int = 3
    stride: int = 2
    activation: str = "relu"

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("kernel", "stride"):
            if not isinstance(getattr(self, key), int) or getattr(self, key) < 1:
                raise ValueError(f"model.{key}={getattr(self, key)!r}: must be a positive integer")
        if not self.channels or any(int(c) < 1 for c in self.channels):
            raise ValueError(f"model.channels={self.channels}: must list positive channel counts")

    def encoder(self, obs_shape: tuple[int, ...]) -> tuple[nn.Module, int]:
        if len(obs_shape) != 3:
            raise ValueError(f"model=cnn needs (H, W, C) observations, got shape {tuple(obs_shape)}")
        act = _activation(self.activation)
        conv = _ConvObs(tuple(obs_shape), tuple(self.channels), self.kernel, self.stride, act)
        return conv, conv.out_features
