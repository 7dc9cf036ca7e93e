"""Statistics of the report: after-convergence scores, tests, IQM, bootstrap CIs.

All functions are plain numpy / scipy on host arrays. Axes are named in shapes:
`[seed, point]` for curves, `[run, task]` for score matrices (rliable's layout).

The aggregate metrics follow rliable (Agarwal et al., 2021, "Deep RL at the Edge of
the Statistical Precipice"): IQM is `scipy.stats.trim_mean(·, 0.25)` over all runs
and tasks; its CI is the percentile interval of a stratified bootstrap (runs
resampled with replacement within each task); probability of improvement is the
Mann–Whitney U statistic over `n·m`, averaged over tasks, with runs of the two
algorithms resampled independently. rliable itself is not a dependency: it pins
`arch` and pulls seaborn for what is, for one task per run directory, a few lines.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, NamedTuple

import numpy as np
import pandas as pd
import scipy.stats

CI_METHODS = ("std", "bootstrap")
DEFAULT_WINDOW = 0.2
DEFAULT_REPS = 10_000
CONFIDENCE = 0.95


class Interval(NamedTuple):
    """A point estimate and a two-sided interval (NaN where undefined)."""

    estimate: float
    low: float
    high: float


class Welch(NamedTuple):
    """One-sided Welch's t-test of H1: mean(x) > mean(y)."""

    statistic: float
    df: float
    pvalue: float


# ---------------------------------------------------------------------------------
# The "after convergence" window.


def window_size(points: int, window: float) -> int:
    """Evaluation points in the window: `max(1, ceil(window · points))`.

    A tolerance keeps float products like `0.2 · 15 = 3.0000000000000004` at 3.
    """
    if not 0 < window <= 1:
        raise ValueError(f"window must be in (0, 1], not {window!r}")
    if points <= 0:
        return 0
    return max(1, math.ceil(window * points - 1e-9))


def after_convergence(evaluations: pd.DataFrame, window: float = DEFAULT_WINDOW) -> pd.DataFrame:
    """Per-run score after convergence: the mean of the run's last evaluation points.

    For each run, its evaluation points (rows of `evaluations`, one schedule,
    counted from the untrained policy's at episode 0) are sorted by env step; the
    last `window_size(n, window)` of them are averaged (each point is already the
    mean return over the evaluation episodes).

    Returns one row per run: run, algorithm, label, tau, seed, points, window_points,
    window_start_episode, window_start_step, score.
    """
    rows = []
    for run, group in evaluations.sort_values(["run", "env_step"], kind="stable").groupby("run", sort=True):
        n = len(group)
        k = window_size(n, window)
        tail = group.iloc[n - k :]
        first = group.iloc[0]
        rows.append(
            dict(
                run=int(run),
                algorithm=first["algorithm"],
                label=first["label"],
                tau=float(first["tau"]),
                seed=int(first["seed"]),
                points=n,
                window_points=k,
                window_start_episode=int(tail["episode"].iloc[0]),
                window_start_step=int(tail["env_step"].iloc[0]),
                score=float(tail["eval_return"].mean()),
            )
        )
    columns = ["run", "algorithm", "label", "tau", "seed", "points", "window_points", "window_start_episode", "window_start_step", "score"]
    return pd.DataFrame(rows, columns=columns)


# ---------------------------------------------------------------------------------
# Tests and aggregate metrics.


def welch(x, y, alternative: str = "two-sided") -> Welch:
    """Welch's t-test (unequal variances): `scipy.stats.ttest_ind(x, y,
    equal_var=False, alternative=alternative)`; NaN when either sample has fewer than
    2 values, or both are constant and equal. (Both constant but different gives
    scipy's t = ±inf, p = 0 or 1.)
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 2 or y.size < 2:
        return Welch(math.nan, math.nan, math.nan)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # near-constant samples
        res = scipy.stats.ttest_ind(x, y, equal_var=False, alternative=alternative)
    return Welch(float(res.statistic), float(res.df), float(res.pvalue))


def welch_greater(x, y) -> Welch:
    """Welch's t-test, one-sided, H1: mean(x) > mean(y) (the paper's Table 3)."""
    return welch(x, y, alternative="greater")


def mean_difference_interval(x, y, confidence: float = CONFIDENCE) -> Interval:
    """mean(x) − mean(y) with its two-sided Welch (Satterthwaite) confidence interval,
    the interval `welch`'s two-sided test inverts; NaN bounds when `welch` is
    undefined (fewer than 2 values in either sample, or no variance in either)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    diff = float(x.mean() - y.mean()) if x.size and y.size else math.nan
    w = welch(x, y)
    se = math.sqrt(x.var(ddof=1) / x.size + y.var(ddof=1) / y.size) if x.size > 1 and y.size > 1 else 0.0
    if math.isnan(w.df) or se == 0.0:
        return Interval(diff, math.nan, math.nan)
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2, w.df)) * se
    return Interval(diff, diff - half, diff + half)


def iqm(scores, axis=None) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50% (`trim_mean(·, 0.25)`).

    `trim_mean` cuts `floor(0.25 · n)` values from each end, so with fewer than 4
    values it is the plain mean.
    """
    return scipy.stats.trim_mean(np.asarray(scores, dtype=float), 0.25, axis=axis)


def _percentile_interval(estimate: float, draws: np.ndarray, confidence: float) -> Interval:
    alpha = 100 * (1 - confidence) / 2
    low, high = np.percentile(draws, [alpha, 100 - alpha])
    return Interval(float(estimate), float(low), float(high))


def stratified_bootstrap(
    scores,
    statistic: Callable[[np.ndarray], np.ndarray],
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = CONFIDENCE,
    rng: np.random.Generator,
) -> Interval:
    """Percentile CI of `statistic` under a stratified bootstrap of runs.

    Args:
      scores: [run, task] (or [run], one task) per-run scores.
      statistic: maps [reps, run, task] samples to [reps] values, and (for the
        point estimate) [1, run, task] to [1].
    Returns:
      The statistic of `scores` and the interval; NaN bounds with a single run.
    """
    scores = np.asarray(scores, dtype=float)
    if scores.ndim == 1:
        scores = scores[:, None]
    runs, tasks = scores.shape
    estimate = float(statistic(scores[None])[0])
    if runs < 2:
        return Interval(estimate, math.nan, math.nan)
    idx = rng.integers(0, runs, size=(reps, runs, tasks))
    samples = np.take_along_axis(np.broadcast_to(scores, (reps, runs, tasks)), idx, axis=1)
    return _percentile_interval(estimate, statistic(samples), confidence)


def iqm_interval(scores, *, reps: int = DEFAULT_REPS, confidence: float = CONFIDENCE, rng: np.random.Generator) -> Interval:
    """IQM over all runs and tasks, with a stratified-bootstrap percentile CI."""
    def statistic(s):
        return iqm(s.reshape(s.shape[0], -1), axis=1)

    return stratified_bootstrap(scores, statistic, reps=reps, confidence=confidence, rng=rng)


def _poi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[reps, n, tasks], [reps, m, tasks] -> [reps] mean over tasks of P(X > Y)."""
    greater = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))
    ties = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return (greater + 0.5 * ties).mean(axis=-1)


def probability_of_improvement(
    x, y, *, reps: int = DEFAULT_REPS, confidence: float = CONFIDENCE, rng: np.random.Generator
) -> Interval:
    """P(X > Y): a run of X beats a run of Y, ties counting ½ (rliable's definition).

    Per task it is the Mann–Whitney U of X over Y divided by `n·m`; tasks are
    averaged. The CI resamples the runs of X and of Y independently, per task.
    NaN bounds if either has a single run.
    """
    x, y = (np.asarray(a, dtype=float) for a in (x, y))
    x, y = (a[:, None] if a.ndim == 1 else a for a in (x, y))
    estimate = float(_poi(x[None], y[None])[0])
    if len(x) < 2 or len(y) < 2:
        return Interval(estimate, math.nan, math.nan)
    chunks = []
    # Chunked so that the [reps, n, m, tasks] comparison stays small in memory.
    for start in range(0, reps, 1000):
        r = min(1000, reps - start)
        ix = rng.integers(0, len(x), size=(r, *x.shape))
        iy = rng.integers(0, len(y), size=(r, *y.shape))
        xs = np.take_along_axis(np.broadcast_to(x, (r, *x.shape)), ix, axis=1)
        ys = np.take_along_axis(np.broadcast_to(y, (r, *y.shape)), iy, axis=1)
        chunks.append(_poi(xs, ys))
    return _percentile_interval(estimate, np.concatenate(chunks), confidence)


# ---------------------------------------------------------------------------------
# Curves across seeds.


def mean_band(
    values,
    ci: str = "std",
    *,
    reps: int = 2_000,
    confidence: float = CONFIDENCE,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean across seeds and a band, per point.

    Args:
      values: [seed, point]; no NaN (align curves first).
      ci: "std" for mean ± 1 sample std (ddof = 1), "bootstrap" for the percentile
        95% CI of the mean under resampling seeds with replacement.
    Returns:
      mean, low, high: each [point]; low and high are NaN with a single seed.
    """
    values = np.asarray(values, dtype=float)
    seeds, points = values.shape
    mean = values.mean(axis=0)
    if seeds < 2:
        nan = np.full(points, np.nan)
        return mean, nan, nan.copy()
    if ci == "std":
        std = values.std(axis=0, ddof=1)
        return mean, mean - std, mean + std
    if ci == "bootstrap":
        rng = rng if rng is not None else np.random.default_rng(0)
        # A resample of seeds is a multinomial count per seed, so its mean is a matrix
        # product; points go in blocks so memory stays [reps, block].
        counts = rng.multinomial(seeds, np.full(seeds, 1.0 / seeds), size=reps) / seeds  # [reps, seed]
        alpha = 100 * (1 - confidence) / 2
        low, high = np.empty(points), np.empty(points)
        for start in range(0, points, 512):
            block = slice(start, start + 512)
            low[block], high[block] = np.percentile(counts @ values[:, block], [alpha, 100 - alpha], axis=0)
        return mean, low, high
    raise ValueError(f"ci must be one of {CI_METHODS}, not {ci!r}")


def align_on(table: pd.DataFrame, x: str, y: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Pivots one group's rows to [seed, point] on the x values every seed reached.

    Returns:
      xs [point], values [seed, point], dropped: x values that some seed lacks
      (so every point of the curve averages the same seeds).
    """
    wide = table.pivot_table(index="seed", columns=x, values=y, aggfunc="mean").sort_index(axis=1)
    complete = wide.notna().all(axis=0)
    wide_c = wide.loc[:, complete]
    return wide_c.columns.to_numpy(dtype=float), wide_c.to_numpy(dtype=float), int((~complete).sum())


def align_on_chunks(table: pd.DataFrame, y: str) -> tuple[np.ndarray, np.ndarray]:
    """Pivots one group's per-chunk rows (one per run and chunk) to [seed, chunk].

    Runs split over devices end their chunks at different env steps, so rows are
    matched by chunk index (the k-th row of each run, in env-step order), and each
    chunk is placed at its mean env step over the seeds.

    Returns: xs [chunk] mean env steps, values [seed, chunk] (chunks every seed has).
    """
    t = table.sort_values(["seed", "env_step"]).assign(chunk=lambda d: d.groupby("seed").cumcount())
    chunks, values, _ = align_on(t, "chunk", y)
    xs = t.groupby("chunk")["env_step"].mean().reindex(chunks.astype(int)).to_numpy(dtype=float)
    return xs, values


def hold_last(steps, values, grid) -> np.ndarray:
    """Value of the latest evaluation at or before each grid step (NaN before the first).

    Args:
      steps: [point] env steps of one run's evaluations, ascending.
      values: [point] their returns.
      grid: [g] env steps.
    Returns: [g].
    """
    steps, values, grid = (np.asarray(a, dtype=float) for a in (steps, values, grid))
    idx = np.searchsorted(steps, grid, side="right") - 1
    out = np.where(idx >= 0, values[np.clip(idx, 0, None)], np.nan)
    return out
