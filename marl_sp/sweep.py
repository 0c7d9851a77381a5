"""A sweep (``python -m marl_sp.train -m ...``): stopping its jobs cleanly, and saying what became of each.

- A signal (SIGTERM, SIGINT) to one job stops that job at its iteration boundary, with a checkpoint; it
  returns like a finished job (``run.json``: "stopped"), so the launcher does not end its siblings (loky
  ends the whole pool when a worker exits), and they go on.
- A signal to the sweep's parent process stops them all: the parent creates the sweep dir's stop file,
  which every running job checks at its iteration boundaries (it checkpoints and stops) and a job yet to
  start finds at its start (it does not start). A second signal interrupts the parent at once.
- Once every job has returned, the parent prints each job's run dir and what became of it (complete,
  stopped at iteration k, crashed), and exits with ``EXIT_STOPPED`` (75) if one is left stopped or the
  sweep was stopped; a crashed job makes it exit 1 (Hydra's own exit). The same command run again
  resumes the stopped jobs, starts the ones never started and skips the complete ones.

``SweepOutcomes`` is the Hydra callback (``hydra.callbacks`` in ``conf/config.yaml``) that does the
parent's part.
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf
from torchrl.checkpoint import StopOnSignal

from marl_sp.run import EXIT_STOPPED, delete, read_text, write_text
from marl_sp.runs import find_runs

STOP_FILE = ".stop"

#: The sweep run by this process, and its stop handlers (the callback itself travels to the launcher's
#: workers, so it holds none of this)
_parent: dict[str, Any] = {}


def stop_file(sweep_dir: str | os.PathLike) -> Path:
    return Path(sweep_dir) / STOP_FILE


def stop_reason(path: Path) -> str | None:
    """Why the sweep was stopped (e.g. "SIGTERM to the sweep"), or None while it was not."""
    try:
        return read_text(path).strip() or "stopped"
    except FileNotFoundError:
        return None


def request_stop(sweep_dir: str | os.PathLike, signal_name: str) -> None:
    """Ask every job of the sweep to stop at its next iteration boundary, and the queued ones not to start."""
    if stop_reason(stop_file(sweep_dir)) is None:
        write_text(stop_file(sweep_dir), f"{signal_name} to the sweep\n", sweep_dir)
        print(
            f"\n{signal_name}: the sweep stops; each job checkpoints at its iteration boundary, queued jobs "
            "do not start (a second signal interrupts at once)",
            file=sys.stderr,
        )


def stopped_job(sweep_dir: str | os.PathLike, signal_name: str) -> None:
    """A job stopped by a signal: if it ran in the sweep's own process (Hydra's basic launcher), the
    signal was the sweep's too, and the jobs after it do not start."""
    if _parent.get("pid") == os.getpid():
        request_stop(sweep_dir, signal_name)


def summarize(sweep_dir: str | os.PathLike) -> int:
    """Print what became of every job in the sweep dir; the exit status that says it (0 or 75)."""
    sweep_dir = Path(sweep_dir)
    try:
        runs = find_runs([sweep_dir])
    except FileNotFoundError:
        runs = []
    stopped = stop_reason(stop_file(sweep_dir))
    lines = [f"sweep {sweep_dir}: {len(runs)} run(s)" + (f", stopped by {stopped}" if stopped else "")]
    lines += [f"  {r.path.relative_to(sweep_dir)}: {r.detail}" for r in runs]
    incomplete = stopped or any(r.status == "incomplete" for r in runs)
    if incomplete:
        lines.append("the same command again resumes the stopped jobs and skips the complete ones")
    print("\n".join(lines), flush=True)
    return EXIT_STOPPED if incomplete else 0


class SweepOutcomes(Callback):
    """The sweep's parent: a signal stops every job cleanly; at the end, each job's outcome and the exit
    status (75 when a job is left stopped)."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        try:
            delete(stop_file(sweep_dir), sweep_dir)  # asked of an earlier run of this sweep: done with
            # Hydra's sweeper writes multirun.yaml in place, following whatever the name leads to: a file
            # of the sweep's own there first (a link planted there removed, never what it leads to; a hard
            # link's other file kept by the rename) is what it then writes into
            delete(sweep_dir / "multirun.yaml")
            write_text(sweep_dir / "multirun.yaml", OmegaConf.to_yaml(config), sweep_dir)
        except OSError as err:  # a callback's exception is only a warning to Hydra, which would go on
            sys.exit(f"error: {err}")
        stop = StopOnSignal(
            (signal.SIGTERM, signal.SIGINT), on_request=lambda name: request_stop(sweep_dir, name)
        )
        _parent.update(pid=os.getpid(), sweep_dir=sweep_dir, stop=stop.__enter__())
        atexit.register(summarize, sweep_dir)  # also when a job's error ends the sweep (exit 1)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        _parent.pop("stop").__exit__(None, None, None)
        atexit.unregister(summarize)
        status = summarize(_parent["sweep_dir"])
        if status:
            sys.exit(status)
