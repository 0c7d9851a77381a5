"""A stored configuration (run.json's, a Hydra config's, a checkpoint's) is data from wherever the run dir
came from: before anything reads it, its shape and types are checked; before anything is built from it, also
that no value is an interpolation (resolving one could read the environment) and that it names only this
project's ``_target_``s (``marl_sp.building.TARGETS``), so nothing else it names runs.
"""

from __future__ import annotations

from typing import Any

from marl_sp.building import check_node, check_targets, check_value
from marl_sp.schemas import RunSettings
from marl_sp.selfplay.selfplay import SelfPlaySettings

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
