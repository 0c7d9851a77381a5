"""Start-up checks of a run's configuration: fail before any work, naming the key, the value and what is
allowed; and the one way objects are built from a configuration (``build``).

Every key has a type: the top-level keys' from ``RunSettings``, a group's from the signature of the
class or function its ``_target_`` names (``PPOSettings``, ``MLP``, the roles, the gates, the samplers,
``make_env`` and, for MAgent2 envs, the env's own keywords and their defaults); the self-play scheme's
own keys' from ``SelfPlaySettings``. A key the target does not take is an error naming the choices. Ranges
are checked by the classes themselves (their ``__post_init__``/``__init__``, with ``check_range``), which
``check_config`` builds for that before any env or network exists, and here for what no class owns (the
budget against the batch, the env's keys). Floats must be finite everywhere. A stored configuration (a
checkpoint's, on resume and in evaluate) is data: ``check_targets`` allows only the ``_target_``s named in
``TARGETS``, so nothing else it names runs.
"""

from __future__ import annotations

import inspect
import math
import types
import typing
import warnings
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import torch
from omegaconf import DictConfig, OmegaConf

if TYPE_CHECKING:
    from marl_sp.ppo import PPOSettings

#: What a ``_target_`` may name: the classes conf/ and users configure, and the env factory, each as conf/
#: spells it and defined in this project. A list, not a prefix: anything reachable under ``marl_sp.``
#: (``marl_sp.run.io.FileIO``) would do, and a stored config is someone else's data. A new class that a
#: config should build is added here.
TARGETS = (
    "marl_sp.envs.make_env",
    "marl_sp.ppo.PPOSettings",
    "marl_sp.models.MLP",
    "marl_sp.models.CNN",
    "marl_sp.loggers.WandbLogger",
    "marl_sp.selfplay.FIFOGate",
    "marl_sp.selfplay.MaxRewardGate",
    "marl_sp.selfplay.RewardMarginGate",
    "marl_sp.selfplay.UniformSampler",
    "marl_sp.selfplay.LatestSampler",
    "marl_sp.selfplay.LatestRatioSampler",
    "marl_sp.selfplay.DeltaUniformSampler",
    "marl_sp.selfplay.PFSPSampler",
    "marl_sp.selfplay.Teammates",
    "marl_sp.selfplay.Opponents",
    "marl_sp.selfplay.Restart",
    "marl_sp.selfplay.Role",  # the role of checkpoints from before roles were classes (upgrade_role_config)
    "marl_sp.selfplay.BatchReward",
    "marl_sp.selfplay.SmoothedReward",
    "marl_sp.selfplay.WindowReward",
    "marl_sp.selfplay.EvaluationReward",
)
#: Hydra's instantiation keys besides ``_target_``; their contents are checked like any other.
HYDRA_KEYS = ("_args_", "_partial_", "_convert_", "_recursive_")
DEVICE_TYPES = ("cpu", "cuda")


@dataclass
class RunSettings:
    """The top-level keys of ``conf/config.yaml`` (the groups aside), with their types and ranges."""

    seed: int = 0
    device: str = "cpu"
    total_env_steps: int = 60000
    train_groups: list[str] | str | None = None
    resume: str | None = None
    checkpoint_every: int = 5
    progress: bool = True
    torch_threads: int | None = None
    parallel_updates: bool | str = "auto"
    metrics_smoothing_episodes: int = 100
    collector: dict | None = None

    def __post_init__(self) -> None:
        _at_least("seed", self.seed, 0)
        if self.seed > 2**31 - 1:
            raise ValueError(f"seed={self.seed}: must lie in [0, {2**31 - 1}]")
        _at_least("total_env_steps", self.total_env_steps, 1)
        _at_least("checkpoint_every", self.checkpoint_every, 1)
        _at_least("metrics_smoothing_episodes", self.metrics_smoothing_episodes, 1)
        if self.torch_threads is not None:
            _at_least("torch_threads", self.torch_threads, 1, "(or null: torch's default)")
        try:
            device = torch.device(self.device)
        except RuntimeError:
            device = None
        if device is None or device.type not in DEVICE_TYPES:
            raise ValueError(f"device={self.device!r}: must be cpu or cuda[:N]")
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device={self.device!r}: CUDA is not available here; use device=cpu")
        if self.train_groups is not None:
            groups = [self.train_groups] if isinstance(self.train_groups, str) else list(self.train_groups)
            if not groups:
                raise ValueError("train_groups=[]: must name at least one group (or null: all groups)")
            if len(set(groups)) < len(groups):
                raise ValueError(f"train_groups={groups}: must name each group once")
        if self.parallel_updates not in ("auto", True, False):
            raise ValueError(f"parallel_updates={self.parallel_updates!r}: choices are auto, true, false")
        if self.parallel_updates is True and torch.device(self.device).type == "cuda":
            raise ValueError("parallel_updates=true forks processes, which CUDA cannot: use auto or false")
        workers = (self.collector or {}).get("num_workers", 1)
        check_value("collector.num_workers", workers, int)
        _at_least("collector.num_workers", workers, 1)


def check_config(cfg: DictConfig) -> PPOSettings:
    """Types and ranges of every key, and the targets of every group, before anything is built; the algo
    settings it builds on the way (``PPOSettings``), for the run to use."""
    check_targets(cfg)
    top = {f.name: cfg.get(f.name) for f in fields(RunSettings)}
    top["collector"] = OmegaConf.to_container(cfg.collector) if cfg.get("collector") is not None else None
    check_node(top, RunSettings, "")
    RunSettings(**top)
    for group in ("algo", "model", "logger"):
        if cfg.get(group) is not None and cfg[group].get("_target_"):
            check_node(cfg[group], _target(cfg[group]), f"{group}.")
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
    """The env group: ``make_env``'s keys, the backend and env name, the episode length; for a MAgent2 env
    its own keywords, their types from the env's defaults, and the smallest map its agents fit on; for a
    short-named MPE env its env class's keywords (any other is unknown), their types and the smallest
    counts of agents."""
    from marl_sp.envs import check_env_name, make_env
    from marl_sp.envs.magent import MAGENT_ENVS, MIN_MAP_SIZE, magent_defaults
    from marl_sp.envs.pettingzoo import MIN_COUNTS, PETTINGZOO_ENVS, make_pettingzoo_env, pettingzoo_env_class

    check_node(env, make_env, "env.")
    backend = env.get("backend", "magent")
    check_env_name(env.get("name"), backend)
    if env.get("max_cycles") is not None:
        check_value("env.max_cycles", env.max_cycles, int)
        _at_least("env.max_cycles", env.max_cycles, 1)
    if env.name not in MAGENT_ENVS:
        if env.get("map_size") is not None:
            raise ValueError(
                f"env.map_size={env.map_size}: a MAgent2 key, and env {env.name!r} is no MAgent2 env "
                "(experiment=smoke sets it: that preset is for MAgent2 envs; shorten another env's run "
                "with total_env_steps)"
            )
        if env.name in PETTINGZOO_ENVS:  # its own keywords, their types and counts from its defaults
            own = pettingzoo_env_class(env.name)
            check_node(env, own, "env.", known=[make_env, make_pettingzoo_env])
            for key, low in MIN_COUNTS.get(env.name, {}).items():
                if env.get(key) is not None:
                    _at_least(f"env.{key}", env[key], low)
        return
    if backend != "magent":
        return  # the stock wrapper's keywords are MAgent2's: the env names any it does not take
    defaults = magent_defaults(env.name)
    for key, value in env.items():
        default = defaults.get(key)
        if default is not None:
            check_value(f"env.{key}", value, type(default))
    if env.get("map_size") is not None and env.name in MIN_MAP_SIZE:
        smallest = MIN_MAP_SIZE[env.name]
        _at_least("env.map_size", env.map_size, smallest, f"(the smallest map {env.name}'s agents fit on)")


def check_selfplay_config(sp: DictConfig) -> None:
    """The self-play scheme: its own keys (``SelfPlaySettings``), and the gate, sampler and role it names."""
    from marl_sp.selfplay.selfplay import SelfPlaySettings

    node = OmegaConf.to_container(sp, resolve=True)
    check_node(node, SelfPlaySettings, "selfplay.")
    settings = SelfPlaySettings.from_config(node)
    if not settings.groups:
        return
    for part in ("gate", "sampler", "role"):
        if sp.get(part) is not None:
            check_node(sp[part], _target(sp[part]), f"selfplay.{part}.")
            build(sp[part])  # settings only: their ranges
    check_node(settings.reward, _target(settings.reward), "selfplay.reward.")
    build(OmegaConf.create(settings.reward))


# ---------------------------------------------------------------- types


def check_node(node: Any, target: Any, prefix: str, known: list | None = None) -> None:
    """Each key of a config node against the type its target takes for it (annotation, else default); a
    key that neither the target nor the ``known`` callables (the target's callers) take is an error,
    unless the target takes any keyword (``**kwargs``)."""
    try:
        hints = typing.get_type_hints(target)
    except Exception:  # a target without resolvable annotations: its defaults still tell
        hints = {}
    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):
        params = None  # a signature it cannot tell: any key may be the target's
    takes_any = params is None or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    params = params or {}
    choices = {k for f in (target, *(known or [])) for k in _keywords(f)}
    for key, value in node.items():
        if str(key).startswith("_"):
            continue
        if not takes_any and key not in choices:
            raise ValueError(f"{prefix}{key}: unknown key; choices: {sorted(choices)}")
        expected = hints.get(key)
        if expected is None and key in params:
            default = params[key].default
            expected = None if default in (inspect.Parameter.empty, None) else type(default)
        if expected is not None:
            check_value(f"{prefix}{key}", value, expected)


def _keywords(function: Any) -> list[str]:
    try:
        params = inspect.signature(function).parameters
    except (TypeError, ValueError):
        return []
    return [k for k, p in params.items() if p.kind is not inspect.Parameter.VAR_KEYWORD]


def check_value(key: str, value: Any, expected: Any) -> None:
    if not _matches(value, expected):
        raise ValueError(f"{key}={value!r}: must be {_describe(expected)}")


def _matches(value: Any, expected: Any) -> bool:
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value, resolve=True)
    origin = typing.get_origin(expected)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, t) for t in typing.get_args(expected))
    if expected is type(None):
        return value is None
    if expected is bool:
        return isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if expected is float:
        return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if expected is str:
        return isinstance(value, str)
    if origin in (list, tuple) or expected in (list, tuple):
        (item,) = typing.get_args(expected)[:1] or (Any,)
        return isinstance(value, list | tuple) and all(_matches(v, item) for v in value)
    if origin is dict or expected is dict:
        return isinstance(value, dict)
    return True  # types this config language cannot hold are the target's to check


def _describe(expected: Any) -> str:
    origin = typing.get_origin(expected)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(t) for t in typing.get_args(expected))
    names = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}
    if expected in names:
        return names[expected]
    if expected is type(None):
        return "null"
    if origin in (list, tuple) or expected in (list, tuple):
        args = typing.get_args(expected)
        return f"a list of {_PLURAL.get(args[0], _describe(args[0]))}" if args else "a list"
    if origin is dict or expected is dict:
        return "a mapping"
    return getattr(expected, "__name__", str(expected))


_PLURAL = {bool: "booleans", int: "integers", float: "finite numbers", str: "strings"}


def check_range(
    key: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    note: str = "",
) -> None:
    """``value`` a finite number within the bounds (``None``: unbounded; ``*_open``: the bound excluded),
    else an error naming the key, the value and the range, e.g. ``algo.lr=2.0: must lie in (0, 1]``."""
    inside = (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (low is None or value > low or (value == low and not low_open))
        and (high is None or value < high or (value == high and not high_open))
    )
    if inside:
        return
    if low is not None and high is not None:
        allowed = f"lie in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
    elif low is not None:
        allowed = f"be {'>' if low_open else '>='} {low}"
    elif high is not None:
        allowed = f"be {'<' if high_open else '<='} {high}"
    else:
        allowed = "be a finite number"
    raise ValueError(f"{key}={value!r}: must {allowed}" + (f" {note}" if note else ""))


def _at_least(key: str, value: Any, low: int, why: str = "") -> None:
    check_range(key, value, low, note=why)


# ---------------------------------------------------------------- targets


def check_targets(node: Any, path: str = "") -> None:
    """Every ``_target_`` in ``node``, at any depth (``_args_`` and nested nodes included), is one of
    ``TARGETS``; anything else is an error naming the key, the value and the allowed names."""
    if OmegaConf.is_config(node):
        node = OmegaConf.to_container(node, resolve=False)
    if isinstance(node, dict):
        target = node.get("_target_")
        if target is not None and target not in TARGETS:  # by name: nothing is imported to decide
            key = f"{path}._target_" if path else "_target_"
            raise ValueError(
                f"{key}={target!r}: only this project's classes and env factory listed in "
                f"marl_sp.config.TARGETS may be built from a configuration: {list(TARGETS)}"
            )
        for key, value in node.items():
            check_targets(value, f"{path}.{key}" if path else str(key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            check_targets(value, f"{path}[{i}]")


def _target(node: Any) -> Any:
    from hydra.utils import get_object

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
    from marl_sp.selfplay.selfplay import SelfPlaySettings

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
    from marl_sp.selfplay.roles import upgrade_role_config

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


def build(node, **kwargs):
    """``hydra.utils.instantiate`` of a config node whose targets ``check_targets`` allows, surfacing a
    config group's own ``ValueError`` as it is.

    Hydra wraps every error raised while building an object; a bad value is the user's to fix, so its
    message (which names the value and the choices) should be what they see.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    check_targets(node)
    try:
        return instantiate(node, _convert_="object", **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, ValueError):
            raise err.__cause__ from None
        raise
