"""``python -m marl_sp.evaluate RUN_OR_SWEEP_DIR ... [--episodes N] [--out DIR] [--gif RUN_DIR]``

Cross-play without learning: every run's predators against every run's prey, and against fixed
references (uniform random play, and a scripted greedy predator that tags whatever prey is in reach),
over the same seeded episodes for every pair. Writes a matrix of hits per episode and of the predators'
team return (mean and 95% confidence interval), OpenSkill ratings of the predator and prey policies, a
heatmap, and optionally an episode rendered to GIF. Reward curves say how a run did against its own
opponents; this says which policy is better against everyone's.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_sp.config import build, check_targets
from marl_sp.envs.stats import EpisodeStats
from marl_sp.ppo import make_actor
from marl_sp.run import RunDir, find_runs, load_checkpoint, usable_runs
from marl_sp.scripted import GreedyPredator, UniformRandomPolicy


@torch.no_grad()
def play(
    env, policies: dict, name: str, episodes_per_world: int = 1, tag_penalty: float = -0.2
) -> list[dict]:
    """Episode records of ``policies`` (group -> module writing ``(group, "action")``) in ``env``.

    Actions are sampled from the policies (``ExplorationType.RANDOM``), as in training. Each world
    plays ``episodes_per_world`` whole episodes from a fresh reset.
    """
    missing = [g for g in env.group_map if g not in policies]
    if missing:
        raise ValueError(f"no policy for group(s) {missing}; groups: {list(env.group_map)}")
    policy = TensorDictSequential(*[policies[g] for g in env.group_map])
    stats = EpisodeStats.for_env(env, name, tag_penalty)
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(env.max_cycles * episodes_per_world, policy, break_when_any_done=False)
    return stats.update(rollout)


def load_policies(run_dir: str | Path, env, device: str = "cpu") -> dict:
    """The final actors of a training run (its checkpoint), one per group, for ``env``.

    The model is rebuilt from the stored configuration through ``build``, which allows only this
    project's classes: a checkpoint is data, and nothing it names runs.
    """
    saved = load_checkpoint(RunDir(run_dir).checkpoint, map_location=device)
    check_targets(saved["config"])
    model = build(OmegaConf.create(saved["config"])["model"])
    actors = {}
    for group in env.group_map:
        actor = make_actor(env, group, model).to(device)
        actor.load_state_dict(saved["learners"][group]["actor"])
        actors[group] = actor.requires_grad_(False)
    return actors


def mean_ci(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its normal 95% confidence interval."""
    x = np.asarray(values, dtype=float)
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else math.nan
    return float(x.mean()), float(half)


def cross_play(
    env, predators: dict, prey: dict, *, episodes_per_world: int, seed: int, name: str
) -> list[dict]:
    """Every predator policy against every prey policy, each pair over the same seeded episodes."""
    rows = []
    for pred_name, pred in predators.items():
        for prey_name, pr in prey.items():
            torch.manual_seed(seed)
            env.set_seed(seed)
            records = play(env, {"predator": pred, "prey": pr}, name, episodes_per_world)
            hits, hits_ci = mean_ci([r["predator/hits"] for r in records])
            team, team_ci = mean_ci([r["predator/team_return"] for r in records])
            rate, _ = mean_ci([r["predator/hit_rate"] for r in records])
            rows.append(
                {
                    "predators": pred_name,
                    "prey": prey_name,
                    "episodes": len(records),
                    "hits_mean": hits,
                    "hits_ci95": hits_ci,
                    "team_return_mean": team,
                    "team_return_ci95": team_ci,
                    "hit_rate_mean": rate,
                    "per_episode_hits": [r["predator/hits"] for r in records],
                }
            )
    return rows


def ratings(rows: list[dict]) -> dict[str, dict[str, tuple[float, float]]]:
    """OpenSkill (Plackett-Luce) ratings of predator and of prey policies from the cross-play episodes.

    Each (opponent, episode) is a match among all the policies of one side that faced that opponent in
    that episode, ranked by hits (more is better for predators, fewer for prey).
    """
    from openskill.models import PlackettLuce

    model = PlackettLuce()
    out = {}
    for side, other, sign in (("predators", "prey", -1.0), ("prey", "predators", 1.0)):
        players = {name: model.rating(name=name) for name in dict.fromkeys(r[side] for r in rows)}
        for opponent in dict.fromkeys(r[other] for r in rows):
            games = [r for r in rows if r[other] == opponent]
            if len(games) < 2:  # a match needs two policies of this side (one run, no references)
                continue
            for episode in range(min(len(r["per_episode_hits"]) for r in games)):
                teams = [[players[r[side]]] for r in games]
                scores = [sign * r["per_episode_hits"][episode] for r in games]  # rank 1 is best
                ranks = [sorted(scores).index(s) + 1 for s in scores]
                for r, team in zip(games, model.rate(teams, ranks=ranks), strict=True):
                    players[r[side]] = team[0]
        out[side] = {name: (p.mu, p.sigma) for name, p in players.items()}
    return out


def write_outputs(rows: list[dict], rated: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    fields = [k for k in rows[0] if k != "per_episode_hits"]
    with (out / "crossplay.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows({k: r[k] for k in fields} for r in rows)
    with (out / "ratings.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["side", "policy", "mu", "sigma", "ordinal"])
        for side, table in rated.items():
            for name, (mu, sigma) in sorted(table.items(), key=lambda kv: -(kv[1][0] - 3 * kv[1][1])):
                writer.writerow([side, name, mu, sigma, mu - 3 * sigma])
    predators = list(dict.fromkeys(r["predators"] for r in rows))
    prey = list(dict.fromkeys(r["prey"] for r in rows))
    cell = {(r["predators"], r["prey"]): r for r in rows}
    lines = [
        "# Cross-play",
        "",
        f"{rows[0]['episodes']} seeded episodes per pair, the same for every pair.",
        "",
    ]
    for metric, title in (
        ("hits", "Hits per episode"),
        ("team_return", "Predators' team return per episode"),
    ):
        lines += [f"## {title} (mean ± 95% CI; rows: predators, columns: prey)", ""]
        lines += ["| predators \\ prey | " + " | ".join(prey) + " |", "|---" * (len(prey) + 1) + "|"]
        for p in predators:
            values = [
                f"{cell[p, q][f'{metric}_mean']:.1f} ± {cell[p, q][f'{metric}_ci95']:.1f}" for q in prey
            ]
            lines.append(f"| {p} | " + " | ".join(values) + " |")
        lines.append("")
    lines += ["## OpenSkill ratings (ordinal = mu - 3 sigma)", ""]
    for side, table in rated.items():
        lines += [f"| {side} | mu | sigma | ordinal |", "|---|---:|---:|---:|"]
        for name, (mu, sigma) in sorted(table.items(), key=lambda kv: -(kv[1][0] - 3 * kv[1][1])):
            lines.append(f"| {name} | {mu:.2f} | {sigma:.2f} | {mu - 3 * sigma:.2f} |")
        lines.append("")
    (out / "crossplay.md").write_text("\n".join(lines))
    heatmap(predators, prey, cell, out / "crossplay.png")
    return [out / n for n in ("crossplay.csv", "ratings.csv", "crossplay.md", "crossplay.png")]


def heatmap(predators: list[str], prey: list[str], cell: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = np.array([[cell[p, q]["hits_mean"] for q in prey] for p in predators])
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(prey), 1.2 + 0.6 * len(predators)))
    image = ax.imshow(values, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(prey)), prey, rotation=30, ha="right")
    ax.set_yticks(range(len(predators)), predators)
    ax.set_xlabel("prey policy")
    ax.set_ylabel("predator policy")
    ax.set_title("Cross-play: predators' hits per episode")
    for i in range(len(predators)):
        for j in range(len(prey)):
            ax.text(
                j,
                i,
                f"{values[i, j]:.0f}",
                ha="center",
                va="center",
                color="w" if values[i, j] < values.max() / 2 else "k",
            )
    fig.colorbar(image, ax=ax, label="hits per episode")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def render_gif(env, policies: dict, path: str | Path, steps: int | None = None, every: int = 2) -> Path:
    """One episode of world 0 as a GIF (MAgent2's renderer, its off-map attack events filtered out)."""
    from PIL import Image

    world = env.worlds[0]
    scale = max(1, round(400 / (8 * world.map_size)))  # small maps drawn larger
    world.render_mode = "rgb_array"
    engine, size = world.env, world.map_size
    render_info = engine._get_render_info

    def on_map_events(x_range, y_range):
        # MAgent2 reports some attack events far outside the map; drawing them takes seconds a frame.
        agents, events = render_info(x_range, y_range)
        keep = (events[:, 1] >= 0) & (events[:, 1] < size) & (events[:, 2] >= 0) & (events[:, 2] < size)
        return agents, events[keep]

    engine._get_render_info = on_map_events
    policy = TensorDictSequential(*[policies[g] for g in env.group_map])
    frames = []
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for t in range(steps or env.max_cycles):
            if t % every == 0:
                if world._renderer is not None:  # draw this step's state, not an animation towards it
                    world._renderer.animation_progress = 10**9
                frame = Image.fromarray(world.render())
                frames.append(frame.resize((frame.width * scale, frame.height * scale), Image.NEAREST))
            td = policy(td)
            _, td = env.step_and_maybe_reset(td)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=80 * every, loop=0)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run dirs, or sweep dirs to search for runs")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per world per pair")
    parser.add_argument("--worlds", type=int, default=4, help="worlds played at once")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--out", type=Path, default=None, help="default: <first dir>/evaluation")
    parser.add_argument("--no-references", action="store_true", help="leave out random and greedy play")
    parser.add_argument("--gif", default=None, help="also render an episode of this run (or 'greedy') to GIF")
    parser.add_argument(
        "--include-incomplete", action="store_true", help="also play runs that stopped before their budget"
    )
    args = parser.parse_args(argv)

    runs = []
    for run in usable_runs(find_runs(args.runs), args.include_incomplete):
        if RunDir(run.path).checkpoint.is_file():
            runs.append(run)
        else:
            print(f"warning: {run.path}: no checkpoint to play; left out", file=sys.stderr)
    runs.sort(key=lambda r: r.name)
    for run in runs:  # a stored config is data: only this project's classes may be built from it
        check_targets(run.config)
    env_cfg = dict(runs[0].config["env"])
    same = lambda env: dict(env, seed=None, device=None, num_envs=None)  # noqa: E731  (what may differ)
    mismatched = [r.name for r in runs if same(r.config["env"]) != same(env_cfg)]
    if mismatched:
        raise ValueError(f"runs {mismatched} were trained on another env config than {runs[0].name}")
    if env_cfg["name"] != "adversarial_pursuit":
        raise ValueError(
            f"cross-play is for adversarial_pursuit (predators vs prey), got env {env_cfg['name']!r}"
        )
    # The native backend whatever the runs trained on: the same env step for step (tests/test_envs.py),
    # much faster, and the greedy reference and the GIF read its engine.
    env_cfg.update(num_envs=args.worlds, seed=args.seed, return_state=False, device="cpu", backend="magent")
    env = build(OmegaConf.create(env_cfg))
    policies = {run.name: load_policies(run.path, env) for run in runs}
    predators = {label: p["predator"] for label, p in policies.items()}
    prey = {label: p["prey"] for label, p in policies.items()}
    if not args.no_references:
        predators["greedy (scripted)"] = GreedyPredator.for_env(env)
        predators["random"] = UniformRandomPolicy.for_env(env, "predator")
        prey["random"] = UniformRandomPolicy.for_env(env, "prey")
    rows = cross_play(
        env, predators, prey, episodes_per_world=args.episodes, seed=args.seed, name=env_cfg["name"]
    )
    out = args.out or Path(args.runs[0]) / "evaluation"
    written = write_outputs(rows, ratings(rows), out)
    if args.gif:
        chosen = (
            {"predator": predators["greedy (scripted)"], "prey": prey["random"]}
            if args.gif == "greedy"
            else load_policies(args.gif, env)
        )
        written.append(render_gif(env, chosen, out / "episode.gif"))
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
