"""Collection: TorchRL's collector over the batched env, in this process or in worker processes."""

from __future__ import annotations

import functools
from collections.abc import Iterator

from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector


def _make_worker_env(env_cfg: dict, **kwargs):
    from marl_sp.config import build

    return build(OmegaConf.create(env_cfg), **kwargs)


class BatchCollector:
    """Yields ``[num_envs, T]`` batches of ``frames_per_batch`` env steps from ``num_workers`` processes.

    One worker steps all the worlds in this process (TorchRL's ``Collector``); with more, each of
    ``MultiSyncCollector``'s processes steps ``num_envs / num_workers`` worlds of its own, and the batches
    are stitched back to ``[num_envs, T]``, worlds in worker order.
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
                f"collector.num_workers ({num_workers}) must divide the number of worlds ({num_envs} = "
                "algo.frames_per_batch / algo.rollout_fragment)"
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
                    num_envs=per_worker,
                    seed=env_seed + 104729 * i,
                    return_state="state" in env.observation_spec.keys(),
                )
                for i in range(num_workers)
            ]
            self.collector = MultiSyncCollector(makers, policy, device=device, **common)
        self.num_workers = num_workers

    def __iter__(self) -> Iterator[TensorDictBase]:
        for batch in self.collector:
            if self.num_workers > 1:
                batch = batch.exclude("collector").reshape(-1, batch.shape[-1])
            yield batch

    def update_policy_weights_(self) -> None:
        self.collector.update_policy_weights_()

    def shutdown(self) -> None:
        self.collector.shutdown()
