"""Hydra structured configs: the schema of the primary config and of each config group's choices, so that
Hydra itself refuses a wrong type or an unknown key as it composes, naming the key.

A schema is made from the settings class itself (``RunSettings``, ``SelfPlaySettings``, and each class a
group's ``_target_`` names: its fields or keywords, their types and defaults), so the class stays the one
place that says what its keys are. ``register`` stores them in Hydra's ``ConfigStore``: the primary
config's as ``config_schema`` (first in ``conf/config.yaml``'s defaults list) and each class's as
``<Class>_schema``, which each choice of its group lists first in its defaults, at its own package
(``conf/algo/ppo_fast.yaml``: ``- /PPOSettings_schema@_here_``). They are stored outside the groups, so
that ``--help`` lists only the groups' choices. Env configs have none (their keys pass through to
the env, whose keywords ``envs.check_env_config`` checks), nor has ``logger`` (``WandbLogger`` takes its run's
keys from the trainer) or ``selfplay=none`` (the baseline has none of a scheme's keys).

``check_schemas`` applies the same schemas where Hydra's composition does not: keys added with ``+``
(Hydra adds them whatever the schema) and stored configurations (a checkpoint's, on resume).
``compose`` is Hydra's compose API with a refused setting raised as one ``ValueError`` line.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
import typing
from typing import Any

import torch
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException
from hydra.utils import get_object
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException, ValidationError

from marl_sp import CONF_DIR
from marl_sp.building import TARGETS, _describe, check_bounds, check_range, check_value
from marl_sp.selfplay.selfplay import SelfPlaySettings

#: The classes config groups choose by ``_target_`` (``algo``, ``model``, ``selfplay/gate``, ``/sampler``,
#: ``/role``, ``/reward``): each has a schema, which each choice's YAML names first in its defaults list.
#: Every buildable target but these: the env factory's and the logger's keys pass through or come from the
#: trainer, and the role of old checkpoints is upgraded before it is checked.
NO_SCHEMA = ("marl_sp.envs.make_env", "marl_sp.loggers.WandbLogger", "marl_sp.selfplay.Role")
SCHEMA_TARGETS = tuple(t for t in TARGETS if t not in NO_SCHEMA)
#: The groups of the primary config, ``Any`` in its schema: each holds its choice's node (typed by the
#: choice's own schema, where it has one).
GROUPS = ("algo", "env", "model", "selfplay", "logger")
#: The self-play scheme's parts (``selfplay.gate`` ...): ``Any`` in its schema, typed by their own.
SELFPLAY_PARTS = ("gate", "sampler", "role", "reward")
SUFFIX = "_schema"


DEVICE_TYPES = ("cpu", "cuda")
#: The most torch threads a run may ask for: torch's OpenMP runtime segfaults at 100,000 (torch 2.13), and
#: no machine has more cores than this.
MAX_THREADS = 1024


@dataclasses.dataclass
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
            check_bounds(
                "torch_threads",
                self.torch_threads,
                1,
                MAX_THREADS,
                "one at least, or null: torch's default",
                "torch's OpenMP runtime fails far above",
            )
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
        _at_least("collector.num_workers", (self.collector or {}).get("num_workers", 1), 1)


def _at_least(key: str, value: Any, low: int, why: str = "") -> None:
    check_range(key, value, low, note=why)


@dataclasses.dataclass
class CollectorSchema:
    """``collector``: processes stepping the worlds."""

    num_workers: int = 1


def _config_type(hint: Any) -> Any:
    """``hint`` as OmegaConf can hold it: a union that includes a container (``list[str] | str``), or a
    type it has no node for, is ``Any`` (and left to the class to check)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        parts = typing.get_args(hint)
        return hint if all(p is type(None) or p in (bool, int, float, str) for p in parts) else Any
    if hint in (bool, int, float, str) or typing.get_origin(hint) in (list, dict):
        return hint
    return Any


def _fields_of(cls: Any) -> list[tuple[str, Any, dataclasses.Field]]:
    """``cls``'s keys as dataclass fields (name, type, default): a dataclass's fields, else its
    constructor's keyword parameters; a key without a default is ``MISSING``."""
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls)
        return [
            (f.name, _config_type(hints.get(f.name, Any)), _field(f.default, f.default_factory))
            for f in dataclasses.fields(cls)
            if f.init
        ]
    hints = typing.get_type_hints(cls.__init__)
    params = [
        p
        for p in inspect.signature(cls).parameters.values()
        if p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    ]
    return [
        (p.name, _config_type(hints.get(p.name, Any)), _field(p.default, dataclasses.MISSING)) for p in params
    ]


def _field(default: Any, factory: Any) -> dataclasses.Field:
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory)
    if default in (dataclasses.MISSING, inspect.Parameter.empty):
        return dataclasses.field(default=MISSING)
    if isinstance(default, list | dict | tuple):  # a fresh copy per instance
        return dataclasses.field(default_factory=lambda: type(default)(default))
    return dataclasses.field(default=default)


@functools.cache
def target_schema(target: str) -> type:
    """The schema of the config node of ``target`` (a ``_target_``): its ``_target_`` and its keys."""
    cls = get_object(target)
    own = [("_target_", str, dataclasses.field(default=target)), *_fields_of(cls)]
    return _schema(f"{cls.__name__}{SUFFIX}", own, cls)


def _schema(name: str, fields: list, settings: type) -> type:
    """A schema dataclass, which remembers its settings class (``settings``) for the types that OmegaConf
    cannot hold."""
    return dataclasses.make_dataclass(name, fields, namespace={"settings": settings})


@functools.cache
def run_schema() -> type:
    """The primary config's schema: ``RunSettings``' keys, ``collector``, and the groups (typed by their
    choices' schemas)."""
    own = [f for f in _fields_of(RunSettings) if f[0] != "collector"]
    groups = [(g, Any, dataclasses.field(default=None)) for g in GROUPS]
    collector = ("collector", CollectorSchema, dataclasses.field(default_factory=CollectorSchema))
    return _schema("config_schema", [*own, collector, *groups], RunSettings)


@functools.cache
def selfplay_schema() -> type:
    """The self-play scheme's schema: ``SelfPlaySettings``' keys; its parts are typed by their groups."""
    own = [(k, Any if k in SELFPLAY_PARTS else t, f) for k, t, f in _fields_of(SelfPlaySettings)]
    return _schema(f"SelfPlaySettings{SUFFIX}", own, SelfPlaySettings)


def register() -> None:
    """Store every schema in Hydra's ``ConfigStore``, where conf/'s defaults lists name them."""
    store = ConfigStore.instance()
    store.store(name="config_schema", node=run_schema())
    store.store(name=f"SelfPlaySettings{SUFFIX}", node=selfplay_schema())
    for target in SCHEMA_TARGETS:
        schema = target_schema(target)
        store.store(name=schema.__name__, node=schema)


def schema_of(target: Any) -> type | None:
    """The schema of a node with this ``_target_``, if it is one of a group's classes."""
    return target_schema(target) if target in SCHEMA_TARGETS else None


# ---------------------------------------------------------------- checking and errors


def check_schemas(cfg: Any) -> None:
    """``cfg`` (a composed or a stored configuration) against the schemas: its top-level keys, the
    self-play scheme's, and every node whose ``_target_`` has one; a ``ValueError`` names the key."""
    node = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else cfg
    top = {k: v for k, v in node.items() if k not in GROUPS}
    _check(run_schema(), top, "")
    selfplay = node.get("selfplay")
    if isinstance(selfplay, dict):
        _check(selfplay_schema(), selfplay, "selfplay.")
    for group in ("algo", "model"):
        _check_target(node.get(group), f"{group}.")
    for part in SELFPLAY_PARTS:
        _check_target((selfplay or {}).get(part), f"selfplay.{part}.")


def _check_target(node: Any, prefix: str) -> None:
    schema = schema_of(node.get("_target_")) if isinstance(node, dict) else None
    if schema is not None:
        _check(schema, node, prefix)


def _check(schema: type, node: dict, prefix: str) -> None:
    """``node`` merged into ``schema``; then by hand what OmegaConf does not hold: a key typed ``Any`` in
    the schema (a union with a list) by its settings class's type, and a float that is not finite."""
    try:
        OmegaConf.merge(OmegaConf.structured(schema), node)
    except OmegaConfBaseException as err:
        raise ValueError(config_error(err, prefix)) from None
    own = typing.get_type_hints(schema.settings)
    for key, held in typing.get_type_hints(schema).items():
        expected = own.get(key, Any) if held is Any else held
        if key in node and expected is not Any and (held is Any or isinstance(node[key], float)):
            check_value(f"{prefix}{key}", node[key], expected)


def config_error(err: OmegaConfBaseException, prefix: str = "") -> str:
    """An OmegaConf error as one line naming the key and the bad value, and the type or the choices."""
    key = f"{prefix}{err.full_key}"
    schema = err.object_type
    if not dataclasses.is_dataclass(schema):
        return f"{key}: {str(err).splitlines()[0]}"
    if isinstance(err, ConfigKeyError | ConfigAttributeError):
        choices = sorted(f.name for f in dataclasses.fields(schema) if not f.name.startswith("_"))
        return f"{key}: unknown key; choices: {choices}"
    if isinstance(err, ValidationError):
        expected = typing.get_type_hints(schema).get(str(err.key), Any)
        return f"{key}={err.value!r}: must be {_describe(expected)}"
    return f"{key}: {str(err).splitlines()[0]}"


def composition_error(err: Exception) -> str:
    """Hydra's composition error (``ConfigCompositionException``) as one line naming the key: a refused
    type or key as ``config_error`` says it, an unknown choice with the group's choices."""
    if isinstance(err.__cause__, OmegaConfBaseException) and err.__cause__.full_key:
        return config_error(err.__cause__)
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if isinstance(err, MissingConfigException) and err.options:
        return f"{lines[0]}; choices: {', '.join(err.options)}"
    return " ".join(lines)


def compose(config_name: str, overrides: list[str]) -> DictConfig:
    """Hydra's compose API on conf/ (the schemas registered), a refused setting raised as a
    ``ValueError`` naming the key."""
    register()
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        try:
            return hydra_compose(config_name=config_name, overrides=list(overrides))
        except ConfigCompositionException as err:
            raise ValueError(composition_error(err)) from err
        except OverrideParseException as err:  # its message spans lines, the override as typed among them
            why = str(err.message).split(":", 1)[0]
            raise ValueError(
                f"{err.override!r}: Hydra's override grammar cannot read it ({why}); quote a value with "
                "spaces, newlines or other special characters: key='the value'"
            ) from err
