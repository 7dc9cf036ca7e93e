"""τ sensitivity across run directories: the paper's Figs. 8–10 as a test.

    python -m vbdsqn_jax.report.tau RUN_DIR [RUN_DIR ...] [--algorithm vbdsqn]
        [--window 0.2] [--episodes N] [--out tau.md]

The paper claims τ has "a slight impact on learning speed but no effect on the final
optimal value". This scores every run of the τ-using algorithm at every τ it was
trained with (Table 2's after-convergence score), pools the run directories (a τ
sweep run apart from the main τ, for instance), and tests the claim: a one-way ANOVA
of the per-τ groups (the claim stands if p ≥ 0.05) and a Kruskal–Wallis test beside
it, with the spread of the per-τ means. Directories are pooled only if they trained
under the same protocol (every config key but the run layout's), and a run present in
two of them is refused rather than counted twice.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd
import scipy.stats

from vbdsqn_jax import stats
from vbdsqn_jax.report.compare import run_scores, scoring_parser, window_error, write_out
from vbdsqn_jax.report.context import algorithm_label, uses_tau
from vbdsqn_jax.rundir import RunDir, RunDirError

# Keys that say which runs a directory holds or how they were laid out, not how a
# run trains (results do not depend on chunks, slots or devices): they may differ.
LAYOUT_KEYS = frozenset({"name", "algorithms", "seeds", "first_seed", "tau", "tau_sweep", "backend", "devices", "chunk_steps",
                         "eval_slots", "episode_slots"})


class TauTest(NamedTuple):
    groups: int
    runs: int
    f: float  # one-way ANOVA
    p_anova: float
    h: float  # Kruskal–Wallis
    p_kruskal: float
    spread: float  # max − min of the per-τ means


def tau_scores(run_dirs: Sequence[str | Path], algorithm: str | None = None, *, window: float = stats.DEFAULT_WINDOW,
               max_episode: int | None = None) -> tuple[str, pd.DataFrame]:
    """(algorithm, scores): one row per run of `algorithm` (default: the first
    directory's tested algorithm) at every τ, pooled over `run_dirs`, with columns
    run_dir, tau, seed, score. Raises RunDirError for directories trained under
    different protocols, a run found twice, or no τ-using runs."""
    run_dirs = [Path(d) for d in run_dirs]
    loaded = {d: RunDir(d).tables() for d in run_dirs}
    configs = {d: tables.config for d, tables in loaded.items()}
    first = configs[run_dirs[0]]
    algorithm = algorithm or first.tested
    if not algorithm or not uses_tau(algorithm):
        raise RunDirError(f"{algorithm or 'no algorithm'} has no τ; name a τ-using algorithm with --algorithm (e.g. vbdsqn).")
    reference = {k: v for k, v in first.to_dict().items() if k not in LAYOUT_KEYS}
    for d, config in configs.items():
        other = {k: v for k, v in config.to_dict().items() if k not in LAYOUT_KEYS}
        differ = sorted(k for k in reference.keys() | other.keys() if reference.get(k) != other.get(k))
        if differ:
            raise RunDirError(f"{d} was trained with other {', '.join(differ)} than {run_dirs[0]}; "
                              "only runs of one protocol are pooled.")
    frames = []
    for d in run_dirs:
        scores, _ = run_scores(loaded[d], window, max_episode, every_tau=True)
        scores = scores[scores["algorithm"] == algorithm]
        frames.append(scores.assign(run_dir=d.name, base_seed=configs[d].seed)[["run_dir", "base_seed", "tau", "seed", "score"]])
    pooled = pd.concat(frames, ignore_index=True)
    if pooled.empty:
        raise RunDirError(f"no {algorithm_label(algorithm)} runs in {', '.join(map(str, run_dirs))}.")
    twice = pooled[pooled.duplicated(["base_seed", "tau", "seed"], keep=False)]
    if len(twice):
        row = twice.iloc[0]
        where = twice[(twice.tau == row.tau) & (twice.seed == row.seed)].run_dir
        raise RunDirError(f"the run τ = {row.tau:g}, seed {row.seed} is in {' and '.join(where)}; pass each run once.")
    return algorithm, pooled.drop(columns="base_seed").sort_values(["tau", "seed"], ignore_index=True)


def tau_test(scores: pd.DataFrame) -> TauTest:
    """The ANOVA and Kruskal–Wallis tests of `scores`' per-τ groups (≥ 2 groups)."""
    groups = [g["score"].to_numpy() for _, g in scores.groupby("tau", sort=True)]
    if len(groups) < 2:
        raise RunDirError("the runs have one τ only; a τ test needs two or more.")
    nan = math.nan
    anova = scipy.stats.f_oneway(*groups) if all(len(g) > 1 for g in groups) else (nan, nan)
    try:
        kruskal = scipy.stats.kruskal(*groups)
    except ValueError:  # every score equal
        kruskal = (nan, nan)
    means = [g.mean() for g in groups]
    return TauTest(len(groups), sum(map(len, groups)), float(anova[0]), float(anova[1]), float(kruskal[0]),
                   float(kruskal[1]), float(max(means) - min(means)))


def per_tau(scores: pd.DataFrame, *, reps: int = stats.DEFAULT_REPS, seed: int = 0) -> pd.DataFrame:
    """One row per τ: tau, run directories, runs, mean, std, iqm, ci_low, ci_high."""
    rows = []
    for tau, g in scores.groupby("tau", sort=True):
        x = g["score"].to_numpy()
        i = stats.iqm_interval(x, reps=reps, rng=np.random.default_rng(seed))
        rows.append(dict(tau=tau, run_dir=", ".join(dict.fromkeys(g["run_dir"])), runs=len(x), mean=float(x.mean()),
                         std=float(x.std(ddof=1)) if len(x) > 1 else math.nan, iqm=i.estimate, ci_low=i.low, ci_high=i.high))
    return pd.DataFrame(rows)


def to_markdown(algorithm: str, table: pd.DataFrame, test: TauTest) -> str:
    f = lambda x, spec=".1f": "—" if math.isnan(x) else format(x, spec)  # noqa: E731
    shown = pd.DataFrame({
        "τ": table["tau"].map(lambda t: f"{t:g}"), "run directory": table["run_dir"], "runs": table["runs"],
        "mean ± std": [f"{f(m)} ± {f(s)}" for m, s in zip(table["mean"], table["std"])],
        "IQM [95% CI]": [f"{f(i)} [{f(lo)}, {f(hi)}]" for i, lo, hi in zip(table["iqm"], table["ci_low"], table["ci_high"])],
    })
    df = f"{test.groups - 1}, {test.runs - test.groups}"
    return "\n".join([
        f"{algorithm_label(algorithm)}'s after-convergence score per τ", "",
        shown.to_markdown(index=False, disable_numparse=True), "",
        f"One-way ANOVA over the {test.groups} τ groups: F({df}) = {f(test.f, '.2f')}, p = {f(test.p_anova, '.3g')}; "
        f"Kruskal–Wallis: H = {f(test.h, '.2f')}, p = {f(test.p_kruskal, '.3g')}; "
        f"the per-τ means span {f(test.spread)}. (p ≥ 0.05: no effect of τ on the final value is found.)",
    ]) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = scoring_parser("python -m vbdsqn_jax.report.tau", __doc__, "run directories written by the sweep, pooled",
                            "also write the table and the tests to this markdown file")
    parser.add_argument("--algorithm", help="the τ-using algorithm (default: the first directory's tested one)")
    args = parser.parse_args(argv)
    if window_error(args.window):
        return 2
    try:
        algorithm, scores = tau_scores(args.run_dirs, args.algorithm, window=args.window, max_episode=args.episodes)
        md = to_markdown(algorithm, per_tau(scores), tau_test(scores))
    except RunDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(md)
    return write_out(args.out, md) if args.out else 0


if __name__ == "__main__":
    sys.exit(main())
