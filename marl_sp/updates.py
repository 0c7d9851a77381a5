"""Each training group's PPO update, one after another or side by side in forked processes.

The groups' updates are independent: each reads the same batch and changes only its own actor, critic and
optimizer. At the paper's minibatch of 128 one update barely uses a second core (an SGD step is many
small operations, each too short to split across threads), so on a CPU the groups update side by side:
this process updates the largest group while a process forked for each other group updates that one.
(This process keeps one thread per group until all are done: taking threads back when a child finishes
would make the thread count, and so the float rounding, depend on timing, and runs not repeatable.) The
fork shares the batch copy-on-write; the child sends back its group's new state and its random generator's,
and this process loads them, so the result is the sequential one (up to the float rounding of a different
thread count), whatever the checkpoint, resume or undo around it.

A forked child runs single-threaded: the OpenMP runtime PyTorch uses on CPU cannot start new threads
after a fork. CUDA cannot be forked at all, so on a GPU the updates run one after another.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import traceback
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase

from marl_sp.ppo import GroupLearner

#: Errors of a forked update raised again here as themselves (the rest as RuntimeError).
ERRORS = {e.__name__: e for e in (FloatingPointError, ValueError, RuntimeError, KeyboardInterrupt)}


def parallel_by_default(device: str, groups: int) -> bool:
    """``parallel_updates=auto``: side by side on a CPU, when torch may use more than one thread (a run
    given ``torch_threads=1``, e.g. one of several jobs sharing the machine, keeps to its one core)."""
    return torch.device(device).type == "cpu" and groups > 1 and torch.get_num_threads() >= 2


def update_groups(
    learners: Mapping[str, GroupLearner],
    batch: TensorDictBase,
    generators: Mapping[str, torch.Generator],
    *,
    parallel: bool,
) -> dict[str, dict[str, float]]:
    """Every learner's ``update`` on ``batch`` with its own generator; their stats, by group."""
    groups = list(learners)
    if not parallel or len(groups) < 2:
        return {g: learners[g].update(batch, generators[g]) for g in groups}
    # the group with the most agent transitions stays here, where all the threads are left
    here = max(groups, key=lambda g: learners[g].n_agents)
    children = {g: _fork_update(learners[g], batch, generators[g]) for g in groups if g != here}
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - len(children)))
    outcomes: dict[str, object] = {}
    try:
        outcomes[here] = learners[here].update(batch, generators[here])
    except Exception as err:  # raised below, in group order, as a sequential update would
        outcomes[here] = err
    finally:
        torch.set_num_threads(threads)
        outcomes.update({g: _join(g, *child) for g, child in children.items()})
    for group in groups:  # the first group's failure, as one after another would have met it first
        if isinstance(outcomes[group], BaseException):
            raise outcomes[group]
    results = {here: outcomes[here]}
    for group in children:
        state, generator_state, stats = outcomes[group]
        learners[group].load_state_dict(state)
        generators[group].set_state(generator_state)
        results[group] = stats
    return {g: results[g] for g in groups}


def _fork_update(learner: GroupLearner, batch: TensorDictBase, generator: torch.Generator):
    context = multiprocessing.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child, args=(learner, batch, generator, sender), daemon=True)
    process.start()
    sender.close()
    return process, receiver


def _child(learner: GroupLearner, batch: TensorDictBase, generator: torch.Generator, sender) -> None:
    torch.set_num_threads(1)
    try:
        stats = learner.update(batch, generator)
        buffer = io.BytesIO()  # tensors as plain bytes: nothing outlives this process
        torch.save(
            {"state": learner.state_dict(), "generator": generator.get_state(), "stats": stats}, buffer
        )
        sender.send_bytes(b"S" + buffer.getvalue())
    except BaseException as err:  # the parent raises it again, with this process's traceback
        failure = [type(err).__name__, str(err), traceback.format_exc()]
        sender.send_bytes(b"E" + json.dumps(failure).encode())
    finally:
        sender.close()


def _join(group: str, process, receiver):
    try:
        message = receiver.recv_bytes()
    except EOFError:
        process.join()
        return RuntimeError(
            f"the process updating group {group!r} died (exit code {process.exitcode}) before sending "
            "its result; run with parallel_updates=false to update the groups in this process"
        )
    finally:
        receiver.close()
    process.join()
    if message[:1] == b"E":  # the update failed there
        name, text, child_traceback = json.loads(message[1:])
        kind = ERRORS.get(name, RuntimeError)
        return kind(f"{text}\n(in the process updating group {group!r}; its traceback:\n{child_traceback})")
    out = torch.load(io.BytesIO(message[1:]), weights_only=True)
    return out["state"], out["generator"], out["stats"]
