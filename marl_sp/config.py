"""Start-up checks of a run's configuration: fail before any work, naming the key, the value and what is
allowed.

Types and unknown keys are the schemas' (``marl_sp.schemas``, Hydra's structured configs made from
``RunSettings``, ``SelfPlaySettings`` and the classes the groups' ``_target_``s name): Hydra refuses them as
it composes, and ``check_schemas`` applies the same schemas to keys added with ``+`` and to a stored
configuration. What is left here: the env group's keys (they pass through to the env: ``make_env``'s and the
env's own keywords, their types from the env's defaults) and the logger's (``WandbLogger`` takes its run's
keys from the trainer), ranges (checked by the classes themselves, their ``__post_init__``/``__init__`` with
``check_range``, which ``check_config`` builds for that before any env or network exists) and the checks
across keys (the budget against the batch, the map against the env). Floats must be finite everywhere. A
stored configuration (a checkpoint's, on resume and in evaluate) is data: ``check_targets`` allows only the
``_target_``s named in ``marl_sp.building.TARGETS``, so nothing else it names runs. Objects are built from
a configuration by ``marl_sp.building.build``; the env's own checks are ``marl_sp.envs.check_env_config``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import fields
from typing import Any

from hydra.utils import get_object
from omegaconf import DictConfig, OmegaConf

from marl_sp.building import build, check_node, check_range, check_targets, check_value
from marl_sp.envs import check_env_config, make_env
from marl_sp.ppo import PPOSettings
from marl_sp.schemas import RunSettings, check_schemas
from marl_sp.selfplay.roles import upgrade_role_config
from marl_sp.selfplay.selfplay import SelfPlaySettings

#: Hydra's instantiation keys besides ``_target_``; their contents are checked like any other.
HYDRA_KEYS = ("_args_", "_partial_", "_convert_", "_recursive_")


def check_config(cfg: DictConfig) -> PPOSettings:
    """Before anything is built: the targets of every group; the keys against the schemas (again: Hydra
    adds a key given with ``+`` whatever the schema, and never saw a stored configuration); the ranges; the
    checks across keys. Returns the algo settings it builds on the way, for the run to use."""
    check_targets(cfg)
    check_schemas(cfg)
    top = {f.name: cfg.get(f.name) for f in fields(RunSettings)}
    top["collector"] = OmegaConf.to_container(cfg.collector) if cfg.get("collector") is not None else None
    RunSettings(**top)
    if cfg.get("logger") is not None and cfg.logger.get("_target_"):  # no schema: the caller passes some keys
        check_node(cfg.logger, _target(cfg.logger), "logger.")
    build(cfg.model)  # settings only: their ranges, before any env or network exists
    algo = build(cfg.algo)
    check_budget(cfg.total_env_steps, algo.frames_per_batch)
    check_env(cfg.env)
    check_selfplay_config(cfg.selfplay)
    return algo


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


def check_env(env: DictConfig) -> None:
    """The env group: ``make_env``'s keys, the episode length, and the env's own checks (the backend and
    env name, its keywords and their ranges: ``marl_sp.envs.check_env_config``)."""
    check_node(env, make_env, "env.")
    check_env_config(env)
    if env.get("max_cycles") is not None:
        check_value("env.max_cycles", env.max_cycles, int)
        _at_least("env.max_cycles", env.max_cycles, 1)


def check_selfplay_config(sp: DictConfig) -> None:
    """The self-play scheme's ranges (``SelfPlaySettings``), and those of the gate, sampler, role and reward
    it names (their types are the schemas')."""
    settings = SelfPlaySettings.from_config(OmegaConf.to_container(sp, resolve=True))
    if not settings.groups:
        return
    for part in ("gate", "sampler", "role"):
        if sp.get(part) is not None:
            build(sp[part])  # settings only: their ranges
    build(OmegaConf.create(settings.reward))


def _at_least(key: str, value: Any, low: int, why: str = "") -> None:
    check_range(key, value, low, note=why)


def _target(node: Any) -> Any:
    return get_object(node["_target_"])


# ---------------------------------------------------------------- stored configurations


#: The groups of a configuration: mappings (or null) in any stored one.
GROUPS = ("algo", "env", "model", "selfplay", "logger", "collector")
#: Keys within groups that the readers of a stored configuration (report, evaluate) use, and their types
#: (each may be missing but ``env.name``).
READ_KEYS = {"env.name": str, "algo.name": str | None, "algo.frames_per_batch": int | None}


def check_stored_config(config: Any) -> None:
    """The shape of a stored configuration (run.json's, a Hydra config's, a checkpoint's) before anything
    reads it: a mapping whose groups are mappings, and whose top-level keys, self-play keys and
    ``READ_KEYS`` are of their types; a ValueError names the key and the value.

    Values are taken as written: an interpolation (``${...}``) is a string, of the wrong type where a
    number is due; ``check_uninterpolated`` refuses them all where a configuration is built."""
    if not isinstance(config, dict):
        raise ValueError(f"the configuration is {type(config).__name__}, not a mapping")
    for group in GROUPS:
        check_value(group, config.get(group), dict | None)
    check_node({k: v for k, v in config.items() if k not in GROUPS}, RunSettings, "")
    check_node(config.get("selfplay") or {}, SelfPlaySettings, "selfplay.")
    for dotted, expected in READ_KEYS.items():
        group, key = dotted.split(".")
        check_value(dotted, (config.get(group) or {}).get(key), expected)


def check_uninterpolated(node: Any, path: str = "") -> None:
    """No value of a stored configuration is an interpolation (``${...}``): it is data, read as written,
    and resolving it would run a resolver (``${oc.env:NAME}`` reads an environment variable)."""
    if isinstance(node, dict):
        for key, value in node.items():
            check_uninterpolated(value, f"{path}.{key}" if path else str(key))
    elif isinstance(node, list | tuple):
        for i, value in enumerate(node):
            check_uninterpolated(value, f"{path}[{i}]")
    elif isinstance(node, str) and "${" in node:
        raise ValueError(
            f"{path}={node!r}: a stored configuration is read as written, and this interpolation would "
            "have to be resolved"
        )


def check_stored(config: Any, source: Any) -> None:
    """A stored configuration that is about to be built (resume, evaluate): its shape and types
    (``check_stored_config``), no interpolation (``check_uninterpolated``), and only this project's
    targets (``check_targets``); a ValueError names ``source`` (its file) and the key."""
    try:
        check_stored_config(config)
        check_uninterpolated(config)
        check_targets(config)
    except ValueError as err:
        raise ValueError(f"{source}: its stored configuration: {err}") from None


# ---------------------------------------------------------------- resume


#: What a resumed run may change of its saved configuration: how long and how it runs, not what it is.
RESUMABLE = (
    "total_env_steps",
    "checkpoint_every",
    "progress",
    "device",
    "torch_threads",
    "logger",
    "collector",
)


#: What the trainer writes into a run's config (``record_derived``): derived from other keys, no setting.
DERIVED = ("env.num_envs", "env.return_state")


def resumed_config(
    saved: dict,
    cfg: DictConfig,
    overrides: list[str] | None,
    source: Any = "the checkpoint",
    run_dir: Any = "the run dir",
) -> DictConfig:
    """A checkpoint's configuration (``check_stored``: ``source`` names its file in an error), with the keys
    the user overrode taken from the composed ``cfg``.

    ``overrides`` None: ``cfg`` is a command run again into the run dir (not ``resume=``). It continues the
    run only if it asks for the same run: every key but the ``RESUMABLE`` ones (which it sets) and the
    ``DERIVED`` ones as saved; otherwise an error names each key that differs, with both values.
    """
    check_stored(saved, source)
    selfplay = saved.get("selfplay") or {}
    if isinstance(selfplay.get("role"), dict):  # a checkpoint of a version before roles were classes
        saved = {**saved, "selfplay": {**selfplay, "role": upgrade_role_config(selfplay["role"])}}
    if "metrics_smoothing_episodes" not in saved:  # a checkpoint from before it: it smoothed over its worlds
        smoothing = (saved.get("env") or {}).get("num_envs") or RunSettings.metrics_smoothing_episodes
        saved = {**saved, "metrics_smoothing_episodes": smoothing}
    resumed = OmegaConf.create(saved)
    if overrides is None:
        new = OmegaConf.to_container(cfg, resolve=True)
        old_values, new_values = _flat(saved), _flat(new)
        differ = [
            k
            for k in sorted(set(old_values) | set(new_values))
            if old_values.get(k, _ABSENT) != new_values.get(k, _ABSENT)
            and k.split(".")[0] not in RESUMABLE
            and k not in DERIVED
        ]
        if differ:
            changes = ", ".join(
                f"{k}: {old_values.get(k, _ABSENT)!r} -> {new_values.get(k, _ABSENT)!r}" for k in differ
            )
            raise ValueError(
                f"{run_dir} holds a run with other settings ({changes}); the same command as that run's "
                f"continues it (or resume={run_dir}), another run dir starts a new run"
            )
        keys = [k for k in RESUMABLE if k in new]
    else:
        keys = [o.split("=", 1)[0].lstrip("+~") for o in overrides]
    for key in keys:
        if key.split(".")[0].split("/")[0] not in RESUMABLE:
            raise ValueError(
                f"a resumed run keeps its configuration; {key!r} cannot change (can: {list(RESUMABLE)})"
            )
        key = key.replace("/", ".")  # a group choice (logger=wandb) brings the whole group
        OmegaConf.update(resumed, key, OmegaConf.select(cfg, key), merge=False)
    return resumed


class _Absent:
    def __repr__(self) -> str:
        return "(absent)"


_ABSENT = _Absent()


def _flat(node: Any, prefix: str = "") -> dict[str, Any]:
    """A nested mapping as {dotted key: value}; lists and empty mappings are values."""
    if not isinstance(node, dict) or not node:
        return {prefix[:-1]: node}
    return {k: v for key, value in node.items() for k, v in _flat(value, f"{prefix}{key}.").items()}


def check_selfplay(cfg: DictConfig, selfplay: dict, train_groups: list[str]) -> None:
    """Self-play needs learning groups."""
    idle = [g for g in selfplay if g not in train_groups]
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
