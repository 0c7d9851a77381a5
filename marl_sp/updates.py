"""Each training group's PPO update, one after another or side by side in forked processes.

The groups' updates are independent: each reads the same batch and changes only its own actor, critic and
optimizer. So, where a learner is ``separable`` (no clipping of the joint gradient norm), are its actor's
and its critic's descents. At the paper's minibatch of 128 one SGD stream barely uses a second core (a step
is many small operations, each too short to split across threads), so on a CPU the updates run as several
streams at once: ``plan`` splits them into units (a group, or one part of a separable group) and deals the
units to one worker per thread, heaviest first, so that the workers' loads come out even (on Adversarial
Pursuit with ``ppo_rllib``: the prey's actor and the predators' critic in one worker, the other two parts
in the other). This process is the first worker; a process forked for each other worker runs its units
one after another.

Every group's values and advantages are computed first, here, with all the threads. (This process keeps one
thread per worker until all are done: taking threads back when a child finishes would make the thread
count, and so the float rounding, depend on timing, and runs not repeatable.) The fork shares the batch
copy-on-write; a child sends back its units' new states and random generators', and this process loads
them, so the result is the sequential one (up to the float rounding of a different thread count), whatever
the checkpoint, resume or undo around it.

A forked child runs single-threaded: the OpenMP runtime PyTorch uses on CPU cannot start new threads
after a fork. CUDA cannot be forked at all, so on a GPU the updates run one after another.
"""

from __future__ import annotations

import io
import multiprocessing
import traceback
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from marl_sp.ppo import PARTS, GroupLearner, PPOSettings

#: Errors of a forked update raised again here as themselves (the rest as RuntimeError).
ERRORS = {e.__name__: e for e in (FloatingPointError, ValueError, RuntimeError, KeyboardInterrupt)}


#: The largest minibatch at which side by side measurably pays (docs/speed.md, "Side by side or one after
#: another"): on 2 idle cores an update ran 1.41x as fast side by side at minibatch 128 (actor and critic
#: apart), 0.87x at 1,024; end to end ppo_fast (2,048) trained at 0.87x, ppo_rllib (128) at 1.34x.
SIDE_BY_SIDE_MAX_MINIBATCH = 128


def parallel_by_default(device: str, groups: int, algo: PPOSettings) -> bool:
    """``parallel_updates=auto``: side by side on a CPU when torch may use more than one thread and the
    minibatch is at most ``SIDE_BY_SIDE_MAX_MINIBATCH`` (a small step is too short to split across threads,
    so two streams beat one; a large one already uses both, and the fork's fixed costs make it slower).
    One after another otherwise: on CUDA (which cannot be forked) and with ``torch_threads=1`` (e.g. one of
    several jobs sharing the machine, which keeps to its one core)."""
    return (
        torch.device(device).type == "cpu"
        and groups > 0
        and torch.get_num_threads() >= 2
        and algo.minibatch_size <= SIDE_BY_SIDE_MAX_MINIBATCH
    )


@dataclass(frozen=True)
class Unit:
    """One stream of SGD: a group's ``parts`` (both, or the actor's or critic's alone), of some ``load``."""

    group: str
    parts: tuple[str, ...]
    load: float


#: Each part's share of a group's SGD step (measured on map 45: the actor's, with its two distributions and
#: the KL term, 2.4 s of an epoch's 4.3 s for the predators at minibatch 128 on one thread).
PART_SHARE = {"actor": 0.55, "critic": 0.45}


def plan(learners: Mapping[str, GroupLearner], workers: int) -> list[list[Unit]]:
    """The units dealt to at most ``workers`` workers, each unit to the least loaded so far, heaviest first
    (loads in agent transitions, a part's in its ``PART_SHARE`` of them). The first worker's is heaviest."""
    units = []
    for group, learner in learners.items():
        if learner.separable and workers > 1:
            units += [Unit(group, (part,), learner.n_agents * PART_SHARE[part]) for part in PARTS]
        else:
            units.append(Unit(group, PARTS, float(learner.n_agents)))
    dealt: list[list[Unit]] = [[] for _ in range(min(workers, len(units)))]
    for unit in sorted(units, key=lambda u: -u.load):  # stable: ties keep the groups' order
        min(dealt, key=lambda w: sum(u.load for u in w)).append(unit)
    merged = []
    for worker in dealt:  # a group whose two parts met in one worker descends as one unit there
        by_group: dict[str, list[Unit]] = {}
        for unit in worker:
            by_group.setdefault(unit.group, []).append(unit)
        merged.append(
            [Unit(g, PARTS, sum(u.load for u in us)) if len(us) > 1 else us[0] for g, us in by_group.items()]
        )
    return sorted(merged, key=lambda w: -sum(u.load for u in w))


def update_groups(
    learners: Mapping[str, GroupLearner],
    batch: TensorDictBase,
    generators: Mapping[str, torch.Generator],
    *,
    parallel: bool,
) -> dict[str, dict[str, float]]:
    """Every learner's ``update`` on ``batch`` with its own generator; their stats, by group."""
    groups = list(learners)
    workers = plan(learners, torch.get_num_threads()) if parallel else []
    if len(workers) < 2:
        return {g: learners[g].update(batch, generators[g]) for g in groups}
    stats = {g: learners[g].prepare(batch) for g in groups}  # with every thread, before the fork
    here, *elsewhere = workers
    children = [_fork(worker, learners, batch, generators) for worker in elsewhere]
    # a group split between this process and a child is undone here if the child's part fails
    split = {u.group for u in here if u.parts != PARTS}
    backups = {g: learners[g].backup() for g in split}
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - len(children)))
    outcomes: dict[tuple[str, tuple[str, ...]], object] = {}
    try:
        outcomes.update(_run(here, learners, batch, generators))
    finally:
        torch.set_num_threads(threads)
        for worker, child in zip(elsewhere, children, strict=True):
            outcomes.update(_join(worker, *child))
    errors = {
        g: [o for (h, _), o in outcomes.items() if h == g and isinstance(o, BaseException)] for g in groups
    }
    for group, backup in backups.items():
        if errors[group]:  # undo this process's part too: the group's update failed
            learners[group].restore(backup)
    for group in groups:  # the first group's failure, as one after another would have met it first
        if errors[group]:
            raise errors[group][0]
    here_units = {(u.group, u.parts) for u in here}
    for (group, parts), outcome in outcomes.items():
        if (group, parts) in here_units:
            stats[group].update(outcome)
            continue
        state, generator_state, unit_stats = outcome
        learners[group].load_part_state(state, parts)
        generators[group].set_state(generator_state)  # both parts of a group draw the same
        stats[group].update(unit_stats)
    return {g: _in_order(stats[g]) for g in groups}


#: The order of an update's stats, as one learner's ``update`` gives them.
ORDER = (
    "explained_variance",
    "value_target_mean",
    "transitions",
    *GroupLearner.LOGGED,
    "kl_coeff",
    "sgd_steps",
)


def _in_order(stats: dict[str, float]) -> dict[str, float]:
    rank = {k: i for i, k in enumerate(ORDER)}
    return dict(sorted(stats.items(), key=lambda item: rank.get(item[0], len(rank))))


def _run(units, learners, batch, generators) -> dict:
    """Each unit's ``descend``, one after another; its stats or its error, by (group, parts)."""
    outcomes = {}
    for unit in units:
        try:
            outcomes[unit.group, unit.parts] = learners[unit.group].descend(
                batch, generators[unit.group], unit.parts
            )
        except Exception as err:  # raised by the caller, in group order, as a sequential update would
            outcomes[unit.group, unit.parts] = err
    return outcomes


def _fork(units: list[Unit], learners, batch, generators):
    context = multiprocessing.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child, args=(units, learners, batch, generators, sender), daemon=True)
    process.start()
    sender.close()
    return process, receiver


def _child(units, learners, batch, generators, sender) -> None:
    torch.set_num_threads(1)
    try:
        results = []
        for (group, _), outcome in _run(units, learners, batch, generators).items():
            if isinstance(outcome, BaseException):  # raised again by the parent, with this traceback
                text = traceback.format_exception(outcome)
                results.append({"error": [type(outcome).__name__, str(outcome), "".join(text)]})
            else:
                state = learners[group].state_dict()
                results.append({"state": state, "generator": generators[group].get_state(), "stats": outcome})
        buffer = io.BytesIO()  # tensors as plain bytes: nothing outlives this process
        torch.save(results, buffer)
        sender.send_bytes(buffer.getvalue())
    finally:
        sender.close()


def _join(units: list[Unit], process, receiver) -> dict:
    """A child's outcomes, by (group, parts): a unit's (state, generator state, stats), or its error."""
    try:
        message = receiver.recv_bytes()
    except EOFError:
        process.join()
        died = RuntimeError(
            f"the process updating group(s) {sorted({u.group for u in units})} died (exit code "
            f"{process.exitcode}) before sending its result; run with parallel_updates=false to update the "
            "groups in this process"
        )
        return {(u.group, u.parts): died for u in units}
    finally:
        receiver.close()
    process.join()
    outcomes = {}
    for unit, result in zip(units, torch.load(io.BytesIO(message), weights_only=True), strict=True):
        if "error" in result:
            name, text, child_traceback = result["error"]
            where = f"in the process updating group {unit.group!r}'s {'/'.join(unit.parts)}"
            outcomes[unit.group, unit.parts] = ERRORS.get(name, RuntimeError)(
                f"{text}\n({where}; its traceback:\n{child_traceback})"
            )
        else:
            outcomes[unit.group, unit.parts] = (result["state"], result["generator"], result["stats"])
    return outcomes
