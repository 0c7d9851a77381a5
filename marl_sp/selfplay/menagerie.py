"""The menagerie: a bounded store of one group's past policies (Hernandez et al.'s pi^o).

Each member is a ``Snapshot``: the policy's parameters as a tensordict (``TensorDict.from_module``),
cloned so that later training never changes them, and its metadata: a run-unique id, the iteration it was
taken at, the mean reward that admitted it, and ratings where a sampler keeps them.

On disk each snapshot's parameters live in their own folder in tensordict's memmap format, written once
(through ``marl_sp.run.atomic_path``) and read back as tensors only (``read_snapshot``: a folder is data,
never unpickled, read from inside the run dir only, its weights finite); which snapshots are members is
part of the trainer's checkpoint (``state_dict``), so a resumed run has exactly the menagerie it had at its
last checkpoint.

``CandidateArchive`` keeps every candidate the gate judged (``selfplay.keep_candidates``), with the policies
it played against, in the same format, so that they can be evaluated again after the run.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from marl_sp.building import check_mapping, check_numbers, check_range, check_value
from marl_sp.run import CheckpointError, atomic_path, delete, inside, read_tensors


@dataclass
class Snapshot:
    """A frozen past policy and what is known of it."""

    id: int
    iteration: int
    reward: float
    params: TensorDictBase = field(repr=False)
    ratings: dict[str, float] = field(default_factory=dict)

    def meta(self) -> dict[str, Any]:
        reward = None if self.reward is None or math.isnan(self.reward) else float(self.reward)
        return {"id": self.id, "iteration": self.iteration, "reward": reward, "ratings": dict(self.ratings)}


def check_member(meta: Any, key: str) -> None:
    """A snapshot's metadata as a checkpoint holds it (``Snapshot.meta``): a whole-number id and iteration
    >= 0, a reward (a number, or null: not yet known), ratings of numbers by name; else a ValueError naming
    the key."""
    check_mapping(key, meta, ("id", "iteration", "reward"), ("ratings",))
    for name in ("id", "iteration"):
        check_value(f"{key}.{name}", meta[name], int)
        check_range(f"{key}.{name}", meta[name], 0)
    if meta["reward"] is not None:
        check_numbers(f"{key}.reward", meta["reward"])
    check_mapping(f"{key}.ratings", meta.get("ratings", {}))
    check_numbers(f"{key}.ratings", meta.get("ratings", {}))


def read_snapshot(
    folder: Path, like: TensorDictBase | None, root: str | os.PathLike | None
) -> TensorDictBase:
    """A snapshot folder's tensors (``read_tensors``, from inside the run dir ``root`` only, of ``like``'s
    fields, dtypes and shapes), refused (``CheckpointError`` naming the folder and the fields) where a
    weight is not finite: a policy with one NaN weight plays NaN logits wherever it is drawn."""
    params = read_tensors(folder, like=like, root=root)
    bad = [
        "/".join(k) if isinstance(k, tuple) else k
        for k, v in params.items(include_nested=True, leaves_only=True)
        if v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise CheckpointError(
            f"snapshot folder {folder}: its weights {bad[:4]} hold non-finite numbers (NaN or infinite); "
            "a policy's snapshot is finite"
        )
    return params


class Menagerie:
    """At most ``capacity`` snapshots of one group's policy, oldest first; their folders in ``directory``,
    which lies in the run dir ``run_dir`` (default: ``directory`` itself), outside of which nothing is
    written or deleted (``marl_sp.run.inside``).

    ``template``: the parameters of the policy (``TensorDict.from_module``); a snapshot folder read back
    must hold exactly its fields, dtypes and shapes (a stranger's folder may declare any).
    """

    def __init__(
        self,
        capacity: int,
        directory: str | os.PathLike | None = None,
        run_dir: str | os.PathLike | None = None,
        template: TensorDictBase | None = None,
    ) -> None:
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(
                f"selfplay.size (the menagerie's capacity) must be an integer >= 1, got {capacity!r}"
            )
        self.capacity = capacity
        self.directory = Path(directory) if directory is not None else None
        self.run_dir = run_dir if run_dir is not None else self.directory
        self.template = template
        self.members: list[Snapshot] = []
        self.next_id = 0

    # ------------------------------------------------------------------ content
    def __len__(self) -> int:
        return len(self.members)

    def __iter__(self):
        return iter(self.members)

    @property
    def full(self) -> bool:
        return len(self.members) >= self.capacity

    def get(self, snapshot_id: int) -> Snapshot:
        for member in self.members:
            if member.id == snapshot_id:
                return member
        raise KeyError(f"no snapshot {snapshot_id} in the menagerie; members: {[m.id for m in self.members]}")

    def snapshot(self, module: nn.Module, iteration: int, reward: float) -> Snapshot:
        """A new snapshot of ``module``'s current parameters (a detached clone, not yet a member)."""
        params = TensorDict.from_module(module).detach().clone().lock_()
        snap = Snapshot(id=self.next_id, iteration=iteration, reward=reward, params=params)
        self.next_id += 1
        return snap

    def add(self, snapshot: Snapshot) -> None:
        if self.full:
            raise RuntimeError(f"the menagerie is full ({self.capacity}); a gate must evict first")
        self.members.append(snapshot)
        if self.directory is not None:
            self._write(snapshot)

    def remove(self, snapshot: Snapshot) -> None:
        self.members.remove(snapshot)

    def summary(self) -> list[dict[str, Any]]:
        return [{"id": m.id, "reward": m.meta()["reward"]} for m in self.members]

    # ------------------------------------------------------------------ persistence
    def _folder(self, snapshot_id: int) -> Path:
        return self.directory / f"snapshot_{snapshot_id:06d}"

    def _write(self, snapshot: Snapshot) -> None:
        # A folder of this id can only be a leftover of a killed run that got past its checkpoint:
        # the resumed run re-creates the id with new parameters, which replace it.
        with atomic_path(self._folder(snapshot.id), self.run_dir) as tmp:
            snapshot.params.memmap(tmp)

    def read(self, meta: dict[str, Any]) -> Snapshot:
        """A snapshot from its folder and metadata (as ``Snapshot.meta`` gives it)."""
        params = read_snapshot(self._folder(meta["id"]), self.template, self.run_dir).lock_()
        reward = math.nan if meta["reward"] is None else float(meta["reward"])
        return Snapshot(meta["id"], meta["iteration"], reward, params, dict(meta.get("ratings", {})))

    def state_dict(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity,
            "next_id": self.next_id,
            "members": [m.meta() for m in self.members],
        }

    @staticmethod
    def check_state(state: Any, key: str) -> None:
        """A saved ``state_dict()`` before it is loaded: a capacity >= 1, a next id >= 0 and at most that
        many members (``check_member``); else a ValueError naming the key."""
        check_mapping(key, state, ("capacity", "next_id", "members"), ())
        check_value(f"{key}.capacity", state["capacity"], int)
        check_range(f"{key}.capacity", state["capacity"], 1)
        check_value(f"{key}.next_id", state["next_id"], int)
        check_range(f"{key}.next_id", state["next_id"], 0)
        check_value(f"{key}.members", state["members"], list)
        for i, meta in enumerate(state["members"]):
            check_member(meta, f"{key}.members[{i}]")
        if len(state["members"]) > state["capacity"]:
            raise ValueError(
                f"{key}.members: {len(state['members'])} members, more than its capacity {state['capacity']}"
            )

    def load_state_dict(self, state: dict[str, Any], keep: set[int] | None = None) -> None:
        """Restore the members a checkpoint lists, reading their parameters from the snapshot folders.

        Folders of snapshots taken after that checkpoint (by a run killed later) are deleted; ``keep``
        names others still needed.
        """
        if self.directory is None:
            raise RuntimeError("this menagerie has no directory to load snapshots from")
        inside(self.run_dir, self.directory)  # a menagerie folder that is a link out: refused as a write's
        self.capacity, self.next_id = int(state["capacity"]), int(state["next_id"])
        self.members = [self.read(meta) for meta in state["members"]]
        self.collect_garbage(keep)

    def collect_garbage(self, keep: set[int] | None = None) -> None:
        """Delete snapshot folders that neither the members nor ``keep`` (a checkpoint's) refer to."""
        if self.directory is None or not inside(self.run_dir, self.directory).exists():
            return
        wanted = {m.id for m in self.members} | (keep or set())
        for folder in self.directory.glob("snapshot_*"):
            name = folder.name.removesuffix(".tmp")  # .tmp: left by older versions of this code
            if folder.name.endswith(".tmp") or int(name.split("_")[1]) not in wanted:
                delete(folder, self.run_dir)


class CandidateArchive:
    """Every gated candidate's match: a folder per candidate (named by its snapshot id) holding one
    tensordict of parameters per group, the candidate's under its own group and the other groups' current
    policies (what the gate's evaluation plays it against) under theirs; written once through
    ``marl_sp.run.atomic_path`` in ``directory``, which lies in the run dir ``run_dir``, and read back as
    tensors only (``marl_sp.run.read_tensors``), shape-checked against the models'.
    """

    def __init__(self, directory: str | os.PathLike, run_dir: str | os.PathLike | None = None) -> None:
        self.directory = Path(directory)
        self.run_dir = run_dir if run_dir is not None else self.directory

    def folder(self, snapshot_id: int) -> Path:
        return self.directory / f"candidate_{snapshot_id:06d}"

    def keep(self, snapshot_id: int, policies: dict[str, nn.Module]) -> None:
        """Write the parameters of ``policies`` (group -> module) as the match of candidate ``snapshot_id``;
        a folder of that id (left by a run killed after its checkpoint) is replaced."""
        params = TensorDict({g: TensorDict.from_module(m).detach().clone() for g, m in policies.items()})
        with atomic_path(self.folder(snapshot_id), self.run_dir) as tmp:
            params.memmap(tmp)

    def read(self, snapshot_id: int, like: TensorDictBase) -> TensorDictBase:
        """Candidate ``snapshot_id``'s match, checked field by field against ``like`` (group -> the
        parameters of that group's model)."""
        return read_snapshot(self.folder(snapshot_id), like, self.run_dir)

    def drop_from(self, snapshot_id: int) -> None:
        """Delete the folders of candidates ``snapshot_id`` and later: taken after the checkpoint a run
        resumes from (the resumed run takes those ids again), or by a run killed before its first."""
        if not inside(self.run_dir, self.directory).exists():
            return
        for folder in self.directory.glob("candidate_*"):
            number = folder.name.removeprefix("candidate_")
            if not number.isdigit() or int(number) >= snapshot_id:
                delete(folder, self.run_dir)
