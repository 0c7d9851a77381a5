"""``python -m marl_sp.rollout``: uniformly random play in an env, with its episode stats and speed."""

from __future__ import annotations

import time

import hydra
import torch
from omegaconf import DictConfig
from tqdm import tqdm

from marl_sp import CONF_DIR
from marl_sp.building import build
from marl_sp.envs.stats import EpisodeStats, mean_records
from marl_sp.envs.tasks import Task, make_task
from marl_sp.schemas import register


def random_rollout(env, task: Task, steps: int, progress: bool = True) -> dict:
    """Step ``env`` ``steps`` times with uniform random actions; return episode means and throughput."""
    stats = EpisodeStats.for_env(env, task)
    num_envs = env.batch_size.numel() or 1
    n_agents = sum(len(a) for a in env.group_map.values())
    td = env.reset()
    records, chunk, start = [], [], time.perf_counter()
    bar = tqdm(total=steps, desc=f"random rollout {task.name}", unit="step", disable=not progress)
    for t in range(steps):
        td = env.rand_action(td)
        step, td = env.step_and_maybe_reset(td)
        chunk.append(step)
        if len(chunk) == 100 or t == steps - 1:
            records += stats.update(torch.stack(chunk, dim=-1))
            chunk = []
            rate = (t + 1) * num_envs / (time.perf_counter() - start)
            bar.set_postfix(env_steps_s=f"{rate:,.0f}", episodes=len(records))
        bar.update(1)
    bar.close()
    wall = time.perf_counter() - start
    summary = mean_records(records)
    summary.update(
        env_steps=steps * num_envs,
        env_steps_per_s=steps * num_envs / wall,
        agent_steps_per_s=steps * num_envs * n_agents / wall,
    )
    return summary


register()  # the schemas conf/'s defaults lists name (rollout.yaml's algo preset has one)


@hydra.main(version_base=None, config_path=CONF_DIR, config_name="rollout")
def main(cfg: DictConfig) -> None:
    env = build(cfg.env, num_envs=cfg.num_envs)
    summary = random_rollout(env, make_task(cfg.env), cfg.steps)
    env.close()
    width = max(map(len, summary))
    for key, value in summary.items():
        print(f"{key:<{width}}  {value:,.3f}")


if __name__ == "__main__":
    main()
