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

It is the τ case of `python -m vbdsqn_jax.report.sensitivity --key tau`, which adds
the learning speed; this command keeps the paper's single-algorithm table.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Sequence

import pandas as pd

from vbdsqn_jax import stats
from vbdsqn_jax.report import sensitivity
from vbdsqn_jax.report.compare import scoring_parser, window_error, write_out
from vbdsqn_jax.report.context import algorithm_label, uses_tau
from vbdsqn_jax.report.sensitivity import LAYOUT_KEYS, OneWay
from vbdsqn_jax.rundir import RunDirError

__all__ = ["LAYOUT_KEYS", "TauTest", "main", "per_tau", "tau_scores", "tau_test"]

TauTest = OneWay  # the τ case of `sensitivity.one_way`


def tau_scores(run_dirs: Sequence[str | Path], algorithm: str | None = None, *, window: float = stats.DEFAULT_WINDOW,
               max_episode: int | None = None) -> tuple[str, pd.DataFrame]:
    """(algorithm, scores): one row per run of `algorithm` (default: the first
    directory's tested algorithm) at every τ, pooled over `run_dirs` by
    `sensitivity.pool`'s rules, with columns run_dir, tau, seed, score."""
    if algorithm is None:
        from vbdsqn_jax.rundir import RunDir

        algorithm = RunDir(run_dirs[0]).config().tested
    if not algorithm or not uses_tau(algorithm):
        raise RunDirError(f"{algorithm or 'no algorithm'} has no τ; name a τ-using algorithm with --algorithm (e.g. vbdsqn).")
    pooled = sensitivity.pool(run_dirs, "tau", algorithms=[algorithm], window=window, max_episode=max_episode)
    scores = pooled.runs.rename(columns={"value": "tau"})[["run_dir", "tau", "seed", "score"]]
    return algorithm, scores.sort_values(["tau", "seed"], ignore_index=True)


def tau_test(scores: pd.DataFrame) -> TauTest:
    """The ANOVA and Kruskal–Wallis tests of `scores`' per-τ groups (≥ 2 groups)."""
    try:
        return sensitivity.one_way(scores.rename(columns={"tau": "value"}))
    except RunDirError:
        raise RunDirError("the runs have one τ only; a τ test needs two or more.") from None


def per_tau(scores: pd.DataFrame, *, reps: int = stats.DEFAULT_REPS, seed: int = 0) -> pd.DataFrame:
    """One row per τ: tau, run directories, runs, mean, std, iqm, ci_low, ci_high."""
    pooled = sensitivity.Pooled("tau", scores.rename(columns={"tau": "value"}).assign(algorithm=""), None, None, ())
    table = sensitivity.per_value(pooled, reps=reps, seed=seed)
    return table.drop(columns="algorithm").rename(columns={"value": "tau"})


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
