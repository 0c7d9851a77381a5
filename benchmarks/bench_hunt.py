"""Time to hunt: how soon the predators of map 45 reach 1,000 hits per episode, and how many they land
within a fixed wall-clock budget. The figure of merit for ``ppo_fast``'s knobs.

    python benchmarks/bench_hunt.py                       # today's default, seed 0 (what make bench runs)
    python benchmarks/bench_hunt.py --study --seeds 0 1   # the knob study of docs/speed.md
    python benchmarks/bench_hunt.py --config width128=model.hidden=[128,128] --seeds 0

Each run trains with ``selfplay=none`` for ``--env-steps`` env steps. The hits per episode are the mean
over the episodes that ended in the last ``--window`` iterations (``<group>/hits_iter`` weighted by
``episodes_this_iteration``), so a lucky episode does not count as hunting. Seconds are the run's own
collect + update time (``wall_s``): compare configs measured on one machine under the same load.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import tempfile
from pathlib import Path

from common import config  # benchmarks/common.py

from marl_sp.envs.tasks import ENDED, HITS
from marl_sp.train import BudgetMet, train

#: The knobs of ppo_fast compared in docs/speed.md, each as the overrides that change it.
STUDY = {
    "default": [],
    "width 128": ["model.hidden=[128,128]"],
    "epochs 2": ["algo.num_epochs=2"],
    "minibatch 4096": ["algo.minibatch_size=4096"],  # the default before this study chose 2,048
    "lr 3e-4": ["algo.lr=3e-4"],
    "cnn": ["model=cnn"],
}


def hunt_curve(rows: list[dict], group: str = "predator", window: int = 4) -> list[tuple[int, float, float]]:
    """``(env_steps, wall_s, hits per episode)`` per iteration, hits over the last ``window`` iterations."""
    curve = []
    for i, row in enumerate(rows):
        recent = rows[max(0, i - window + 1) : i + 1]
        weights = [float(r.get(ENDED) or 0) for r in recent]
        values = [r.get(f"{group}/{HITS}_iter") or "" for r in recent]
        pairs = [
            (float(v), w) for v, w in zip(values, weights, strict=True) if v not in ("", "nan") and w > 0
        ]
        if pairs:
            hits = sum(v * w for v, w in pairs) / sum(w for _, w in pairs)
            curve.append((int(float(row["env_steps"])), float(row["wall_s"]), hits))
    return curve


def time_to_hunt(curve, target: float, wall_budget: float) -> dict:
    reached = next(((steps, wall) for steps, wall, hits in curve if hits >= target), (None, None))
    within = [hits for _, wall, hits in curve if wall <= wall_budget]
    return {
        "env_steps_to_target": reached[0],
        "seconds_to_target": reached[1],
        "hits_within_budget": within[-1] if within else None,
        "final_hits": curve[-1][2] if curve else None,
        "env_steps": curve[-1][0] if curve else 0,
        "seconds": curve[-1][1] if curve else 0.0,
    }


def run(
    overrides: list[str], seed: int, env_steps: int, window: int, target: float, budget: float, keep=None
):
    """One training run's time to hunt; in ``keep`` (a run dir) it resumes a killed run and reuses a
    complete one."""
    cfg = config(
        *overrides, f"seed={seed}", f"total_env_steps={env_steps}", "progress=false", "checkpoint_every=5"
    )
    with tempfile.TemporaryDirectory() as scratch:
        run_dir = Path(keep or scratch)
        try:
            train(cfg, run_dir)
        except BudgetMet:  # done before: its metrics are all there
            pass
        with (run_dir / "metrics.csv").open() as f:
            rows = list(csv.DictReader(f))
    curve = hunt_curve(rows, window=window)
    return {**time_to_hunt(curve, target, budget), "curve": curve}


def summarise(name: str, runs: list[dict]) -> dict:
    def spread(key):
        values = [r[key] for r in runs if r[key] is not None]
        if not values:
            return None, None
        return statistics.mean(values), (statistics.stdev(values) if len(values) > 1 else None)

    out = {
        "config": name,
        "seeds": len(runs),
        "reached": sum(r["env_steps_to_target"] is not None for r in runs),
    }
    for key in ("env_steps_to_target", "seconds_to_target", "hits_within_budget", "final_hits"):
        out[key], out[f"{key}_std"] = spread(key)
    out["env_steps_per_s"] = statistics.mean(r["env_steps"] / r["seconds"] for r in runs)
    return out


def cell(value, std, fmt: str) -> str:
    if value is None:
        return "not reached"
    return f"{value:{fmt}}" + (f" ± {std:{fmt}}" if std is not None else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--study", action="store_true", help="every config of STUDY")
    parser.add_argument("--only", nargs="+", default=None, help="with --study: these configs of it")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads per run (1: updates in turn)"
    )
    parser.add_argument("--config", action="append", default=[], help="NAME=OVERRIDE[,OVERRIDE...]")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--env-steps", type=int, default=40000)
    parser.add_argument("--target", type=float, default=1000.0, help="hits per episode")
    parser.add_argument("--wall-budget", type=float, default=120.0, help="seconds of collect + update")
    parser.add_argument("--window", type=int, default=4, help="iterations the hits are averaged over")
    parser.add_argument("--runs-dir", type=Path, default=None, help="keep the runs here (resumable)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/hunt.json"))
    args = parser.parse_args()
    configs = {k: v for k, v in STUDY.items() if args.only is None or k in args.only} if args.study else {}
    for spec in args.config:
        name, _, overrides = spec.partition("=")
        configs[name] = [o for o in overrides.split(",") if o]
    configs = configs or {"default": []}
    results = []
    common = [f"device={args.device}"]
    if args.threads:  # e.g. two runs side by side, one core each: their updates in turn
        common += [f"torch_threads={args.threads}", "parallel_updates=false"]
    for name, overrides in configs.items():
        keep = args.runs_dir / name.replace(" ", "_") if args.runs_dir else None
        runs = [
            run(
                [*common, *overrides],
                s,
                args.env_steps,
                args.window,
                args.target,
                args.wall_budget,
                keep and keep / f"s{s}",
            )
            for s in args.seeds
        ]
        results.append({**summarise(name, runs), "overrides": overrides, "runs": runs})
        print(f"{name}: {json.dumps({k: v for k, v in results[-1].items() if k != 'runs'})}", flush=True)
    print(f"\nTime to {args.target:,.0f} hits per episode, map 45, seeds {args.seeds} (mean ± sample std)\n")
    print(
        f"| config | reached | env steps to {args.target:,.0f} | seconds to {args.target:,.0f} | "
        f"hits within {args.wall_budget:.0f} s | hits at {args.env_steps:,} | env steps/s |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(
            f"| {r['config']} | {r['reached']}/{r['seeds']} "
            f"| {cell(r['env_steps_to_target'], r['env_steps_to_target_std'], ',.0f')} "
            f"| {cell(r['seconds_to_target'], r['seconds_to_target_std'], ',.0f')} "
            f"| {cell(r['hits_within_budget'], r['hits_within_budget_std'], ',.0f')} "
            f"| {cell(r['final_hits'], r['final_hits_std'], ',.0f')} | {r['env_steps_per_s']:,.0f} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
