"""Stopping cleanly on SIGTERM or SIGINT from a program's first line on (``stop_on_signals``).

Training stops on them: while the training loop runs, at the iteration boundary with a checkpoint
(``marl_sp.train``); before it (the seconds of imports, composing the config, building the env) and after
it, at once, with one line and ``EXIT_STOPPED``.
This module imports nothing heavy, so that the handlers are in place before those imports start.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager

#: The exit status of a run stopped by a signal: 75, ``EX_TEMPFAIL`` ("try again later"), the value of
#: ``marl_sp.run.EXIT_STOPPED`` (not imported: a signal may come while ``marl_sp.run``'s imports run).
EXIT_STOPPED = 75
#: The signals that stop a run cleanly (submitit's preemption signal is the training loop's alone).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class SignalStop(SystemExit):
    """SIGTERM or SIGINT while no training loop holds the signals: raised where it finds the process,
    which exits with ``EXIT_STOPPED`` (nothing of a run is lost: its files are written atomically, and a
    training loop it stops records the stop in run.json)."""

    def __init__(self, signal_name: str) -> None:
        super().__init__(EXIT_STOPPED)
        self.signal_name = signal_name


def _stop(signal_number: int, frame: object) -> None:
    name = signal.Signals(signal_number).name
    # os.write: a signal handler may interrupt a print to the same stream
    os.write(
        2,
        f"\nstopped by {name} outside the training loop (no iteration under way, nothing lost); "
        "the same command starts or continues the run\n".encode(),
    )
    raise SignalStop(name)


def stop_on_signals() -> None:
    """From now on SIGTERM and SIGINT stop the process at once (``SignalStop``), until the training loop
    takes them over."""
    for signal_number in STOP_SIGNALS:
        signal.signal(signal_number, _stop)


@contextmanager
def stopping_on_signals() -> Iterator[None]:
    """``stop_on_signals`` while the block runs; the handlers it found are put back after it (a caller in
    this process, e.g. a test, keeps its own)."""
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    stop_on_signals()
    try:
        yield
    finally:
        for signal_number, handler in previous.items():
            signal.signal(signal_number, signal.SIG_DFL if handler is None else handler)
