"""Collection: TorchRL's collector over the batched env, in this process or in worker processes; what the env
gave checked to be finite (``check_env_data``)."""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Unbounded
from torchrl.envs import Transform, TransformedEnv
from torchrl.weight_update import SharedMemWeightSyncScheme

from marl_sp.building import build
from marl_sp.ppo import NonFiniteData, all_finite

#: The key a collector worker's worlds carry their index under (``WorldIndex``); absent when one process
#: steps all the worlds, whose rows of a ``SelfPlayActor``'s frozen mask are then all of them, in order.
WORLD_KEY = "world"


class WorldIndex(Transform):
    """Each world's index among all the worlds of a batch, under ``WORLD_KEY``: a worker stepping worlds
    ``first, first + 1, ...`` tells the policy which they are (a ``SelfPlayActor`` plays their rows of the
    frozen mask)."""

    def __init__(self, first: int) -> None:
        super().__init__(in_keys=[], out_keys=[WORLD_KEY])
        self.first = first

    def _index(self, td: TensorDictBase) -> torch.Tensor:
        return torch.arange(self.first, self.first + td.batch_size[0], device=td.device)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(WORLD_KEY, self._index(next_tensordict))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(WORLD_KEY, self._index(tensordict_reset))

    def transform_observation_spec(self, observation_spec):
        observation_spec[WORLD_KEY] = Unbounded(
            shape=observation_spec.shape, dtype=torch.long, device=observation_spec.device
        )
        return observation_spec


def check_env_data(batch: TensorDictBase, groups: Iterable[str]) -> None:
    """Raise ``NonFiniteData`` (source: the env) where a batch holds a group's non-finite rewards or
    observations, or a non-finite global state. The observations the policy acted on were checked as it
    collected (``marl_sp.ppo.check_outputs``); these are the ones only the critic and the statistics read
    (after each step, an episode's last among them). One sum per tensor: a fraction of a percent of a step."""
    after = batch.get("next")
    for group in groups:
        for what, key in (("rewards", "reward"), ("observations", "observation")):
            if not all_finite([after.get((group, key))]):
                raise NonFiniteData(group, "env", what)
    if "state" in after.keys() and not all_finite([after.get("state")]):
        raise NonFiniteData(None, "env", "global state")


def _make_worker_env(env_cfg: dict, *, first_world: int, **kwargs):
    return TransformedEnv(build(OmegaConf.create(env_cfg), **kwargs), WorldIndex(first_world))


class BatchCollector:
    """Yields ``[num_envs, T]`` batches of ``frames_per_batch`` env steps from ``num_workers`` processes.

    One worker steps all the worlds in this process (TorchRL's ``Collector``); with more, each of
    ``MultiSyncCollector``'s processes steps ``num_envs / num_workers`` worlds of its own, and the batches
    are stitched back to ``[num_envs, T]``, worlds in worker order. A worker's worlds carry their index in
    that order (``WorldIndex``), so that a self-playing actor plays their own rows of its frozen mask; its
    mask and snapshot are buffers and parameters of the policy, which ``update_policy_weights_`` sends.
    """

    def __init__(
        self,
        env,
        env_cfg: DictConfig,
        policy,
        *,
        frames_per_batch: int,
        num_envs: int,
        num_workers: int,
        env_seed: int,
        device: str,
    ) -> None:
        if not isinstance(num_workers, int) or num_workers < 1:
            raise ValueError(f"collector.num_workers must be an integer >= 1, got {num_workers!r}")
        if num_envs % num_workers:
            raise ValueError(
                f"collector.num_workers ({num_workers}) must divide the number of worlds ({num_envs}: "
                "algo.num_worlds, or algo.frames_per_batch / algo.rollout_fragment)"
            )
        common = dict(
            frames_per_batch=frames_per_batch, total_frames=-1, auto_register_policy_transforms=False
        )
        if num_workers == 1:
            self.collector = Collector(env, policy, device=device, **common)
        else:
            plain = OmegaConf.to_container(env_cfg, resolve=True)
            per_worker = num_envs // num_workers
            makers = [
                functools.partial(
                    _make_worker_env,
                    plain,
                    first_world=per_worker * i,
                    num_envs=per_worker,
                    seed=env_seed + 104729 * i,
                    return_state="state" in env.observation_spec.keys(),
                )
                for i in range(num_workers)
            ]
            # atomic: each worker keeps its own copy of the weights, replaced whole by update_policy_weights_
            # (a new frozen mask and its snapshot arrive together, never half-way through a batch)
            schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
            self.collector = MultiSyncCollector(
                makers, policy, device=device, weight_sync_schemes=schemes, **common
            )
        self.num_workers = num_workers

    def __iter__(self) -> Iterator[TensorDictBase]:
        for batch in self.collector:
            if self.num_workers > 1:
                batch = batch.exclude("collector", WORLD_KEY, ("next", WORLD_KEY))
                batch = batch.reshape(-1, batch.shape[-1])
            yield batch

    def update_policy_weights_(self) -> None:
        self.collector.update_policy_weights_()

    def shutdown(self) -> None:
        self.collector.shutdown()
