"""The report of a run directory: the paper's figures and tables, and ours beside them.

    python -m vbdsqn_jax.report RUN_DIR [--ci std|bootstrap] [--window 0.2]

or `write_report(run_dir)` from Python. It reads the run directory (`vbdsqn_jax.rundir`)
and writes, beside it,

    report.md                       header, figures, tables, definitions, notes
    figures/learning_curve_episodes.png   paper Figs. 3 / 5 / 7 (x: training episodes)
    figures/learning_curve_steps.png      the same against env steps
    figures/tau_sensitivity.png           paper Figs. 8 / 9 / 10, and score vs τ
    figures/diagnostics.png               β of VBDSQN and mean Q(s, a) over training
    figures/training_returns.png          smoothed training-episode returns
    tables/{table2,table3,iqm,tau,scores}.{csv,md}
    random_policy.json                    the measured random-policy baseline (cache)

The main comparison uses VBDSQN at τ = `config.tau` (the first τ); algorithms
without τ have one set of runs. Every figure colours an algorithm the same way.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from vbdsqn_jax import paper, stats
from vbdsqn_jax.config import ALGORITHMS, Config
from vbdsqn_jax.rundir import RunDirError, RunTables, load_tables, save_tables

__all__ = ["write_report", "save_tables", "load_tables", "RunDirError", "main"]

REPORT = "report.md"
FIGURES = "figures"
TABLES = "tables"
RANDOM_CACHE = "random_policy.json"
RANDOM_EPISODES = 100

COLORS = {"dqn": "#1f77b4", "dsn": "#ff7f0e", "vbdsqn": "#2ca02c", "ddqn": "#d62728", "mix": "#9467bd"}
CURVE_GRID = 201
CURVE_REPS = 2_000


# ---------------------------------------------------------------------------------
# Which runs are compared.


def _uses_tau(algorithm: str) -> bool:
    return ALGORITHMS[algorithm].uses_tau if algorithm in ALGORITHMS else False


def _label(algorithm: str) -> str:
    return ALGORITHMS[algorithm].label if algorithm in ALGORITHMS else algorithm


def _algorithms(config: Config, table: pd.DataFrame) -> list[str]:
    """Algorithms present in `table`, in the config's order."""
    present = set(table["algorithm"]) if len(table) else set()
    order = [a for a in config.algorithms if a in present]
    return order + sorted(present - set(order))


def _main_runs(config: Config, table: pd.DataFrame) -> pd.DataFrame:
    """Rows of τ-free algorithms, and of τ-using ones at τ = config.tau only."""
    if not len(table):
        return table
    uses = table["algorithm"].map(_uses_tau).astype(bool)
    at_tau = np.isclose(table["tau"].to_numpy(dtype=float), float(config.tau))
    return table[~uses | at_tau]


def _legend(config: Config, algorithm: str) -> str:
    return f"{_label(algorithm)} (τ = {config.tau:g})" if _uses_tau(algorithm) else _label(algorithm)


def _tau_values(config: Config, table: pd.DataFrame) -> list[float]:
    rows = table[table["algorithm"] == "vbdsqn"] if len(table) else table
    present = set(np.round(rows["tau"].dropna().astype(float), 12)) if len(rows) else set()
    return [t for t in config.taus if round(t, 12) in present]


# ---------------------------------------------------------------------------------
# Curves: [seed, point] per group, then mean and band.


class Curve:
    """One group's aggregated curve: x [point], mean / low / high [point], seeds."""

    def __init__(self, x, values, ci: str, rng: np.random.Generator):
        self.x = np.asarray(x, dtype=float)
        self.seeds = values.shape[0]
        self.mean, self.low, self.high = stats.mean_band(values, ci, reps=CURVE_REPS, rng=rng)


def _episode_curve(rows: pd.DataFrame, y: str, ci: str, rng) -> tuple[Curve | None, int]:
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


def _plot(ax, curve: Curve, color: str, label: str, lw: float = 1.8, steps: bool = False) -> None:
    """Mean line and band; `steps` draws a held-last-value curve as steps."""
    style = dict(drawstyle="steps-post") if steps else {}
    ax.plot(curve.x, curve.mean, color=color, lw=lw, label=f"{label} (n={curve.seeds})", **style)
    if curve.seeds > 1:
        ax.fill_between(curve.x, curve.low, curve.high, color=color, alpha=0.18, lw=0, step="post" if steps else None)


def _finish(fig: Figure, path: Path) -> str:
    fig.savefig(path, dpi=120)
    return path.name


def _tau_colors(taus: Sequence[float]) -> dict[float, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    ordered = sorted(taus)
    n = max(len(ordered) - 1, 1)
    return {t: cmap(0.05 + 0.85 * i / n) for i, t in enumerate(ordered)}


def _band_text(ci: str) -> str:
    return "mean ± 1 std across seeds" if ci == "std" else "mean and 95% bootstrap CI across seeds"


# ---------------------------------------------------------------------------------
# The report.


class _Report:
    def __init__(self, tables: RunTables, ci: str, window: float, random_episodes: int, reps: int):
        self.t = tables
        self.c = tables.config
        self.ci = ci
        self.window = window
        self.random_episodes = random_episodes
        self.reps = reps
        self.notes: list[str] = []
        self.dir = tables.run_dir
        (self.dir / FIGURES).mkdir(exist_ok=True)
        (self.dir / TABLES).mkdir(exist_ok=True)
        self.paper_env = paper.paper_env(self.c.env)
        self.paper_figs = paper.FIGURES.get(self.paper_env or "", {})
        ev = tables.evaluations
        self.schedules = [s for s in ("episode", "step", "final") if (ev["schedule"] == s).any()]
        self.schedule = self.schedules[0] if self.schedules else None
        self.ev = ev[ev["schedule"] == self.schedule] if self.schedule else ev.iloc[:0]
        self.algorithms = _algorithms(self.c, tables.evaluations)
        self.taus = _tau_values(self.c, self.ev)
        self.scores = stats.after_convergence(self.ev, window) if len(self.ev) else None

    def rng(self) -> np.random.Generator:
        """A fresh generator per use, so each number is reproducible on its own."""
        return np.random.default_rng(self.c.seed)

    def fig_ref(self, kind: str) -> str:
        n = self.paper_figs.get(kind)
        return f" (cf. paper Fig. {n})" if n else ""

    # -- figures ---------------------------------------------------------------------

    def learning_curves(self) -> list[tuple[str, str]]:
        out = []
        main = _main_runs(self.c, self.ev)
        if self.schedule == "episode":
            fig = Figure(figsize=(7.5, 4.6), layout="constrained")
            ax = fig.add_subplot()
            ends = []
            for algo in self.algorithms:
                rows = main[main["algorithm"] == algo]
                curve, dropped = _episode_curve(rows, "eval_return", self.ci, self.rng())
                if curve is None:
                    continue
                _plot(ax, curve, COLORS.get(algo, "gray"), _legend(self.c, algo))
                ends.append(f"{_label(algo)} at episode {curve.x[-1]:.0f}" + (f" ({dropped} later point{'s' * (dropped != 1)} reached by only some seeds)" if dropped else ""))
            ax.set_xlabel("training episodes")
            ax.set_ylabel("evaluation return (mean over eval episodes)")
            ax.set_title(f"{self.c.env}: greedy policy every {self.c.eval_every_episodes} training episodes{self.fig_ref('curve')}")
            ax.legend(title=_band_text(self.ci), fontsize=9, title_fontsize=8)
            ax.grid(alpha=0.3)
            name = _finish(fig, self.dir / FIGURES / "learning_curve_episodes.png")
            caption = (
                f"Evaluation return against training episodes, {_band_text(self.ci)}. "
                f"Each curve stops at the last evaluation every seed reached: {'; '.join(ends)}."
            )
            out.append((name, caption))
        else:
            self.notes.append("No episode-based evaluation schedule (`eval_every_episodes: 0`), so there is no curve against training episodes as in the paper's figures.")

        fig = Figure(figsize=(7.5, 4.6), layout="constrained")
        ax = fig.add_subplot()
        if "step" in self.schedules:
            ev = self.t.evaluations
            rows_all = _main_runs(self.c, ev[ev["schedule"] == "step"])
            how = f"every {self.c.eval_every_steps} env steps (step schedule)"
        else:
            ev = self.t.evaluations
            rows_all = _main_runs(self.c, ev[ev["schedule"].isin(["episode", "final"])])
            how = "latest evaluation so far (episode schedule, plus the final one)"
        plotted = False
        for algo in self.algorithms:
            rows = rows_all[rows_all["algorithm"] == algo]
            if "step" in self.schedules:
                x, values, _ = stats.align_on(rows, "env_step", "eval_return")
                curve = Curve(x, values, self.ci, self.rng()) if values.shape[1] else None
            else:
                curve = _step_curve(rows.drop_duplicates(["seed", "env_step"], keep="last"), "env_step", "eval_return", self.ci, self.rng())
            if curve is None:
                continue
            plotted = True
            _plot(ax, curve, COLORS.get(algo, "gray"), _legend(self.c, algo), steps="step" not in self.schedules)
        if not plotted:
            self.notes.append("Too few evaluation points per run for a curve against env steps.")
            return out
        ax.set_xlabel("env steps")
        ax.set_ylabel("evaluation return (mean over eval episodes)")
        ax.set_title(f"{self.c.env}: evaluation return vs env steps")
        ax.legend(title=_band_text(self.ci), fontsize=9, title_fontsize=8)
        ax.grid(alpha=0.3)
        name = _finish(fig, self.dir / FIGURES / "learning_curve_steps.png")
        out.append((name, f"Evaluation return against env steps: {how}, {_band_text(self.ci)}."))
        return out

    def tau_sensitivity(self) -> list[tuple[str, str]]:
        if "vbdsqn" not in self.algorithms:
            self.notes.append("No VBDSQN runs, so there is no τ-sensitivity figure.")
            return []
        if len(self.taus) < 2:
            self.notes.append(f"VBDSQN ran with one τ only ({', '.join(f'{t:g}' for t in self.taus)}), so there is no τ-sensitivity figure; set `tau_sweep` for one.")
            return []
        colors = _tau_colors(self.taus)
        fig = Figure(figsize=(11, 4.4), layout="constrained")
        ax, ax2 = fig.subplots(1, 2, width_ratios=[1.6, 1])
        vb = self.ev[self.ev["algorithm"] == "vbdsqn"]
        for tau in sorted(self.taus):
            rows = vb[np.isclose(vb["tau"], tau)]
            if self.schedule == "episode":
                curve, _ = _episode_curve(rows, "eval_return", self.ci, self.rng())
            else:
                x, values, _ = stats.align_on(rows, "env_step", "eval_return")
                curve = Curve(x, values, self.ci, self.rng()) if values.shape[1] else None
            if curve is not None:
                main = math.isclose(tau, self.c.tau)
                _plot(ax, curve, colors[tau], f"τ = {tau:g}" + (", main" if main else ""), lw=2.4 if main else 1.5)
        ax.set_xlabel("training episodes" if self.schedule == "episode" else "env steps")
        ax.set_ylabel("evaluation return (mean over eval episodes)")
        ax.set_title(f"VBDSQN on {self.c.env}, one curve per τ{self.fig_ref('tau')}")
        ax.legend(title=_band_text(self.ci), fontsize=9, title_fontsize=8)
        ax.grid(alpha=0.3)

        s = self.scores[self.scores["algorithm"] == "vbdsqn"]
        for tau in self.taus:
            x = s[np.isclose(s["tau"], tau)]["score"].to_numpy()
            ax2.scatter(np.full(len(x), tau), x, color=colors[tau], s=14, alpha=0.6, zorder=2)
            if len(x) > 1:
                ax2.errorbar([tau], [x.mean()], yerr=[x.std(ddof=1)], color="black", capsize=4, marker="o", ms=5, zorder=3)
            elif len(x):
                ax2.plot([tau], [x.mean()], "ko", ms=5, zorder=3)
        if max(self.taus) / min(self.taus) > 10:
            ax2.set_xscale("log")
        ax2.set_xticks(self.taus, [f"{t:g}" for t in self.taus])
        ax2.minorticks_off()
        ax2.set_xlabel("τ (inverse sensitivity)")
        ax2.set_ylabel("after-convergence score (evaluation return)")
        ax2.set_title(f"score over the last {self.window:.0%} of evaluations\nper seed (dots), mean ± 1 std (black)", fontsize=10)
        ax2.grid(alpha=0.3)
        name = _finish(fig, self.dir / FIGURES / "tau_sensitivity.png")
        return [(name, f"VBDSQN for each τ: learning curves ({_band_text(self.ci)}) and the after-convergence score per τ.")]

    def diagnostics(self) -> list[tuple[str, str]]:
        d = self.t.diagnostics
        if not len(d):
            self.notes.append("The diagnostics table is empty (no updates yet), so there is no β / Q figure.")
            return []
        fig = Figure(figsize=(11, 4.2), layout="constrained")
        ax, ax2 = fig.subplots(1, 2)
        vb = d[d["algorithm"] == "vbdsqn"]
        if len(vb) and self.taus:
            colors = _tau_colors(self.taus)
            for tau in sorted(self.taus):
                rows = vb[np.isclose(vb["tau"], tau)]
                x, values = stats.align_on_chunks(rows, "beta")
                if values.shape[1]:
                    _plot(ax, Curve(x, values, self.ci, self.rng()), colors[tau], f"τ = {tau:g}")
                    ax.plot(x, values.mean(0), "o", color=colors[tau], ms=3)
            ax.legend(fontsize=9)
        else:
            ax.text(0.5, 0.5, "no VBDSQN runs", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlabel("env steps")
        ax.set_ylabel("β (mean over the chunk's updates)")
        ax.set_ylim(bottom=0)
        ax.set_title("VBDSQN: Sarsa weight β = |tanh(Δq / 2τ)|")
        ax.grid(alpha=0.3)
        main = _main_runs(self.c, d)
        for algo in self.algorithms:
            rows = main[main["algorithm"] == algo]
            x, values = stats.align_on_chunks(rows, "q")
            if values.shape[1]:
                _plot(ax2, Curve(x, values, self.ci, self.rng()), COLORS.get(algo, "gray"), _legend(self.c, algo))
        ax2.set_xlabel("env steps")
        ax2.set_ylabel("mean Q(s, a) of sampled batches")
        ax2.set_title("Value estimates during training")
        ax2.legend(fontsize=9)
        ax2.grid(alpha=0.3)
        name = _finish(fig, self.dir / FIGURES / "diagnostics.png")
        return [(name, "One point per compiled chunk (at most "
                       f"{self.c.chunk_steps:,} env steps; a chunk ends early when evaluations are due), "
                       "averaged over the chunk's updates and placed at the chunk's mean env step over the "
                       f"seeds; {_band_text(self.ci)}.")]

    def training_returns(self) -> list[tuple[str, str]]:
        ep = _main_runs(self.c, self.t.episodes)
        if not len(ep):
            self.notes.append("No training episode finished, so there is no training-return figure.")
            return []
        per_run = ep.groupby("run").size()
        k = int(np.clip(round(per_run.median() / 20), 1, 100))
        ep = ep.sort_values(["run", "episode"]).copy()
        ep["smoothed"] = ep.groupby("run")["return"].transform(lambda r: r.rolling(k, min_periods=1).mean())
        fig = Figure(figsize=(11, 4.2), layout="constrained")
        ax, ax2 = fig.subplots(1, 2)
        for algo in self.algorithms:
            rows = ep[ep["algorithm"] == algo]
            color, label = COLORS.get(algo, "gray"), _legend(self.c, algo)
            curve, _ = _episode_curve(rows, "smoothed", self.ci, self.rng())
            if curve is not None:
                _plot(ax, curve, color, label)
            curve = _step_curve(rows, "end_step", "smoothed", self.ci, self.rng())
            if curve is not None:
                _plot(ax2, curve, color, label)
        ax.set_xlabel("training episodes")
        ax2.set_xlabel("env steps")
        for a in (ax, ax2):
            a.set_ylabel(f"training return (running mean of {k} episodes)")
            a.grid(alpha=0.3)
            a.legend(fontsize=9)
        ax.set_title(f"{self.c.env}: training-episode returns")
        ax2.set_title("the same against env steps")
        name = _finish(fig, self.dir / FIGURES / "training_returns.png")
        return [(name, f"Returns of the ε-greedy training episodes, a running mean over {k} episodes per run, {_band_text(self.ci)}; curves end where the first seed ends.")]

    # -- tables ----------------------------------------------------------------------

    def random_policy(self) -> dict | None:
        cache = self.dir / RANDOM_CACHE
        want = dict(env=self.c.env, episodes=self.random_episodes, seed=self.c.seed)
        if cache.is_file():
            try:
                cached = json.loads(cache.read_text())
                if all(cached.get(k) == v for k, v in want.items()):
                    return cached
            except (ValueError, OSError):
                pass  # a damaged cache is measured again
        from vbdsqn_jax import envs

        if self.c.env not in envs.names():
            self.notes.append(f"The random policy was not measured: env {self.c.env!r} is not in this installation's registry.")
            return None
        from vbdsqn_jax.baselines import random_policy_returns

        returns = random_policy_returns(self.c.env, self.random_episodes, self.c.seed)
        out = {**want, "mean": float(returns.mean()), "std": float(returns.std(ddof=1)), "returns": returns.tolist()}
        tmp = cache.with_name(f".{cache.name}.tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(cache)
        return out

    def main_scores(self) -> dict[str, np.ndarray]:
        main = _main_runs(self.c, self.scores)
        return {a: main[main["algorithm"] == a].sort_values("seed")["score"].to_numpy() for a in self.algorithms if (main["algorithm"] == a).any()}

    def table2(self, scores: dict[str, np.ndarray], random: dict | None) -> pd.DataFrame:
        ref = paper.TABLE2.get(self.paper_env or "", {})
        rows = []
        if random is not None or "Random" in ref:
            p = ref.get("Random", (math.nan, None))
            rows.append(dict(
                algorithm="Random", runs=math.nan, episodes=random["episodes"] if random else math.nan,
                mean=random["mean"] if random else math.nan, std=random["std"] if random else math.nan,
                paper_mean=p[0], paper_std=math.nan if p[1] is None else p[1],
            ))
        first = _main_runs(self.c, self.ev).sort_values("env_step", kind="stable").groupby("run").head(1)
        if len(first):
            x = first["eval_return"].to_numpy(dtype=float)
            rows.append(dict(
                algorithm="Untrained (first evaluation)", runs=len(x), episodes=math.nan,
                mean=float(x.mean()), std=float(x.std(ddof=1)) if len(x) > 1 else math.nan,
                paper_mean=math.nan, paper_std=math.nan,
            ))
        for algo, x in scores.items():
            p = ref.get(_label(algo), (math.nan, math.nan))
            rows.append(dict(
                algorithm=_legend(self.c, algo), runs=len(x), episodes=math.nan,
                mean=float(x.mean()), std=float(x.std(ddof=1)) if len(x) > 1 else math.nan,
                paper_mean=p[0], paper_std=math.nan if p[1] is None else p[1],
            ))
        return pd.DataFrame(rows, columns=["algorithm", "runs", "episodes", "mean", "std", "paper_mean", "paper_std"])

    def iqm_table(self, scores: dict[str, np.ndarray]) -> pd.DataFrame:
        rows = []
        for algo, x in scores.items():
            i = stats.iqm_interval(x, reps=self.reps, rng=self.rng())
            rows.append(dict(algorithm=_legend(self.c, algo), runs=len(x), iqm=i.estimate, ci_low=i.low, ci_high=i.high, mean=float(x.mean())))
        return pd.DataFrame(rows, columns=["algorithm", "runs", "iqm", "ci_low", "ci_high", "mean"])

    def table3(self, scores: dict[str, np.ndarray]) -> pd.DataFrame | None:
        if "vbdsqn" not in scores:
            self.notes.append("No VBDSQN runs, so Table 3 (VBDSQN > DQN, VBDSQN > DSN) is skipped.")
            return None
        others = [a for a in ("dqn", "dsn") if a in scores]
        if not others:
            self.notes.append("Neither DQN nor DSN ran, so Table 3 is skipped.")
            return None
        for a in ("dqn", "dsn"):
            if a not in scores:
                self.notes.append(f"No {_label(a)} runs, so Table 3 has no VBDSQN > {_label(a)} row.")
        ref = paper.TABLE3.get(self.paper_env or "", {})
        v = scores["vbdsqn"]
        rows = []
        for a in others:
            x = scores[a]
            w = stats.welch_greater(v, x)
            poi = stats.probability_of_improvement(v, x, reps=self.reps, rng=self.rng())
            h, sig = ref.get(_label(a), (None, math.nan))
            rows.append(dict(
                hypothesis=f"VBDSQN > {_label(a)}", runs_vbdsqn=len(v), runs_other=len(x),
                mean_difference=float(v.mean() - x.mean()), t=w.statistic, df=w.df, p_value=w.pvalue,
                reject_at_0_05=(w.pvalue < paper.TABLE3_ALPHA) if not math.isnan(w.pvalue) else None,
                paper_H=h, paper_significance=sig,
                p_improvement=poi.estimate, p_improvement_low=poi.low, p_improvement_high=poi.high,
            ))
        if len(v) < 2 or any(len(scores[a]) < 2 for a in others):
            self.notes.append("With a single seed the t-test, std and confidence intervals are undefined (shown as —).")
        return pd.DataFrame(rows)

    def tau_table(self) -> pd.DataFrame | None:
        if len(self.taus) < 2:
            return None
        s = self.scores[self.scores["algorithm"] == "vbdsqn"]
        rows = []
        for tau in self.taus:
            x = s[np.isclose(s["tau"], tau)]["score"].to_numpy()
            i = stats.iqm_interval(x, reps=self.reps, rng=self.rng())
            rows.append(dict(tau=tau, main=math.isclose(tau, self.c.tau), runs=len(x), mean=float(x.mean()),
                             std=float(x.std(ddof=1)) if len(x) > 1 else math.nan, iqm=i.estimate, ci_low=i.low, ci_high=i.high))
        return pd.DataFrame(rows)

    # -- markdown --------------------------------------------------------------------

    def write_table(self, name: str, frame: pd.DataFrame, shown: pd.DataFrame) -> str:
        frame.to_csv(self.dir / TABLES / f"{name}.csv", index=False)
        md = shown.to_markdown(index=False, disable_numparse=True)
        (self.dir / TABLES / f"{name}.md").write_text(md + "\n")
        return md

    def header(self) -> list[str]:
        c, ev = self.c, self.t.evaluations
        runs = ev["run"].nunique() if len(ev) else 0
        reached = int(max(ev["env_step"].max() if len(ev) else 0, self.t.diagnostics["env_step"].max() if len(self.t.diagnostics) else 0))
        episodes = self.t.episodes.groupby("run").size()
        taus = ", ".join(f"{t:g}" for t in c.taus)
        groups = [f"{_label(a)} × {len(c.taus)} τ ({taus})" if _uses_tau(a) and len(c.taus) > 1 else _label(a) for a in c.algorithms]
        lines = [
            f"# {c.name}: {c.env}",
            "",
            f"- **Runs**: {runs} = ({', '.join(groups)}) × {c.seeds} seeds",
            f"- **Budget**: {c.total_steps:,} env steps per run; reached {reached:,}"
            + ("" if reached >= c.total_steps else " — **training not finished; this report is provisional**"),
            f"- **Training episodes per run**: {int(episodes.min()) if len(episodes) else 0}–{int(episodes.max()) if len(episodes) else 0}",
            f"- **Agent**: MLP {list(c.hidden)}, Adam lr {c.lr:g} (b1 {c.adam_b1:g}), {'grad-norm' if c.clip == 'global_norm' else 'element-wise'} clip {c.max_grad_norm:g}, γ {c.gamma:g}, "
            f"batch {c.batch_size}, buffer {c.buffer_size:,}, learning starts {c.learning_starts:,}, target copy every {c.target_period} steps",
            f"- **Exploration**: ε {c.eps_start:g} → {c.eps_end:g} linearly over {c.decay_steps:,} steps; main τ = {c.tau:g}",
            f"- **Evaluation**: greedy (ε = {c.eval_epsilon:g}), {c.eval_episodes} episodes"
            + (f" every {c.eval_every_episodes} training episodes" if c.eval_every_episodes else "")
            + (f", every {c.eval_every_steps:,} env steps" if c.eval_every_steps else "")
            + (", and at the end" if c.eval_final else ""),
            f"- **Tables and statistics use** the {self.schedule or 'no'} evaluation schedule; figures and tables are regenerated by "
            f"`python -m vbdsqn_jax.report {self.dir} --ci {self.ci} --window {self.window:g}`.",
            "",
        ]
        return lines

    def definitions(self) -> list[str]:
        return [
            "## Definitions",
            "",
            f"- **Evaluation return**: the mean undiscounted return of {self.c.eval_episodes} greedy episodes of a snapshot of the policy; "
            "one evaluation point per snapshot. The first point of every run is the untrained policy (episode 0).",
            f"- **After-convergence score of a run** (Tables 2 and 3): the mean evaluation return over the run's last "
            f"k = max(1, ⌈{self.window:g} · n⌉) evaluation points, where n counts all of that run's points of the `{self.schedule}` schedule "
            "(including episode 0). Runs complete different numbers of episodes, so n, k and the window's first episode differ per run "
            "(`tables/scores.csv` lists them).",
            "- **Mean ± std** (Table 2): mean and sample standard deviation (ddof = 1) across seeds of the per-run scores. "
            "The Random row's std is across its episodes.",
            "- **Welch's t-test** (Table 3): `scipy.stats.ttest_ind(vbdsqn, other, equal_var=False, alternative='greater')` on the per-run scores; "
            "H1: VBDSQN's mean score is greater. `reject` is p < 0.05. The paper's column is its \"(H, significance)\" as printed.",
            f"- **IQM**: the interquartile mean of per-run scores, `scipy.stats.trim_mean(x, 0.25)` (cuts ⌊n/4⌋ runs from each end, "
            f"so with under 4 runs it is the mean). 95% CI: percentile interval of a stratified bootstrap over runs ({self.reps:,} resamples; "
            "one task per run directory, so the strata are that task) — rliable's protocol.",
            "- **Probability of improvement** P(VBDSQN > X): the chance a VBDSQN run's score beats an X run's, ties ½ "
            "(Mann–Whitney U / (n·m)); 95% CI from resampling both sets of runs independently.",
            f"- **Curve bands**: {'mean ± 1 sample std across seeds' if self.ci == 'std' else f'percentile 95% CI of the mean across seeds ({CURVE_REPS:,} bootstrap resamples of seeds)'}. "
            "Against training episodes a curve uses only the evaluation points every seed reached. Against env steps, each seed's curve holds "
            "its latest evaluation until the next one.",
            f"- **Random policy**: uniform random actions in the same registry env (same episode cap), {self.random_episodes} episodes, "
            "measured once and cached in `random_policy.json`.",
            f"- Bootstrap draws use `numpy.random.default_rng({self.c.seed})` (config `seed`), so the report is reproducible.",
            "",
        ]

    def write(self) -> Path:
        md = self.header()
        if self.schedule is None:
            self.notes.append("The run has no evaluation points yet, so there are no learning curves or tables.")
        figures: list[tuple[str, str, str]] = []
        if self.schedule:
            for name, cap in self.learning_curves():
                figures.append(("Learning curves", name, cap))
            for name, cap in self.tau_sensitivity():
                figures.append(("τ sensitivity", name, cap))
        for name, cap in self.diagnostics():
            figures.append(("Training diagnostics", name, cap))
        for name, cap in self.training_returns():
            figures.append(("Training diagnostics", name, cap))

        if self.scores is not None and len(self.scores):
            random = self.random_policy()
            scores = self.main_scores()
            md += self.tables_md(scores, random)
        md += ["## Figures", ""]
        section = None
        for sec, name, cap in figures:
            if sec != section:
                md += [f"### {sec}", ""]
                section = sec
            md += [f"![{name}]({FIGURES}/{name})", "", cap, ""]
        md += self.definitions()
        if self.notes:
            md += ["## Notes", ""] + [f"- {n}" for n in dict.fromkeys(self.notes)] + [""]
        path = self.dir / REPORT
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text("\n".join(md))
        tmp.replace(path)
        return path

    def tables_md(self, scores: dict[str, np.ndarray], random: dict | None) -> list[str]:
        f1 = lambda x: "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"
        fp = lambda x: "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"
        fi = lambda x: "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{int(x)}"
        f2 = lambda x: "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"
        pe = self.paper_env or "—"
        out = []

        t2 = self.table2(scores, random)
        shown = pd.DataFrame({
            "algorithm": t2["algorithm"],
            "runs": [fi(x) if a != "Random" else f"{fi(e)} episodes" for a, x, e in zip(t2["algorithm"], t2["runs"], t2["episodes"])],
            "ours: mean": t2["mean"].map(f1), "ours: std": t2["std"].map(f1),
            f"paper ({pe}): mean": t2["paper_mean"].map(f1), "paper: std": t2["paper_std"].map(f1),
        })
        out += [f"## Table 2: score after convergence (last {self.window:.0%} of evaluation points per run)", "",
                self.write_table("table2", t2, shown), ""]
        lines = []
        if random is not None:
            lines.append(f"Random: uniform random actions measured here ({random['episodes']} episodes); the paper's Random is as printed.")
        lines.append("Untrained: the first evaluation of every run in the table (the greedy policy of the initial network), across those runs.")
        if self.paper_env in paper.RANDOM_NOTES:
            lines.append(paper.RANDOM_NOTES[self.paper_env])
        out += [" ".join(lines), ""]

        iq = self.iqm_table(scores)
        shown = pd.DataFrame({
            "algorithm": iq["algorithm"], "runs": iq["runs"].map(fi), "IQM": iq["iqm"].map(f1),
            "95% CI": [f"[{f1(lo)}, {f1(hi)}]" if not math.isnan(lo) else "—" for lo, hi in zip(iq["ci_low"], iq["ci_high"])],
            "mean": iq["mean"].map(f1),
        })
        out += ["## Interquartile mean (rliable)", "", self.write_table("iqm", iq, shown), ""]

        t3 = self.table3(scores)
        if t3 is not None:
            shown = pd.DataFrame({
                "H1": t3["hypothesis"], "runs": [f"{a} vs {b}" for a, b in zip(t3["runs_vbdsqn"], t3["runs_other"])],
                "mean diff": t3["mean_difference"].map(f1), "Welch t": t3["t"].map(f2), "df": t3["df"].map(f1),
                "p (ours)": t3["p_value"].map(fp),
                "reject at 0.05": ["—" if r is None else ("yes" if r else "no") for r in t3["reject_at_0_05"]],
                f"paper ({pe}): (H, significance)": [f"({fi(h)}, {fp(s)})" if h is not None else "—" for h, s in zip(t3["paper_H"], t3["paper_significance"])],
                "P(improvement) [95% CI]": [f"{f2(e)} [{f2(lo)}, {f2(hi)}]" if not math.isnan(lo) else f2(e)
                                            for e, lo, hi in zip(t3["p_improvement"], t3["p_improvement_low"], t3["p_improvement_high"])],
            })
            out += ["## Table 3: one-sided tests on the after-convergence scores", "", self.write_table("table3", t3, shown), ""]
            if self.paper_env == "CartPole-v1":
                out += ["The paper prints H = 1 (reject) beside significance 0.17 and 0.28 for CartPole-v1; read as p-values these would not reject at α = 0.05.", ""]

        tt = self.tau_table()
        if tt is not None:
            shown = pd.DataFrame({
                "τ": [f"{t:g}" + (" (main)" if m else "") for t, m in zip(tt["tau"], tt["main"])],
                "runs": tt["runs"].map(fi), "mean": tt["mean"].map(f1), "std": tt["std"].map(f1), "IQM": tt["iqm"].map(f1),
                "95% CI": [f"[{f1(lo)}, {f1(hi)}]" if not math.isnan(lo) else "—" for lo, hi in zip(tt["ci_low"], tt["ci_high"])],
            })
            out += ["## VBDSQN after-convergence score per τ", "", self.write_table("tau", tt, shown), ""]

        self.scores.to_csv(self.dir / TABLES / "scores.csv", index=False)
        out += [f"Per-run scores, with each run's n and window: [`{TABLES}/scores.csv`]({TABLES}/scores.csv).", ""]
        return out


def write_report(
    run_dir: str | Path,
    *,
    ci: str = "std",
    window: float = stats.DEFAULT_WINDOW,
    random_episodes: int = RANDOM_EPISODES,
    reps: int = stats.DEFAULT_REPS,
) -> Path:
    """Writes `report.md`, `figures/*.png` and `tables/*` into a run directory.

    Args:
      run_dir: a directory written by `save_tables` (the sweep's output).
      ci: curve bands, "std" (mean ± 1 std across seeds) or "bootstrap" (95% CI).
      window: the after-convergence window, a fraction in (0, 1] of each run's
        evaluation points (the last ones).
      random_episodes: episodes of the random-policy baseline.
      reps: bootstrap resamples for the IQM and probability-of-improvement CIs.
    Returns:
      The path of `report.md`.
    Raises:
      RunDirError: the run directory cannot be read (one sentence).
      ValueError: `ci` or `window` out of range.
    """
    if ci not in stats.CI_METHODS:
        raise ValueError(f"ci must be one of {', '.join(stats.CI_METHODS)}, not {ci!r}.")
    if not 0 < window <= 1:
        raise ValueError(f"window must be a fraction in (0, 1], not {window!r}.")
    tables = load_tables(run_dir)
    return _Report(tables, ci, window, random_episodes, reps).write()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vbdsqn_jax.report",
        description="Regenerate report.md, figures/ and tables/ of a run directory.",
    )
    parser.add_argument("run_dir", help="a run directory written by the sweep")
    parser.add_argument("--ci", choices=stats.CI_METHODS, default="std", help="curve bands: mean ± 1 std (default) or a 95%% bootstrap CI")
    parser.add_argument("--window", type=float, default=stats.DEFAULT_WINDOW, help="after-convergence window: the last fraction of each run's evaluation points (default 0.2)")
    parser.add_argument("--random-episodes", type=int, default=RANDOM_EPISODES, help="episodes of the random-policy baseline (default 100)")
    args = parser.parse_args(argv)
    if not 0 < args.window <= 1:
        print(f"error: --window is {args.window:g}, but it must be a fraction in (0, 1].", file=sys.stderr)
        return 2
    if args.random_episodes < 1:
        print(f"error: --random-episodes is {args.random_episodes}, but it must be at least 1.", file=sys.stderr)
        return 2
    try:
        path = write_report(args.run_dir, ci=args.ci, window=args.window, random_episodes=args.random_episodes)
    except RunDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
