"""Start-up checks of a run's configuration: fail before any work, naming the key, the value and what is
allowed.

Each part checks itself: types and unknown keys are the schemas' (``marl_sp.schemas``: Hydra refuses them as
it composes, and ``check_schemas`` applies them again to keys added with ``+``); ranges are the settings
classes' own (built here as settings alone, before any env or network exists); the env group's keys, which
pass through to the env, are the env's (``marl_sp.envs.check_env_config``). What this module holds is the
order of those checks and the checks across keys: the budget against the batch, the self-playing groups
against the learning ones, the learning groups against the env's. A stored configuration is checked by
``marl_sp.stored``, a resumed one composed by ``marl_sp.resume``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import fields

from hydra.utils import get_object
from omegaconf import DictConfig, OmegaConf

from marl_sp.building import build, check_node, check_targets
from marl_sp.envs import check_env_config
from marl_sp.ppo import PPOSettings
from marl_sp.schemas import RunSettings, check_schemas
from marl_sp.selfplay.selfplay import SelfPlaySettings


def check_config(cfg: DictConfig) -> PPOSettings:
    """Before anything is built: the targets of every group; the keys against the schemas (again: Hydra
    adds a key given with ``+`` whatever the schema, and never saw a stored configuration); each part's
    ranges; the checks across keys. Returns the algo settings it builds on the way, for the run to use."""
    check_given(cfg)
    check_targets(cfg)
    check_schemas(cfg)
    top = {f.name: cfg.get(f.name) for f in fields(RunSettings)}
    top["collector"] = OmegaConf.to_container(cfg.collector) if cfg.get("collector") is not None else None
    RunSettings(**top)
    if cfg.get("logger") is not None and cfg.logger.get("_target_"):  # no schema: the caller passes some keys
        check_node(cfg.logger, get_object(cfg.logger._target_), "logger.")
    build(cfg.model)  # settings only: their ranges, before any env or network exists
    algo = build(cfg.algo)
    check_budget(cfg.total_env_steps, algo.frames_per_batch)
    check_env_config(cfg.env)
    SelfPlaySettings.from_config(cfg.selfplay).check_parts()
    return algo


def check_given(cfg: DictConfig) -> None:
    """Every key has a value: ``???`` (OmegaConf's mandatory value, which a YAML or the command line may
    set) is an error naming the first such key, before anything reads one."""
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        more = f" (and {missing[1:]})" if len(missing) > 1 else ""
        raise ValueError(f"{missing[0]}=???: no value given{more}; set it, e.g. {missing[0]}=<value>")


def check_budget(total_env_steps: int, frames_per_batch: int) -> None:
    """A run does whole iterations of ``frames_per_batch`` env steps: a budget below one is refused, and
    one that is no multiple is rounded up (as RLlib's ``timesteps_total`` stops at the first iteration
    that reaches it), with a warning that says so."""
    if total_env_steps < frames_per_batch:
        raise ValueError(
            f"total_env_steps={total_env_steps}: must be >= algo.frames_per_batch={frames_per_batch} "
            "(a run does whole iterations of frames_per_batch env steps)"
        )
    if total_env_steps % frames_per_batch:
        iterations = math.ceil(total_env_steps / frames_per_batch)
        warnings.warn(
            f"total_env_steps={total_env_steps} is no multiple of algo.frames_per_batch={frames_per_batch}: "
            f"the run does {iterations} iterations, {iterations * frames_per_batch} env steps",
            stacklevel=2,
        )


def check_selfplay_groups(selfplay_groups: list[str], train_groups: list[str]) -> None:
    """Self-play needs learning groups: each self-playing group is one of ``train_groups``."""
    idle = [g for g in selfplay_groups if g not in train_groups]
    if idle:
        raise ValueError(
            f"selfplay.groups {idle} do not learn (train_groups: {train_groups}): nothing to self-play"
        )


def resolve_train_groups(cfg: DictConfig, env) -> list[str]:
    """The groups that learn: ``train_groups`` (all groups when null), checked against the env's."""
    groups = list(env.group_map)
    if cfg.train_groups is None:
        return groups
    wanted = [cfg.train_groups] if isinstance(cfg.train_groups, str) else list(cfg.train_groups)
    unknown = [g for g in wanted if g not in groups]
    if unknown:
        raise ValueError(f"train_groups {unknown} are not groups of env {cfg.env.name!r}; choices: {groups}")
    return wanted
