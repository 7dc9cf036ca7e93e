"""The report's figures: learning curves (paper Figs. 3/5/7), τ sensitivity (Figs.
8/9/10), training diagnostics (β, Q) and training-episode returns."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from vbdsqn_jax import stats
from vbdsqn_jax.report.context import (
    COLORS, CURVE_GRID, CURVE_REPS, Context, algorithm_label, band_text, legend, main_runs, uses_tau,
)
from vbdsqn_jax.files import atomic_write
from vbdsqn_jax.rundir import FIGURES


class Curve:
    """One group's aggregated curve: x [point], mean / low / high [point], seeds."""

    def __init__(self, x, values, ci: str, rng: np.random.Generator):
        self.x = np.asarray(x, dtype=float)
        self.seeds = values.shape[0]
        self.mean, self.low, self.high = stats.mean_band(values, ci, reps=CURVE_REPS, rng=rng)


def episode_curve(rows: pd.DataFrame, y: str, ci: str, rng) -> tuple[Curve | None, int]:
    x, values, dropped = stats.align_on(rows, "episode", y)
    return (Curve(x, values, ci, rng) if values.shape[1] else None), dropped


def _step_curve(rows: pd.DataFrame, x: str, y: str, ci: str, rng) -> Curve | None:
    """Latest value at or before each env step, per seed, on a common grid.

    The grid runs from 0 to the earliest last point of any seed, so no seed is
    extrapolated past its last evaluation.
    """
    per_seed = [g.sort_values(x, kind="stable") for _, g in rows.groupby("seed")]
    if not per_seed:
        return None
    end = min(g[x].iloc[-1] for g in per_seed)
    start = max(g[x].iloc[0] for g in per_seed)
    if end <= start:
        return None
    grid = np.linspace(start, end, CURVE_GRID)
    values = np.stack([stats.hold_last(g[x], g[y], grid) for g in per_seed])
    return Curve(grid, values, ci, rng)


def plot(ax, curve: Curve, color: str, label: str, lw: float = 1.8, steps: bool = False, style: str = "-") -> None:
    """Mean line and band; `steps` draws a held-last-value curve as steps."""
    draw = dict(drawstyle="steps-post") if steps else {}
    ax.plot(curve.x, curve.mean, style, color=color, lw=lw, label=f"{label} (n={curve.seeds})", **draw)
    if curve.seeds > 1:
        ax.fill_between(curve.x, curve.low, curve.high, color=color, alpha=0.18, lw=0, step="post" if steps else None)


def _return_axes(ax, ctx: Context, xlabel: str, title: str) -> None:
    """Labels, title, legend and grid of an evaluation-return panel."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel("evaluation return (mean over eval episodes)")
    ax.set_title(title)
    ax.legend(title=band_text(ctx.ci), fontsize=9, title_fontsize=8)
    ax.grid(alpha=0.3)


def _finish(fig: Figure, path: Path) -> str:
    atomic_write(path, lambda p: fig.savefig(p, dpi=120, format="png"))  # p has no .png suffix
    return path.name


def tau_colors(taus: Sequence[float]) -> dict[float, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    ordered = sorted(taus)
    n = max(len(ordered) - 1, 1)
    return {t: cmap(0.05 + 0.85 * i / n) for i, t in enumerate(ordered)}


def learning_curves(ctx: Context) -> list[tuple[str, str]]:
    out = []
    main = main_runs(ctx.c, ctx.ev)
    if ctx.schedule == "episode":
        fig = Figure(figsize=(7.5, 4.6), layout="constrained")
        ax = fig.add_subplot()
        ends = []
        for algo in ctx.algorithms:
            rows = main[main["algorithm"] == algo]
            curve, dropped = episode_curve(rows, "eval_return", ctx.ci, ctx.rng())
            if curve is None:
                continue
            plot(ax, curve, COLORS.get(algo, "gray"), legend(ctx.c, algo))
            later = f" ({dropped} later point{'s' * (dropped != 1)} reached by only some seeds)" if dropped else ""
            ends.append(f"{algorithm_label(algo)} at episode {curve.x[-1]:.0f}{later}")
        _return_axes(ax, ctx, "training episodes",
                     f"{ctx.c.env}: greedy policy every {ctx.c.eval_every_episodes} training episodes{ctx.fig_ref('curve')}")
        name = _finish(fig, ctx.out / FIGURES / "learning_curve_episodes.png")
        caption = (
            f"Evaluation return against training episodes, {band_text(ctx.ci)}. "
            f"Each curve stops at the last evaluation every seed reached: {'; '.join(ends)}."
        )
        out.append((name, caption))
    else:
        ctx.notes.append("No episode-based evaluation schedule (`eval_every_episodes: 0`), "
                         "so there is no curve against training episodes as in the paper's figures.")

    fig = Figure(figsize=(7.5, 4.6), layout="constrained")
    ax = fig.add_subplot()
    if "step" in ctx.schedules:
        ev = ctx.t.evaluations
        rows_all = main_runs(ctx.c, ev[ev["schedule"] == "step"])
        how = f"every {ctx.c.eval_every_steps} env steps (step schedule)"
    else:
        ev = ctx.t.evaluations
        rows_all = main_runs(ctx.c, ev[ev["schedule"].isin(["episode", "final"])])
        how = "latest evaluation so far (episode schedule, plus the final one)"
    plotted = False
    for algo in ctx.algorithms:
        rows = rows_all[rows_all["algorithm"] == algo]
        if "step" in ctx.schedules:
            x, values, _ = stats.align_on(rows, "env_step", "eval_return")
            curve = Curve(x, values, ctx.ci, ctx.rng()) if values.shape[1] else None
        else:
            curve = _step_curve(rows.drop_duplicates(["seed", "env_step"], keep="last"), "env_step", "eval_return", ctx.ci, ctx.rng())
        if curve is None:
            continue
        plotted = True
        plot(ax, curve, COLORS.get(algo, "gray"), legend(ctx.c, algo), steps="step" not in ctx.schedules)
    if not plotted:
        ctx.notes.append("Too few evaluation points per run for a curve against env steps.")
        return out
    _return_axes(ax, ctx, "env steps", f"{ctx.c.env}: evaluation return vs env steps")
    name = _finish(fig, ctx.out / FIGURES / "learning_curve_steps.png")
    out.append((name, f"Evaluation return against env steps: {how}, {band_text(ctx.ci)}."))
    return out


def tau_sensitivity(ctx: Context) -> list[tuple[str, str]]:
    if ctx.tested is None or not uses_tau(ctx.tested):
        what = f"The tested algorithm ({algorithm_label(ctx.c.tested)}) did not run" if ctx.tested is None else \
            f"The tested algorithm ({algorithm_label(ctx.tested)}) has no τ"
        ctx.notes.append(f"{what}, so there is no τ-sensitivity figure.")
        return []
    if len(ctx.taus) < 2:
        taus = ", ".join(f"{t:g}" for t in ctx.taus)
        ctx.notes.append(f"{algorithm_label(ctx.tested)} ran with one τ only ({taus}), so there is no τ-sensitivity figure; set `tau_sweep` for one.")
        return []
    colors = tau_colors(ctx.taus)
    fig = Figure(figsize=(11, 4.4), layout="constrained")
    ax, ax2 = fig.subplots(1, 2, width_ratios=[1.6, 1])
    vb = ctx.ev[ctx.ev["algorithm"] == ctx.tested]
    for tau in sorted(ctx.taus):
        rows = vb[np.isclose(vb["tau"], tau)]
        if ctx.schedule == "episode":
            curve, _ = episode_curve(rows, "eval_return", ctx.ci, ctx.rng())
        else:
            x, values, _ = stats.align_on(rows, "env_step", "eval_return")
            curve = Curve(x, values, ctx.ci, ctx.rng()) if values.shape[1] else None
        if curve is not None:
            main = math.isclose(tau, ctx.c.tau)
            plot(ax, curve, colors[tau], f"τ = {tau:g}" + (", main" if main else ""), lw=2.4 if main else 1.5)
    _return_axes(ax, ctx, "training episodes" if ctx.schedule == "episode" else "env steps",
                 f"{algorithm_label(ctx.tested)} on {ctx.c.env}, one curve per τ{ctx.fig_ref('tau')}")

    s = ctx.scores[ctx.scores["algorithm"] == ctx.tested]
    for tau in ctx.taus:
        x = s[np.isclose(s["tau"], tau)]["score"].to_numpy()
        ax2.scatter(np.full(len(x), tau), x, color=colors[tau], s=14, alpha=0.6, zorder=2)
        if len(x) > 1:
            ax2.errorbar([tau], [x.mean()], yerr=[x.std(ddof=1)], color="black", capsize=4, marker="o", ms=5, zorder=3)
        elif len(x):
            ax2.plot([tau], [x.mean()], "ko", ms=5, zorder=3)
    if max(ctx.taus) / min(ctx.taus) > 10:
        ax2.set_xscale("log")
    ax2.set_xticks(ctx.taus, [f"{t:g}" for t in ctx.taus])
    ax2.minorticks_off()
    ax2.set_xlabel("τ (inverse sensitivity)")
    ax2.set_ylabel("after-convergence score (evaluation return)")
    ax2.set_title(f"score over the last {ctx.window:.0%} of evaluations\nper seed (dots), mean ± 1 std (black)", fontsize=10)
    ax2.grid(alpha=0.3)
    name = _finish(fig, ctx.out / FIGURES / "tau_sensitivity.png")
    return [(name, f"{algorithm_label(ctx.tested)} for each τ: learning curves ({band_text(ctx.ci)}) and the after-convergence score per τ.")]


def diagnostics(ctx: Context) -> list[tuple[str, str]]:
    d = ctx.t.diagnostics
    if not len(d):
        ctx.notes.append("The diagnostics table is empty (no updates yet), so there is no β / Q figure.")
        return []
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    # β of every τ-using algorithm, one colour per τ (one line style per algorithm);
    # the others' β is a constant of the algorithm.
    tau_runs = d[d["algorithm"].isin(ctx.tau_algorithms)]
    if len(tau_runs) and ctx.taus:
        colors = tau_colors(ctx.taus)
        for algo, style in zip(ctx.tau_algorithms, ("-", "--", ":", "-.")):
            for tau in sorted(ctx.taus):
                rows = tau_runs[(tau_runs["algorithm"] == algo) & np.isclose(tau_runs["tau"], tau)]
                x, values = stats.align_on_chunks(rows, "beta")
                if values.shape[1]:
                    name = f"τ = {tau:g}" if len(ctx.tau_algorithms) == 1 else f"{algorithm_label(algo)}, τ = {tau:g}"
                    plot(ax, Curve(x, values, ctx.ci, ctx.rng()), colors[tau], name, style=style)
                    ax.plot(x, values.mean(0), "o", color=colors[tau], ms=3)
        ax.legend(fontsize=9)
    else:
        ax.text(0.5, 0.5, "no τ-using algorithm ran", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("env steps")
    ax.set_ylabel("β (mean over the chunk's updates)")
    ax.set_ylim(bottom=0)
    ax.set_title(f"{', '.join(map(algorithm_label, ctx.tau_algorithms)) or 'VBDSQN'}: Sarsa weight β per update")
    ax.grid(alpha=0.3)
    main = main_runs(ctx.c, d)
    for algo in ctx.algorithms:
        rows = main[main["algorithm"] == algo]
        x, values = stats.align_on_chunks(rows, "q")
        if values.shape[1]:
            plot(ax2, Curve(x, values, ctx.ci, ctx.rng()), COLORS.get(algo, "gray"), legend(ctx.c, algo))
    ax2.set_xlabel("env steps")
    ax2.set_ylabel("mean Q(s, a) of sampled batches")
    ax2.set_title("Value estimates during training")
    ax2.legend(fontsize=9)
    ax2.grid(alpha=0.3)
    name = _finish(fig, ctx.out / FIGURES / "diagnostics.png")
    return [(name, "One point per compiled chunk (at most "
                   f"{ctx.c.chunk_steps:,} env steps; a chunk ends early only when a run's episode log or evaluation record is full), "
                   "averaged over the chunk's updates and placed at the chunk's mean env step over the "
                   f"seeds; {band_text(ctx.ci)}.")]


def training_returns(ctx: Context) -> list[tuple[str, str]]:
    ep = main_runs(ctx.c, ctx.t.episodes)
    if not len(ep):
        ctx.notes.append("No training episode finished, so there is no training-return figure.")
        return []
    per_run = ep.groupby("run").size()
    k = int(np.clip(round(per_run.median() / 20), 1, 100))
    ep = ep.sort_values(["run", "episode"]).copy()
    ep["smoothed"] = ep.groupby("run")["return"].transform(lambda r: r.rolling(k, min_periods=1).mean())
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    for algo in ctx.algorithms:
        rows = ep[ep["algorithm"] == algo]
        color, label = COLORS.get(algo, "gray"), legend(ctx.c, algo)
        curve, _ = episode_curve(rows, "smoothed", ctx.ci, ctx.rng())
        if curve is not None:
            plot(ax, curve, color, label)
        curve = _step_curve(rows, "end_step", "smoothed", ctx.ci, ctx.rng())
        if curve is not None:
            plot(ax2, curve, color, label)
    ax.set_xlabel("training episodes")
    ax2.set_xlabel("env steps")
    for a in (ax, ax2):
        a.set_ylabel(f"training return (running mean of {k} episodes)")
        a.grid(alpha=0.3)
        a.legend(fontsize=9)
    ax.set_title(f"{ctx.c.env}: training-episode returns")
    ax2.set_title("the same against env steps")
    name = _finish(fig, ctx.out / FIGURES / "training_returns.png")
    return [(name, f"Returns of the ε-greedy training episodes, a running mean over {k} episodes per run, "
                   f"{band_text(ctx.ci)}; curves end where the first seed ends.")]
