"""Building objects from a configuration, and the checks of the values that go in; the layer every other
module may use (it imports no other module of this project).

``build`` is the one way an object is made from a config node: Hydra's ``instantiate``, allowing only the
``_target_``s listed in ``TARGETS`` (``check_targets``: a stored config is someone else's data, and nothing
else it names runs). A key's type is checked against what its target takes (``check_node``,
``check_value``); a value's range by the built classes themselves (``check_range``). Data read back from a
run dir (a checkpoint's states) is checked against what this version writes there (``check_mapping``,
``check_like``, ``check_numbers``).
"""

from __future__ import annotations

import inspect
import math
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import OmegaConf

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


def build(node: Any, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate`` of a config node whose targets ``check_targets`` allows, surfacing a
    config group's own ``ValueError`` as it is.

    Hydra wraps every error raised while building an object; a bad value is the user's to fix, so its
    message (which names the value and the choices) should be what they see.
    """
    check_targets(node)
    try:
        return instantiate(node, _convert_="object", **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, ValueError):
            raise err.__cause__ from None
        raise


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
                f"marl_sp.building.TARGETS may be built from a configuration: {list(TARGETS)}"
            )
        for key, value in node.items():
            check_targets(value, f"{path}.{key}" if path else str(key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            check_targets(value, f"{path}[{i}]")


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


def check_bounds(key: str, value: Any, low: float, high: float, low_why: str, high_why: str) -> None:
    """``value`` a finite number in ``[low, high]``, each bound with its reason: the error names the key,
    the value, the bound it misses and the other one, e.g. ``env.map_size=1000000: must be <= 400 (the
    largest map the engine runs; at least 9: the smallest its agents fit on)``."""
    if isinstance(value, int | float) and not isinstance(value, bool) and value >= low:
        check_range(key, value, None, high, note=f"({high_why}; at least {low}: {low_why})")
    check_range(key, value, low, note=f"({low_why}; at most {high}: {high_why})")


# ---------------------------------------------------------------- data read back


def _sub(key: str, name: Any) -> str:
    return f"{key}.{name}" if key else str(name)


def check_mapping(
    key: str, value: Any, required: Iterable[Any] = (), optional: Iterable[Any] | None = None
) -> None:
    """``value`` a mapping that holds every key of ``required`` and, where ``optional`` is given, no key but
    those and ``optional``'s; else an error naming the key (``key.name``) and what it holds or may hold."""
    if not isinstance(value, Mapping):
        raise ValueError(f"{key or 'it'}: must be a mapping, not {type(value).__name__}")
    required = list(required)
    missing = [k for k in required if k not in value]
    if missing:
        raise ValueError(f"{_sub(key, missing[0])}: missing (it holds {sorted(map(str, value))})")
    if optional is not None:
        allowed = [*required, *optional]
        unknown = [k for k in value if k not in allowed]
        if unknown:
            raise ValueError(f"{_sub(key, unknown[0])}: unknown key; choices: {sorted(map(str, allowed))}")


def _tensor(value: torch.Tensor) -> str:
    return f"a {str(value.dtype).removeprefix('torch.')} tensor of shape {list(value.shape)}"


def check_like(key: str, value: Any, like: Any) -> None:
    """``value`` (data read back, e.g. a checkpoint's) laid out as ``like`` (what this version writes there):
    a mapping with exactly its keys, a list or tuple of its length, a tensor of its dtype and shape (and
    finite, a floating-point one), a plain value of its type (any finite number for a float); else an
    error naming the key (``key.name``, ``key[i]``) and what it must be."""
    if torch.is_tensor(like):
        if not torch.is_tensor(value):
            raise ValueError(f"{key}: must be {_tensor(like)}, not {type(value).__name__}")
        if value.dtype != like.dtype or value.shape != like.shape:
            raise ValueError(f"{key}: must be {_tensor(like)}, not {_tensor(value)}")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{key}: holds non-finite numbers (NaN or infinite)")
    elif isinstance(like, Mapping):
        check_mapping(key, value, like, ())
        for name, part in like.items():
            check_like(_sub(key, name), value[name], part)
    elif isinstance(like, list | tuple):
        if not isinstance(value, list | tuple) or len(value) != len(like):
            got = f"{len(value)} items" if isinstance(value, list | tuple) else type(value).__name__
            raise ValueError(f"{key}: must be a list of {len(like)} items, not {got}")
        for i, (item, part) in enumerate(zip(value, like, strict=True)):
            check_like(f"{key}[{i}]", item, part)
    else:
        check_value(key, value, float if isinstance(like, float) else type(like))


def check_numbers(key: str, value: Any) -> None:
    """``value`` plain numbers (NaN included: a statistic of no episode), in mappings by name and in lists,
    at any depth; else an error naming the key."""
    if isinstance(value, Mapping):
        for name, item in value.items():
            if not isinstance(name, str):
                raise ValueError(f"{key}: its key {name!r} is not a string")
            check_numbers(_sub(key, name), item)
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            check_numbers(f"{key}[{i}]", item)
    elif isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{key}={value!r}: must be a number")
