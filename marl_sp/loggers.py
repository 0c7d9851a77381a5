"""Where metrics go: ``metrics.csv`` in the run dir always, and wandb when asked (offline by default)."""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

from marl_sp.run import append_text, csv_lines, inside, read_csv, write_csv


class CSVLogger:
    """One row per iteration in ``metrics.csv``; a column that appears later widens the file in place
    (through ``marl_sp.run``'s atomic write). ``RunDir.truncate_logs`` cuts it back on resume. ``run_dir``:
    the run dir the file must stay in (``marl_sp.run.inside``)."""

    def __init__(self, path: str | os.PathLike, run_dir: str | os.PathLike | None = None) -> None:
        self.path, self.run_dir = Path(path), run_dir
        self.columns: list[str] = read_csv(self.path, self.run_dir)[0]

    def log(self, row: dict[str, Any]) -> None:
        new = [k for k in row if k not in self.columns]
        if new:
            _, rows, _ = read_csv(self.path, self.run_dir)
            self.columns += new
            write_csv(self.path, self.columns, [r + [""] * len(new) for r in rows], self.run_dir)
        append_text(self.path, csv_lines([[_fmt(row.get(k)) for k in self.columns]]), self.run_dir)

    def close(self) -> None:
        pass


def _fmt(value: Any) -> Any:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return value


class WandbLogger:
    """wandb dashboards that never hang: ``offline`` unless the user asks for ``online``.

    An online run that cannot reach the server within ``init_timeout`` seconds falls back to offline
    (sync it later with ``wandb sync``).
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        run_config: dict,
        *,
        project: str = "marl_sp",
        entity: str | None = None,
        mode: str = "offline",
        group: str | None = None,
        job_type: str | None = None,
        name: str | None = None,
        tags: list[str] | None = None,
        init_timeout: float = 30.0,
        resume_id: str | None = None,
    ) -> None:
        inside(run_dir, Path(run_dir) / "wandb")  # wandb writes there
        import wandb

        if mode not in ("offline", "online", "disabled"):
            raise ValueError(f"Unknown logger.mode {mode!r}; choices: offline, online, disabled")
        kwargs = dict(
            project=project,
            entity=entity,
            group=group,
            job_type=job_type,
            name=name,
            tags=list(tags or []),
            config=run_config,
            dir=str(run_dir),
            id=resume_id,
            resume="allow" if resume_id else None,
            settings=wandb.Settings(init_timeout=init_timeout, console="off", silent=True),
        )
        try:
            self.run = wandb.init(mode=mode, **kwargs)
        except Exception as err:  # network failures take many shapes
            if mode != "online":
                raise
            warnings.warn(f"wandb online init failed ({err}); logging offline instead", stacklevel=2)
            self.run = wandb.init(mode="offline", **kwargs)
        self.id = self.run.id
        # Charts against our own iteration, not wandb's step: a resumed run logs the iterations past its
        # checkpoint again, which wandb's monotonic step would drop.
        self.run.define_metric("iteration")
        self.run.define_metric("*", step_metric="iteration")

    def log(self, row: dict[str, Any]) -> None:
        self.run.log({k: v for k, v in row.items() if v is not None})

    def close(self) -> None:
        self.run.finish()
