"""Finding runs: the run dirs that ``report``, ``evaluate`` and a sweep's parent read, each with its status
judged (complete, incomplete, crashed, running, unreadable), its stored configuration checked
(``marl_sp.stored.check_stored_config``) and its metrics, labelled by what varies among them.

A run dir may come from someone else: everything here is read through ``marl_sp.run``'s bounded readers,
and a run with a malformed file is listed as unreadable, with the ``RunDirError`` naming it, beside the
others; so is a run that fails to be read in any other way, and one that a tool fails to use
(``each_usable``): whatever is wrong in one run, the tools go on with the rest. A metrics cell that is
empty, not a number, or not finite is a missing value (NaN).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from marl_sp.run import (
    LAST,
    MAX_LOG_BYTES,
    LinkLeavesRunDir,
    RunDir,
    RunDirError,
    atomic_path,
    delete,
    output_root,
    read_candidates,
    read_config,
    read_csv,
    read_events,
    read_file,
)
from marl_sp.stored import check_stored_config


@dataclass
class Run:
    """A run dir as ``report`` and ``evaluate`` see it: what it ran, how far it got, its metrics."""

    path: Path
    config: dict[str, Any]
    status: str  # complete, incomplete, crashed, running, unreadable (not read or used: detail says why)
    detail: str  # what the status means for this run, e.g. "killed at iteration 8 of 30"
    torn: bool  # metrics.csv had torn lines (left out)
    env_steps: np.ndarray
    metrics: dict[str, np.ndarray]
    seed: int = 0
    scheme: str = "none"
    role: str | None = None
    size: int | None = None
    label: str = ""  # scheme, plus " / role" when the runs hold several roles of the scheme
    group: str = ""  # label, plus " size=N" when the runs vary selfplay.size
    name: str = ""  # one run: label and seed (and its folder where two would read the same)
    warnings: list[str] = field(default_factory=list)
    resumed_at: list[int] = field(default_factory=list)  # iterations it resumed at (run.json)
    events: list[dict[str, Any]] = field(default_factory=list)  # menagerie.jsonl, read once
    candidates: list[dict[str, Any]] = field(default_factory=list)  # candidates.csv, read once

    @property
    def complete(self) -> bool:
        return self.status == "complete" and not self.torn


def is_run_dir(path: Path) -> bool:
    run = RunDir(path)
    try:
        return run.checkpoint.exists() or run.hydra_config.exists() or run.status_file.exists()
    except OSError:  # a folder that may not be looked into
        return False


def _subfolders(folder: Path, root: Path) -> list[Path]:
    """The folders in ``folder`` to look for runs in: not hidden, and not links out of ``root`` (the
    resolved folder the search started at); none, with a warning, if it cannot be listed."""
    try:
        children = [c for c in folder.iterdir() if c.name[0] != "." and c.is_dir()]
        return [c for c in children if c.resolve().is_relative_to(root)]
    except (OSError, RuntimeError) as err:  # RuntimeError: a link loop
        print(f"warning: {folder}: not searched for runs ({err})", file=sys.stderr)
        return []


def find_runs(paths: list[str | os.PathLike], max_depth: int = 3) -> list[Run]:
    """Every run dir given, or at most ``max_depth`` levels below the given folders, labelled and in order.

    A run dir is a folder with a checkpoint, a Hydra config or a ``run.json``; links out of a given
    folder are not followed. Its status comes from ``run.json``, its metrics and its budget: complete;
    incomplete (stopped, killed or still running, and how far); crashed (with the error, also a job that
    never logged a row); unreadable (a file of it is malformed: the ``RunDirError``, which names it).
    """
    dirs: list[Path] = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise FileNotFoundError(f"{path} does not exist or is not a directory")
        found, level, root = [], [path], path.resolve()
        for _ in range(max_depth + 1):
            found += [d for d in level if is_run_dir(d)]
            level = sorted(c for d in level if not is_run_dir(d) for c in _subfolders(d, root))
        if not found:
            raise FileNotFoundError(
                f"no training run in {path}: no folder up to {max_depth} levels below it holds "
                f"checkpoints/{LAST}, .hydra/config.yaml or run.json"
            )
        dirs += sorted(found)
    unique: dict[Path, Path] = {}  # a run reached by a link too is read once
    for d in dirs:
        unique.setdefault(d.resolve(), d)
    runs = [_read_or_unreadable(d) for d in unique.values()]
    # the Hydra dir of a `resume=<run>` job only logs that job: its run is the one it resumed
    runs = [r for r in runs if not (r.config.get("resume") and not RunDir(r.path).metrics.exists())]
    assign_labels(runs)
    return sorted(runs, key=_order_key)


def _read_or_unreadable(path: Path) -> Run:
    """``read_run``; a run that fails to be read, whatever the error (a malformed file's ``RunDirError``, or
    anything else a stranger's files may cause), is an unreadable one, the error its detail."""
    try:
        return read_run(path)
    except Exception as err:
        run = Run(path, {}, "", "", False, np.array([]), {})
        mark_unreadable(run, err, "reading its files")
        return run


def why_unreadable(err: Exception, doing: str) -> str:
    """An error as one line: a ``RunDirError``'s names its file and why; any other's, its type and what was
    being done (``doing``)."""
    text = str(err) if isinstance(err, RunDirError) else f"{type(err).__name__}: {err} (while {doing})"
    return " ".join(text.split())


def mark_unreadable(run: Run, err: Exception, doing: str) -> None:
    """Make ``run`` an unreadable one (left out by ``usable_runs``): ``err`` its detail and a warning."""
    run.status, run.detail = "unreadable", f"unreadable: {why_unreadable(err, doing)}"
    run.warnings.append(f"{run.path}: {run.detail}")


Used = TypeVar("Used")


def each_usable(
    runs: list[Run], use: Callable[[Run], Used], doing: str
) -> tuple[list[tuple[Run, Used]], list[tuple[Run, Exception]]]:
    """``(run, use(run))`` for each run that ``use`` (``doing`` says what it does) does not fail on, and
    ``(run, error)`` for each other: such a run, whatever the error, is left out (``mark_unreadable``) with
    a warning line naming it and why, so that one bad run does not stop a tool from using the rest."""
    used, failed = [], []
    for run in runs:
        try:
            used.append((run, use(run)))
        except Exception as err:
            mark_unreadable(run, err, doing)
            print(f"warning: {run.warnings[-1]}", file=sys.stderr)
            failed.append((run, err))
    return used, failed


def read_run(path: Path) -> Run:
    """One run dir, its status judged (labels still unset); a malformed file is a ``RunDirError``."""
    run_dir = RunDir(path)
    header, rows, torn = read_csv(run_dir.metrics, path)
    columns = {c: np.array([_cell(r[i]) for r in rows]) for i, c in enumerate(header)}
    if not np.isfinite(columns.get("iteration", [])).all():
        raise RunDirError(f"{run_dir.metrics}: its iteration column holds cells that are no numbers")
    status = run_dir.read_status() or {}
    config, source = (status["config"], run_dir.status_file) if status.get("config") else read_config(run_dir)
    try:
        check_stored_config(config)
    except ValueError as err:
        raise RunDirError(f"{source}: {err}") from None
    events = read_events(run_dir.menagerie_log, path)  # a malformed log leaves the run out
    candidates = read_candidates(run_dir.candidates, path)  # and a malformed table
    candidates = [{k: _finite_or_nan(v) for k, v in row.items()} for row in candidates]
    done = int(columns["iteration"][-1]) if len(columns.get("iteration", [])) else 0
    planned = status.get("iterations") or _planned(config)
    state = status.get("state")
    how_far = f"iteration {done} of {planned}" if planned else f"iteration {done}"
    if state == "crashed":
        kind, detail = "crashed", f"crashed at {how_far}: {status.get('error', 'unknown error')}"
    elif not run_dir.metrics.exists() and state is None:
        kind, detail = "crashed", "crashed before its first iteration (no metrics.csv)"
    elif state == "running" and run_dir.is_being_written():
        kind, detail = "running", f"still running, at {how_far}"
    elif state == "running":
        kind, detail = "incomplete", f"killed at {how_far}"
    elif state == "stopped":
        kind, detail = "incomplete", f"stopped by {status.get('signal', 'a signal')} at {how_far}"
    elif planned and done < planned:
        kind, detail = "incomplete", f"incomplete: {how_far}"
    else:
        kind, detail = "complete", f"complete: {how_far}"
    selfplay = config.get("selfplay") or {}
    size = selfplay.get("size")
    run = Run(
        path=path,
        config=config,
        status=kind,
        detail=detail,
        torn=torn,
        env_steps=columns.pop("env_steps", np.array([])),
        metrics=columns,
        seed=int(config.get("seed") or 0),
        scheme=str(selfplay.get("name") or "none"),
        role=(selfplay.get("role") or {}).get("name"),
        size=int(size) if isinstance(size, int) else None,
        resumed_at=list(status.get("resumed_at") or []),
        events=events,
        candidates=candidates,
    )
    if kind != "complete":
        run.warnings.append(f"{path}: {detail}")
    if torn:
        run.warnings.append(f"{path}: metrics.csv has torn lines (a killed write); read its whole rows")
    return run


def _cell(cell: str) -> float:
    """A metrics cell as a number; an empty, non-numeric or non-finite one is missing (NaN)."""
    try:
        return _finite_or_nan(float(cell))
    except ValueError:
        return math.nan


def _finite_or_nan(value: Any) -> Any:
    """A float that is not finite (inf, NaN) is a missing value, NaN; anything else is itself."""
    return math.nan if isinstance(value, float) and not math.isfinite(value) else value


def _planned(config: dict[str, Any]) -> int | None:
    steps, batch = config.get("total_env_steps"), (config.get("algo") or {}).get("frames_per_batch")
    if isinstance(steps, int) and isinstance(batch, int) and batch > 0:
        return math.ceil(steps / batch)
    return None


def assign_labels(runs: list[Run]) -> None:
    """Each run's label, group and name, from what varies across all of them (one rule for every tool)."""
    roles: dict[str, set] = {}
    for r in runs:
        roles.setdefault(r.scheme, set()).add(r.role)
    varies_size = len(selfplay_sizes(runs)) > 1
    for r in runs:
        r.label = "baseline (none)" if r.scheme == "none" else r.scheme
        if len(roles[r.scheme]) > 1:
            r.label += f" / {r.role}"
        r.group = r.label + (f" size={r.size}" if varies_size and r.size is not None else "")
        r.name = f"{r.group} s{r.seed}"
    names = [r.name for r in runs]
    for r in runs:  # same scheme and seed from two sweeps: tell them apart
        if names.count(r.name) > 1:
            r.name = f"{r.name} ({r.path.name})"


def selfplay_sizes(runs: list[Run]) -> list[int]:
    return sorted({r.size for r in runs if r.scheme != "none" and r.size is not None})


SCHEME_ORDER = ("none", "naive", "max_reward")  # the paper's order; other schemes follow alphabetically


def _order_key(r: Run) -> tuple:
    rank = SCHEME_ORDER.index(r.scheme) if r.scheme in SCHEME_ORDER else len(SCHEME_ORDER)
    return (rank, r.scheme, str(r.role), r.size if r.size is not None else -1, r.seed, str(r.path))


def usable_runs(runs: list[Run], include_incomplete: bool = False) -> list[Run]:
    """The runs to aggregate: complete ones (all but the crashed and unreadable with
    ``include_incomplete``); a warning line per run that is not complete."""
    for run in runs:
        for line in run.warnings:
            print(f"warning: {line}", file=sys.stderr)
    keep = [
        r for r in runs if r.complete or (include_incomplete and r.status not in ("crashed", "unreadable"))
    ]
    if not keep:
        raise FileNotFoundError(
            f"no complete run among {len(runs)} (see the warnings above)"
            + ("" if include_incomplete else "; --include-incomplete also uses incomplete ones")
        )
    return keep


#: What a shipped run holds: everything the report reads (its rows, its gate's events, the independent
#: evaluation of its candidates, its status and configuration), a few hundred KB a run; checkpoints,
#: snapshots and kept candidates stay behind.
SHIPPED = ("metrics.csv", "menagerie.jsonl", "candidates.csv", "run.json")


def ship_runs(sweep_dir: str | os.PathLike, dest: str | os.PathLike) -> list[Path]:
    """Copy each run's ``SHIPPED`` files from a sweep into ``dest``, under the same relative folders, so that
    ``report`` rebuilds the same tables from ``dest``; every file read within bounds. The folders written."""
    sweep_dir, dest = Path(sweep_dir), Path(dest)
    written = []
    for run in find_runs([sweep_dir]):
        target = dest / run.path.relative_to(sweep_dir)
        for name in SHIPPED:
            source = run.path / name
            if source.is_file():
                data = read_file(source, MAX_LOG_BYTES, run.path)
                with atomic_path(target / name, dest) as tmp:
                    tmp.write_bytes(data)
        written.append(target)
    return written


def writable_output(out: str | os.PathLike, sources: list[str | os.PathLike]) -> Path | None:
    """Make ``out``, the folder report or evaluate writes its files in, and check that one can be written
    there, before their work (evaluate's games take minutes); the run or sweep dir among ``sources`` it
    lies in, which no link may lead its files out of (``output_root``), None for the user's own folder.
    A folder that cannot be made or written there stops the tool with one line naming it."""
    out = Path(out)
    root = output_root(out, sources)
    probe = out / ".write-test"
    try:  # made and written as its files will be: the one test of writing that holds for root too
        with atomic_path(probe, root) as tmp:
            tmp.write_bytes(b"")
        delete(probe, root)
    except LinkLeavesRunDir:
        raise  # its own message
    except OSError as err:
        raise SystemExit(
            f"error: cannot write in the output folder {out} ({err.strerror or err}); choose another "
            "with --out"
        ) from None
    return root
