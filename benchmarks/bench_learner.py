"""Learner speed on the paper's map, as ratios to a bare-PyTorch PPO step run in the same process.

    python benchmarks/bench_learner.py [--device cpu] [--seconds 2] [--sizes 128 1024 4096] [--no-iteration]
        [--out benchmarks/results/learner.json]

(1) SGD samples/s at each minibatch of ``--sizes`` on one collected ``ppo_fast`` batch of map 45:
    - ``bare``: a plain PyTorch PPO step (clipped surrogate, entropy, value loss, grad clip, fused Adam)
      on the same tensors with the same network shapes: the reference, and the machine's limit;
    - ``bare_side_by_side``: bare steps of both groups at once, a single-threaded process each: the
      limit for the groups updating side by side;
    - ``step``: one group's ``GroupLearner.sgd_step`` (TorchRL's loss, minibatches as slices);
    - ``update``: both groups' whole update as training runs it (GAE, then one epoch over the batch),
      one after another and side by side (``parallel_updates``); ``apart`` without joint gradient
      clipping (as ``ppo_rllib``), so that each group's actor and critic descend in different workers.
    Every figure is printed as a ratio to ``bare`` at its minibatch and to the best rate at the largest
    minibatch (4,096 by default), the machine's limit; then, per minibatch, the side-by-side updates' rate
    as a ratio to one after another's (what ``parallel_updates=auto``'s rule is chosen from).
(2) (Skipped with ``--no-iteration``.) One ``ppo_rllib`` iteration (the paper's Table 1: 4,000 env
    steps = 300k agent transitions, 30 epochs of minibatch 128): collection measured whole, the update
    from its 1- and 2-epoch times (+28 epochs); with this code, and with the previous code's path in the
    same process (TorchRL's full ``ClipPPOLoss.forward``, minibatches gathered by index, groups one after
    another).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from pathlib import Path

import torch
from common import pursuit_learners  # benchmarks/common.py
from torch import nn

from marl_sp.ppo import PARTS
from marl_sp.updates import update_groups


def sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def best_seconds(work, device: str, repeats: int = 3) -> float:
    """The fewest seconds of ``repeats`` runs of ``work()``: a moment when the machine is busy elsewhere
    slows one run, not the best."""
    best = float("inf")
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        work()
        sync(device)
        best = min(best, time.perf_counter() - start)
    return best


def rate(step, samples_per_call: int, seconds: float, device: str, windows: int = 5) -> float:
    """Samples/s of ``step()``: the best of ``windows`` windows of ``seconds / windows``, after warm-up."""
    step(), step()
    best = 0.0
    for _ in range(windows):
        sync(device)
        calls, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / windows:
            step()
            calls += 1
        sync(device)
        best = max(best, calls * samples_per_call / (time.perf_counter() - start))
    return best


class BarePPO:
    """The reference: one PPO step in plain PyTorch on plain tensors, the MLP's shapes (2x256 tanh)."""

    def __init__(self, obs: torch.Tensor, n_actions: int, device: str) -> None:
        features = obs[0].numel()
        self.obs = obs.reshape(len(obs), features).to(device)
        n = len(obs)
        self.action = torch.randint(0, n_actions, (n,), device=device)
        self.log_prob = torch.full((n,), -(torch.tensor(float(n_actions)).log().item()), device=device)
        self.advantage, self.target = torch.randn(n, device=device), torch.randn(n, device=device)

        def mlp(out: int) -> nn.Module:
            return nn.Sequential(
                nn.Linear(features, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, out)
            ).to(device)

        self.actor, self.critic = mlp(n_actions), mlp(1)
        self.params = [*self.actor.parameters(), *self.critic.parameters()]
        self.optimizer = torch.optim.Adam(self.params, lr=1e-4, fused=True)
        self.start = 0

    def step(self, size: int) -> None:
        rows = slice(self.start, self.start + size)
        self.start = (self.start + size) % (len(self.obs) - size)
        obs, advantage = self.obs[rows], self.advantage[rows]
        log_probs = self.actor(obs).log_softmax(-1)
        ratio = (log_probs.gather(-1, self.action[rows, None]).squeeze(-1) - self.log_prob[rows]).exp()
        surrogate = torch.minimum(ratio * advantage, ratio.clamp(0.8, 1.2) * advantage)
        entropy = -(log_probs.exp() * log_probs).sum(-1)
        value_loss = (self.critic(obs).squeeze(-1) - self.target[rows]).pow(2)
        loss = -surrogate.mean() - 0.05 * entropy.mean() + value_loss.mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 0.5)
        self.optimizer.step()


def bare_side_by_side(steppers: list[BarePPO], size: int, seconds: float) -> float:
    """Samples/s of bare PPO steps for every group at once, one forked single-threaded process each
    (this process steps the first): the limit for groups updating side by side at this minibatch."""
    context = multiprocessing.get_context("fork")
    queue = context.SimpleQueue()

    def count(stepper: BarePPO) -> int:
        torch.set_num_threads(1)
        stepper.step(size)  # warm-up
        calls, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            stepper.step(size)
            calls += 1
        return calls

    children = [context.Process(target=lambda s=s: queue.put(count(s))) for s in steppers[1:]]
    threads = torch.get_num_threads()
    for child in children:
        child.start()
    try:
        calls = count(steppers[0])
    finally:
        torch.set_num_threads(threads)
    calls += sum(queue.get() for _ in children)
    for child in children:
        child.join()
    return calls * size / seconds


def bench_sgd(device: str, seconds: float, sizes: list[int]) -> dict:
    _, algo, learners, collector = pursuit_learners("ppo_fast", device, frames=1000)
    batch = next(iter(collector))
    collector.shutdown()
    views = {}
    for group, learner in learners.items():
        learner.prepare(batch)
        views[group] = learner.training_view(batch)
    predator = learners["predator"]
    data = views["predator"]
    bares = [
        BarePPO(views[g][g, "observation"], learner.actor.module[0].module.net[-1].out_features, device)
        for g, learner in learners.items()
    ]
    bare = bares[0]
    modes = ("update_sequential", "update_parallel", "update_parallel_apart")
    out: dict = {k: {} for k in ("bare", "bare_side_by_side", "step", *modes)}
    for size in sizes:
        out["bare"][size] = rate(lambda s=size: bare.step(s), size, seconds, device)
        if torch.device(device).type == "cpu":
            out["bare_side_by_side"][size] = bare_side_by_side(bares, size, seconds)
        shuffled, start = data[torch.randperm(len(data), device=data.device)], [0]

        def step(size=size, shuffled=shuffled, start=start):
            predator.sgd_step(shuffled[start[0] : start[0] + size])
            start[0] = (start[0] + size) % (len(shuffled) - size)

        out["step"][size] = rate(step, size, seconds, device)
        for mode in modes:
            parallel = mode != "update_sequential"
            if not parallel or torch.device(device).type == "cpu":  # CUDA cannot be forked
                # "apart": without joint gradient clipping (as ppo_rllib), each group's actor and critic
                # descend in different workers
                clip = {"max_grad_norm": None} if mode == "update_parallel_apart" else {}
                out[mode][size] = bench_update(learners, batch, size, parallel, device, **clip)
    return out


def time_updates(
    learners: dict,
    batch,
    device: str,
    *,
    parallel: bool,
    legacy: bool = False,
    repeats: int = 3,
    warm_up: bool = True,
    **algo_changes,
) -> tuple[float, dict]:
    """The best seconds of every group's ``update`` on ``batch`` with ``algo_changes`` (through the previous
    code's path with ``legacy``), the learners put back as they were after each run; and the stats."""
    saved = {g: (learner.algo, learner.state_dict()) for g, learner in learners.items()}
    for learner in learners.values():
        learner.algo = type(learner.algo)(**{**vars(learner.algo), **algo_changes})
    stats: dict = {}

    def work() -> None:
        generators = {g: torch.Generator().manual_seed(0) for g in learners}
        with previous_code_path(learners.values(), enabled=legacy):
            stats.update(update_groups(learners, batch, generators, parallel=parallel))
        for g, (_, state) in saved.items():
            learners[g].load_state_dict(state)

    try:
        if warm_up:
            work()
        seconds = best_seconds(work, device, repeats)
    finally:
        for g, (algo, _) in saved.items():
            learners[g].algo = algo
    return seconds, stats


def bench_update(learners: dict, batch, size: int, parallel: bool, device: str, **algo_changes) -> float:
    """Samples/s of every group's whole ``update``: one epoch over the batch in minibatches of ``size``."""
    seconds, _ = time_updates(
        learners, batch, device, parallel=parallel, minibatch_size=size, num_epochs=1, **algo_changes
    )
    return sum(int(learner.train_mask(batch).sum()) for learner in learners.values()) / seconds


def bench_ppo_rllib_iteration(device: str) -> dict:
    """Seconds of one ppo_rllib iteration, now and with the previous code's path, in this process."""
    _, algo, learners, collector = pursuit_learners("ppo_rllib", device)
    batches = iter(collector)
    next(batches)  # warm-up
    start = time.perf_counter()
    batch = next(batches)
    collect_s = time.perf_counter() - start
    collector.shutdown()
    start = time.perf_counter()
    for learner in learners.values():
        learner.prepare(batch)
    prepare_s = time.perf_counter() - start
    # an update of 1 epoch and one of 2: their difference is an epoch, the rest the update's fixed cost
    out = {"collect_s": collect_s, "prepare_s": prepare_s}
    parallel_ok = torch.device(device).type == "cpu"
    for name, legacy, parallel in (("previous", True, False), ("now", False, parallel_ok)):
        seconds, stats = {}, {}
        for epochs in (1, 2):
            seconds[epochs], stats = time_updates(
                learners,
                batch,
                device,
                parallel=parallel,
                legacy=legacy,
                repeats=2,
                warm_up=False,
                num_epochs=epochs,
            )
        epoch_s = seconds[2] - seconds[1]
        update_s = seconds[1] + (algo.num_epochs - 1) * epoch_s
        out[name] = {
            "epoch_s": epoch_s,
            "update_s": update_s,
            "iteration_s": collect_s + update_s,
            "sgd_steps": {g: int(s["sgd_steps"]) // 2 * algo.num_epochs for g, s in stats.items()},
        }
    out["speedup"] = out["previous"]["iteration_s"] / out["now"]["iteration_s"]
    return out


class previous_code_path:
    """The learner as the previous release ran it: TorchRL's whole ``ClipPPOLoss.forward`` (its
    diagnostics and explained variance included) on minibatches gathered by index every step."""

    def __init__(self, learners, enabled: bool) -> None:
        self.learners, self.enabled = list(learners), enabled

    def __enter__(self):
        if self.enabled:
            for learner in self.learners:
                # TorchRL's forward for every step, whatever parts the step asks for
                learner.loss.part_losses = lambda td, parts=PARTS, loss=learner.loss: loss.reference_forward(
                    td
                )
                learner.loss.log_explained_variance = True
                learner.sgd_step = _gather_by_index(learner.sgd_step)
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            for learner in self.learners:
                del learner.loss.part_losses, learner.sgd_step
                learner.loss.log_explained_variance = False


def _gather_by_index(sgd_step):
    def step(minibatch, parts=PARTS):
        index = torch.arange(minibatch.shape[0], device=minibatch.device)
        return sgd_step(minibatch[index], parts)  # a fancy-index gather, as the previous code made per step

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per SGD-rate measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 1024, 4096], help="SGD minibatches")
    parser.add_argument("--no-iteration", action="store_true", help="skip (2), the ppo_rllib iteration")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/learner.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    sgd = bench_sgd(args.device, args.seconds, args.sizes)
    largest = max(args.sizes)
    limit = max(rates[largest] for rates in sgd.values() if largest in rates)
    results = {"device": args.device, "torch_threads": torch.get_num_threads(), "sgd": sgd, "limit": limit}
    threads = torch.get_num_threads()
    print(f"\nLearner, Adversarial Pursuit map 45, device {args.device}, {threads} torch threads")
    print("SGD samples/s; x bare: to bare PyTorch at the same minibatch;", end=" ")
    print(f"x limit: to the best {largest:,} rate\n")
    print("| path | minibatch | samples/s | x bare | x limit |\n|---|---:|---:|---:|---:|")
    for path, rates in sgd.items():
        for size, value in rates.items():
            ratio = value / sgd["bare"][size]
            print(f"| {path} | {size:,} | {value:,.0f} | {ratio:.2f} | {value / limit:.2f} |")
    if sgd["update_parallel"]:  # not on CUDA
        print("\nSide by side, x one after another (update_parallel(_apart) / update_sequential)\n")
        print("| minibatch | whole groups | actor and critic apart |\n|---:|---:|---:|")
        for size, sequential in sgd["update_sequential"].items():
            whole, apart = (
                sgd["update_parallel"][size] / sequential,
                sgd["update_parallel_apart"][size] / sequential,
            )
            print(f"| {size:,} | {whole:.2f} | {apart:.2f} |")
    if not args.no_iteration:
        rllib = results["ppo_rllib"] = bench_ppo_rllib_iteration(args.device)
        prev, now = rllib["previous"], rllib["now"]
        print(
            f"\nOne ppo_rllib iteration: collect {rllib['collect_s']:.1f} s, GAE {rllib['prepare_s']:.1f} s"
        )
        print("| code | s per epoch | update s (30 epochs) | iteration s |\n|---|---:|---:|---:|")
        for name, r in (("previous", prev), ("now", now)):
            print(f"| {name} | {r['epoch_s']:,.1f} | {r['update_s']:,.0f} | {r['iteration_s']:,.0f} |")
        print(f"speed-up x{rllib['speedup']:.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=str))
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
