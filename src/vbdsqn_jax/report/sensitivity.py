"""Sensitivity of the final score and of the learning speed to one hyperparameter.

    python -m vbdsqn_jax.report.sensitivity RUN_DIR [RUN_DIR ...] --key lr
        [--algorithm vbdsqn ...] [--window 0.2] [--episodes N] [--speed-episodes E]
        [--out sensitivity.md] [--figure sensitivity.png]

`--key` is a grid key (`config.GRID_KEYS`) or `tau`. A run's value is its grid
point's (or, in a directory without that key in its grid, the config's own value),
so a grid sweep and configs that each set one value pool alike. Other grid keys are
held at their main point (the config's own value where the grid has it, else the
grid's first); τ-using algorithms are taken at the config's τ, unless `--key tau`.
Directories are pooled under `report.tau`'s rules: the same protocol (every config
key but the run layout's, the grid and the key), no run counted twice.

Per algorithm and value: the after-convergence score (Table 2's) and the learning
speed, each with its mean, std and IQM with a 95 % stratified-bootstrap CI. Per
algorithm: "the value changes the score", a one-way ANOVA and a Kruskal–Wallis test
over the values. Per baseline: whether the tested algorithm's advantage depends on
the value, a two-way ANOVA of algorithm × value whose interaction term answers it.
The same for the learning speed.

The learning-speed statistic, fixed before any run: a run's mean evaluation return
over its first E training episodes, the area under its evaluation curve (the
episode schedule, from the untrained policy's point at episode 0 to episode E, by
the trapezoid rule) divided by E. E is `--speed-episodes`, by default the most
episodes every pooled run has evaluated.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd
import scipy.stats

from vbdsqn_jax import stats
from vbdsqn_jax.config import GRID_KEYS, Config
from vbdsqn_jax.files import WriteError, atomic_write, make_dirs
from vbdsqn_jax.report.compare import run_scores, scoring_parser, window_error, write_out
from vbdsqn_jax.report.context import algorithm_label, at_point, main_point, uses_tau
from vbdsqn_jax.rundir import RunDir, RunDirError

# Keys that say which runs a directory holds or how they were laid out, not how a
# run trains (results do not depend on chunks, slots or devices): they may differ.
LAYOUT_KEYS = frozenset({"name", "algorithms", "seeds", "first_seed", "tau", "tau_sweep", "backend", "devices", "chunk_steps",
                         "eval_slots", "episode_slots"})
KEYS = ("tau", *GRID_KEYS)
MEASURES = {"score": "after-convergence score", "speed": "learning speed"}


class Pooled(NamedTuple):
    """One row per run: run_dir, algorithm, value, seed, score, speed (NaN without an
    episode schedule); `speed_episodes` is the E of the learning speed."""

    key: str
    runs: pd.DataFrame
    speed_episodes: int | None
    tested: str | None
    baselines: tuple[str, ...]


class OneWay(NamedTuple):
    groups: int
    runs: int
    f: float  # one-way ANOVA
    p_anova: float
    h: float  # Kruskal–Wallis
    p_kruskal: float
    spread: float  # max − min of the per-value means


class Interaction(NamedTuple):
    """The two-way ANOVA (type II sums of squares) of one measure ~ algorithm × value,
    for the tested algorithm and one baseline."""

    baseline: str
    f_algorithm: float
    p_algorithm: float
    f_value: float
    p_value: float
    f_interaction: float
    p_interaction: float
    df_interaction: float
    df_residual: float


def learning_speed(curve: pd.DataFrame, episodes: int) -> float:
    """The mean evaluation return over the first `episodes` training episodes of one
    run's episode-schedule evaluations (`curve`: episode, eval_return): the trapezoid
    area under the curve from episode 0 to `episodes`, divided by `episodes`."""
    curve = curve.sort_values("episode")
    x, y = curve["episode"].to_numpy(dtype=float), curve["eval_return"].to_numpy(dtype=float)
    if not len(x) or x[-1] < episodes:
        return math.nan
    inside = x <= episodes
    x, y = x[inside], y[inside]
    return float(np.trapezoid(y, x) / episodes)


def _protocol(config: Config, key: str) -> dict:
    return {k: v for k, v in config.to_dict().items() if k not in LAYOUT_KEYS | {"grid", key}}


def _values(config: Config, table: pd.DataFrame, key: str) -> pd.DataFrame:
    """`table`'s rows that vary `key` alone, with the run's value in column `value`."""
    others = tuple((k, v) for k, v in main_point(config) if k != key)
    table = at_point(table, others)
    uses = table["algorithm"].map(uses_tau).astype(bool)
    if key == "tau":
        return table[uses].assign(value=table.loc[uses, "tau"].astype(float))
    at_tau = np.isclose(table["tau"].to_numpy(dtype=float), float(config.tau))
    table = table[~uses | at_tau]
    value = table[key].astype(float) if key in config.grid_keys else float(getattr(config, key))
    return table.assign(value=value)


def pool(run_dirs: Sequence[str | Path], key: str, *, algorithms: Sequence[str] | None = None,
         window: float = stats.DEFAULT_WINDOW, max_episode: int | None = None,
         speed_episodes: int | None = None) -> Pooled:
    """The runs of `run_dirs` scored per value of `key`. Raises RunDirError (one
    sentence) for an unknown key, directories of different protocols, a run found
    twice, or no runs."""
    if key not in KEYS:
        raise RunDirError(f"--key {key} is not a key a sensitivity sweeps; use tau or one of {', '.join(GRID_KEYS)}.")
    run_dirs = [Path(d) for d in run_dirs]
    loaded = {d: RunDir(d).tables() for d in run_dirs}
    first = loaded[run_dirs[0]].config
    reference = _protocol(first, key)
    for d, tables in loaded.items():
        other = _protocol(tables.config, key)
        differ = sorted(k for k in reference.keys() | other.keys() if reference.get(k) != other.get(k))
        if differ:
            raise RunDirError(f"{d} was trained with other {', '.join(differ)} than {run_dirs[0]}; "
                              "only runs of one protocol are pooled.")
    frames, curves = [], {}
    for n, d in enumerate(run_dirs):
        t = loaded[d]
        ev = _values(t.config, t.evaluations, key)
        scores, _ = run_scores(dataclasses.replace(t, evaluations=ev), window, max_episode, every_tau=True)
        value = ev.groupby("run")["value"].first()
        frames.append(scores.assign(run_dir=d.name, dir_index=n, base_seed=t.config.seed, value=scores["run"].map(value)))
        for run, g in ev[ev["schedule"] == "episode"].groupby("run"):
            curves[(n, run)] = g[["episode", "eval_return"]]
    runs = pd.concat(frames, ignore_index=True)
    wanted = list(algorithms) if algorithms else list(dict.fromkeys(runs["algorithm"]))
    runs = runs[runs["algorithm"].isin(wanted)]
    if runs.empty:
        raise RunDirError(f"no runs of {', '.join(map(algorithm_label, wanted)) or 'any algorithm'} vary {key} in "
                          f"{', '.join(map(str, run_dirs))}.")
    twice = runs[runs.duplicated(["base_seed", "algorithm", "value", "seed"], keep=False)]
    if len(twice):
        row = twice.iloc[0]
        where = twice[(twice.algorithm == row.algorithm) & (twice.value == row.value) & (twice.seed == row.seed)].run_dir
        raise RunDirError(f"the run {algorithm_label(row.algorithm)} {key} = {row.value:g}, seed {row.seed} is in "
                          f"{' and '.join(where)}; pass each run once.")
    mine = [curves.get((n, run)) for n, run in zip(runs["dir_index"], runs["run"])]
    if all(c is not None for c in mine):
        reached = int(min(c["episode"].max() for c in mine))
        if max_episode is not None:  # the runs are scored up to it: so is their speed
            reached = min(reached, max_episode)
        e = speed_episodes or reached
        if e > reached:
            raise RunDirError(f"--speed-episodes is {e:,}, but a run's evaluations end at training episode {reached:,}; "
                              "give at most that.")
        speed = [learning_speed(c, e) for c in mine]
    else:  # no episode schedule in some directory: no learning speed
        e, speed = None, [math.nan] * len(runs)
    runs = runs.assign(speed=speed)[["run_dir", "algorithm", "value", "seed", "score", "speed"]]
    runs = runs.sort_values(["algorithm", "value", "seed"], key=lambda c: c.map(wanted.index) if c.name == "algorithm" else c,
                            ignore_index=True)
    tested = first.tested if first.tested in wanted else None
    return Pooled(key, runs, e, tested, tuple(b for b in first.baselines if b in wanted))


def per_value(pooled: Pooled, measure: str = "score", *, reps: int = stats.DEFAULT_REPS, seed: int = 0) -> pd.DataFrame:
    """One row per (algorithm, value): runs, mean, std, iqm, ci_low, ci_high of `measure`."""
    rows = []
    for (algorithm, value), g in pooled.runs.groupby(["algorithm", "value"], sort=False):
        x = g[measure].to_numpy(dtype=float)
        x = x[np.isfinite(x)]
        if len(x):
            i = stats.iqm_interval(x, reps=reps, rng=np.random.default_rng(seed))
            iqm, low, high = i.estimate, i.low, i.high
        else:
            iqm = low = high = math.nan
        rows.append(dict(algorithm=algorithm, value=value, run_dir=", ".join(dict.fromkeys(g["run_dir"])), runs=len(x),
                         mean=float(x.mean()) if len(x) else math.nan,
                         std=float(x.std(ddof=1)) if len(x) > 1 else math.nan, iqm=iqm, ci_low=low, ci_high=high))
    return pd.DataFrame(rows)


def one_way(runs: pd.DataFrame, measure: str = "score") -> OneWay:
    """The one-way ANOVA and Kruskal–Wallis tests of `runs`' per-value groups of
    `measure` (one algorithm's runs; two values or more)."""
    groups = [g[measure].to_numpy(dtype=float) for _, g in runs.groupby("value", sort=True)]
    groups = [g[np.isfinite(g)] for g in groups]
    if len(groups) < 2:
        raise RunDirError("the runs have one value only; a sensitivity test needs two or more.")
    nan = math.nan
    anova = scipy.stats.f_oneway(*groups) if all(len(g) > 1 for g in groups) else (nan, nan)
    try:
        kruskal = scipy.stats.kruskal(*groups)
    except ValueError:  # every value equal
        kruskal = (nan, nan)
    means = [g.mean() for g in groups]
    return OneWay(len(groups), sum(map(len, groups)), float(anova[0]), float(anova[1]), float(kruskal[0]),
                  float(kruskal[1]), float(max(means) - min(means)))


def two_way(runs: pd.DataFrame, tested: str, baseline: str, measure: str = "score") -> Interaction:
    """Whether `tested`'s advantage over `baseline` in `measure` depends on the value:
    the two-way ANOVA measure ~ C(algorithm) × C(value), type II sums of squares."""
    from statsmodels.formula.api import ols
    from statsmodels.stats.anova import anova_lm

    data = runs[runs["algorithm"].isin([tested, baseline])][["algorithm", "value", measure]].rename(columns={measure: "y"})
    data = data[np.isfinite(data["y"])]
    if data["algorithm"].nunique() < 2 or data["value"].nunique() < 2:
        raise RunDirError(f"a two-way ANOVA needs runs of {algorithm_label(tested)} and {algorithm_label(baseline)} "
                          "at two values or more.")
    table = anova_lm(ols("y ~ C(algorithm) * C(value)", data=data).fit(), typ=2)
    row = lambda name: (float(table.loc[name, "F"]), float(table.loc[name, "PR(>F)"]))  # noqa: E731
    inter = "C(algorithm):C(value)"
    return Interaction(baseline, *row("C(algorithm)"), *row("C(value)"), *row(inter), float(table.loc[inter, "df"]),
                       float(table.loc["Residual", "df"]))


def _f(x: float, spec: str = ".1f") -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def to_markdown(pooled: Pooled, *, reps: int = stats.DEFAULT_REPS) -> str:
    key, runs = pooled.key, pooled.runs
    algorithms = list(dict.fromkeys(runs["algorithm"]))
    out = [f"# Sensitivity to {key}", "",
           f"{len(runs)} runs of {', '.join(map(algorithm_label, algorithms))} over {key} ∈ "
           f"{{{', '.join(f'{v:g}' for v in sorted(runs['value'].unique()))}}}, from "
           f"{', '.join(dict.fromkeys(runs['run_dir']))}."]
    measures = ["score"] + (["speed"] if pooled.speed_episodes else [])
    for measure in measures:
        table = per_value(pooled, measure, reps=reps)
        what = (MEASURES[measure] if measure == "score" else
                f"learning speed (mean evaluation return over the first {pooled.speed_episodes:,} training episodes)")
        shown = pd.DataFrame({
            "algorithm": table["algorithm"].map(algorithm_label), key: table["value"].map(lambda v: f"{v:g}"),
            "runs": table["runs"],
            "mean ± std": [f"{_f(m)} ± {_f(s)}" for m, s in zip(table["mean"], table["std"])],
            "IQM [95% CI]": [f"{_f(i)} [{_f(lo)}, {_f(hi)}]" for i, lo, hi in zip(table["iqm"], table["ci_low"], table["ci_high"])],
        })
        out += ["", f"## The {what}", "", shown.to_markdown(index=False, disable_numparse=True), ""]
        for algorithm in algorithms:
            try:
                t = one_way(runs[runs["algorithm"] == algorithm], measure)
            except RunDirError:
                continue
            out.append(f"- {algorithm_label(algorithm)}: one-way ANOVA over the {t.groups} values F({t.groups - 1}, "
                       f"{t.runs - t.groups}) = {_f(t.f, '.2f')}, p = {_f(t.p_anova, '.3g')}; Kruskal–Wallis H = "
                       f"{_f(t.h, '.2f')}, p = {_f(t.p_kruskal, '.3g')}; the per-value means span {_f(t.spread)}"
                       f" (p < 0.05: {key} changes the {MEASURES[measure]}).")
        if pooled.tested and key != "tau":
            for baseline in pooled.baselines:
                try:
                    i = two_way(runs, pooled.tested, baseline, measure)
                except RunDirError:
                    continue
                out.append(f"- {algorithm_label(pooled.tested)} against {algorithm_label(baseline)}, two-way ANOVA "
                           f"(algorithm × {key}): algorithm F = {_f(i.f_algorithm, '.2f')}, p = {_f(i.p_algorithm, '.3g')}; "
                           f"{key} F = {_f(i.f_value, '.2f')}, p = {_f(i.p_value, '.3g')}; interaction "
                           f"F({i.df_interaction:g}, {i.df_residual:g}) = {_f(i.f_interaction, '.2f')}, "
                           f"p = {_f(i.p_interaction, '.3g')} (p < 0.05: the advantage depends on {key}).")
    return "\n".join(out) + "\n"


def figure(pooled: Pooled, path: str | Path, *, reps: int = stats.DEFAULT_REPS) -> Path:
    """Score (and learning speed) against the value, one line per algorithm: its IQM
    with the 95 % CI as a band. Written atomically; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vbdsqn_jax.report.context import COLORS

    measures = ["score"] + (["speed"] if pooled.speed_episodes else [])
    fig, axes = plt.subplots(1, len(measures), figsize=(5.5 * len(measures), 4), squeeze=False)
    values = sorted(pooled.runs["value"].unique())
    for ax, measure in zip(axes[0], measures):
        table = per_value(pooled, measure, reps=reps)
        for algorithm, g in table.groupby("algorithm", sort=False):
            g = g.sort_values("value")
            color = COLORS.get(algorithm)
            ax.plot(g["value"], g["iqm"], "o-", color=color, label=algorithm_label(algorithm))
            ax.fill_between(g["value"], g["ci_low"], g["ci_high"], color=color, alpha=0.2)
        if values[0] > 0 and values[-1] / values[0] > 10:
            ax.set_xscale("log")
        ax.set_xticks(values, [f"{v:g}" for v in values])
        ax.set_xlabel(pooled.key)
        ax.set_ylabel("IQM " + ("after-convergence score" if measure == "score" else
                                f"mean return, first {pooled.speed_episodes:,} episodes"))
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle(f"Sensitivity to {pooled.key} (IQM and 95% CI across seeds)")
    fig.tight_layout()
    path = Path(path)
    kind = path.suffix.lstrip(".") or "png"
    make_dirs(path.parent)
    atomic_write(path, lambda p: fig.savefig(p, dpi=120, format=kind))
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = scoring_parser("python -m vbdsqn_jax.report.sensitivity", __doc__, "run directories written by the sweep, pooled",
                            "also write the tables and the tests to this markdown file")
    parser.add_argument("--key", required=True, help=f"the hyperparameter: tau or one of {', '.join(GRID_KEYS)}")
    parser.add_argument("--algorithm", action="append", help="an algorithm to include (repeat; default: every one)")
    parser.add_argument("--speed-episodes", type=int, help="E of the learning speed (default: the most every run has)")
    parser.add_argument("--figure", help="also draw score (and speed) against the value to this image file")
    args = parser.parse_args(argv)
    if window_error(args.window):
        return 2
    try:
        pooled = pool(args.run_dirs, args.key, algorithms=args.algorithm, window=args.window, max_episode=args.episodes,
                      speed_episodes=args.speed_episodes)
        md = to_markdown(pooled)
    except RunDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(md)
    if args.out and write_out(args.out, md):
        return 74
    if args.figure:
        try:
            print(f"figure: {figure(pooled, args.figure)}")
        except WriteError as err:
            print(f"error: {err}; the tables above are complete", file=sys.stderr)
            return 74
    return 0


if __name__ == "__main__":
    sys.exit(main())
