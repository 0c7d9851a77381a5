"""A run directory: its layout, its one writer, its logs and checkpoint, its status and configuration.

Everything that reads or writes a run dir goes through here, so that there is one answer to "where is
it", "who may write it", "how far did it get" and "what of it can be trusted":

- ``RunDir.writing()`` holds an exclusive lock (``filelock``) for the whole time a process writes there; a
  second writer fails at once, naming the holder's pid and host. The kernel drops the lock of a process
  that dies, so a killed run's lock is simply taken over. Taking it also deletes the temporary files a
  killed writer left (``.*.tmp``). A lock file deleted or replaced under its writer would let a second
  writer in: the writer checks it before each iteration's writes (``check_lock``) and stops.
- ``atomic_path`` is the one way anything here is written: into a temporary name next to the target,
  flushed, then renamed over it, so a kill at any moment leaves the old version or the new one.
- a run dir may come from someone else: every write or delete in it (``inside``) first follows the links
  on the way and refuses a path that leaves the run dir, so a link planted there writes nothing outside.
- ``RunDir.truncate_logs`` cuts every log (``metrics.csv``, ``menagerie.jsonl``) back to a checkpoint's
  iteration and drops lines torn by a kill, so a resumed run neither loses nor repeats an entry.
- checkpoints hold plain data only and load with ``torch.load(weights_only=True)``; a file that does not
  load is an error naming it.
- ``run.json`` says what became of the run: running, complete, stopped by a signal,
  crashed (with the error), and its configuration (as data); ``marl_sp.runs.find_runs`` reads it for
  ``report`` and ``evaluate``.
- a run dir may come from someone else: every file in it is read through ``read_file``, which takes
  regular files only (no device, FIFO or link out of the run dir) within a size bound, and a file that is
  too large, too deeply nested or not what it should be is a ``RunDirError`` naming it.
  ``marl_sp.runs.find_runs`` lists such a run as unreadable, with that message, and reads the others.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import socket
import stat
import time
import uuid
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from filelock import FileLock, Timeout
from omegaconf import OmegaConf

from marl_sp.building import check_value

LAST = "last.pt"
TMP_SUFFIX = ".tmp"
#: The exit code of a run stopped by SIGTERM or SIGINT at an iteration boundary, its checkpoint written:
#: resume it (75 is ``EX_TEMPFAIL``, "try again later").
EXIT_STOPPED = 75
#: What ``run.json`` may say; "running" of a run whose lock nobody holds means it was killed.
STATES = ("running", "complete", "stopped", "crashed")


class RunDirLocked(RuntimeError):
    """Another process is writing in this run dir."""


class RunDirError(RuntimeError):
    """A file of a run dir that cannot be read as what it should be; the message names it and why."""


class LockLost(RuntimeError):
    """The lock file of the run dir this process writes was deleted or replaced: another writer may be in."""


class CheckpointError(RunDirError):
    """A checkpoint file that cannot be read as one."""


class LinkLeavesRunDir(PermissionError):
    """A path in a run dir that a link leads out of it: nothing is written or deleted through it."""


# Bounds on what a run dir's files may hold, far above what any real run writes, so that a stranger's run
# dir cannot make a reader hang or exhaust memory.
#: metrics.csv and menagerie.jsonl: a 140k-step study's metrics.csv is ~1 MB.
MAX_LOG_BYTES = 256 * 2**20
#: a line of a log: a metrics row is a few KB; a menagerie line lists the members, ~40 bytes each.
MAX_LINE_CHARS = 2**20
#: run.json, .hydra/config.yaml, a snapshot's meta.json, .lock: a few KB each.
MAX_TEXT_BYTES = 2**20
#: a checkpoint, or one tensor of a snapshot: the paper's networks are a few MB.
MAX_BINARY_BYTES = 2**30
#: levels of mappings and lists in a JSON or YAML file: a configuration nests 4.
MAX_DEPTH = 32


# ---------------------------------------------------------------- writing safely


def inside(root: str | os.PathLike | None, path: str | os.PathLike) -> Path:
    """``path``, checked to stay in the run dir ``root`` once every link on the way is followed (a
    dangling one too); None: no run dir, nothing to check. A run dir received from someone else may hold
    links planted to make a write or a delete land outside it."""
    path = Path(path)
    if root is None:
        return path
    try:
        real = path.resolve()
        leaves = not real.is_relative_to(Path(root).resolve())
    except (OSError, RuntimeError):  # a loop of links
        real, leaves = "a loop of links", True
    if leaves:
        raise LinkLeavesRunDir(
            f"{path} leads through a link leaving the run dir {root} (to {real}): nothing is written or "
            "deleted through it; remove the link"
        )
    return path


@contextmanager
def atomic_path(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Iterator[Path]:
    """A temporary path next to ``path`` to write a file or a folder at; renamed over ``path`` on success.

    The temporary is flushed to disk before the rename, so after a crash a file ``path`` is either its
    old content or the new one; a failed write leaves ``path`` as it was and removes the temporary. A
    folder cannot be renamed over another: an old one is removed first (only the menagerie replaces
    folders, and only the void ones of a run killed after its checkpoint). ``root``: the run dir
    ``path`` must stay in (``inside``).
    """
    path = inside(root, path)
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
            delete(path, root)
        os.replace(tmp, path)
    except BaseException:
        delete(tmp)
        raise


def delete(path: str | os.PathLike, root: str | os.PathLike | None = None) -> None:
    """Remove a file, a link (never what it leads to) or a folder, if there is one; ``root``: the run dir
    ``path`` must stay in (``inside``)."""
    path = inside(root, path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def output_root(out: str | os.PathLike, sources: list[str | os.PathLike]) -> Path | None:
    """The run or sweep dir among ``sources`` (what report or evaluate read) that the output folder ``out``
    lies in, which its files must stay in (``inside``); None for a folder elsewhere, the user's own."""
    out = Path(os.path.abspath(out))
    return next((Path(s) for s in sources if out.is_relative_to(os.path.abspath(s))), None)


#: Characters that Markdown or HTML read as markup: backslash-escaped where text from a run dir enters it.
MARKDOWN_SPECIAL = "\\`*[]<>|&"


def markdown_text(value: Any) -> str:
    """``value`` as text for one line (or table cell) of Markdown: text from a run dir (a config's names, a
    path, an error) cannot end the line or the cell, nor start a link, HTML or a code span."""
    text = "".join(c if c.isprintable() else " " for c in str(value))  # line breaks, controls
    return "".join("\\" + c if c in MARKDOWN_SPECIAL else c for c in text)


def write_text(path: str | os.PathLike, text: str, root: str | os.PathLike | None = None) -> None:
    with atomic_path(path, root) as tmp:
        tmp.write_text(text)


def append_text(path: str | os.PathLike, text: str, root: str | os.PathLike | None = None) -> None:
    """Append ``text`` to a log, flushed to disk; ``root``: the run dir it must stay in (``inside``)."""
    path = inside(root, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


# ---------------------------------------------------------------- reading within bounds


def read_file(path: str | os.PathLike, limit: int, root: str | os.PathLike | None = None) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes inside the folder ``root`` (its own
    folder by default); anything else (a device, a FIFO, a folder, a link out of ``root``, a larger file)
    is a ``RunDirError`` naming it, raised before anything is read. A missing file is FileNotFoundError."""
    path = Path(path)
    root = Path(root) if root is not None else path.parent
    try:
        inside(root, path)
    except LinkLeavesRunDir:
        raise RunDirError(
            f"{path} is a link out of {root}: a run dir's files are read only inside it"
        ) from None
    try:
        # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise
    except OSError as err:
        raise RunDirError(f"{path} cannot be opened ({err.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise RunDirError(f"{path} is not a regular file (a device, FIFO, socket or folder)")
        if info.st_size > limit:
            raise RunDirError(f"{path} holds {info.st_size} bytes, more than the {limit} allowed")
        data = f.read(limit + 1)
    if len(data) > limit:  # it grew while being read
        raise RunDirError(f"{path} holds more than the {limit} bytes allowed")
    return data


def read_text(
    path: str | os.PathLike, limit: int = MAX_TEXT_BYTES, root: str | os.PathLike | None = None
) -> str:
    """``read_file`` as UTF-8 text whose lines are at most ``MAX_LINE_CHARS`` long."""
    try:
        text = read_file(path, limit, root).decode()
    except UnicodeDecodeError as err:
        raise RunDirError(f"{path} is not UTF-8 text (byte {err.start})") from None
    if max(map(len, text.splitlines()), default=0) > MAX_LINE_CHARS:
        raise RunDirError(f"{path} has a line longer than {MAX_LINE_CHARS} characters")
    return text


def parse_json(text: str, path: str | os.PathLike) -> Any:
    """JSON text of ``path`` as data at most ``MAX_DEPTH`` levels deep; ValueError if it does not parse."""
    try:
        data = json.loads(text)
    except RecursionError:  # deeper than the parser's stack, so deeper than MAX_DEPTH too
        raise _too_deep(path) from None
    check_depth(data, path)
    return data


def check_depth(data: Any, path: str | os.PathLike, depth: int = 0) -> None:
    """Mappings and lists in ``data`` nest at most ``MAX_DEPTH`` levels (readers recurse into them)."""
    if depth > MAX_DEPTH:
        raise _too_deep(path)
    if isinstance(data, dict):
        data = list(data.values())
    if isinstance(data, list | tuple):
        for item in data:
            if isinstance(item, dict | list | tuple):
                check_depth(item, path, depth + 1)


def _too_deep(path: str | os.PathLike) -> RunDirError:
    return RunDirError(f"{path} nests mappings or lists deeper than {MAX_DEPTH} levels")


# ---------------------------------------------------------------- logs


def read_csv(
    path: str | os.PathLike, root: str | os.PathLike | None = None
) -> tuple[list[str], list[list[str]], bool]:
    """(header, whole rows, torn) of a CSV log (``read_file`` within ``root``): a last line without its
    newline, or a row with another number of cells than the header (two rows merged by a kill), is torn
    and left out."""
    path = Path(path)
    if not path.exists():
        return [], [], False
    lines = read_text(path, MAX_LOG_BYTES, root).splitlines(keepends=True)
    torn = bool(lines) and not lines[-1].endswith("\n")
    if torn:
        lines = lines[:-1]
    try:
        rows = list(csv.reader(lines))
    except csv.Error as err:
        raise RunDirError(f"{path} cannot be read as a CSV log ({err})") from None
    if not rows:
        return [], [], torn
    header, body = rows[0], rows[1:]
    whole = [r for r in body if len(r) == len(header)]
    return header, whole, torn or len(whole) < len(body)


def write_csv(
    path: str | os.PathLike, header: list[str], rows: list[list[Any]], root: str | os.PathLike | None = None
) -> None:
    write_text(path, csv_lines([header, *rows]), root)


def csv_lines(rows: list[list[Any]]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    return buffer.getvalue()


def read_jsonl(path: str | os.PathLike, root: str | os.PathLike | None = None) -> tuple[list[Any], bool]:
    """(records, torn) of a JSON-lines log (``read_file`` within ``root``); lines that do not parse (torn
    by a kill) are left out."""
    path = Path(path)
    if not path.exists():
        return [], False
    records, torn = [], False
    for line in read_text(path, MAX_LOG_BYTES, root).splitlines(keepends=True):
        try:
            if not line.endswith("\n"):
                raise ValueError("no newline")
            records.append(parse_json(line, path))
        except ValueError:
            torn = True
    return records, torn


def read_events(path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """The events of a ``menagerie.jsonl`` (``read_jsonl``); a record that is not a mapping with an integer
    ``iteration``, a string ``event`` and a string (or no) ``group`` is a ``RunDirError`` naming the file."""
    records, _ = read_jsonl(path, root)
    for number, record in enumerate(records, 1):
        if not (
            isinstance(record, dict)
            and _is_int(record.get("iteration"))
            and isinstance(record.get("event"), str)
            and isinstance(record.get("group"), str | None)
        ):
            raise RunDirError(
                f"{path}: record {number} is no menagerie event (a mapping with an integer iteration, a "
                f"string event and group): {json.dumps(record)[:100]}"
            )
    return records


#: The columns of a run's ``candidates.csv``: per gated candidate (``group``, its snapshot ``id``, the
#: ``iteration`` it was gated at, the gate's ``event`` and ``gate_score``), the independent evaluation's
#: ``reward_per_agent`` and ``hits_per_agent`` (empty where the env's task counts no hits) over its
#: ``episodes``, played from ``seed``.
CANDIDATE_FIELDS = (
    "group",
    "id",
    "iteration",
    "event",
    "gate_score",
    "reward_per_agent",
    "hits_per_agent",
    "episodes",
    "seed",
)
_CANDIDATE_TYPES = {"id": int, "iteration": int, "episodes": int, "seed": int}


def read_candidates(path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """The rows of a ``candidates.csv`` (``read_csv`` within ``root``; none if there is no file), typed:
    integers, floats (an empty cell is NaN) and strings (``group``, ``event``). A file without
    ``CANDIDATE_FIELDS`` as its header, with torn rows or with a cell that is not its column's type is a
    ``RunDirError`` naming the file, the row and the column."""
    header, rows, torn = read_csv(path, root)
    if not header and not rows:
        return []
    if tuple(header) != CANDIDATE_FIELDS or torn:
        why = "torn rows" if torn else f"the header {header[:12]}"
        raise RunDirError(f"{path} is no candidates table ({why}); its columns are {list(CANDIDATE_FIELDS)}")
    out = []
    for number, row in enumerate(rows, 1):
        record: dict[str, Any] = {}
        for name, cell in zip(CANDIDATE_FIELDS, row, strict=True):
            kind = _CANDIDATE_TYPES.get(name, str if name in ("group", "event") else float)
            try:
                record[name] = math.nan if kind is float and cell == "" else kind(cell)
            except ValueError:
                raise RunDirError(
                    f"{path}: row {number}, column {name}: {cell[:40]!r} is not {kind.__name__}"
                ) from None
        out.append(record)
    return out


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def append_jsonl(
    path: str | os.PathLike, record: dict[str, Any], root: str | os.PathLike | None = None
) -> None:
    append_text(path, json.dumps(record) + "\n", root)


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

    def kept_candidates(self, group: str) -> Path:
        """The folder of a group's gated candidates, kept with ``selfplay.keep_candidates``."""
        return self.path / "candidates" / group

    @property
    def candidates(self) -> Path:
        """The independent evaluation of the kept candidates (``marl_sp.evaluate candidates``)."""
        return self.path / "candidates.csv"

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

        The lock file names its holder (pid, host, since when) for the error a second writer gets. A run
        dir whose own parts are links leaving it is refused before anything is written (``inside``).
        """
        self.path.mkdir(parents=True, exist_ok=True)
        layout = (self.lock_file, self.status_file, self.metrics, self.menagerie_log, self.checkpoint)
        for part in (*layout, self.path / "menagerie", self.path / "candidates"):
            inside(self.path, part)
        lock = FileLock(self.lock_file, timeout=0, preserve_lock_file=True)
        try:
            lock.acquire()
        except Timeout:
            try:
                holder = parse_json(read_text(self.lock_file) or "{}", self.lock_file)
            except (OSError, ValueError, RunDirError):
                holder = {}
            holder = holder if isinstance(holder, dict) else {}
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
            delete(path, self.path)

    # ------------------------------------------------------------------ status
    def write_status(self, state: str, **fields: Any) -> None:
        if state not in STATES:
            raise ValueError(f"unknown run state {state!r}; choices: {list(STATES)}")
        status = {"state": state, "time": _now(), **fields}
        write_text(self.status_file, json.dumps(status, indent=1) + "\n", self.path)

    def read_status(self) -> dict[str, Any] | None:
        """``run.json`` (None if there is none); one that is not what ``write_status`` writes is a
        ``RunDirError`` naming it."""
        if not self.status_file.exists():
            return None
        try:
            status = parse_json(read_text(self.status_file, root=self.path), self.status_file)
        except ValueError as err:
            raise RunDirError(f"{self.status_file} is not JSON ({err})") from None
        if not isinstance(status, dict):
            raise RunDirError(f"{self.status_file} is not a mapping but {type(status).__name__}")
        try:
            expected_types = {
                "iterations": int,
                "config": dict,
                "error": str,
                "signal": str,
                "resumed_at": list[int],
            }
            for key, expected in expected_types.items():
                check_value(key, status.get(key), expected | None)
        except ValueError as err:
            raise RunDirError(f"{self.status_file}: {err}") from None
        if status.get("state") not in (*STATES, None):
            raise RunDirError(f"{self.status_file}: state={status['state']!r}: choices: {list(STATES)}")
        return status

    # ------------------------------------------------------------------ logs
    def truncate_logs(self, iteration: int | None) -> None:
        """Keep the log entries of iterations up to ``iteration`` (a checkpoint's); None keeps none.

        A fresh start passes None: what a run killed before its first checkpoint logged is void. Lines
        torn by a kill are dropped either way.
        """
        if iteration is None:
            for log in (self.metrics, self.menagerie_log):
                delete(log, self.path)
            return
        if self.metrics.exists():
            header, rows, _ = read_csv(self.metrics, self.path)
            at = header.index("iteration") if "iteration" in header else None
            kept = [r for r in rows if at is not None and _number(r[at]) <= iteration]
            write_csv(self.metrics, header, kept, self.path)
        if self.menagerie_log.exists():
            records, _ = read_jsonl(self.menagerie_log, self.path)
            kept = [r for r in records if isinstance(r, dict) and _number(r.get("iteration")) <= iteration]
            write_text(self.menagerie_log, "".join(json.dumps(r) + "\n" for r in kept), self.path)

    # ------------------------------------------------------------------ checkpoint
    def save_checkpoint(self, state: dict[str, Any]) -> Path:
        """``torch.save`` of plain data (tensors, numbers, strings, lists, dicts) through ``atomic_path``."""
        with atomic_path(self.checkpoint, self.path) as tmp:
            torch.save(state, tmp)
        return self.checkpoint

    def load_checkpoint(self, map_location: str | torch.device = "cpu") -> dict[str, Any]:
        return load_checkpoint(self.checkpoint, map_location, root=self.path)


#: What every checkpoint holds; a file without them is no checkpoint of this project.
CHECKPOINT_KEYS = ("config", "iteration", "counters", "learners")


def load_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu", root: str | os.PathLike | None = None
) -> dict[str, Any]:
    """A checkpoint as plain data (``read_file`` within ``root``); never unpickles objects, and names the
    file when it cannot be read."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    data = read_file(path, MAX_BINARY_BYTES, root)
    try:
        # torch.save writes a zip archive of uncompressed entries; torch.load would also take compressed
        # ones (which may unpack to any size) and its legacy format (which allocates what its header says)
        if any(e.compress_type != zipfile.ZIP_STORED for e in zipfile.ZipFile(io.BytesIO(data)).infolist()):
            raise CheckpointError(f"{path} is not a checkpoint of this project: its entries are compressed")
        state = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except CheckpointError:
        raise
    except Exception as err:  # truncated, empty, random or foreign files fail in many ways
        raise CheckpointError(
            f"{path} cannot be read as a checkpoint ({type(err).__name__}: it is truncated, corrupted or "
            "not a checkpoint of this project, or holds objects other than plain data); restore it from a "
            "copy, or delete it to start the run over"
        ) from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path} is not a checkpoint of this project: it lacks {missing}")
    check_depth(state, path)
    return state


#: Keys of a tensordict memmap folder's meta.json that describe the folder, not a field.
_MEMMAP_META = ("shape", "device", "_type", "_format_version", "_class", "names")


def read_tensors(folder: str | os.PathLike, like: Any = None, root: str | os.PathLike | None = None):
    """A tensordict saved with ``TensorDict.memmap``, read as tensors only.

    ``TensorDict.load_memmap`` would unpickle a non-tensor field (``other.pickle``) and build the class
    that ``meta.json`` names; here a field that is not a plain tensor or a nested tensordict is an error
    naming the folder, and the tensors are copied out of their files (``read_file`` within ``root``, the
    folder by default). ``like`` (a tensordict, e.g. the parameters of the model a snapshot is for): the
    fields, dtypes and shapes meta.json declares must be its own, each checked before its file is read.
    """
    from tensordict import TensorDict

    folder = Path(folder)
    root = Path(root) if root is not None else folder

    def refuse(why: str) -> CheckpointError:
        return CheckpointError(f"snapshot folder {folder}: {why}; snapshot folders hold tensors only")

    try:
        meta = parse_json(read_text(folder / "meta.json", root=root), folder / "meta.json")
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
        nested = entry.get("type") == "TensorDict"
        if not nested:
            dtype = getattr(torch, str(entry.get("dtype", "")).removeprefix("torch."), None)
            if "type" in entry or not isinstance(dtype, torch.dtype) or entry.get("is_nested"):
                raise refuse(f"field {key!r} is not a tensor ({entry.get('type') or entry.get('dtype')})")
            shape = _shape(entry.get("shape", []), refuse, f"field {key!r}")
        if like is not None:
            model = like.get(key) if key in like.keys() else None
            declared = "a tensordict" if nested else f"{dtype} {shape}"
            if declared != _declared(model):
                raise refuse(f"field {key!r} is {declared}; the model's is {_declared(model)}")
        if nested:
            fields[key] = read_tensors(folder / key, None if like is None else like.get(key), root)
            continue
        count = math.prod(shape)
        size = count * dtype.itemsize
        if size > MAX_BINARY_BYTES:
            raise refuse(f"field {key!r} declares {size} bytes, more than the {MAX_BINARY_BYTES} allowed")
        file = folder / f"{key}.memmap"
        try:
            data = read_file(file, size, root) if count else b""
        except (OSError, RunDirError) as err:
            raise refuse(f"field {key!r}: {file.name} does not hold {size} bytes ({err})") from None
        if len(data) != size:
            raise refuse(f"field {key!r}: {file.name} does not hold {size} bytes")
        fields[key] = (
            torch.frombuffer(bytearray(data), dtype=dtype).reshape(shape).clone()
            if count
            else torch.empty(shape, dtype=dtype)
        )
    missing = [] if like is None else sorted(set(like.keys()) - set(fields))
    if missing:
        raise refuse(f"it lacks the model's fields {missing}")
    return TensorDict(fields, batch_size=_shape(meta.get("shape", []), refuse, "its batch"))


def _declared(value: Any) -> str:
    """What a field of a model's parameters is, as ``read_tensors`` compares it to a snapshot's."""
    if value is None:
        return "no field"
    return f"{value.dtype} {list(value.shape)}" if torch.is_tensor(value) else "a tensordict"


def _shape(value: Any, refuse, what: str) -> list[int]:
    """A shape from meta.json: a list of integers >= 0."""
    if not isinstance(value, list) or not all(_is_int(n) and n >= 0 for n in value):
        raise refuse(f"{what}'s shape {value!r} is not a list of integers >= 0")
    return value


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.inf  # an entry without a readable iteration is past any checkpoint


def read_config(run_dir: RunDir) -> tuple[Any, Path]:
    """The run's configuration as data, and the file it is from: the Hydra config of its job, as written
    (an interpolation stays a string: resolving one may read an environment variable), or else its
    checkpoint's; a run dir with neither is a ``RunDirError``. Nothing in it is built here."""
    path = run_dir.hydra_config
    if path.exists():
        text = read_text(path, root=run_dir.path)
        try:
            config = OmegaConf.to_container(OmegaConf.create(text), resolve=False)
        except RecursionError:
            raise _too_deep(path) from None
        except Exception as err:  # malformed YAML fails in many ways
            raise RunDirError(f"{path} cannot be read as a configuration ({type(err).__name__})") from None
        check_depth(config, path)
        return config, path
    if run_dir.checkpoint.exists():
        return load_checkpoint(run_dir.checkpoint, root=run_dir.path)["config"], run_dir.checkpoint
    raise RunDirError(
        f"{run_dir.path} holds no configuration (in run.json, .hydra/config.yaml or a checkpoint)"
    )
