"""Console entry points (``marl-sp-train``, ``marl-sp-report``, ...), the same as ``python -m marl_sp.X``.

The report and evaluation mains return the paths they wrote (handy in tests and notebooks); a console
script's return value becomes its exit status, so these wrappers drop it. The signal handlers go in
first (``marl_sp.signals``): the imports after them take seconds.
"""

from __future__ import annotations

from marl_sp.signals import stop_on_signals


def train() -> None:
    stop_on_signals()  # before the imports below: they take seconds
    from marl_sp.train import main

    main()


def report() -> None:
    from marl_sp.report import main

    main()


def evaluate() -> None:
    from marl_sp.evaluate import main

    main()


def rollout() -> None:
    from marl_sp.rollout import main

    main()
