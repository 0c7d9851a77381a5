"""A run directory: its layout, its one writer, its logs and checkpoint, its status and configuration.

Everything that reads or writes a run dir goes through here, so that there is one answer to "where is
it", "who may write it", "how far did it get" and "what of it can be trusted":

- ``RunDir.writing()`` holds an exclusive lock (``flock`` on ``.lock``) for the whole time a process writes
  there; a second writer fails at once, naming the holder's pid and host. The kernel drops the lock of a
  process that dies, so a killed run's lock is simply taken over. Taking it also deletes the temporary
  files a killed writer left (``.*.tmp``). A lock file deleted or replaced under its writer would let a
  second writer in: the writer checks it before each iteration's writes (``check_lock``) and stops.
- ``atomic_path`` is the one way anything here is written: into a temporary name next to the target,
  flushed, then renamed over it, so a kill at any moment leaves the old version or the new one, and a hard
  link planted at the name keeps its other file's content. Logs are appended to only when they are files
  of their own (one name), and a writer keeps each log open from its first line (``RunDir.append``).
- a run dir may come from someone else: every write, delete or read in it first follows the links on the
  way and refuses a path that leaves the run dir (``inside``), then reaches the file from the run dir's own
  descriptor, one folder at a time, following no link (``_folder``): a name swapped for a link between the
  check and the use makes the use fail, never land outside.
- ``RunDir.truncate_logs`` cuts every log (``metrics.csv``, ``menagerie.jsonl``) back to a checkpoint's
  iteration and drops lines torn by a kill, so a resumed run neither loses nor repeats an entry.
- checkpoints hold plain data only and load with ``torch.load(weights_only=True)``; a file that does not
  load is an error naming it.
- ``run.json`` says what became of the run: running, complete, stopped by a signal,
  crashed (with the error), and its configuration (as data); ``marl_sp.runs.find_runs`` reads it for
  ``report`` and ``evaluate``.
- a run dir may come from someone else: every file in it is read through ``read_file``, which takes
  regular files only (no device, FIFO or link out of the run dir) within a size bound, and a file that is
  too large, too deeply nested or not what it should be is a ``RunDirError`` naming it. YAML is read
  without aliases (``parse_yaml``: a few hundred bytes of nested aliases would expand to gigabytes).
  ``marl_sp.runs.find_runs`` lists such a run as unreadable, with that message, and reads the others.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import io
import json
import logging
import math
import os
import shutil
import socket
import stat
import sys
import time
import uuid
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import torch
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
#
# Every file of a run dir is reached from a descriptor of the run dir itself, one folder at a time, never
# following a link (``O_NOFOLLOW``): a path swapped for a link between the check and the use makes the
# use fail, not land elsewhere. Files are replaced by a rename in their folder (so a planted hard link's
# other name keeps its content) and appended to only when they have no other name.

_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC
#: Where a folder's descriptor can be named as a path (Linux): tools that take a path (``torch.save``,
#: ``savefig``, ``TensorDict.memmap``) then write into that very folder, whatever its name leads to now.
_FD_PATHS = Path("/proc/self/fd").is_dir()
#: The run dirs this process writes (``RunDir.writing``): their descriptors, taken once, by absolute path.
_writers: dict[str, RunDir] = {}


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


def _swapped(path: Path, root: Path | str, link: bool = True) -> LinkLeavesRunDir:
    """A folder on the way to ``path`` in ``root`` that is a link now (it changed since ``inside`` looked),
    or a file where a folder belongs."""
    if not link:
        return LinkLeavesRunDir(f"{path}: a folder on its way in {root} is a file: nothing is written there")
    return LinkLeavesRunDir(
        f"{path} changed into a link while it was being opened in {root}: nothing is written, deleted or "
        "read through it; remove the link"
    )


def _open_root(root: Path) -> int:
    """A descriptor of the run dir ``root``: the one its writer holds, else ``root`` opened now (created
    if missing: the user's own path, whose links are theirs)."""
    holder = _writers.get(os.path.abspath(root))
    if holder is not None and holder._fd is not None:
        return os.dup(holder._fd)
    root.mkdir(parents=True, exist_ok=True)
    return os.open(root, _DIR_FLAGS)


def _walk(fd: int, parts: tuple[str, ...], create: bool, shown: Path, root: Path | str) -> int:
    """The folder ``parts`` below the open folder ``fd`` (which is closed), opened one name at a time
    without following links; missing folders are made when ``create``."""
    for part in parts:
        try:
            try:
                child = os.open(part, _DIR_FLAGS | os.O_NOFOLLOW, dir_fd=fd)
            except FileNotFoundError:
                if not create:
                    raise
                with suppress(FileExistsError):
                    os.mkdir(part, dir_fd=fd)
                child = os.open(part, _DIR_FLAGS | os.O_NOFOLLOW, dir_fd=fd)
        except OSError as err:
            if err.errno not in (errno.ELOOP, errno.ENOTDIR):
                raise
            raise _swapped(shown, root, link=err.errno == errno.ELOOP) from None  # O_NOFOLLOW met a link
        finally:
            os.close(fd)
        fd = child
    return fd


def _folder(
    path: str | os.PathLike, root: str | os.PathLike | None, create: bool = True, follow_last: bool = False
) -> tuple[int, str]:
    """(a descriptor of ``path``'s folder, ``path``'s name in it): the folder is reached from the run dir
    ``root`` without following links once ``inside`` has checked where they lead (links that stay in the
    run dir are followed by that check); ``follow_last``: the name is resolved too (a read)."""
    path = inside(root, path)
    if root is None:
        parent = Path(os.path.abspath(path.parent))
        if create:
            parent.mkdir(parents=True, exist_ok=True)
        return os.open(parent, _DIR_FLAGS), path.name
    root = Path(root)
    real_root = root.resolve()
    target = path.resolve() if follow_last else path.parent.resolve() / path.name
    if target == real_root:
        raise IsADirectoryError(f"{path} is the run dir {root} itself, not a file in it")
    try:
        parts = target.relative_to(real_root).parts
    except ValueError:  # a link changed since inside() followed it
        raise _swapped(path, root) from None
    return _walk(_open_root(root), parts[:-1], create, path, root), parts[-1]


def _at(fd: int, name: str, shown: Path) -> Path:
    """A path for tools that take one: through the folder's descriptor where the system names one."""
    return Path(f"/proc/self/fd/{fd}/{name}") if _FD_PATHS else shown.parent / name


@contextmanager
def atomic_path(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Iterator[Path]:
    """A temporary path next to ``path`` to write a file or a folder at; renamed over ``path`` on success.

    The temporary is flushed to disk before the rename, so after a crash a file ``path`` is either its
    old content or the new one; a failed write leaves ``path`` as it was and removes the temporary. The
    rename replaces the name, never what it leads to: a link or a hard link planted there keeps the file
    it names. A folder cannot be renamed over another: an old one is removed first (only the menagerie
    replaces folders, and only the void ones of a run killed after its checkpoint). ``root``: the run dir
    ``path`` must stay in (``inside``), reached from its descriptor (``_folder``).
    """
    path = Path(path)
    fd, name = _folder(path, root)
    tmp = f".{name}.{uuid.uuid4().hex[:8]}{TMP_SUFFIX}"
    try:
        yield _at(fd, tmp, path)
        _fsync_tree(fd, tmp)
        with suppress(FileNotFoundError):
            if stat.S_ISDIR(os.stat(name, dir_fd=fd, follow_symlinks=False).st_mode):
                shutil.rmtree(name, dir_fd=fd)
        os.replace(tmp, name, src_dir_fd=fd, dst_dir_fd=fd)
        _forget_log(root, path)
    except BaseException:
        _remove(fd, tmp)
        raise
    finally:
        os.close(fd)


def _fsync_tree(fd: int, name: str) -> None:
    """Flush the file ``name`` in the folder ``fd``, or every file of the folder ``name``, to disk."""
    info = os.stat(name, dir_fd=fd, follow_symlinks=False)
    if stat.S_ISREG(info.st_mode):
        file = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=fd)
        try:
            os.fsync(file)
        finally:
            os.close(file)
    elif stat.S_ISDIR(info.st_mode):
        sub = os.open(name, _DIR_FLAGS | os.O_NOFOLLOW, dir_fd=fd)
        try:
            for entry in os.listdir(sub):
                _fsync_tree(sub, entry)
        finally:
            os.close(sub)


def _remove(fd: int, name: str) -> None:
    """Remove the file, link (never what it leads to) or folder ``name`` of the folder ``fd``, if any."""
    try:
        if stat.S_ISDIR(os.stat(name, dir_fd=fd, follow_symlinks=False).st_mode):
            shutil.rmtree(name, dir_fd=fd, ignore_errors=True)
        else:
            os.unlink(name, dir_fd=fd)
    except FileNotFoundError:
        pass


def delete(path: str | os.PathLike, root: str | os.PathLike | None = None) -> None:
    """Remove a file, a link (never what it leads to) or a folder, if there is one; ``root``: the run dir
    ``path`` must stay in (``inside``)."""
    try:
        fd, name = _folder(path, root, create=False)
    except FileNotFoundError:
        return
    try:
        _remove(fd, name)
        _forget_log(root, Path(path))
    finally:
        os.close(fd)


def make_folder(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """Make the folder ``path`` and those above it (if missing); ``path``. In the run dir ``root`` each
    one is made from the folder above's descriptor, following no link (``_folder``)."""
    path = Path(path)
    if root is None or os.path.abspath(path) == os.path.abspath(root):
        path.mkdir(parents=True, exist_ok=True)
        return path
    fd, name = _folder(path, root)
    try:
        os.close(_walk(os.dup(fd), (name,), True, path, root))
    finally:
        os.close(fd)
    return path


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


def save_figure(fig: Any, path: Path, root: Path | None = None) -> Path:
    """``fig`` written to ``path`` through ``atomic_path`` (``root``: the run or sweep dir it must stay in),
    so a file linked at ``path`` keeps its content; in the format ``path``'s suffix names (the temporary's
    name does not end with it)."""
    with atomic_path(path, root) as tmp:
        fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip("."))
    return path


def open_in_place(
    fd: int, name: str, shown: str | os.PathLike, flags: int = os.O_WRONLY | os.O_APPEND
) -> int:
    """``name`` of the folder ``fd`` opened with ``flags`` (created if missing) to be written in place: a
    regular file with no other name, never through a link; anything else is ``LinkLeavesRunDir`` naming
    ``shown``. A file that cannot be written at all (permissions, a read-only disk) is the OSError."""
    try:
        file = os.open(name, flags | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644, dir_fd=fd)
    except OSError as err:
        if isinstance(err, PermissionError) or err.errno == errno.EROFS:
            raise
        raise LinkLeavesRunDir(
            f"{shown} is a link or not a file ({err.strerror}): nothing is written in it"
        ) from None
    info = os.fstat(file)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(file)
        raise LinkLeavesRunDir(
            f"{shown} has {info.st_nlink} names (a hard link to another file): it is written in place, so it "
            "must be a file of its own; remove it"
        )
    return file


def append_text(path: str | os.PathLike, text: str, root: str | os.PathLike | None = None) -> None:
    """Append ``text`` to a log, flushed to disk; ``root``: the run dir it must stay in (``inside``). In a
    run dir this process writes, the log stays open from its first line on (``RunDir.append``): a swap of
    its name cannot take a line elsewhere or lose it."""
    holder = _writers.get(os.path.abspath(root)) if root is not None else None
    if holder is not None:
        holder.append(Path(path), text)
        return
    fd, name = _folder(path, root)
    try:
        file = open_in_place(fd, name, path)
    finally:
        os.close(fd)
    try:
        _write_all(file, text.encode())
    finally:
        os.close(file)


def _write_all(file: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(file, view) :]
    os.fsync(file)


def _forget_log(root: str | os.PathLike | None, path: Path) -> None:
    """A log replaced or deleted: its writer's open descriptor is of the old file, so drop it."""
    holder = _writers.get(os.path.abspath(root)) if root is not None else None
    if holder is not None:
        holder._close_log(path)


class LogFileHandler(logging.FileHandler):
    """``logging.FileHandler`` for a job's log in its run dir (``hydra.job_logging`` in conf/config.yaml):
    the file is appended to only if it is one of its own, never through a link (``open_in_place``);
    otherwise the log says so once on stderr and goes nowhere (the run itself goes on)."""

    def _open(self):
        path = Path(self.baseFilename)
        fd = os.open(path.parent, _DIR_FLAGS)
        try:
            file = open_in_place(fd, path.name, path)
        except LinkLeavesRunDir as err:
            print(f"warning: the job's log is not written: {err}", file=sys.stderr)
            return open(os.devnull, "a")  # noqa: SIM115 (the handler closes its stream)
        finally:
            os.close(fd)
        return os.fdopen(file, "a", encoding=self.encoding, errors=self.errors)


# ---------------------------------------------------------------- reading within bounds


def read_file(path: str | os.PathLike, limit: int, root: str | os.PathLike | None = None) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes inside the folder ``root`` (its own
    folder by default); anything else (a device, a FIFO, a folder, a link out of ``root``, a larger file)
    is a ``RunDirError`` naming it, raised before anything is read. A missing file is FileNotFoundError.
    The file is opened from ``root``'s descriptor without following links (``_folder``), so that a swap
    after the check cannot lead the read out."""
    path = Path(path)
    root = Path(root) if root is not None else path.parent
    try:
        fd, name = _folder(path, root, create=False, follow_last=True)
    except LinkLeavesRunDir:
        raise RunDirError(
            f"{path} is a link out of {root}: a run dir's files are read only inside it"
        ) from None
    except (FileNotFoundError, IsADirectoryError):
        raise
    except OSError as err:
        raise RunDirError(f"{path} cannot be opened ({err.strerror})") from None
    try:
        # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer
        file = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=fd)
    except FileNotFoundError:
        raise
    except OSError as err:
        raise RunDirError(f"{path} cannot be opened ({err.strerror})") from None
    finally:
        os.close(fd)
    with os.fdopen(file, "rb") as f:
        info = os.fstat(file)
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

    def __init__(self, path: str | os.PathLike, within: str | os.PathLike | None = None) -> None:
        self.path = Path(path)
        #: the folder the run dir must lie in without a link on the way (a sweep job's: its sweep dir)
        self.within = Path(within) if within is not None else None
        self._held: tuple[int, int] | None = None  # (device, inode) of the lock file while writing()
        self._fd: int | None = None  # the run dir's own descriptor while writing()
        self._logs: dict[str, int] = {}  # the logs appended to while writing(), open from their first line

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

        The run dir is opened once, and every file of it is reached from that descriptor while the block
        runs (``_folder``), so that a name swapped for a link cannot redirect a write. The lock file names
        its holder (pid, host, since when) for the error a second writer gets. A run dir whose own parts
        are links leaving it is refused before anything is written (``inside``), and so is a sweep job's
        run dir that a link leads out of its sweep dir (``within``).
        """
        fd = self._open_own()
        lock = None
        try:
            layout = (self.lock_file, self.status_file, self.metrics, self.menagerie_log, self.checkpoint)
            for part in (*layout, self.path / "menagerie", self.path / "candidates", self.path / ".hydra"):
                inside(self.path, part)
            lock = self._take_lock(fd)
            self._fd = fd
            _writers[os.path.abspath(self.path)] = self
            self.remove_leftovers()
            yield self
        finally:
            if _writers.get(os.path.abspath(self.path)) is self:
                del _writers[os.path.abspath(self.path)]
            for file in self._logs.values():
                os.close(file)
            self._logs.clear()
            self._fd = self._held = None
            if lock is not None:
                os.close(lock)  # releases the lock
            os.close(fd)

    def _open_own(self) -> int:
        """A descriptor of the run dir, made if missing; under ``within``, reached from it without links."""
        if self.within is None:
            self.path.mkdir(parents=True, exist_ok=True)
            return os.open(self.path, _DIR_FLAGS)
        within, path = Path(os.path.abspath(self.within)), Path(os.path.abspath(self.path))
        if not path.is_relative_to(within) or path == within:
            raise ValueError(f"the run dir {self.path} does not lie in the folder {self.within}")
        within.mkdir(parents=True, exist_ok=True)
        try:
            return _walk(os.open(within, _DIR_FLAGS), path.relative_to(within).parts, True, path, within)
        except LinkLeavesRunDir:
            raise LinkLeavesRunDir(
                f"{self.path} is reached through a link (or a file) in {self.within}: a job's run dir is a "
                "folder of its sweep dir, so nothing is written there; remove the link"
            ) from None

    def _take_lock(self, fd: int) -> int:
        """The lock file, opened (never through a link, never one with another name) and locked; its
        holder's name written in it. A run dir another process holds is ``RunDirLocked``."""
        lock = open_in_place(fd, self.lock_file.name, self.lock_file, os.O_RDWR)
        info = os.fstat(lock)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = parse_json(os.pread(lock, MAX_TEXT_BYTES, 0).decode() or "{}", self.lock_file)
            except (OSError, ValueError, RunDirError):
                holder = {}
            finally:
                os.close(lock)
            holder = holder if isinstance(holder, dict) else {}
            raise RunDirLocked(
                f"{self.path} is being written by another run (pid {holder.get('pid', '?')} on host "
                f"{holder.get('host', '?')}, since {holder.get('since', '?')}); wait for it to end, or "
                f"choose another run dir. Do not delete {self.lock_file.name} while that run lives: a second "
                "writer would mix its logs and checkpoints with the first one's"
            ) from None
        # the holder's name in the lock file itself: the one file a second writer can trust to be about the
        # current holder (a dead holder's lock, with its stale name, is simply taken over)
        owner = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": _now()})
        os.ftruncate(lock, 0)
        os.pwrite(lock, owner.encode(), 0)
        self._held = (info.st_dev, info.st_ino)
        return lock

    def append(self, path: Path, text: str) -> None:
        """Append ``text`` to the log ``path`` of this run dir, which stays open from its first line until
        ``writing()`` ends (or the log is replaced): its lines go to that file whatever its name leads to."""
        key = os.path.abspath(path)
        file = self._logs.get(key)
        if file is None:
            fd, name = _folder(path, self.path)
            try:
                file = self._logs[key] = open_in_place(fd, name, path)
            finally:
                os.close(fd)
        _write_all(file, text.encode())

    def _close_log(self, path: Path) -> None:
        file = self._logs.pop(os.path.abspath(path), None)
        if file is not None:
            os.close(file)

    def check_lock(self) -> None:
        """Fail (``LockLost``) unless the lock file this process took in ``writing()`` is still in place.

        flock locks an inode, not a name: once the file is deleted or replaced, a second writer can take a
        lock on a new file of the same name. One ``stat``, cheap enough before every iteration's writes.
        """
        try:
            if self._fd is None:
                raise FileNotFoundError
            now = os.stat(self.lock_file.name, dir_fd=self._fd, follow_symlinks=False)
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
        try:
            fd, name = _folder(self.lock_file, self.path, create=False)
        except (OSError, LinkLeavesRunDir):
            return False
        try:
            lock = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, dir_fd=fd)
        except OSError:  # none, or a link: nobody's lock
            return False
        finally:
            os.close(fd)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return False
        except BlockingIOError:
            return True
        except OSError:  # a copy where locks are not kept: nobody writes there
            return False
        finally:
            os.close(lock)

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
        return parse_yaml(read_text(path, root=run_dir.path), path), path
    if run_dir.checkpoint.exists():
        return load_checkpoint(run_dir.checkpoint, root=run_dir.path)["config"], run_dir.checkpoint
    raise RunDirError(
        f"{run_dir.path} holds no configuration (in run.json, .hydra/config.yaml or a checkpoint)"
    )


def parse_yaml(text: str, path: str | os.PathLike) -> Any:
    """YAML text of ``path`` as plain data, read as OmegaConf reads it but without aliases (each one a copy
    of its anchor, so that nesting them multiplies the size); interpolations stay strings, unresolved. A
    file that is not such YAML is a ``RunDirError`` naming it."""
    import yaml
    from omegaconf._utils import get_yaml_loader

    class NoAliases(get_yaml_loader()):
        def compose_node(self, parent: Any, index: Any) -> Any:
            if self.check_event(yaml.AliasEvent):
                mark = self.peek_event().start_mark
                raise RunDirError(
                    f"{path} uses a YAML alias (line {mark.line + 1}): a run dir's YAML is read without them"
                )
            return super().compose_node(parent, index)

    try:
        data = yaml.load(text, Loader=NoAliases)  # noqa: S506 (a SafeLoader: plain data only)
        config = OmegaConf.to_container(OmegaConf.create(data if data is not None else {}), resolve=False)
    except RunDirError:
        raise
    except RecursionError:
        raise _too_deep(path) from None
    except Exception as err:  # malformed YAML fails in many ways
        raise RunDirError(f"{path} cannot be read as a configuration ({type(err).__name__})") from None
    check_depth(config, path)
    return config
