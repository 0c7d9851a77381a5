"""``python -m marl_sp.evaluate RUN_OR_SWEEP_DIR ... [--episodes N] [--out DIR] [--gif RUN_DIR]``

Cross-play without learning: every run's policy of one group against every run's policy of the other,
and against fixed references (uniform random play, and whatever scripted players the env's task has),
over the same seeded episodes for every pair. Which two groups meet, what is tabulated and what ranks
them is the env's task's (``marl_sp.envs.tasks``). Writes a matrix of each score (mean and 95% confidence
interval), the first score by group of runs (IQM over runs and probability of improvement, with CIs),
OpenSkill ratings of both groups' policies, a heatmap of the first score, and optionally an episode
rendered to GIF. Reward curves say how a run did against its own opponents; this says which
policy is better against everyone's.

``python -m marl_sp.evaluate candidates RUN_OR_SWEEP_DIR ... [--episodes N] [--worlds W] [--seed S]``
plays every candidate the gate judged in runs that kept them (``selfplay.keep_candidates``) again, against
the policies the gate's evaluation played it against, in seeded episodes disjoint from the gate's, and
writes ``candidates.csv`` in each run dir (``candidates``).

A run whose checkpoint, configuration or policies cannot be read, whatever is wrong in it, is left out with
a warning line naming it and why, and the others are played (an error only when none is left). The output
folder is made, and checked to take files, before any game; every file goes through
``marl_sp.run.atomic_path`` (a temporary renamed over the old name: a file linked there keeps its content).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl._utils import seed_generator
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_sp import evidence
from marl_sp.building import build, check_targets
from marl_sp.envs import MAGENT_ENVS
from marl_sp.envs.tasks import CrossPlay, Task, make_task
from marl_sp.episodes import play
from marl_sp.ppo import make_actor
from marl_sp.run import (
    CANDIDATE_FIELDS,
    RunDir,
    RunDirLocked,
    atomic_path,
    csv_lines,
    inside,
    markdown_text,
    save_figure,
    write_csv,
    write_text,
)
from marl_sp.runs import Run, each_usable, find_runs, usable_runs, writable_output
from marl_sp.selfplay.menagerie import CandidateArchive
from marl_sp.selfplay.rewards import REWARDS, EvaluationReward, RewardContext, reward_node
from marl_sp.stored import check_stored, check_uninterpolated


def load_policies(run_dir: str | Path, env, device: str = "cpu") -> dict:
    """The final actors of a training run (its checkpoint), one per group, for ``env``.

    The model is rebuilt from the stored configuration through ``build``, which allows only this
    project's classes: a checkpoint is data, and nothing it names runs.
    """
    run = RunDir(run_dir)
    saved = run.load_checkpoint(map_location=device)
    check_stored(saved["config"], run.checkpoint)
    model = build(OmegaConf.create(saved["config"])["model"])
    actors = {}
    for group in env.group_map:
        actor = make_actor(env, group, model).to(device)
        actor.load_state_dict(saved["learners"][group]["actor"])
        actors[group] = actor.requires_grad_(False)
    return actors


def cross_play(
    env, rows: dict, columns: dict, *, task: Task, setup: CrossPlay, episodes_per_world: int, seed: int
) -> list[dict]:
    """Every row group policy against every column group policy, each pair over the same seeded episodes.

    A result row names the two policies under ``setup.sides``, and has each score's mean and the half-width
    of its Student-t 95% CI (``<score>_mean``, ``<score>_ci95``: ``evidence.mean_interval``) and the
    ranking score's per-episode values (``per_episode_<score>``).
    """
    row_group, column_group = setup.groups
    row_side, column_side = setup.sides
    ranking = setup.scores[0][0]
    results = []
    for row_name, row_policy in rows.items():
        for column_name, column_policy in columns.items():
            torch.manual_seed(seed)
            env.set_seed(seed)
            records = play(
                env, {row_group: row_policy, column_group: column_policy}, task, episodes_per_world
            )
            result = {row_side: row_name, column_side: column_name, "episodes": len(records)}
            for short, key, _ in setup.scores:
                score = evidence.mean_interval([r[key] for r in records])
                result[f"{short}_mean"], result[f"{short}_ci95"] = score.point, score.high - score.point
            result[f"per_episode_{ranking}"] = [r[setup.scores[0][1]] for r in records]
            results.append(result)
    return results


def ratings(results: list[dict], setup: CrossPlay) -> dict[str, dict[str, tuple[float, float]]]:
    """OpenSkill (Plackett-Luce) ratings of each side's policies from the cross-play episodes.

    Each (opponent, episode) is a match among all the policies of one side that faced that opponent in
    that episode, ranked by the ranking score (higher is better for the row side, lower for the column side).
    """
    from openskill.models import PlackettLuce

    model = PlackettLuce()
    row_side, column_side = setup.sides
    per_episode = f"per_episode_{setup.scores[0][0]}"
    out = {}
    for side, other, sign in ((row_side, column_side, -1.0), (column_side, row_side, 1.0)):
        players = {name: model.rating(name=name) for name in dict.fromkeys(r[side] for r in results)}
        for opponent in dict.fromkeys(r[other] for r in results):
            games = [r for r in results if r[other] == opponent]
            if len(games) < 2:  # a match needs two policies of this side (one run, no references)
                continue
            for episode in range(min(len(r[per_episode]) for r in games)):
                teams = [[players[r[side]]] for r in games]
                scores = [sign * r[per_episode][episode] for r in games]  # rank 1 is best
                ranks = [sorted(scores).index(s) + 1 for s in scores]
                for r, team in zip(games, model.rate(teams, ranks=ranks), strict=True):
                    players[r[side]] = team[0]
        out[side] = {name: (p.mu, p.sigma) for name, p in players.items()}
    return out


#: the columns of crossplay_groups.csv: a group's IQM row leaves versus and the probability empty, a
#: comparison row the IQM
GROUP_FIELDS = ("side", "group", "versus", "runs", "iqm", "probability_of_improvement", "ci_low", "ci_high")


def by_group(results: list[dict], setup: CrossPlay, groups: dict[str, str]) -> list[dict]:
    """Cross-play by group of runs (a scheme, or a scheme and role): each trained policy's mean ranking
    score against every trained opponent, then per group the IQM over its runs with a bootstrap 95% CI,
    and the probability that a run of one group does better than a run of another, with its CI.

    ``groups`` maps a trained policy's name to its run's group; references are left out on both sides,
    so every policy is scored against the same opponents. "Better" is a higher score for the row side and
    a lower one for the column side. A row per (side, group), then a row per (side, group, other group).
    """
    ranking = f"{setup.scores[0][0]}_mean"
    rows = []
    for side, other, sign in ((setup.sides[0], setup.sides[1], 1.0), (setup.sides[1], setup.sides[0], -1.0)):
        scores: dict[str, list[float]] = {}
        for name in dict.fromkeys(r[side] for r in results if r[side] in groups):
            faced = [r[ranking] for r in results if r[side] == name and r[other] in groups]
            scores.setdefault(groups[name], []).append(float(np.mean(faced)))
        for group, values in scores.items():
            est = evidence.iqm(values)
            rows.append(
                dict(
                    side=side, group=group, runs=len(values), iqm=est.point, ci_low=est.low, ci_high=est.high
                )
            )
        for x, y in ((x, y) for x in scores for y in scores if x != y):
            p = evidence.probability_of_improvement(
                [sign * v for v in scores[x]], [sign * v for v in scores[y]]
            )
            rows.append(
                dict(
                    side=side,
                    group=x,
                    versus=y,
                    runs=len(scores[x]),
                    probability_of_improvement=p.point,
                    ci_low=p.low,
                    ci_high=p.high,
                )
            )
    return rows


def _by_group_lines(rows: list[dict], setup: CrossPlay) -> list[str]:
    title = setup.scores[0][2]
    lines = [
        f"## By group: {title.lower()} against every trained opponent",
        "",
        "Per trained policy, its mean over the trained policies of the other side (references left out);",
        "per group, the IQM over its runs [95% stratified-bootstrap CI], and P(X better than Y): the",
        f"probability that a run of X beats a run of Y (more for the {setup.sides[0]}, fewer for the "
        f"{setup.sides[1]}) [95% CI].",
        "",
        "| side | group | runs | IQM [95% CI] |",
        "|---|---|---:|---:|",
    ]
    for r in (r for r in rows if "versus" not in r):
        lines.append(
            f"| {r['side']} | {markdown_text(r['group'])} | {r['runs']} | "
            f"{evidence.Interval(r['iqm'], r['ci_low'], r['ci_high'])} |"
        )
    lines += ["", "| side | X | Y | P(X better than Y) [95% CI] |", "|---|---|---|---:|"]
    for r in (r for r in rows if "versus" in r):
        p = evidence.Interval(r["probability_of_improvement"], r["ci_low"], r["ci_high"])
        lines.append(f"| {r['side']} | {markdown_text(r['group'])} | {markdown_text(r['versus'])} | {p} |")
    return lines + [""]


def write_outputs(
    results: list[dict],
    rated: dict,
    setup: CrossPlay,
    out: Path,
    groups: dict[str, str] | None = None,
    root: Path | None = None,
) -> list[Path]:
    """crossplay.csv, ratings.csv, crossplay.md (names from the runs escaped: ``markdown_text``),
    crossplay_groups.csv and crossplay.png in ``out``; ``root``: the run dir ``out`` lies in, which no
    link may lead them out of (``marl_sp.run.inside``)."""

    def output(name: str) -> Path:
        return inside(root, out / name)

    fields = [k for k in results[0] if not k.startswith("per_episode_")]
    table = csv_lines([fields, *[[r[k] for k in fields] for r in results]])
    write_text(output("crossplay.csv"), table, root)
    ranked = [
        [side, name, mu, sigma, mu - 3 * sigma]
        for side, table in rated.items()
        for name, (mu, sigma) in sorted(table.items(), key=lambda kv: -(kv[1][0] - 3 * kv[1][1]))
    ]
    write_text(
        output("ratings.csv"), csv_lines([["side", "policy", "mu", "sigma", "ordinal"], *ranked]), root
    )
    row_side, column_side = setup.sides
    rows = list(dict.fromkeys(r[row_side] for r in results))
    columns = list(dict.fromkeys(r[column_side] for r in results))
    cell = {(r[row_side], r[column_side]): r for r in results}
    lines = [
        "# Cross-play",
        "",
        f"{results[0]['episodes']} seeded episodes per pair, the same for every pair.",
        "",
    ]
    for short, _, title in setup.scores:
        lines += [f"## {title} (mean ± 95% CI; rows: {row_side}, columns: {column_side})", ""]
        lines += [f"| {row_side} \\ {column_side} | " + " | ".join(map(markdown_text, columns)) + " |"]
        lines += ["|---" * (len(columns) + 1) + "|"]
        for p in rows:
            values = [
                f"{cell[p, q][f'{short}_mean']:.1f} ± {cell[p, q][f'{short}_ci95']:.1f}" for q in columns
            ]
            lines.append(f"| {markdown_text(p)} | " + " | ".join(values) + " |")
        lines.append("")
    grouped = by_group(results, setup, groups or {})
    if grouped:
        lines += _by_group_lines(grouped, setup)
        table = [[r.get(k, "") for k in GROUP_FIELDS] for r in grouped]
        write_text(output("crossplay_groups.csv"), csv_lines([list(GROUP_FIELDS), *table]), root)
    lines += ["## OpenSkill ratings (ordinal = mu - 3 sigma)", ""]
    for side, table in rated.items():
        lines += [f"| {side} | mu | sigma | ordinal |", "|---|---:|---:|---:|"]
        for name, (mu, sigma) in sorted(table.items(), key=lambda kv: -(kv[1][0] - 3 * kv[1][1])):
            lines.append(f"| {markdown_text(name)} | {mu:.2f} | {sigma:.2f} | {mu - 3 * sigma:.2f} |")
        lines.append("")
    write_text(output("crossplay.md"), "\n".join(lines), root)
    heatmap(rows, columns, cell, setup, output("crossplay.png"), root)
    names = ("crossplay.csv", "ratings.csv", "crossplay.md", "crossplay.png")
    return [out / n for n in names] + ([out / "crossplay_groups.csv"] if grouped else [])


def heatmap(
    rows: list[str], columns: list[str], cell: dict, setup: CrossPlay, path: Path, root: Path | None = None
) -> None:
    """The ranking score of every pair. The colour scale spans the trained policies' block: the reference
    players (random play is far weaker than anything trained) sit apart, after a white line, their cells
    clipped to the scale's ends with the exact numbers written in. ``root``: as ``write_outputs``'s."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    is_reference = [set(setup.references.get(g, {})) for g in setup.groups]
    rows = [p for p in rows if p not in is_reference[0]] + [p for p in rows if p in is_reference[0]]
    columns = [q for q in columns if q not in is_reference[1]] + [q for q in columns if q in is_reference[1]]
    trained_rows = sum(p not in is_reference[0] for p in rows)
    trained_columns = sum(q not in is_reference[1] for q in columns)
    short, _, title = setup.scores[0]
    values = np.array([[cell[p, q][f"{short}_mean"] for q in columns] for p in rows])
    block = values[:trained_rows, :trained_columns]
    scale = block if block.size else values
    vmin, vmax = float(scale.min()), float(scale.max())
    if vmin == vmax:
        vmin, vmax = vmin - 1, vmax + 1
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(columns), 1.2 + 0.6 * len(rows)))
    image = ax.imshow(values, cmap="viridis", aspect="auto", vmin=vmin, vmax=vmax)
    ax.set_xticks(range(len(columns)), columns, rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), rows)
    for label in ax.get_xticklabels()[trained_columns:] + ax.get_yticklabels()[trained_rows:]:
        label.set_fontstyle("italic")
    if 0 < trained_rows < len(rows):
        ax.axhline(trained_rows - 0.5, color="w", lw=4)
    if 0 < trained_columns < len(columns):
        ax.axvline(trained_columns - 0.5, color="w", lw=4)
    ax.set_xlabel(f"{setup.sides[1]} policy (references in italics)")
    ax.set_ylabel(f"{setup.sides[0]} policy")
    ax.set_title(f"Cross-play: {title}")
    middle = (vmin + vmax) / 2
    for i in range(len(rows)):
        for j in range(len(columns)):
            value = values[i, j]
            ax.text(j, i, f"{value:,.0f}", ha="center", va="center", color="w" if value < middle else "k")
    fig.colorbar(image, ax=ax, label=f"{short.replace('_', ' ')} (scale: trained policies)")
    fig.tight_layout()
    save_figure(fig, path, root)
    plt.close(fig)


def render_gif(
    env,
    policies: dict,
    path: str | Path,
    steps: int | None = None,
    every: int = 2,
    root: str | Path | None = None,
) -> Path:
    """One episode of world 0 as a GIF (MAgent2's renderer, its off-map attack events filtered out),
    written through ``atomic_path`` (``root``: the run dir it must stay in)."""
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
    with atomic_path(path, root) as tmp:  # GIF named: the temporary's suffix is not .gif
        frames[0].save(tmp, "GIF", save_all=True, append_images=frames[1:], duration=80 * every, loop=0)
    return path


# ---------------------------------------------------------------- the gate's candidates, evaluated again


def world_seeds(seed: int, worlds: int) -> list[int]:
    """The seeds ``env.set_seed(seed)`` gives an env's worlds: ``seed`` for the first, each next one the
    next of TorchRL's chain (``seed_generator``), as ``MAgentEnv`` and TorchRL's ``SerialEnv`` do."""
    seeds = [int(seed)]
    while len(seeds) < worlds:
        seeds.append(seed_generator(seeds[-1]))
    return seeds


def independent_evaluation(
    config: dict, episodes: int | None = None, worlds: int | None = None, seed: int | None = None
) -> EvaluationReward:
    """The evaluation of a run's candidates: the gate's own (``selfplay.reward``, when it is
    ``evaluation``; else that reward's defaults), with ``episodes`` and ``worlds`` where given, played
    from another seed. The gate seeds torch and its worlds from its ``seed`` (``world_seeds``) and plays
    whole episodes from there; by default this one starts at the next seed of the chain after the gate's
    worlds, so its worlds' seeds continue the chain past the gate's. A ``seed`` whose worlds' seeds
    include one of the gate's is refused."""
    node = reward_node((config.get("selfplay") or {}).get("reward"))
    gate = build(OmegaConf.create(node)) if node.get("_target_") == REWARDS["evaluation"] else None
    gate = gate or EvaluationReward()
    worlds = worlds or gate.worlds
    theirs = world_seeds(gate.seed, gate.worlds)
    if seed is None:
        seed = seed_generator(theirs[-1])
    shared = sorted(set(world_seeds(seed, worlds)) & set(theirs))
    if shared:
        raise ValueError(
            f"--seed {seed}: its worlds' seeds {shared} are the gate's (seed {gate.seed}, {gate.worlds} "
            "worlds); the independent evaluation needs episodes of its own (without --seed: the seeds "
            "after the gate's)"
        )
    return EvaluationReward(episodes=episodes or gate.episodes, worlds=worlds, seed=seed)


def gated_candidates(run: Run) -> list[dict]:
    """The candidates the gate judged, in order: the ``admit`` and ``reject`` events of ``menagerie.jsonl``
    after iteration 0 (where the initial policy is admitted, not gated), with the gate's score."""
    return [
        {
            "group": e["group"],
            "id": e["id"],
            "iteration": e["iteration"],
            "event": e["event"],
            "gate_score": math.nan if e.get("reward") is None else float(e["reward"]),
        }
        for e in run.events
        if e["event"] in ("admit", "reject") and e["iteration"] > 0
    ]


def evaluate_candidates(run: Run, evaluation: EvaluationReward) -> list[dict]:
    """``candidates.csv``'s rows for one run that kept its candidates: each candidate's match read back
    (``CandidateArchive``: the candidate and the policies the gate's evaluation played it against,
    shape-checked against the run's model), played by ``evaluation`` (``EvaluationReward.records``)."""
    check_targets(run.config)  # a stored config is data: only this project's classes may be built from it
    env_cfg = dict(run.config["env"], stagger=False, return_state=False, device="cpu")
    check_uninterpolated(env_cfg)  # a stored config is read as written: nothing in it is resolved
    make_env = lambda worlds: build(OmegaConf.create(env_cfg), num_envs=worlds)  # noqa: E731
    env = make_env(1)
    model = build(OmegaConf.create(run.config["model"]))
    actors = {g: make_actor(env, g, model).requires_grad_(False) for g in env.group_map}
    like = TensorDict({g: TensorDict.from_module(a) for g, a in actors.items()})
    task = make_task(env_cfg)
    rows = []
    for candidate in gated_candidates(run):
        group = candidate["group"]
        archive = CandidateArchive(RunDir(run.path).kept_candidates(group), run.path)
        folder = archive.folder(candidate["id"])
        if not folder.is_dir():
            raise FileNotFoundError(
                f"{folder}: candidate {candidate['id']} of {group}, gated at iteration "
                f"{candidate['iteration']}, was not kept (runs keep them with selfplay.keep_candidates=true)"
            )
        match = archive.read(candidate["id"], like)
        for g, actor in actors.items():
            TensorDict.from_module(actor).data.copy_(match[g])
        evaluation.bind(RewardContext(group, policies=actors, make_env=make_env, task=task))
        records = evaluation.records(actors[group])
        hits = [r[f"{group}/hits_per_agent"] for r in records if f"{group}/hits_per_agent" in r]
        rows.append(
            {
                **candidate,
                "reward_per_agent": float(np.mean([r[f"{group}/reward_per_agent"] for r in records])),
                "hits_per_agent": float(np.mean(hits)) if hits else math.nan,
                "episodes": len(records),
                "seed": evaluation.seed,
            }
        )
    return rows


def candidates_main(argv: list[str] | None = None) -> list[Path]:
    """``python -m marl_sp.evaluate candidates ...``: ``candidates.csv`` in every complete self-play run
    given (or found below a sweep dir given) that kept its candidates, written while holding the run dir's
    lock. A run whose ``candidates.csv`` already holds every candidate at these settings is skipped, so a
    command cut short is run again to finish; one whose candidates cannot be read or played is left out,
    named in a warning line, and the others are evaluated."""
    parser = argparse.ArgumentParser(
        prog="python -m marl_sp.evaluate candidates",
        description="Evaluate every candidate the gate judged again, in episodes disjoint from the gate's",
    )
    parser.add_argument("runs", nargs="+", help="run dirs, or sweep dirs to search for runs")
    parser.add_argument(
        "--episodes", type=_positive, default=None, help="per candidate (default: the gate's)"
    )
    parser.add_argument("--worlds", type=_positive, default=None, help="played at once (default: the gate's)")
    parser.add_argument("--seed", type=int, default=None, help="default: the chain's seeds after the gate's")
    args = parser.parse_args(argv)
    runs = [r for r in usable_runs(find_runs(args.runs)) if r.scheme != "none"]
    kept = [r for r in runs if (r.config.get("selfplay") or {}).get("keep_candidates")]
    for run in (r for r in runs if r not in kept):
        print(
            f"warning: {run.path}: selfplay.keep_candidates=false, no candidates kept; left out",
            file=sys.stderr,
        )
    if not kept:
        raise FileNotFoundError(
            f"no complete self-play run in {args.runs} kept its candidates (selfplay.keep_candidates=true)"
        )

    def evaluate_run(run: Run) -> Path | None:
        """The run's ``candidates.csv``, written; None where it is complete already or being written."""
        run_dir = RunDir(run.path)
        try:
            evaluation = independent_evaluation(run.config, args.episodes, args.worlds, args.seed)
        except ValueError as err:  # a --seed of the gate's
            parser.error(str(err))
        planned = [(c["group"], c["id"], evaluation.episodes, evaluation.seed) for c in gated_candidates(run)]
        if [(r["group"], r["id"], r["episodes"], r["seed"]) for r in run.candidates] == planned:
            print(f"complete, skipped: {run_dir.candidates}", file=sys.stderr)
            return None
        start, cpu = time.perf_counter(), time.process_time()
        try:
            with run_dir.writing():  # no training run resumes here meanwhile
                rows = evaluate_candidates(run, evaluation)
                table = [[_cell(r[k]) for k in CANDIDATE_FIELDS] for r in rows]
                write_csv(run_dir.candidates, list(CANDIDATE_FIELDS), table, run.path)
        except RunDirLocked as err:
            print(f"warning: {err}; left out", file=sys.stderr)
            return None
        steps = sum(r["episodes"] for r in rows) * (run.config["env"].get("max_cycles") or 0)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
        print(
            f"{run.name}: {len(rows)} candidates, {steps:,} env steps, {seconds:.0f} s ({cpu:.0f} s CPU)",
            file=sys.stderr,
        )
        print(run_dir.candidates)
        return run_dir.candidates

    # a run whose candidates cannot be read or played is left out, named; the others are evaluated
    done = _playable(each_usable(kept, evaluate_run, "evaluating its candidates again"))
    return [path for _, path in done if path is not None]


def _positive(text: str) -> int:
    """An argparse type: an integer >= 1."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= 1")
    return int(text)


def _cell(value):
    """A CSV cell: NaN empty, as metrics.csv writes it."""
    return "" if isinstance(value, float) and math.isnan(value) else value


def _check_buildable(run: Run) -> None:
    """A stored config is data: only this project's classes may be built from it, and its env is read as
    written (no interpolation in it is resolved)."""
    check_targets(run.config)
    check_uninterpolated(run.config["env"])


def _playable(checked: tuple[list[tuple[Run, Any]], list[tuple[Run, Exception]]]) -> list[tuple[Run, Any]]:
    """What ``each_usable`` kept (it named each run left out in a warning line); with nothing kept, the
    first run's error: all there is to say when a single run is given."""
    kept, failed = checked
    if not kept:
        raise failed[0][1]
    return kept


def main(argv: list[str] | None = None) -> list[Path]:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["candidates"]:
        return candidates_main(argv[1:])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run dirs, or sweep dirs to search for runs")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per world per pair")
    parser.add_argument("--worlds", type=int, default=4, help="worlds played at once")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--out", type=Path, default=None, help="default: <first dir>/evaluation")
    parser.add_argument("--no-references", action="store_true", help="leave out the reference policies")
    parser.add_argument(
        "--gif",
        default=None,
        help="also render an episode of this run (or 'reference': the references) to GIF",
    )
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
    if not runs:
        raise FileNotFoundError(f"no run with a checkpoint to play in {args.runs} (see the warnings above)")
    runs.sort(key=lambda r: r.name)
    out = args.out or Path(args.runs[0]) / "evaluation"
    # before the games, not after: in a run dir given no link planted there is followed out, and a folder
    # that cannot be written stops it at once
    root = writable_output(out, args.runs)
    checked = each_usable(runs, _check_buildable, "checking what its stored config builds")
    runs = [run for run, _ in _playable(checked)]
    env_cfg = dict(runs[0].config["env"])
    # what may differ among runs of one env: the worlds, and the global state only some models read
    same = lambda env: dict(env, seed=None, device=None, num_envs=None, return_state=None)  # noqa: E731
    mismatched = [r.name for r in runs if same(r.config["env"]) != same(env_cfg)]
    if mismatched:
        raise ValueError(f"runs {mismatched} were trained on another env config than {runs[0].name}")
    # A MAgent2 env plays on the native backend whatever the runs trained on: the same env step for step
    # (tests/test_envs.py), much faster, and scripted references and the GIF read its engine.
    backend = "magent" if env_cfg["name"] in MAGENT_ENVS else env_cfg.get("backend")
    # whole, seeded episodes from a common start: the worlds in lockstep
    env_cfg.update(
        num_envs=args.worlds, seed=args.seed, return_state=False, device="cpu", backend=backend, stagger=False
    )
    env = build(OmegaConf.create(env_cfg))
    task = make_task(env_cfg)
    setup = task.crossplay(env)
    if setup is None:
        raise ValueError(
            f"cross-play needs two groups that meet; env {env_cfg['name']!r} has {list(env.group_map)}"
        )
    loaded = _playable(each_usable(runs, lambda run: load_policies(run.path, env), "loading its policies"))
    policies = {run.name: actors for run, actors in loaded}
    groups = {run.name: run.group for run, _ in loaded}
    if args.gif:  # before the games, as the runs' policies
        chosen = (
            {g: next(iter(setup.references[g].values())) for g in setup.groups}
            if args.gif == "reference"
            else load_policies(args.gif, env)
        )
    sides = {g: {label: p[g] for label, p in policies.items()} for g in setup.groups}
    if not args.no_references:
        for g in setup.groups:
            sides[g].update(setup.references.get(g, {}))
    rows, columns = (sides[g] for g in setup.groups)
    results = cross_play(
        env, rows, columns, task=task, setup=setup, episodes_per_world=args.episodes, seed=args.seed
    )
    written = write_outputs(results, ratings(results, setup), setup, out, groups, root)
    if args.gif:
        written.append(render_gif(env, chosen, inside(root, out / "episode.gif"), root=root))
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
