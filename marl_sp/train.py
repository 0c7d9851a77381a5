"""``python -m marl_sp.train [overrides]``: PPO with parameter sharing per group, as a Hydra app.

One iteration (``_train``, Algorithm 1; ``Training`` holds the run's parts): collect ``algo.frames_per_batch``
env steps from ``num_envs`` worlds with every group's current shared policy, record the episodes that ended
and let self-play's gate see the policy that collected, let each training group take its PPO update, let
self-play draw the next past policy, log a row, checkpoint.
Episode statistics are moving means over the last ``metrics_smoothing_episodes`` episodes (RLlib's), with
the episodes that ended in the iteration alone in ``<statistic>_iter`` columns.
Metrics go to ``metrics.csv`` (and wandb), checkpoints to ``checkpoints/last.pt`` in the run dir.
In a sweep (``-m``) a job stopped by a signal returns like a finished one; the sweep's parent
(``marl_sp.sweep``) says what became of each job and sets the exit status.

What a run takes in is checked as it comes: a non-finite observation, reward or logit stops the run
(``NonFiniteData``: one line naming the group, the source and the iteration, ``EXIT_NON_FINITE``), its last
checkpoint kept; a checkpoint resumed from is data, each value held to its type and shape before use.
"""

# ruff: noqa: E402 (the stop handlers go in before the imports, which take seconds)
from __future__ import annotations

from marl_sp.signals import SignalStop, stop_on_signals, stopping_on_signals

if __name__ == "__main__":  # python -m marl_sp.train: a signal during the imports below stops it cleanly too
    stop_on_signals()

import math
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict import TensorDictBase
from torchrl.checkpoint import GlobalRNGState, StopOnSignal
from tqdm import tqdm

from marl_sp import CONF_DIR, sweep
from marl_sp.building import build, check_mapping
from marl_sp.collect import BatchCollector, check_env_data
from marl_sp.config import check_config, check_given, check_selfplay_groups, resolve_train_groups
from marl_sp.envs.stats import EpisodeStats, mean_records
from marl_sp.envs.tasks import ENDED, EPISODES, Task, make_task
from marl_sp.loggers import CSVLogger
from marl_sp.models import ModelFactory
from marl_sp.ppo import GroupLearner, PPOSettings, as_fragments
from marl_sp.resume import check_checkpoint, resumed_config
from marl_sp.run import (
    EXIT_STOPPED,
    CheckpointError,
    LinkLeavesRunDir,
    LockLost,
    RunDir,
    RunDirError,
    write_text,
)
from marl_sp.schemas import compose, register
from marl_sp.selfplay.selfplay import (
    SelfPlayContext,
    SelfPlaySettings,
    collection_policy,
    equal_learning,
    limit_learning,
    make_selfplay,
)
from marl_sp.updates import parallel_by_default, update_groups

#: The exit code of a run whose settings or run dir were refused (a ``ValueError`` naming the key, a
#: ``RunDirError`` naming the file): 2, a usage error.
EXIT_REJECTED = 2
#: The exit code of a run stopped by non-finite numbers (``NonFiniteData``, or an update's): 65,
#: ``EX_DATAERR``; its last checkpoint stays.
EXIT_NON_FINITE = 65

register()  # the schemas conf/'s defaults lists name, before Hydra composes


class RunStopped(Exception):
    """The run stopped at an iteration boundary on a signal, its checkpoint written: resume it."""

    def __init__(self, signal_name: str, iteration: int, checkpoint: Path) -> None:
        super().__init__(f"stopped by {signal_name} after iteration {iteration}; checkpoint: {checkpoint}")
        self.signal_name, self.iteration = signal_name, iteration


class BudgetMet(ValueError):
    """A resumed run that has nothing left to do."""


class RunDirRefused(ValueError):
    """A run dir this process cannot start in (no checkpoint to resume, not writable, a part of it a link
    out of it): the message names it and why."""


@contextmanager
def starting_in(run: RunDir) -> Iterator[None]:
    """Start-up's OS errors in ``run`` (a read-only run dir) as one refusal naming it: the run has not
    begun, and nothing of it is lost. A link planted there (``LinkLeavesRunDir``) is refused as it is."""
    try:
        yield
    except LinkLeavesRunDir:
        raise
    except OSError as err:
        raise RunDirRefused(
            f"run dir {run.path}: {err}; choose a run dir this user can write (hydra.run.dir=...), or resume "
            "a copy of it there"
        ) from err


class StopRequest(StopOnSignal):
    """A stop asked for by a signal to this process, or by the sweep's stop file (``marl_sp.sweep``: a
    signal to the sweep's parent process)."""

    def __init__(self, signals: tuple[int, ...], stop_file: Path | None = None) -> None:
        super().__init__(signals)
        self.stop_file = stop_file

    @property
    def requested(self) -> bool:
        if self.signal_name is None and self.stop_file is not None:
            self.signal_name = sweep.stop_reason(self.stop_file)
        return self.signal_name is not None


def train(
    cfg: DictConfig,
    run_dir: str | Path,
    resume_overrides: list[str] | None = None,
    *,
    stop_file: Path | None = None,
    hydra_files: dict[str, str] | None = None,
    within: Path | None = None,
) -> dict:
    """Train per ``cfg`` in ``run_dir``; the last metrics row.

    If ``run_dir`` holds a checkpoint, the run resumes from it with its own saved configuration; the keys
    named by ``resume_overrides`` (``resume=``'s command-line overrides, e.g. a larger
    ``total_env_steps``) take their values from ``cfg``, and only ``RESUMABLE`` ones may. Without
    ``resume_overrides`` (a command run again into its run dir) the run continues only if ``cfg`` asks
    for the same run, else an error names the keys that differ. The run dir is locked for the whole run,
    and nothing is written there before the lock is held and the run accepted: ``hydra_files`` (Hydra's
    record of the command, name: text) go to ``.hydra/`` then. SIGTERM or SIGINT, or ``stop_file``
    appearing, stop the run after the iteration under way, with a checkpoint (``RunStopped``). ``within``:
    the folder ``run_dir`` must lie in with no link on the way (a sweep job's: its sweep dir).
    """
    run = RunDir(run_dir, within=within)
    with ExitStack() as held:
        with starting_in(run):
            held.enter_context(run.writing())
            saved = run.load_checkpoint() if run.checkpoint.exists() else None
            if saved is not None:
                check_checkpoint(saved, run.checkpoint)
                cfg = resumed_config(saved["config"], cfg, resume_overrides, run.checkpoint, run.path)
            algo = check_config(cfg)
            iterations = math.ceil(cfg.total_env_steps / algo.frames_per_batch)
            if saved is not None and saved["iteration"] >= iterations:
                env_steps = saved["counters"].get("env_steps", saved["iteration"] * algo.frames_per_batch)
                raise BudgetMet(
                    f"total_env_steps={cfg.total_env_steps}: the run in {run.path} has already done it "
                    f"({env_steps} env steps, iteration {saved['iteration']} of {iterations}); to train on, "
                    "resume with a larger total_env_steps"
                )
            for name, text in (hydra_files or {}).items():
                write_text(run.path / ".hydra" / name, text, run.path)
        return _train(cfg, run, saved, algo, iterations, stop_file)


def _train(
    cfg: DictConfig,
    run: RunDir,
    saved: dict | None,
    algo: PPOSettings,
    iterations: int,
    stop_file: Path | None,
) -> dict:
    """Algorithm 1: build and restore, then per iteration collect, record (the gate sees the policy that
    collected), update, draw the next past policy, log, checkpoint."""
    with starting_in(run):
        loop = Training(cfg, run, algo, iterations, saved)
    row: dict = {}
    try:
        with StopRequest(stop_signals(), stop_file) as stop:
            batches = iter(loop.collector)
            loop.status("running")
            while loop.iteration < iterations:
                t0 = time.perf_counter()
                batch = next(batches)  # each group's actor checks its logits as it collects
                check_env_data(batch, loop.learners)
                t1 = time.perf_counter()
                run.check_lock()  # before this iteration's first write (the menagerie's)
                ended, played = loop.record(batch)
                learned = loop.update(batch)
                t2 = time.perf_counter()
                run.check_lock()  # again after the update: the logs and the checkpoint
                loop.advance(seconds=t2 - t0)
                row = loop.log(ended, learned, played, collect_s=t1 - t0, train_s=t2 - t1)
                done = loop.iteration == iterations
                if done or stop.requested or loop.iteration % cfg.checkpoint_every == 0:
                    loop.save()
                if stop.requested and not done:
                    loop.status("stopped", signal=stop.signal_name)
                    raise RunStopped(stop.signal_name, loop.iteration, run.checkpoint)
        loop.status("complete")
    except LockLost:  # another writer may be in: run.json is no longer this process's to write
        raise
    except RunStopped:
        raise
    except KeyboardInterrupt:  # a second signal, mid-iteration
        loop.status("stopped", signal="a second signal, mid-iteration")
        raise
    except SignalStop as stop:  # a signal before the loop took the signals over, or after
        loop.status("stopped", signal=stop.signal_name)
        raise
    except BaseException as err:
        loop.crashed(err)
        raise
    finally:
        loop.close()
    return row


class Training:
    """A run's parts and state, built and restored from its checkpoint (or started afresh), with one
    method per step of the loop in ``_train``."""

    def __init__(
        self, cfg: DictConfig, run: RunDir, algo: PPOSettings, iterations: int, saved: dict | None
    ) -> None:
        self.run, self.algo, self.iterations = run, algo, iterations
        if cfg.torch_threads:
            torch.set_num_threads(int(cfg.torch_threads))
        torch.manual_seed(cfg.seed)
        model = build(cfg.model)
        # The engine's RNG cannot be saved: a resumed run reseeds its worlds from the iteration it resumes at.
        start = saved["iteration"] if saved else 0
        env_seed = cfg.seed + 7919 * start
        record_derived(cfg, algo, model)
        settings = SelfPlaySettings.from_config(cfg.selfplay)
        env, self.worlds = build_env(cfg, algo, settings, env_seed)
        self.steps_per_world = algo.frames_per_batch // algo.num_envs
        self.n_agents = sum(len(agents) for agents in env.group_map.values())
        self.train_groups = resolve_train_groups(cfg, env)
        self.learners = {g: GroupLearner(env, g, model, algo, device=cfg.device) for g in env.group_map}
        policies = {g: learner.policy for g, learner in self.learners.items()}
        self.task = make_task(cfg.env)
        context = SelfPlayContext(
            group_sizes={g: len(agents) for g, agents in env.group_map.items()},
            num_envs=self.worlds,
            episode_length=cfg.env.get("max_cycles"),
            run_dir=run.path,
            seed=cfg.seed,
            smoothing_episodes=cfg.metrics_smoothing_episodes,
            actors={g: p.actor for g, p in policies.items()},
            # selfplay/reward=evaluation's worlds: whole episodes from a common start
            make_eval_env=lambda worlds: build(cfg.env, num_envs=worlds, stagger=False),
            task=self.task,
        )
        self.selfplay = make_selfplay(settings, policies, context)
        check_selfplay_groups(list(self.selfplay), self.train_groups)
        if self.worlds > algo.num_envs:
            limit_learning(
                self.learners,
                self.selfplay,
                algo.frames_per_batch // algo.rollout_fragment,
                algo.frames_per_batch,
            )
        policy = collection_policy(policies, self.selfplay)
        self.stats = EpisodeStats.for_env(env, self.task)
        # the episodes behind each row's means: RLlib's metrics_smoothing_episodes
        self.recent = deque(maxlen=cfg.metrics_smoothing_episodes)
        # env_steps: the budget's (the baseline's worlds); extra_env_steps: equal_learning's other worlds
        self.counters = {
            "iteration": 0,
            "env_steps": 0,
            "agent_steps": 0,
            "extra_env_steps": 0,
            "wall_s": 0.0,
        }
        self.restore(saved)
        # the iterations this run resumed at (its worlds reseeded there), for run.json and the report
        self.resumed_at = [*saved.get("resumed_at", []), saved["iteration"]] if saved else []
        self.config = OmegaConf.to_container(cfg, resolve=True)  # what ran, derived values included
        self.loggers = [CSVLogger(run.metrics, run.path)] + _extra_loggers(cfg, self.config, run.path, saved)
        try:
            self.collector = BatchCollector(
                env,
                cfg.env,
                policy,
                frames_per_batch=self.worlds * self.steps_per_world,
                num_envs=self.worlds,
                num_workers=cfg.collector.num_workers,
                env_seed=env_seed,
                device=cfg.device,
            )
        except FloatingPointError as err:  # its first pass of the policy (for its outputs' layout) met them
            self.crashed(err)
            raise
        # one minibatch-order generator per group, so that the groups' updates can run side by side
        self.generators = {
            g: torch.Generator().manual_seed(cfg.seed + start + 1_000_003 * i)
            for i, g in enumerate(self.train_groups)
        }
        parallel = cfg.get("parallel_updates", "auto")
        self.parallel = (
            parallel_by_default(cfg.device, len(self.train_groups), algo) if parallel == "auto" else parallel
        )
        self.bar = tqdm(total=iterations, initial=self.iteration, desc="train", disable=not cfg.progress)

    @property
    def iteration(self) -> int:
        """The iterations done."""
        return self.counters["iteration"]

    def restore(self, saved: dict | None) -> None:
        """Put the run back where its checkpoint left it, logs cut back to match; or start it afresh."""
        if saved is None:  # a fresh start: what a killed run logged before its first checkpoint is void
            self.run.truncate_logs(None)
            self.selfplay.start(iteration=0)
            return
        try:
            self.check_saved(saved)
            for group, state in saved["learners"].items():
                self.learners[group].load_state_dict(state)
            self.counters.update(saved["counters"])
            self.recent.extend(saved["recent_episodes"])
            restore_rng(saved["rng"])
        except ValueError as err:
            raise CheckpointError(f"{self.run.checkpoint}: {err}") from None
        self.run.truncate_logs(self.iteration)
        self.selfplay.load_state_dict(saved["selfplay"])

    def check_saved(self, saved: dict) -> None:
        """A checkpoint's states against this run's parts (its own values are ``check_checkpoint``'s): a
        learner for every group and for no other, each of its learner's layout (``GroupLearner.check_state``),
        and a self-play state for every self-playing group (``SelfPlay.check_state``); a ValueError names
        the key."""
        check_mapping("learners", saved["learners"], self.learners, ())
        for group, learner in self.learners.items():
            learner.check_state(saved["learners"][group], f"learners.{group}")
        check_mapping("selfplay", saved["selfplay"], self.selfplay)
        for group, selfplay in self.selfplay.items():
            selfplay.check_state(saved["selfplay"][group], f"selfplay.{group}")

    def record(self, batch: TensorDictBase) -> tuple[list[dict], dict[str, float]]:
        """The episodes that ended in ``batch``; self-play's metrics, its gate having seen the policy that
        collected (before the update) and which snapshot played (before a new draw)."""
        ended = self.stats.update(batch)
        self.recent.extend(ended)
        return ended, self.selfplay.observe(self.iteration + 1, batch, ended)

    def update(self, batch: TensorDictBase) -> dict[str, dict[str, float]]:
        """Every training group's PPO update on ``batch``; their statistics, by group."""
        fragments = as_fragments(batch, self.algo.rollout_fragment)
        learners = {g: self.learners[g] for g in self.train_groups}
        learned = update_groups(learners, fragments, self.generators, parallel=self.parallel)
        # before the next collection samples, before a checkpoint keeps them
        for learner in learners.values():
            learner.check_finite(fragments)
        return learned

    def advance(self, seconds: float) -> None:
        """The iteration done: count it, let self-play draw for the next ones, send the collector the new
        weights."""
        self.counters["iteration"] += 1
        self.selfplay.after_update(self.iteration)
        self.collector.update_policy_weights_()
        self.counters["env_steps"] += self.algo.frames_per_batch
        self.counters["agent_steps"] += self.algo.frames_per_batch * self.n_agents
        self.counters["extra_env_steps"] += (self.worlds - self.algo.num_envs) * self.steps_per_world
        self.counters["wall_s"] += seconds

    def log(self, ended: list[dict], learned: dict, played: dict, collect_s: float, train_s: float) -> dict:
        """The iteration's metrics row, written to every logger and shown on the progress bar."""
        smoothed = mean_records(list(self.recent))
        env_steps_per_s = self.worlds * self.steps_per_world / (collect_s + train_s)
        row = {
            **self.counters,
            **smoothed,
            **iteration_means(ended, smoothed),
            **{f"{g}/{k}": v for g, group_stats in learned.items() for k, v in group_stats.items()},
            **played,
            "env_steps_per_s": env_steps_per_s,
            "agent_steps_per_s": env_steps_per_s * self.n_agents,
            ENDED: len(ended),
            "collect_s": collect_s,
            "train_s": train_s,
        }
        for logger in self.loggers:
            logger.log(row)
        self.bar.set_postfix(progress_fields(row, self.task), refresh=False)
        self.bar.update(1)
        return row

    def save(self) -> None:
        """Everything a resumed run needs, as plain data (loads with ``weights_only=True``).

        Snapshot parameters live in the menagerie's folders; the checkpoint lists the members, and only
        once it is safely written are folders no checkpoint refers to any more deleted.
        """
        wandb_id = next((lg.id for lg in self.loggers if hasattr(lg, "id")), None)
        self.run.save_checkpoint(
            {
                "config": self.config,
                "iteration": self.iteration,
                "counters": dict(self.counters),
                "learners": {g: learner.state_dict() for g, learner in self.learners.items()},
                "selfplay": self.selfplay.state_dict(),
                "recent_episodes": list(self.recent),
                "rng": GlobalRNGState().state_dict(),
                "wandb_id": wandb_id,
                "resumed_at": list(self.resumed_at),
            }
        )
        self.selfplay.after_checkpoint()
        self.status("running")

    def status(self, state: str, **fields) -> None:
        """The run's state in run.json, with the config: what ran, for report and evaluate."""
        self.run.write_status(
            state,
            iteration=self.iteration,
            iterations=self.iterations,
            resumed_at=self.resumed_at,
            config=self.config,
            **fields,
        )

    def crashed(self, err: BaseException) -> None:
        """``err`` in run.json (crashed); non-finite numbers (``FloatingPointError``) with the iteration
        they stopped named first in their message."""
        if isinstance(err, FloatingPointError):
            err.args = (f"iteration {self.iteration + 1}: {err}", *err.args[1:])
        self.status("crashed", error=f"{type(err).__name__}: {err}")

    def close(self) -> None:
        self.bar.close()
        self.collector.shutdown()
        for logger in self.loggers:
            logger.close()


def build_env(
    cfg: DictConfig, algo: PPOSettings, settings: SelfPlaySettings, env_seed: int
) -> tuple[Any, int]:
    """The env and its number of worlds: ``algo.num_envs``, or more under ``selfplay.equal_learning``."""
    env = build(cfg.env, seed=env_seed)
    worlds = equal_learning(settings, {g: len(a) for g, a in env.group_map.items()}, algo.num_envs)
    if worlds > algo.num_envs:  # the env again, with the extra worlds (recorded in the run's config)
        env.close()
        with open_dict(cfg):
            cfg.env.num_envs = worlds
        env = build(cfg.env, seed=env_seed)
    return env, worlds


def iteration_means(ended: list[dict], smoothed: dict) -> dict[str, float]:
    """The unsmoothed means of the episodes that ended in this iteration, as ``<statistic>_iter`` (NaN
    where none ended), beside the smoothed ones."""
    means = mean_records(ended)
    return {f"{k}_iter": means.get(k, math.nan) for k in smoothed if k != EPISODES}


def restore_rng(state: dict) -> None:
    """Python, NumPy and torch RNGs as a checkpoint saved them (``GlobalRNGState``'s layout, or the one
    checkpoints of earlier versions of this project have); a state they do not take is a ValueError."""
    try:
        if "python_version" in state:
            python, numpy = state["python"], state["numpy"]
            state = {
                "python": (state["python_version"], tuple(python[:-1]), python[-1]),
                "numpy": (numpy["kind"], numpy["keys"], numpy["pos"], *numpy["gauss"]),
                "torch_cpu": state["torch"],
            }
        GlobalRNGState().load_state_dict(state)
    except (TypeError, ValueError, KeyError, IndexError, RuntimeError, AttributeError) as err:
        raise ValueError(f"rng: not the random generators' state ({type(err).__name__}: {err})") from None


def stop_signals() -> tuple[int, ...]:
    """SIGTERM and SIGINT, and submitit's preemption signal (``SUBMITIT_PREEMPT_SIGNAL``, USR2) when a
    handler for it is installed: the run checkpoints at the iteration boundary first, and ``main`` then
    hands the signal on to submitit, which requeues the job."""
    signals = [signal.SIGTERM, signal.SIGINT]
    preempt = getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"), None)
    if preempt is not None and callable(signal.getsignal(preempt)):
        signals.append(preempt)
    return tuple(signals)


def _extra_loggers(cfg: DictConfig, config: dict, run_dir: Path, saved: dict | None) -> list:
    if cfg.logger.get("_target_") is None:
        return []
    resume_id = saved.get("wandb_id") if saved else None
    make_logger = build(cfg.logger, _partial_=True)  # the run config holds _target_s: not to be built
    return [make_logger(run_dir=str(run_dir), run_config=config, resume_id=resume_id)]


def record_derived(cfg: DictConfig, algo: PPOSettings, model: ModelFactory) -> None:
    """Write what the run derives into its config, so the saved config (checkpoint, run.json, wandb) shows
    what ran: the number of worlds (``algo.num_envs``) and whether the env returns
    the global state (the model's need)."""
    with open_dict(cfg):
        cfg.env.num_envs = algo.num_envs
        cfg.env.return_state = model.uses_state


def progress_fields(row: dict, task: Task) -> dict:
    """The progress bar's fields: throughput, and the task's metrics that have a format."""
    shown = {"steps/s": f"{row['env_steps_per_s']:,.0f}"}
    for metric in task.metrics:
        if metric.fmt and metric.key in row:
            shown[metric.short] = f"{row[metric.key]:{metric.fmt}}"
    return shown


def reject(err: Exception, in_sweep: bool | None = None, code: int = EXIT_REJECTED) -> None:
    """A refused setting or run dir: its one line and ``code`` (``EXIT_REJECTED``; ``EXIT_NON_FINITE`` for a
    run stopped by non-finite numbers), not a traceback. With ``HYDRA_FULL_ERROR=1``, and in a sweep (whose
    other jobs go on; Hydra reports the failed one at the end), raised as it is."""
    if in_sweep is None:
        in_sweep = HydraConfig.get().mode == RunMode.MULTIRUN
    if os.environ.get("HYDRA_FULL_ERROR") == "1" or in_sweep:
        raise err
    print(f"error: {err}", file=sys.stderr)
    sys.exit(code)


def main() -> None:
    """The command line: Hydra's app (``run_app``). A single run's overrides are composed first, so that a
    setting Hydra refuses as it composes (a wrong type, an unknown key or choice, an override it cannot
    parse, a ``???`` left) is one line and ``EXIT_REJECTED`` too; with ``HYDRA_FULL_ERROR=1``, or any flag
    (``-m``, ``--help``, ``--cfg`` ...), Hydra composes and reports alone. SIGTERM and SIGINT stop it cleanly
    at any time, with ``EXIT_STOPPED`` (``marl_sp.signals``: at once before and after the training loop, at
    its iteration boundary while it runs; a second signal mid-iteration, at once)."""
    with stopping_on_signals():
        try:
            overrides = sys.argv[1:]
            if os.environ.get("HYDRA_FULL_ERROR") != "1" and not any(a.startswith("-") for a in overrides):
                try:
                    check_given(compose("config", overrides))
                except ValueError as err:
                    reject(err, in_sweep=False)
            run_app()
        except KeyboardInterrupt as err:  # a second signal while an iteration ran (StopOnSignal's)
            why = str(err).rstrip(".;") or "interrupted"
            lost = "the iteration under way is lost, the last checkpoint stays"
            print(f"\nstopped at once: {why}; {lost}", file=sys.stderr)
            sys.exit(EXIT_STOPPED)


@hydra.main(version_base=None, config_path=CONF_DIR, config_name="config")
def run_app(cfg: DictConfig) -> None:
    hydra_cfg = HydraConfig.get()
    output_dir = Path(hydra_cfg.runtime.output_dir)
    run_dir = Path(cfg.resume) if cfg.resume else output_dir
    run = RunDir(run_dir)
    in_sweep = hydra_cfg.mode == RunMode.MULTIRUN
    stop_file = sweep.stop_file(hydra_cfg.sweep.dir) if in_sweep else None
    if stop_file is not None and (reason := sweep.stop_reason(stop_file)):
        print(f"not started: the sweep was stopped ({reason}); run it again to run this job", file=sys.stderr)
        return
    overrides = None
    # Hydra's record of the command (conf/config.yaml sets hydra.output_subdir: null), written into the
    # run dir only once its lock is held and the run accepted; a resume= job writes only in its run
    hydra_files = None
    if cfg.resume:
        if not run.checkpoint.exists():
            reject(RunDirRefused(f"resume={cfg.resume!r}: no checkpoint at {run.checkpoint} to resume"))
        overrides = [o for o in hydra_cfg.overrides.task if not o.startswith(("resume=", "hydra.", "hydra/"))]
    else:
        hydra_files = {
            "config.yaml": OmegaConf.to_yaml(cfg),
            "hydra.yaml": OmegaConf.to_yaml(HydraConfig.instance().cfg),
            "overrides.yaml": OmegaConf.to_yaml(hydra_cfg.overrides.task),
        }
    handlers = {s: signal.getsignal(s) for s in stop_signals()}
    try:
        # a job's run dir is a folder of its sweep dir: a link planted there leads nothing out
        within = Path(hydra_cfg.sweep.dir) if in_sweep and not cfg.resume else None
        row = train(cfg, run_dir, overrides, stop_file=stop_file, hydra_files=hydra_files, within=within)
    except BudgetMet as met:
        if cfg.resume:  # asked to train on: say why there is nothing to do
            reject(met)
        # the same job again into its own run dir (a sweep run once more after a kill): already done
        print(f"complete, skipped: {met}", file=sys.stderr)
        return
    except ValueError as err:  # this project's word for a bad setting, naming the key and what is allowed
        reject(err)
    except (RunDirError, LinkLeavesRunDir) as err:  # a file of the run dir not what it should be, named
        reject(err)
    except FloatingPointError as err:  # non-finite numbers, named; the run stopped, its checkpoint kept
        reject(err, code=EXIT_NON_FINITE)
    except RunStopped as stopped:
        print(f"\n{stopped}\nresume: python -m marl_sp.train resume={run_dir}", file=sys.stderr)
        handler = handlers.get(getattr(signal, stopped.signal_name, None))
        if stopped.signal_name not in ("SIGTERM", "SIGINT") and callable(handler):
            handler(getattr(signal, stopped.signal_name), None)  # submitit: requeue the job, then exit
        if not in_sweep:
            sys.exit(EXIT_STOPPED)
        # a sweep's job returns, its state in run.json: its siblings go on, and the sweep's parent sets the
        # exit status once all are done (loky ends the whole pool when a worker exits)
        sweep.stopped_job(hydra_cfg.sweep.dir, stopped.signal_name)
        return
    print(f"\nmetrics:    {run.metrics}\ncheckpoint: {run.checkpoint}")
    if row:
        shown = [m.key for m in make_task(cfg.env).metrics if m.fmt]
        keys = ["iteration", "env_steps", *shown]
        print("last iteration: " + ", ".join(f"{k}={row[k]:.4g}" for k in keys if k in row))


if __name__ == "__main__":
    main()
