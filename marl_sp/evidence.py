"""The report's statistics, as Agarwal et al. 2021 ("Deep RL at the edge of the statistical precipice")
recommend, through their ``rliable`` package: per group the interquartile mean (IQM) over seeds with a
stratified-bootstrap 95% CI, the probability of improvement of one group over another with its CI, and
performance profiles; the rank correlation of the gate's scores with an independent evaluation
(``rank_correlation``); and the rules that turn them into a verdict on each of the paper's claims.

Every bootstrap is seeded (``seed``) and its number of resamples is a parameter (``reps``). rliable draws
its resamples from NumPy's global generator (its ``random_state`` seeds only arch's, which it does not
use), so each call here seeds that generator and restores its state afterwards.

Per-run scalars (``run_scalars``) read a run's per-iteration values (``Curve``: the mean of the episodes
that ended in each iteration, weighted by their number), never a long moving mean: a statistic whose
window spans a large part of a run measures the window, not the policy. With w = ``window(n)`` iterations
(at most ``WINDOW`` = 5% of the run's n iterations) and m the curve smoothed by a centred, episode-weighted
mean over w iterations:

- ``final``: the mean over the last ``FINAL`` = 10% of the run's episodes;
- ``auc``: the mean over all its episodes, i.e. the area under its per-episode curve over its length;
- ``best``: the highest m, reached at ``peak_steps`` env steps;
- ``retained`` = (end − first) / (best − first), with first and end the means over the first and the last
  w iterations: the fraction of its gain the run kept at its end (1 if it ends at its best; when it
  never rose above its start, 1 if it ends there and 0 otherwise);
- ``stability`` = −max_t(max_{u≤t} m_u − m_t), minus the largest fall below its running best (0 for a
  curve that never falls; higher is more stable); ``max_drop`` is that fall;
- ``collapsed``: 1 if the run ended having kept less than ``COLLAPSE_RETAINED`` = 2/3 of its gain, by
  more than ``COLLAPSE_SIZE`` = a tenth of its best's size (noise on a flat curve is no collapse), else 0.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from rliable import library as rly
from rliable import metrics as rlm

#: Bootstrap resamples unless told otherwise (rliable's examples use 2,000 for intervals and profiles).
REPS = 2000
SEED = 0
CONFIDENCE = 0.95
#: The smoothing window of the per-run statistics, as a fraction of a run's iterations.
WINDOW = 0.05
#: ``final`` is the mean over this last fraction of a run's episodes.
FINAL = 0.10
#: A run that ends having kept less than this share of its gain collapsed (2/3, not 1/2: hits that halve
#: over a run's last fifth average, over its last 5%, about half its gain, and 1/2 would miss them) ...
COLLAPSE_RETAINED = 2 / 3
#: ... if what it lost is also more than this fraction of its best's size.
COLLAPSE_SIZE = 0.1
#: Fewer seeds than this per group and a claim can't be told: a percentile bootstrap of so few runs gives
#: intervals far too narrow (two groups whose runs do not overlap get P = 1 with CI [1, 1] whatever n).
MIN_SEEDS = 5

SUPPORTED, CONTRADICTED, CANT_TELL = "supported", "contradicted", "can't tell at this budget"
VERDICTS = (SUPPORTED, CONTRADICTED, CANT_TELL)
#: The per-run scalars the comparisons and the claims read (``run_scalars`` has these and more).
SCALARS = ("final", "auc", "retained", "peak_steps", "stability")
RUN_STATISTICS = (*SCALARS, "best", "max_drop", "collapsed")


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """NumPy's global generator seeded for the block (rliable draws from it), its state restored after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


@dataclass(frozen=True)
class Interval:
    """A point estimate and its bootstrap CI."""

    point: float
    low: float
    high: float

    @property
    def degenerate(self) -> bool:
        """Every resample gave the same value: with a handful of runs a side, what groups that do not
        overlap give, not certainty."""
        return self.low == self.high

    def __str__(self) -> str:
        if math.isnan(self.point):
            return "–"
        shown = f"{_fmt(self.point)} [{_fmt(self.low)}, {_fmt(self.high)}]"
        return shown + (" (degenerate)" if self.degenerate else "")


def _fmt(x: float) -> str:
    decimals = 0 if abs(x) >= 1000 else 1 if abs(x) >= 100 else 2 if abs(x) >= 1 else 3
    return f"{x:,.{decimals}f}"


NAN_INTERVAL = Interval(math.nan, math.nan, math.nan)


def _column(scores: Any) -> np.ndarray:
    """Scores as rliable wants them, (runs, tasks): one task here."""
    x = np.asarray(scores, dtype=float).reshape(-1)
    return x[~np.isnan(x)].reshape(-1, 1)


def iqm(scores: Any, reps: int = REPS, seed: int = SEED) -> Interval:
    """The IQM over runs with its stratified-bootstrap CI (percentile method); NaN without scores."""
    x = _column(scores)
    if not x.size:
        return NAN_INTERVAL
    return _iqm(tuple(x[:, 0].tolist()), reps, seed)


# The bootstraps are seeded, so the same scores always give the same interval: a report asks for many
# twice (a table and its figure), and each costs thousands of resamples.
@functools.lru_cache(maxsize=4096)
def _iqm(scores: tuple[float, ...], reps: int, seed: int) -> Interval:
    x = np.array(scores).reshape(-1, 1)
    with seeded(seed):
        point, ci = rly.get_interval_estimates(
            {"x": x},
            lambda s: np.array([rlm.aggregate_iqm(s)]),
            reps=reps,
            confidence_interval_size=CONFIDENCE,
        )
    return Interval(float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0]))


def probability_of_improvement(x: Any, y: Any, reps: int = REPS, seed: int = SEED) -> Interval:
    """P(X > Y) + P(X = Y) / 2 for a run X of one group and a run Y of the other (the Mann-Whitney
    statistic), with its CI from resampling each group's runs independently; NaN if a group has none.

    The pair is resampled in one canonical order, so P(Y > X) is exactly ``flipped(P(X > Y))``, CI
    included, and a report quotes one interval for a comparison whichever way round it asks."""
    a, b = _column(x), _column(y)
    if not a.size or not b.size:
        return NAN_INTERVAL
    if _canonical(b) < _canonical(a):
        return flipped(probability_of_improvement(y, x, reps, seed))
    return _probability_of_improvement(tuple(a[:, 0].tolist()), tuple(b[:, 0].tolist()), reps, seed)


@functools.lru_cache(maxsize=4096)
def _probability_of_improvement(x: tuple[float, ...], y: tuple[float, ...], reps: int, seed: int) -> Interval:
    a, b = np.array(x).reshape(-1, 1), np.array(y).reshape(-1, 1)
    with seeded(seed):
        point, ci = rly.get_interval_estimates(
            {"p": [a, b]},
            lambda s, t: np.array([_poi(s, t)]),
            reps=reps,
            confidence_interval_size=CONFIDENCE,
        )
    return Interval(float(point["p"][0]), float(ci["p"][0, 0]), float(ci["p"][1, 0]))


def _canonical(scores: np.ndarray) -> tuple[int, list[float]]:
    """A total order on score columns (runs, then values), to resample a pair the same way round."""
    return scores.shape[0], scores[:, 0].tolist()


def _poi(x: np.ndarray, y: np.ndarray) -> float:
    """``rliable.metrics.probability_of_improvement`` for one task, without a scipy call per resample:
    the Mann-Whitney U over n m, i.e. the share of pairs (x, y) with x > y, ties counting half."""
    diff = x[:, 0][:, None] - y[:, 0][None, :]
    return float(np.mean(diff > 0) + 0.5 * np.mean(diff == 0))


def flipped(p: Interval) -> Interval:
    """P(Y > X) from P(X > Y): 1 − p on every resample, so the CI flips too."""
    return Interval(1 - p.point, 1 - p.high, 1 - p.low)


def performance_profile(
    scores: dict[str, Any], taus: np.ndarray, reps: int = REPS, seed: int = SEED
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per group, the fraction of its runs scoring above each tau, and its CI (2 x len(taus))."""
    data = {k: _column(v) for k, v in scores.items() if _column(v).size}
    with seeded(seed):
        return rly.create_performance_profile(data, taus, reps=reps, confidence_interval_size=CONFIDENCE)


# ---------------------------------------------------------------- per-run scalars


@dataclass(frozen=True)
class Curve:
    """A run's per-iteration values of one metric: at ``steps`` (env steps at each iteration's end) the
    mean ``values`` of the ``episodes`` that ended in the iteration. Iterations in which no episode ended
    hold no value and are not in it."""

    steps: np.ndarray
    values: np.ndarray
    episodes: np.ndarray

    @classmethod
    def of(cls, steps: Any, values: Any, episodes: Any = None) -> Curve:
        """A curve from logged columns: rows with a missing (NaN or infinite) step, value or number of
        episodes, or no episode, are left out; without an episodes column every row weighs one."""
        steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
        episodes = np.ones_like(values) if episodes is None else np.asarray(episodes, dtype=float)
        keep = np.isfinite(steps) & np.isfinite(values) & np.isfinite(episodes) & (episodes > 0)
        return cls(steps[keep], values[keep], episodes[keep])

    def __len__(self) -> int:
        return len(self.values)


def window(iterations: int) -> int:
    """The smoothing window, in iterations: ``WINDOW`` of them, at least one."""
    return max(1, int(WINDOW * iterations))


def _weighted_means(curve: Curve, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The episode-weighted mean of the values of iterations [low, high) for each pair of bounds."""
    sums = np.concatenate([[0.0], np.cumsum(curve.values * curve.episodes)])
    counts = np.concatenate([[0.0], np.cumsum(curve.episodes)])
    return (sums[high] - sums[low]) / (counts[high] - counts[low])


def smoothed(curve: Curve) -> np.ndarray:
    """The curve's centred, episode-weighted mean over ``window`` iterations (fewer at its two ends)."""
    n, w = len(curve), window(len(curve))
    before = (w - 1) // 2
    at = np.arange(n)
    return _weighted_means(curve, np.maximum(at - before, 0), np.minimum(at - before + w, n))


def final(curve: Curve) -> float:
    """The mean over the last ``FINAL`` of the curve's episodes (an iteration counted in part where the
    share ends inside it)."""
    share = FINAL * curve.episodes.sum()
    later = np.concatenate([np.cumsum(curve.episodes[::-1])[:-1][::-1], [0.0]])  # episodes after each
    weights = np.clip(share - later, 0.0, curve.episodes)
    return float(np.sum(weights * curve.values) / np.sum(weights))


def steps_to(curve: Curve, threshold: float) -> float:
    """The first env steps at which the smoothed curve reaches ``threshold``; NaN if it never does."""
    hit = np.nonzero(smoothed(curve) >= threshold)[0]
    return float(curve.steps[hit[0]]) if hit.size else math.nan


def run_scalars(curve: Curve) -> dict[str, float]:
    """The per-run statistics of the module docstring (``RUN_STATISTICS``), NaN for an empty curve."""
    n = len(curve)
    if not n:
        return dict.fromkeys(RUN_STATISTICS, math.nan)
    m, w = smoothed(curve), window(n)
    first, end = _weighted_means(curve, np.array([0, n - w]), np.array([w, n]))
    best = float(m.max())
    if best > first:
        retained = float((end - first) / (best - first))
    else:
        retained = 1.0 if end == first else 0.0
    drop = float(np.max(np.maximum.accumulate(m) - m))
    collapsed = retained < COLLAPSE_RETAINED and best - end > COLLAPSE_SIZE * abs(best)
    return {
        "final": final(curve),
        "auc": float(np.sum(curve.values * curve.episodes) / curve.episodes.sum()),
        "retained": retained,
        "peak_steps": float(curve.steps[int(np.argmax(m))]),
        "stability": -drop,
        "best": best,
        "max_drop": drop,
        "collapsed": float(collapsed),
    }


def neighbour_improvements(
    by_size: dict[int, list[float]], reps: int = REPS, seed: int = SEED
) -> list[tuple[int, int, Interval]]:
    """For each pair of neighbouring sizes (a < b, in size order), P(a run at b beats one at a) with its
    CI (``probability_of_improvement``): whether growing the menagerie from a to b helps."""
    sizes = sorted(by_size)
    return [
        (a, b, probability_of_improvement(by_size[b], by_size[a], reps, seed))
        for a, b in zip(sizes, sizes[1:], strict=False)
    ]


def sampled_age(events: list[dict[str, Any]]) -> float:
    """The mean age, in iterations, of the members a run's sampler drew: over its ``sample`` events (of
    one group, in log order), the sample's iteration minus the iteration of the sampled snapshot's
    ``admit`` event (when it was taken); NaN without a sample of an admitted snapshot."""
    taken: dict[int, int] = {}
    ages = []
    for e in events:
        if e["event"] == "admit":
            taken[e["id"]] = e["iteration"]
        elif e["event"] == "sample" and e.get("id") in taken:
            ages.append(e["iteration"] - taken[e["id"]])
    return float(np.mean(ages)) if ages else math.nan


def decision_agreement(decisions: list[dict[str, Any]], independent: dict[int, float]) -> tuple[int, int]:
    """How many of the gate's compared decisions the independent evaluation makes the same way (admit
    when the candidate's independent reward is above the member's, reject otherwise), of those where
    both have one (the initial policy, never gated, has none): ``(agree, decisions)``."""
    checked = [
        d
        for d in decisions
        if not math.isnan(independent.get(d["candidate"], math.nan))
        and not math.isnan(independent.get(d["member"], math.nan))
    ]
    agree = sum(
        (independent[d["candidate"]] > independent[d["member"]]) == (d["event"] == "admit") for d in checked
    )
    return agree, len(checked)


def mean_interval(values: Any) -> Interval:
    """The mean of a few values (a policy's score over seeded episodes) with its Student-t 95% CI; the
    interval is NaN with fewer than two values."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return Interval(float(x.mean()) if x.size else math.nan, math.nan, math.nan)
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return Interval(float(x.mean()), float(x.mean()) - half, float(x.mean()) + half)


def proportion_interval(successes: int, trials: int) -> Interval:
    """A proportion ``successes / trials`` with its exact (Clopper-Pearson) 95% CI, which holds its
    coverage at the handful of trials a run gives (a run's gate decisions); NaN with no trial."""
    from scipy import stats

    if trials == 0:
        return NAN_INTERVAL
    ci = stats.binomtest(int(successes), int(trials)).proportion_ci(CONFIDENCE, method="exact")
    return Interval(successes / trials, float(ci.low), float(ci.high))


def rank_correlation(x: Any, y: Any, reps: int = REPS, seed: int = SEED) -> Interval:
    """Spearman's rank correlation of paired values (ties share their mean rank; pairs with a NaN left
    out), with a percentile-bootstrap 95% CI from ``reps`` resamples of the pairs (seeded; resamples
    whose ranks are all tied, which have no correlation, left out). NaN with fewer than 3 pairs.

    E.g. a run's candidates: the gate's score of each against an independent evaluation of it. The pairs
    are resampled as if exchangeable; consecutive candidates of one run are alike, so the interval is, if
    anything, narrower than it should be."""
    x, y = np.asarray(x, dtype=float).reshape(-1), np.asarray(y, dtype=float).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"rank_correlation: {x.size} values against {y.size}; they must be pairs")
    keep = ~(np.isnan(x) | np.isnan(y))
    x, y = x[keep], y[keep]
    if x.size < 3:
        return NAN_INTERVAL
    point = float(_spearman(x[None], y[None])[0])
    resampled = np.random.default_rng(seed).integers(0, x.size, size=(reps, x.size))
    boot = _spearman(x[resampled], y[resampled])
    boot = boot[~np.isnan(boot)]
    if not boot.size:
        return Interval(point, math.nan, math.nan)
    low, high = np.percentile(boot, [50 * (1 - CONFIDENCE), 50 * (1 + CONFIDENCE)])
    return Interval(point, float(low), float(high))


def _spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman's correlation of each row of ``x`` with the same row of ``y`` (n_rows, n_pairs): the
    Pearson correlation of their ranks; NaN for a row whose ranks are all tied."""
    from scipy.stats import rankdata

    rx, ry = (r - r.mean(axis=1, keepdims=True) for r in (rankdata(x, axis=1), rankdata(y, axis=1)))
    spread = np.sqrt((rx**2).sum(axis=1) * (ry**2).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(spread > 0, (rx * ry).sum(axis=1) / spread, np.nan)


# ---------------------------------------------------------------- the paper's claims


@dataclass
class Claim:
    claim: str
    verdict: str
    evidence: str  # the numbers behind the verdict
    rule: str  # the rule applied
    intervals: int = 0  # how many 95% intervals the verdict reads (each may exclude its bound by chance)


def _better(p: Interval) -> bool:
    return p.low > 0.5


def _worse(p: Interval) -> bool:
    return p.high < 0.5


def _collapses(r: Interval) -> bool:
    return r.high < COLLAPSE_RETAINED


def _keeps(r: Interval) -> bool:
    return r.low > COLLAPSE_RETAINED


def claims(
    scalars: dict[str, dict[str, list[float]]],
    baseline: str | None,
    naive: str | None,
    max_reward: str | None,
    reps: int = REPS,
    seed: int = SEED,
    min_seeds: int = MIN_SEEDS,
) -> list[Claim]:
    """One verdict per claim of the paper, from ``scalars[group][scalar]`` (a value per run) of the
    groups named ``baseline``, ``naive``, ``max_reward`` (None where the sweep lacks the scheme).

    With P(A > B) the probability of improvement on a scalar and R a group's IQM of ``retained``, each
    with its 95% CI [low, high]: "A beats B" when P's low > 0.5, "B beats A" when P's high < 0.5; a group
    "collapses" when R's high < 2/3 (``COLLAPSE_RETAINED``) and "keeps its gain" when R's low > 2/3. A
    claim whose groups are not all in the sweep, or have fewer than ``min_seeds`` runs, can't be told.
    """

    def poi(a: str, b: str, key: str) -> Interval:
        return probability_of_improvement(scalars[a][key], scalars[b][key], reps, seed)

    def retained(g: str) -> Interval:
        return iqm(scalars[g]["retained"], reps, seed)

    def missing(*groups: str) -> str:
        """Why the named schemes' groups can't be used ('' if they can)."""
        names = ("baseline", "naive", "max-reward")
        given = dict(zip(names, (baseline, naive, max_reward), strict=True))
        why = []
        for n in names:
            if n not in groups:
                continue
            if given[n] is None:
                why.append(f"no {n} runs")
            elif (k := len(scalars[given[n]]["final"])) < min_seeds:
                why.append(f"{k} {n} seeds, fewer than {min_seeds}")
        return "; ".join(why)

    out = []
    # 1. max-reward > naive > baseline, on the final value
    text = "max-reward > naive > baseline (final value)"
    rule = "supported: P(max-reward > naive) and P(naive > baseline) both have CI low > 0.5; contradicted: "
    rule += "either has CI high < 0.5"
    if lack := missing("max-reward", "naive", "baseline"):
        out.append(Claim(text, CANT_TELL, lack, rule))
    else:
        mn, nb = poi(max_reward, naive, "final"), poi(naive, baseline, "final")
        verdict = (
            SUPPORTED
            if _better(mn) and _better(nb)
            else CONTRADICTED
            if _worse(mn) or _worse(nb)
            else CANT_TELL
        )
        evidence = f"P(max-reward > naive) = {mn}; P(naive > baseline) = {nb}"
        out.append(Claim(text, verdict, evidence, rule, intervals=2))

    # 2. the baseline collapses
    text = "the baseline collapses"
    rule = "supported: the baseline's R has CI high < 2/3; contradicted: CI low > 2/3"
    if lack := missing("baseline"):
        out.append(Claim(text, CANT_TELL, lack, rule))
    else:
        rb = retained(baseline)
        verdict = SUPPORTED if _collapses(rb) else CONTRADICTED if _keeps(rb) else CANT_TELL
        out.append(Claim(text, verdict, f"baseline R = {rb}", rule, intervals=1))

    # 3. naive collapses later than the baseline
    text = "naive collapses later than the baseline"
    rule = (
        "supported: both collapse and P(naive's peak steps > the baseline's) has CI low > 0.5; "
        "contradicted: both collapse and that P has CI high < 0.5, or naive collapses and the baseline "
        "keeps its gain"
    )
    if lack := missing("naive", "baseline"):
        out.append(Claim(text, CANT_TELL, lack, rule))
    else:
        rn, rb, later = retained(naive), retained(baseline), poi(naive, baseline, "peak_steps")
        both = _collapses(rn) and _collapses(rb)
        if both and _better(later):
            verdict = SUPPORTED
        elif (both and _worse(later)) or (_collapses(rn) and _keeps(rb)):
            verdict = CONTRADICTED
        else:
            verdict = CANT_TELL
        evidence = f"naive R = {rn}; baseline R = {rb}; P(naive peaks later) = {later}"
        out.append(Claim(text, verdict, evidence, rule, intervals=3))

    # 4. max-reward never collapses
    text = "max-reward never collapses"
    rule = "supported: max-reward's R has CI low > 2/3 and no run collapsed; contradicted: CI high < 2/3"
    if lack := missing("max-reward"):
        out.append(Claim(text, CANT_TELL, lack, rule))
    else:
        rm = retained(max_reward)
        lost = int(sum(scalars[max_reward]["collapsed"]))
        n = len(scalars[max_reward]["collapsed"])
        verdict = SUPPORTED if _keeps(rm) and not lost else CONTRADICTED if _collapses(rm) else CANT_TELL
        evidence = f"max-reward R = {rm}; runs that collapsed: {lost}/{n}"
        out.append(Claim(text, verdict, evidence, rule, intervals=1))

    # 5. max-reward is the most stable
    text = "max-reward is the most stable"
    rule = (
        "supported: P(max-reward more stable than X) has CI low > 0.5 for every other scheme X present; "
        "contradicted: CI high < 0.5 for one of them"
    )
    others = [(n, g) for n, g in (("naive", naive), ("baseline", baseline)) if g is not None]
    lack = missing("max-reward", *(n for n, _ in others)) or ("" if others else "no naive or baseline runs")
    if lack:
        out.append(Claim(text, CANT_TELL, lack, rule))
    else:
        ps = {n: poi(max_reward, g, "stability") for n, g in others}
        ok = all(_better(p) for p in ps.values())
        verdict = SUPPORTED if ok else CONTRADICTED if any(_worse(p) for p in ps.values()) else CANT_TELL
        evidence = "; ".join(f"P(max-reward more stable than {n}) = {p}" for n, p in ps.items())
        out.append(Claim(text, verdict, evidence, rule, intervals=len(ps)))
    return out
