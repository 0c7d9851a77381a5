"""A run directory: its layout, its one writer, its logs and checkpoint, its status, and finding runs.

Everything that reads or writes a run dir goes through here, so that there is one answer to "where is
it", "who may write it", "how far did it get" and "what of it can be trusted":

- ``RunDir.writing()`` holds an exclusive lock (``filelock``) for the whole time a process writes there; a
  second writer fails at once, naming the holder's pid and host. The kernel drops the lock of a process
  that dies, so a killed run's lock is simply taken over. Taking it also deletes the temporary files a
  killed writer left (``.*.tmp``). A lock file deleted or replaced under its writer would let a second
  writer in: the writer checks it before each iteration's writes (``check_lock``) and stops.
- ``atomic_path`` is the one way anything here is written: into a temporary name next to the target,
  flushed, then renamed over it, so a kill at any moment leaves the old version or the new one.
- ``RunDir.truncate_logs`` cuts every log (``metrics.csv``, ``menagerie.jsonl``) back to a checkpoint's
  iteration and drops lines torn by a kill, so a resumed run neither loses nor repeats an entry.
- checkpoints hold plain data only and load with ``torch.load(weights_only=True)``; a file that does not
  load is an error naming it.
- ``run.json`` says what became of the run: running, complete, stopped by a signal,
  crashed (with the error), and its configuration (as data); ``find_runs`` reads it for ``report`` and
  ``evaluate``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from filelock import FileLock, Timeout

LAST = "last.pt"
TMP_SUFFIX = ".tmp"
#: The exit code of a run stopped by SIGTERM or SIGINT at an iteration boundary, its checkpoint written:
#: resume it (75 is ``EX_TEMPFAIL``, "try again later").
EXIT_STOPPED = 75
#: What ``run.json`` may say; "running" of a run whose lock nobody holds means it was killed.
STATES = ("running", "complete", "stopped", "crashed")


class RunDirLocked(RuntimeError):
    """Another process is writing in this run dir."""


class LockLost(RuntimeError):
    """The lock file of the run dir this process writes was deleted or replaced: another writer may be in."""


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read as one."""


# ---------------------------------------------------------------- writing safely


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path next to ``path`` to write a file or a folder at; renamed over ``path`` on success.

    The temporary is flushed to disk before the rename, so after a crash a file ``path`` is either its
    old content or the new one; a failed write leaves ``path`` as it was and removes the temporary. A
    folder cannot be renamed over another: an old one is removed first (only the menagerie replaces
    folders, and only the void ones of a run killed after its checkpoint).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}{TMP_SUFFIX}")
    try:
        yield tmp
        for file in [tmp] if tmp.is_file() else [p for p in tmp.rglob("*") if p.is_file()]:
            fd = os.open(file, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        if path.is_dir():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


# ---------------------------------------------------------------- logs


def read_csv(path: str | os.PathLike) -> tuple[list[str], list[list[str]], bool]:
    """(header, whole rows, torn) of a CSV log: a last line without its newline, or a row with another
    number of cells than the header (two rows merged by a kill), is torn and left out."""
    path = Path(path)
    if not path.exists():
        return [], [], False
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    torn = bool(lines) and not lines[-1].endswith("\n")
    if torn:
        lines = lines[:-1]
    rows = list(csv.reader(lines))
    if not rows:
        return [], [], torn
    header, body = rows[0], rows[1:]
    whole = [r for r in body if len(r) == len(header)]
    return header, whole, torn or len(whole) < len(body)


def write_csv(path: str | os.PathLike, header: list[str], rows: list[list[Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    write_text(path, buffer.getvalue())


def read_jsonl(path: str | os.PathLike) -> tuple[list[dict[str, Any]], bool]:
    """(records, torn) of a JSON-lines log; lines that do not parse (torn by a kill) are left out."""
    path = Path(path)
    if not path.exists():
        return [], False
    records, torn = [], False
    for line in path.read_text().splitlines(keepends=True):
        try:
            if not line.endswith("\n"):
                raise ValueError("no newline")
            records.append(json.loads(line))
        except ValueError:
            torn = True
    return records, torn


def append_jsonl(path: str | os.PathLike, record: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


# ---------------------------------------------------------------- the run dir


class RunDir:
    """The files of one training run, and the rules for writing them."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._held: tuple[int, int] | None = None  # (device, inode) of the lock file while writing()

    # ------------------------------------------------------------------ layout
    @property
    def checkpoint(self) -> Path:
        return self.path / "checkpoints" / LAST

    @property
    def metrics(self) -> Path:
        return self.path / "metrics.csv"

    @property
    def menagerie_log(self) -> Path:
        return self.path / "menagerie.jsonl"

    def menagerie(self, group: str) -> Path:
        """The folder of a group's snapshots."""
        return self.path / "menagerie" / group

    @property
    def status_file(self) -> Path:
        return self.path / "run.json"

    @property
    def lock_file(self) -> Path:
        return self.path / ".lock"

    @property
    def hydra_config(self) -> Path:
        return self.path / ".hydra" / "config.yaml"

    # ------------------------------------------------------------------ one writer
    @contextmanager
    def writing(self) -> Iterator[RunDir]:
        """Hold the run dir's lock while the block writes there; fail at once if another process does.

        The lock file names its holder (pid, host, since when) for the error a second writer gets.
        """
        self.path.mkdir(parents=True, exist_ok=True)
        lock = FileLock(self.lock_file, timeout=0, preserve_lock_file=True)
        try:
            lock.acquire()
        except Timeout:
            try:
                holder = json.loads(self.lock_file.read_text() or "{}")
            except (OSError, ValueError):
                holder = {}
            raise RunDirLocked(
                f"{self.path} is being written by another run (pid {holder.get('pid', '?')} on host "
                f"{holder.get('host', '?')}, since {holder.get('since', '?')}); wait for it to end, or "
                f"choose another run dir. Do not delete {self.lock_file.name} while that run lives: a second "
                "writer would mix its logs and checkpoints with the first one's"
            ) from None
        try:
            # the holder's name in the lock file itself: the one file a second writer can trust to be
            # about the current holder (a dead holder's lock, with its stale name, is simply taken over)
            owner = {"pid": os.getpid(), "host": socket.gethostname(), "since": _now()}
            with open(self.lock_file, "w") as f:
                f.write(json.dumps(owner))
                held = os.fstat(f.fileno())
            self._held = (held.st_dev, held.st_ino)
            self.remove_leftovers()
            yield self
        finally:
            self._held = None
            lock.release()

    def check_lock(self) -> None:
        """Fail (``LockLost``) unless the lock file this process took in ``writing()`` is still in place.

        flock locks an inode, not a name: once the file is deleted or replaced, a second writer can take a
        lock on a new file of the same name. One ``stat``, cheap enough before every iteration's writes.
        """
        try:
            now = os.stat(self.lock_file)
        except FileNotFoundError:
            now = None
        if self._held is None or now is None or (now.st_dev, now.st_ino) != self._held:
            raise LockLost(
                f"{self.lock_file} was deleted or replaced while this process was writing {self.path}: "
                "another run may be writing there now, so this one stops without writing again (its last "
                f"checkpoint stays). Never delete {self.lock_file.name} of a live run"
            )

    def is_being_written(self) -> bool:
        """Whether some process holds the run dir's lock now."""
        if not self.lock_file.exists():
            return False
        try:
            with FileLock(self.lock_file, timeout=0, preserve_lock_file=True):
                return False
        except Timeout:
            return True
        except OSError:  # a read-only copy of a run dir: nobody writes there
            return False

    def remove_leftovers(self) -> None:
        """Delete what writers killed mid-write left: temporaries of ``atomic_path``, and those of older
        versions of this code (``checkpoints/.last.pt.XXXX``, ``metrics.csv.tmp``, ...)."""
        leftovers = [p for p in self.path.rglob(f".*{TMP_SUFFIX}")]
        leftovers += list(self.checkpoint.parent.glob(f".{LAST}.*"))
        leftovers += [self.path / "metrics.csv.tmp", self.path / "menagerie.jsonl.tmp"]
        for path in leftovers:
            _remove(path)

    # ------------------------------------------------------------------ status
    def write_status(self, state: str, **fields: Any) -> None:
        if state not in STATES:
            raise ValueError(f"unknown run state {state!r}; choices: {list(STATES)}")
        status = {"state": state, "time": _now(), **fields}
        write_text(self.status_file, json.dumps(status, indent=1) + "\n")

    def read_status(self) -> dict[str, Any] | None:
        try:
            status = json.loads(self.status_file.read_text())
        except (OSError, ValueError):
            return None
        return status if isinstance(status, dict) else None

    # ------------------------------------------------------------------ logs
    def truncate_logs(self, iteration: int | None) -> None:
        """Keep the log entries of iterations up to ``iteration`` (a checkpoint's); None keeps none.

        A fresh start passes None: what a run killed before its first checkpoint logged is void. Lines
        torn by a kill are dropped either way.
        """
        if iteration is None:
            for log in (self.metrics, self.menagerie_log):
                log.unlink(missing_ok=True)
            return
        if self.metrics.exists():
            header, rows, _ = read_csv(self.metrics)
            at = header.index("iteration") if "iteration" in header else None
            kept = [r for r in rows if at is not None and _number(r[at]) <= iteration]
            write_csv(self.metrics, header, kept)
        if self.menagerie_log.exists():
            records, _ = read_jsonl(self.menagerie_log)
            kept = [r for r in records if isinstance(r, dict) and _number(r.get("iteration")) <= iteration]
            write_text(self.menagerie_log, "".join(json.dumps(r) + "\n" for r in kept))

    # ------------------------------------------------------------------ checkpoint
    def save_checkpoint(self, state: dict[str, Any]) -> Path:
        """``torch.save`` of plain data (tensors, numbers, strings, lists, dicts) through ``atomic_path``."""
        with atomic_path(self.checkpoint) as tmp:
            torch.save(state, tmp)
        return self.checkpoint

    def load_checkpoint(self, map_location: str | torch.device = "cpu") -> dict[str, Any]:
        return load_checkpoint(self.checkpoint, map_location)


#: What every checkpoint holds; a file without them is no checkpoint of this project.
CHECKPOINT_KEYS = ("config", "iteration", "counters", "learners")


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint as plain data; never unpickles objects, and names the file when it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # truncated, empty, random or foreign files fail in many ways
        raise CheckpointError(
            f"{path} cannot be read as a checkpoint ({type(err).__name__}: it is truncated, corrupted or "
            "not a checkpoint of this project, or holds objects other than plain data); restore it from a "
            "copy, or delete it to start the run over"
        ) from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path} is not a checkpoint of this project: it lacks {missing}")
    return state


#: Keys of a tensordict memmap folder's meta.json that describe the folder, not a field.
_MEMMAP_META = ("shape", "device", "_type", "_format_version", "_class", "names")


def read_tensors(folder: str | os.PathLike):
    """A tensordict saved with ``TensorDict.memmap``, read as tensors only.

    ``TensorDict.load_memmap`` would unpickle a non-tensor field (``other.pickle``) and build the class
    that ``meta.json`` names; here a field that is not a plain tensor or a nested tensordict is an error
    naming the folder, and the tensors are copied out of their files.
    """
    from tensordict import TensorDict

    folder = Path(folder)

    def refuse(why: str) -> CheckpointError:
        return CheckpointError(f"snapshot folder {folder}: {why}; snapshot folders hold tensors only")

    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError) as err:
        raise refuse(f"no readable meta.json ({type(err).__name__})") from None
    if not isinstance(meta, dict):
        raise refuse("meta.json is not a mapping")
    fields: dict[str, Any] = {}
    for key, entry in meta.items():
        if key in _MEMMAP_META:
            continue
        if not isinstance(entry, dict) or not key or "/" in key or key in (".", ".."):
            raise refuse(f"field {key!r} is not a tensor")
        if entry.get("type") == "TensorDict":
            fields[key] = read_tensors(folder / key)
            continue
        dtype = getattr(torch, str(entry.get("dtype", "")).removeprefix("torch."), None)
        if "type" in entry or not isinstance(dtype, torch.dtype) or entry.get("is_nested"):
            raise refuse(f"field {key!r} is not a tensor ({entry.get('type') or entry.get('dtype')})")
        shape = [int(n) for n in entry.get("shape", [])]
        count = math.prod(shape)
        file = folder / f"{key}.memmap"
        expected = count * dtype.itemsize
        if count and (not file.is_file() or file.stat().st_size != expected):
            raise refuse(f"field {key!r}: {file.name} does not hold {expected} bytes")
        data = file.read_bytes() if count else b""
        fields[key] = (
            torch.frombuffer(bytearray(data), dtype=dtype).reshape(shape).clone()
            if count
            else torch.empty(shape, dtype=dtype)
        )
    return TensorDict(fields, batch_size=[int(n) for n in meta.get("shape", [])])


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.inf  # an entry without a readable iteration is past any checkpoint


# ---------------------------------------------------------------- finding runs


@dataclass
class Run:
    """A run dir as ``report`` and ``evaluate`` see it: what it ran, how far it got, its metrics."""

    path: Path
    config: dict[str, Any]
    status: str  # complete, incomplete, crashed, running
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

    @property
    def complete(self) -> bool:
        return self.status == "complete" and not self.torn


def is_run_dir(path: Path) -> bool:
    run = RunDir(path)
    return run.checkpoint.is_file() or run.hydra_config.is_file() or run.status_file.is_file()


def find_runs(paths: list[str | os.PathLike], max_depth: int = 3) -> list[Run]:
    """Every run dir given, or at most ``max_depth`` levels below the given folders, labelled and in order.

    A run dir is a folder with a checkpoint, a Hydra config or a ``run.json``. Its status comes from
    ``run.json``, its metrics and its budget: complete; incomplete (stopped, killed or still running, and
    how far); crashed (with the error, also a job that never logged a row).
    """
    dirs: list[Path] = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise FileNotFoundError(f"{path} does not exist or is not a directory")
        found, level = [], [path]
        for _ in range(max_depth + 1):
            found += [d for d in level if is_run_dir(d)]
            level = sorted(
                c for d in level if not is_run_dir(d) for c in d.iterdir() if c.is_dir() and c.name[0] != "."
            )
        if not found:
            raise FileNotFoundError(
                f"no training run in {path}: no folder up to {max_depth} levels below it holds "
                f"checkpoints/{LAST}, .hydra/config.yaml or run.json"
            )
        dirs += sorted(found)
    runs = [read_run(d) for d in dict.fromkeys(dirs)]
    # the Hydra dir of a `resume=<run>` job only logs that job: its run is the one it resumed
    runs = [r for r in runs if not (r.config.get("resume") and not RunDir(r.path).metrics.exists())]
    assign_labels(runs)
    return sorted(runs, key=_order_key)


def read_run(path: Path) -> Run:
    """One run dir, its status judged (labels still unset)."""
    run_dir = RunDir(path)
    header, rows, torn = read_csv(run_dir.metrics)
    columns = {c: np.array([_cell(r[i]) for r in rows]) for i, c in enumerate(header)}
    status = run_dir.read_status() or {}
    config = status.get("config") or _read_config(run_dir)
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
    )
    if kind != "complete":
        run.warnings.append(f"{path}: {detail}")
    if torn:
        run.warnings.append(f"{path}: metrics.csv has torn lines (a killed write); read its whole rows")
    return run


def _cell(cell: str) -> float:
    try:
        return float(cell)
    except ValueError:
        return math.nan


def _read_config(run_dir: RunDir) -> dict[str, Any]:
    """The run's configuration as data: the Hydra config of its job (interpolations resolved where they
    can be), or else its checkpoint's. Nothing in it is built here."""
    from omegaconf import OmegaConf

    if run_dir.hydra_config.is_file():
        cfg = OmegaConf.load(run_dir.hydra_config)
        try:
            return OmegaConf.to_container(cfg, resolve=True)
        except Exception:  # unresolvable interpolations, e.g. ${hydra:...}, take many shapes
            return OmegaConf.to_container(cfg, resolve=False)
    try:
        return dict(load_checkpoint(run_dir.checkpoint)["config"])
    except (CheckpointError, FileNotFoundError):
        return {}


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
    """The runs to aggregate: complete ones (all but the crashed with ``include_incomplete``); a warning
    line per run that is not complete."""
    for run in runs:
        for line in run.warnings:
            print(f"warning: {line}", file=sys.stderr)
    keep = [r for r in runs if r.complete or (include_incomplete and r.status != "crashed")]
    if not keep:
        raise FileNotFoundError(
            f"no complete run among {len(runs)} (see the warnings above)"
            + ("" if include_incomplete else "; --include-incomplete also uses incomplete ones")
        )
    return keep
