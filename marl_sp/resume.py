"""Resuming a run: its checkpoint's configuration, with what the user may change taken from the command.

A resumed run keeps what it is (its env, algorithm, model and self-play) and may change only how long and
how it runs (``RESUMABLE``). Running the same command again into a run dir continues that run; a command
with other settings is refused, naming each key that differs.

A checkpoint is data from wherever the run dir came from: ``check_checkpoint`` holds its own values to
their types before anything reads them (the learners' and self-play's states are held to the built run's,
``marl_sp.train.Training.restore``), each failure a ``CheckpointError`` naming the file and the key.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf

from marl_sp.building import check_mapping, check_numbers, check_range, check_value
from marl_sp.run import CheckpointError
from marl_sp.schemas import RunSettings
from marl_sp.selfplay.roles import upgrade_role_config
from marl_sp.stored import check_stored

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


#: The counters of a checkpoint and their types (a checkpoint of an earlier version may lack some).
COUNTERS = {"iteration": int, "env_steps": int, "agent_steps": int, "extra_env_steps": int, "wall_s": float}
#: The keys of the random generators' state a checkpoint holds: ``GlobalRNGState``'s, or those checkpoints of
#: earlier versions of this project have (``marl_sp.train.restore_rng`` reads both).
RNG_LAYOUTS = (("python", "numpy", "torch_cpu"), ("python_version", "python", "numpy", "torch"))


def check_checkpoint(saved: dict, path: Any) -> None:
    """A checkpoint's own values (``load_checkpoint`` found its keys), before a run resumes from it: the
    iteration and counters, whole numbers >= 0 (the wall time a number), the learners and self-play states
    mappings by group, the recent episodes records of numbers, the random generators' state of a known
    layout, the wandb id and the iterations resumed at; a ``CheckpointError`` names ``path`` and the key."""
    try:
        check_value("iteration", saved["iteration"], int)
        check_range("iteration", saved["iteration"], 0)
        counters = saved["counters"]
        check_mapping("counters", counters, (), COUNTERS)
        for key, kind in COUNTERS.items():
            if key in counters:
                check_value(f"counters.{key}", counters[key], kind)
                check_range(f"counters.{key}", counters[key], 0)
        if counters.get("iteration", saved["iteration"]) != saved["iteration"]:
            raise ValueError(
                f"counters.iteration={counters['iteration']}: must be iteration={saved['iteration']}"
            )
        for key in ("learners", "selfplay"):
            check_mapping(key, saved.get(key))
            for group, state in saved[key].items():
                check_mapping(f"{key}.{group}", state)
        check_value("recent_episodes", saved.get("recent_episodes"), list)
        for i, record in enumerate(saved["recent_episodes"]):
            check_mapping(f"recent_episodes[{i}]", record)
            check_numbers(f"recent_episodes[{i}]", record)
        rng = saved.get("rng")
        check_mapping("rng", rng)
        if not any(all(k in rng for k in layout) for layout in RNG_LAYOUTS):
            held, layout = sorted(map(str, rng)), list(RNG_LAYOUTS[0])
            raise ValueError(f"rng: holds {held}, not the random generators' state ({layout})")
        check_value("wandb_id", saved.get("wandb_id"), str | None)
        check_value("resumed_at", saved.get("resumed_at", []), list[int])
    except ValueError as err:
        raise CheckpointError(f"{path}: {err}") from None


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
