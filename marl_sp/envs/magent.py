"""A native, batched TorchRL environment over MAgent2 worlds.

TorchRL's stock PettingZoo wrapper walks every agent in Python on every step (and rebuilds a spec for
each), which costs two orders of magnitude of the engine's speed. This env drives ``num_envs`` MAgent2
worlds in one process through the engine's per-group arrays instead, with the same grouped layout and,
for the same seed and actions, the same data as ``PettingZooWrapper(..., done_on_any=False)``.

With ``stagger=True`` the worlds are desynchronised: after a reset of all worlds at once, world ``i``'s
first episode starts at step ``i * max_cycles // num_envs`` (a shortened episode, truncated at the time
limit like any other), so that a batch holds every phase of the episode instead of one fixed window of it.
The root key ``episode_step`` (the observation's index within its episode) lets the statistics leave those
shortened episodes out.
"""

from __future__ import annotations

import ctypes
import importlib
import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from magent2.c_lib import _LIB
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from marl_sp.building import check_bounds, check_value

#: Every MAgent2 environment, by the name users give it, with its PettingZoo module.
MAGENT_ENVS: dict[str, str] = {
    "adversarial_pursuit": "magent2.environments.adversarial_pursuit_v4",
    "battle": "magent2.environments.battle_v4",
    "battlefield": "magent2.environments.battlefield_v5",
    "combined_arms": "magent2.environments.combined_arms_v6",
    "gather": "magent2.environments.gather_v5",
    "tiger_deer": "magent2.environments.tiger_deer_v4",
}

#: The smallest ``map_size`` each env's agents fit on (measured on MAgent2 0.3: smaller maps fail in the
#: engine with an assertion or an IndexError). gather has a fixed map.
MIN_MAP_SIZE: dict[str, int] = {
    "adversarial_pursuit": 9,
    "battle": 12,
    "battlefield": 46,
    "combined_arms": 16,
    "tiger_deer": 10,
}

#: The largest ``map_size`` of every env (measured on MAgent2 0.3): at 513 tiger_deer's and at 515
#: adversarial_pursuit's first reset corrupts the engine's heap, and 1,000,000 overflows its map's size
#: (each aborts the process); 400 ran every env (there adversarial_pursuit has 6,000 agents a world).
MAX_MAP_SIZE = 400

#: MAgent2 envs in which no agent ever dies, so no ``mask`` is needed.
IMMORTAL_ENVS = frozenset({"adversarial_pursuit"})


def magent_module(name: str):
    """The PettingZoo module of a MAgent2 env, with a clear error for unknown names."""
    if name not in MAGENT_ENVS:
        raise ValueError(f"Unknown MAgent2 env {name!r}; choices: {sorted(MAGENT_ENVS)}")
    return importlib.import_module(MAGENT_ENVS[name])


def magent_kwargs(name: str) -> set[str]:
    """The keyword arguments a MAgent2 env's ``parallel_env`` accepts (its reward args included)."""
    module = magent_module(name)
    params = inspect.signature(module.parallel_env).parameters
    accepted = {p for p, v in params.items() if v.kind is not inspect.Parameter.VAR_KEYWORD}
    # The ``**reward_args`` of parallel_env end up as get_config's keywords.
    get_config = importlib.import_module(module.parallel_env.__module__).get_config
    config_params = set(inspect.signature(get_config).parameters)
    accepted |= config_params - {"map_size", "size", "minimap_mode", "seed"}
    return accepted - {"render_mode"}


def magent_defaults(name: str) -> dict[str, Any]:
    """The default of each keyword a MAgent2 env takes (its reward args included): what type it wants."""
    module = magent_module(name)
    get_config = importlib.import_module(module.parallel_env.__module__).get_config
    reward_args = getattr(importlib.import_module(module.parallel_env.__module__), "default_reward_args", {})
    defaults = {k: float(v) for k, v in reward_args.items()}  # gather's dead_penalty=-1 is a number too
    for function in (get_config, module.parallel_env):
        for key, p in inspect.signature(function).parameters.items():
            if p.default is not inspect.Parameter.empty:
                defaults[key] = p.default
    return {k: v for k, v in defaults.items() if k in magent_kwargs(name)}


def check_magent_config(env: Mapping[str, Any]) -> None:
    """A MAgent2 env's keywords on the native backend: each of the type of its default, and ``map_size`` at
    least the smallest map the env's agents fit on and at most ``MAX_MAP_SIZE``."""
    name = env["name"]
    defaults = magent_defaults(name)
    for key, value in env.items():
        default = defaults.get(key)
        if default is not None:
            check_value(f"env.{key}", value, type(default))
    if env.get("map_size") is not None and name in MIN_MAP_SIZE:
        smallest = MIN_MAP_SIZE[name]
        check_bounds(
            "env.map_size",
            env["map_size"],
            smallest,
            MAX_MAP_SIZE,
            f"the smallest map {name}'s agents fit on",
            "the largest map the engine runs",
        )


def make_magent_parallel_env(name: str, **env_kwargs: Any):
    """Build a MAgent2 PettingZoo parallel env, checking its keywords first."""
    accepted = magent_kwargs(name)
    unknown = sorted(set(env_kwargs) - accepted)
    if unknown:
        raise ValueError(f"MAgent2 env {name!r} takes no keyword(s) {unknown}; choices: {sorted(accepted)}")
    return _count_teams_after_reset(magent_module(name).parallel_env(**env_kwargs))


def _count_teams_after_reset(world):
    """Fix MAgent2 0.3's ``reset``, which counts the teams before placing agents on the map.

    Its ``team_sizes`` are then all 0 on the first step after every reset, and ``step`` hands the engine
    empty action arrays: that step's actions are silently dropped (the engine replays stale ones).
    """
    reset = world.reset

    def counted_reset(*args, **kwargs):
        out = reset(*args, **kwargs)
        world.team_sizes = [world.env.get_num(handle) for handle in world.handles]
        return out

    world.reset = counted_reset
    return world


@dataclass(frozen=True)
class _Group:
    """One team of a MAgent2 world: its engine handle and where its agents sit in ``possible_agents``."""

    name: str
    handle: Any
    offset: int
    n_agents: int
    n_actions: int
    obs_shape: tuple[int, ...]
    obs_low: np.ndarray
    obs_high: np.ndarray


class _GroupIO:
    """One group of one world read straight from the engine into buffers allocated once.

    MAgent2's getters allocate arrays and build ctypes pointers on every call; at 75 agents and thousands
    of steps per second that overhead is most of the step, so the pointers are made once here.
    """

    def __init__(self, engine, group: _Group) -> None:
        self.game, self.handle = engine.game, group.handle
        n = group.n_agents
        self.ids = np.empty(n, dtype=np.int32)
        self.alive = np.empty(n, dtype=bool)
        self.reward = np.empty(n, dtype=np.float32)
        self.view = np.empty((n, *engine.view_space[group.handle.value]), dtype=np.float32)
        self.features = np.empty((n, *engine.feature_space[group.handle.value]), dtype=np.float32)
        self.actions = np.empty(n, dtype=np.int32)
        self._num = ctypes.c_int32()
        self._actions_ptr = self.actions.ctypes.data_as(ctypes.POINTER(ctypes.c_int32))
        self._ids_ptr = self.ids.ctypes.data_as(ctypes.POINTER(ctypes.c_int32))
        self._alive_ptr = self.alive.ctypes.data_as(ctypes.POINTER(ctypes.c_bool))
        self._reward_ptr = self.reward.ctypes.data_as(ctypes.POINTER(ctypes.c_float))
        self._obs_ptrs = (ctypes.POINTER(ctypes.c_float) * 2)()
        self._obs_ptrs[0] = self.view.ctypes.data_as(ctypes.POINTER(ctypes.c_float))
        self._obs_ptrs[1] = self.features.ctypes.data_as(ctypes.POINTER(ctypes.c_float))

    def act(self, actions: np.ndarray, acting: np.ndarray) -> None:
        """Hand the engine the actions of the agents still in play, in agent order (as PettingZoo does)."""
        n = int(acting.sum())
        self.actions[:n] = actions if n == len(acting) else actions[acting]
        _LIB.env_set_action(self.game, self.handle, self._actions_ptr)

    def read(self, *, rewards: bool) -> int:
        """Fetch the ids, alive flags, views, features (and rewards) of the agents in the engine."""
        _LIB.env_get_info(self.game, self.handle, b"num", ctypes.byref(self._num))
        _LIB.env_get_info(self.game, self.handle, b"id", self._ids_ptr)
        _LIB.env_get_info(self.game, self.handle, b"alive", self._alive_ptr)
        _LIB.env_get_observation(self.game, self.handle, self._obs_ptrs)
        if rewards:
            _LIB.env_get_reward(self.game, self.handle, self._reward_ptr)
        return self._num.value


class MAgentEnv(EnvBase):
    """``num_envs`` MAgent2 worlds as one TorchRL env of batch size ``[num_envs]``.

    Each group (team) is a sub-tensordict of shape ``[num_envs, n_agents]`` holding ``observation``
    (H, W, C float32, as MAgent2 gives it), ``action`` (categorical), ``reward``, ``done``,
    ``terminated`` and ``truncated`` (and ``mask``, True while the agent still acts, where agents can
    die); the root holds the world's ``done``/``terminated``/``truncated`` (a world is done once all its
    agents are) and, with ``return_state``, the global ``state``. Finished worlds are reset one by one
    through the root ``_reset`` entry, as TorchRL collectors do it.
    """

    batch_locked = True

    def __init__(
        self,
        name: str = "adversarial_pursuit",
        *,
        num_envs: int = 1,
        seed: int | None = 0,
        device: str | torch.device = "cpu",
        return_state: bool = False,
        use_mask: bool | None = None,
        stagger: bool = False,
        **env_kwargs: Any,
    ) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        num_envs = int(num_envs)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.name = name
        self.num_envs = num_envs
        self.return_state = return_state
        self.stagger = bool(stagger)
        self.use_mask = (name not in IMMORTAL_ENVS) if use_mask is None else use_mask
        self.worlds = [make_magent_parallel_env(name, **env_kwargs) for _ in range(num_envs)]
        self.groups = self._read_groups(self.worlds[0])
        self.group_map = {
            g.name: self.worlds[0].possible_agents[g.offset : g.offset + g.n_agents] for g in self.groups
        }
        self.max_cycles = self.worlds[0].max_cycles
        self._io = [[_GroupIO(world.env, g) for g in self.groups] for world in self.worlds]
        # Which agents are still in play, per world and group (PettingZoo's ``agents`` list).
        self._acting = [
            {g.name: np.ones(g.n_agents, dtype=bool) for g in self.groups} for _ in range(num_envs)
        ]
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    @staticmethod
    def _read_groups(world) -> list[_Group]:
        groups, offset = [], 0
        for handle, size in zip(world.handles, world.team_sizes, strict=True):
            first = world.possible_agents[offset]
            space = world.observation_space(first)
            groups.append(
                _Group(
                    name=first.rsplit("_", 1)[0],
                    handle=handle,
                    offset=offset,
                    n_agents=int(size),
                    n_actions=int(world.action_space(first).n),
                    obs_shape=tuple(space.shape),
                    obs_low=space.low,
                    obs_high=space.high,
                )
            )
            offset += int(size)
        return groups

    def _make_specs(self) -> None:
        b, dev = self.batch_size, self.device
        observation, action, reward, done = {}, {}, {}, {}
        for g in self.groups:
            shape = (*b, g.n_agents)
            obs = {
                "observation": Bounded(
                    low=torch.as_tensor(np.broadcast_to(g.obs_low, (*shape, *g.obs_shape)).copy()),
                    high=torch.as_tensor(np.broadcast_to(g.obs_high, (*shape, *g.obs_shape)).copy()),
                    shape=(*shape, *g.obs_shape),
                    dtype=torch.float32,
                    device=dev,
                )
            }
            if self.use_mask:
                obs["mask"] = Categorical(n=2, shape=shape, dtype=torch.bool, device=dev)
            observation[g.name] = Composite(obs, shape=shape, device=dev)
            action[g.name] = Composite(
                action=Categorical(n=g.n_actions, shape=shape, dtype=torch.int64, device=dev),
                shape=shape,
                device=dev,
            )
            reward[g.name] = Composite(
                reward=Unbounded(shape=(*shape, 1), dtype=torch.float32, device=dev), shape=shape, device=dev
            )
            done[g.name] = Composite(
                {k: Categorical(n=2, shape=(*shape, 1), dtype=torch.bool, device=dev) for k in _DONE_KEYS},
                shape=shape,
                device=dev,
            )
        if self.return_state:
            state_space = self.worlds[0].state_space
            observation["state"] = Bounded(
                low=torch.as_tensor(np.broadcast_to(state_space.low, (*b, *state_space.shape)).copy()),
                high=torch.as_tensor(np.broadcast_to(state_space.high, (*b, *state_space.shape)).copy()),
                shape=(*b, *state_space.shape),
                dtype=torch.float32,
                device=dev,
            )
        if self.stagger:
            observation["episode_step"] = Unbounded(shape=(*b, 1), dtype=torch.int64, device=dev)
        for k in _DONE_KEYS:
            done[k] = Categorical(n=2, shape=(*b, 1), dtype=torch.bool, device=dev)
        self.observation_spec = Composite(observation, shape=b, device=dev)
        self.action_spec = Composite(action, shape=b, device=dev)
        self.reward_spec = Composite(reward, shape=b, device=dev)
        self.done_spec = Composite(done, shape=b, device=dev)

    # ------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        # Seeds follow TorchRL's SerialEnv chain so a batch of stock wrappers sees the same worlds.
        for i, world in enumerate(self.worlds):
            world.reset(seed=seed)
            self._acting[i] = {g.name: np.ones(g.n_agents, dtype=bool) for g in self.groups}
            if seed is not None and i + 1 < self.num_envs:
                seed = seed_generator(seed)

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        self._set_seed(seed)
        if seed is None:
            return None
        for _ in range(self.num_envs):
            seed = seed_generator(seed)
        return seed

    # ------------------------------------------------------------ helpers
    @staticmethod
    def _observation(world, view: np.ndarray, features: np.ndarray) -> np.ndarray:
        """Observations as MAgent2's PettingZoo env builds them: the view, plus features where asked."""
        if not (world.minimap_mode or world.extra_features):
            return view
        feats = features[:, -2:] if (world.minimap_mode and not world.extra_features) else features
        tiled = np.broadcast_to(feats[:, None, None, :], (*view.shape[:3], feats.shape[-1]))
        return np.concatenate([view, tiled], axis=-1)

    def _state(self, world, fetched: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """The global state exactly as MAgent2's ``state()``, reusing views already fetched this step."""
        state = world.base_state.copy()
        n_teams = len(world.team_sizes)
        for handle in world._all_handles:
            view, features = (
                fetched[handle.value] if handle.value in fetched else world.env.get_observation(handle)
            )
            pos = world.env.get_pos(handle)
            if len(pos) == 0:
                continue
            x, y = pos[:, 0], pos[:, 1]
            state[x, y, 1 + handle.value * 2] = 1
            state[x, y, 2 + handle.value * 2] = view[:, view.shape[1] // 2, view.shape[2] // 2, 2]
            if world.extra_features:
                mm = world._minimap_features
                width = state.shape[2] - (1 + n_teams * 2 + features.shape[1] - mm)
                actions = np.concatenate(
                    [features[:, : -1 - mm], np.zeros((features.shape[0], width))], axis=1
                )
                rewards = features[:, -1 - mm].reshape(-1, 1)
                state[x, y, 1 + n_teams * 2 :] = np.hstack((actions, rewards))
        return state

    def _empty_buffers(self) -> dict[str, dict[str, np.ndarray]]:
        n = self.num_envs
        buffers = {}
        for g in self.groups:
            buffers[g.name] = {
                "observation": np.zeros((n, g.n_agents, *g.obs_shape), dtype=np.float32),
                "reward": np.zeros((n, g.n_agents, 1), dtype=np.float32),
                "terminated": np.zeros((n, g.n_agents, 1), dtype=bool),
                "truncated": np.zeros((n, g.n_agents, 1), dtype=bool),
                "mask": np.zeros((n, g.n_agents), dtype=bool),
            }
        if self.return_state:
            buffers["state"] = np.zeros((n, *self.worlds[0].state_space.shape), dtype=np.float32)
        if self.stagger:
            buffers["episode_step"] = np.zeros((n, 1), dtype=np.int64)
        return buffers

    def _write_world(self, i: int, buffers: dict, *, step_done: bool, after_step: bool) -> None:
        """Fill world ``i``'s slice of the buffers from the engine (after a step or a reset)."""
        world = self.worlds[i]
        truncate = after_step and world.frames >= self.max_cycles
        fetched: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for g, io in zip(self.groups, self._io[i], strict=True):
            buf, acting = buffers[g.name], self._acting[i][g.name]
            n = io.read(rewards=after_step)
            view, features = io.view[:n], io.features[:n]
            fetched[g.handle.value] = (view, features)
            slots = io.ids[:n] - g.offset
            # While nobody has died the engine lists the agents in order: copy a slice, not scatter.
            rows = slice(0, n) if n == g.n_agents and slots[0] == 0 and slots[-1] == n - 1 else slots
            buf["observation"][i, rows] = self._observation(world, view, features)
            if after_step:
                buf["reward"][i, rows, 0] = io.reward[:n]
                # As PettingZoo's wrapper reports them: agents gone earlier read terminated and truncated.
                terminated = np.ones(g.n_agents, dtype=bool)
                truncated = np.ones(g.n_agents, dtype=bool)
                if not step_done:
                    terminated[rows] = ~io.alive[:n]
                truncated[acting] = truncate
                buf["terminated"][i, :, 0] = terminated
                buf["truncated"][i, :, 0] = truncated
                acting &= ~(terminated | truncated)
            buf["mask"][i] = acting
            if after_step and not io.alive[:n].all():
                del fetched[g.handle.value]  # its dead leave the map below: read its state after that
        if after_step:
            world.env.clear_dead()
        if self.return_state:
            buffers["state"][i] = self._state(world, fetched)
        if self.stagger:
            buffers["episode_step"][i] = world.frames

    def _to_tensordict(self, buffers: dict, *, after_step: bool) -> TensorDictBase:
        dev = self.device
        out = {}
        world_done = np.ones((self.num_envs, 1), dtype=bool)
        world_terminated = np.ones((self.num_envs, 1), dtype=bool)
        world_truncated = np.ones((self.num_envs, 1), dtype=bool)
        for g in self.groups:
            buf = buffers[g.name]
            group = {"observation": torch.from_numpy(buf["observation"])}
            if self.use_mask:
                group["mask"] = torch.from_numpy(buf["mask"])
            if after_step:
                done = buf["terminated"] | buf["truncated"]
                world_done &= done.all(1)
                world_terminated &= buf["terminated"].all(1)
                world_truncated &= buf["truncated"].all(1)
                group["reward"] = torch.from_numpy(buf["reward"])
                group["done"] = torch.from_numpy(done)
                group["terminated"] = torch.from_numpy(buf["terminated"])
                group["truncated"] = torch.from_numpy(buf["truncated"])
            else:
                zeros = torch.zeros((self.num_envs, g.n_agents, 1), dtype=torch.bool)
                group.update(done=zeros, terminated=zeros.clone(), truncated=zeros.clone())
            out[g.name] = TensorDict(group, batch_size=(self.num_envs, g.n_agents))
        if not after_step:
            world_done = world_terminated = world_truncated = np.zeros((self.num_envs, 1), dtype=bool)
        out["done"] = torch.from_numpy(world_done)
        out["terminated"] = torch.from_numpy(world_terminated)
        out["truncated"] = torch.from_numpy(world_truncated)
        if self.return_state:
            out["state"] = torch.from_numpy(buffers["state"])
        if self.stagger:
            out["episode_step"] = torch.from_numpy(buffers["episode_step"])
        td = TensorDict(out, batch_size=self.batch_size)
        return td if dev.type == "cpu" else td.to(dev, non_blocking=True)

    # ------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        which = range(self.num_envs) if reset is None else reset.reshape(-1).nonzero().flatten().tolist()
        buffers = self._empty_buffers()
        for i in which:
            self.worlds[i].reset()
            if self.stagger and reset is None:  # a reset of all worlds: spread their phases again
                self.worlds[i].frames = self.stagger_offset(i)
            self._acting[i] = {g.name: np.ones(g.n_agents, dtype=bool) for g in self.groups}
            self._write_world(i, buffers, step_done=False, after_step=False)
        return self._to_tensordict(buffers, after_step=False)

    def stagger_offset(self, i: int) -> int:
        """The step world ``i``'s first episode starts at after a reset of all worlds (with ``stagger``):
        the phases spread evenly over ``max_cycles``."""
        return i * self.max_cycles // self.num_envs

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = {g.name: tensordict.get((g.name, "action")).to("cpu").numpy() for g in self.groups}
        buffers = self._empty_buffers()
        for i, world in enumerate(self.worlds):
            engine = world.env
            for g, io in zip(self.groups, self._io[i], strict=True):
                io.act(actions[g.name][i], self._acting[i][g.name])
            world.frames += 1
            step_done = engine.step()
            self._write_world(i, buffers, step_done=step_done, after_step=True)
        return self._to_tensordict(buffers, after_step=True)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for world in self.worlds:
            world.close()
        super().close(raise_if_closed=raise_if_closed)


_DONE_KEYS = ("done", "terminated", "truncated")
