"""Several run directories side by side: one row per (run directory, algorithm).

    python -m vbdsqn_jax.report.compare RUN_DIR [RUN_DIR ...] [--baseline RUN_DIR]
        [--window 0.2] [--episodes N] [--out comparison.md] [--figure curves.png]

For studies that change one setting per run directory (a reading of the paper, an
initialisation, a peer library's runs converted to a run directory): the
after-convergence score of every run (Table 2's definition, the paper's evaluation
schedule when present), its mean ± std, IQM with a 95% stratified-bootstrap CI, the
paper's number, the two-sided Welch test against the same algorithm in the baseline
directory (default: the first), and Table 3's one-sided tests (the first τ-using
algorithm against DQN and DSN) within each directory. τ-using algorithms are scored
at their config's main τ. `--episodes N` scores every run on its first N training
episodes, as the paper's figures count them (train with enough steps to reach N).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from vbdsqn_jax import paper, stats
from vbdsqn_jax.report.context import algorithm_label, main_runs, schedules
from vbdsqn_jax.files import EXIT_WRITE_FAILED, WriteError, atomic_write, make_dirs
from vbdsqn_jax.rundir import RunDir, RunDirError, RunTables


def run_scores(run_dir: str | Path | RunTables, window: float = stats.DEFAULT_WINDOW,
               max_episode: int | None = None, *, every_tau: bool = False) -> tuple[pd.DataFrame, str | None]:
    """Per-run after-convergence scores of a run directory's main runs (τ-using
    algorithms at the config's τ; at every τ of its sweep with `every_tau`), and the
    evaluation schedule they use. run_dir: a path, or its tables already loaded.

    max_episode: score each run on its evaluations up to this training episode (the
    paper's budgets are in episodes); a run that did not reach it raises RunDirError.
    """
    tables = run_dir if isinstance(run_dir, RunTables) else RunDir(run_dir).tables()
    ev = tables.evaluations
    present = schedules(ev)
    if not present:
        return pd.DataFrame(columns=["algorithm", "seed", "score"]), None
    ev = ev[ev["schedule"] == present[0]]
    ev = ev if every_tau else main_runs(tables.config, ev)
    if max_episode is not None:
        short = ev.groupby("run")["episode"].max() < max_episode
        if short.any():
            raise RunDirError(f"{tables.run_dir}: {int(short.sum())} run(s) ended before training episode {max_episode:,}; "
                              "score on fewer episodes or train longer.")
        ev = ev[ev["episode"] <= max_episode]
    return stats.after_convergence(ev, window), present[0]


def compare(run_dirs: Sequence[str | Path], baseline: str | Path | None = None, *, window: float = stats.DEFAULT_WINDOW,
            max_episode: int | None = None, reps: int = stats.DEFAULT_REPS, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Returns (scores table, Table 3 table) over `run_dirs`.

    Scores: one row per (run directory, algorithm) with runs, mean, std, iqm, ci_low,
    ci_high, paper_mean, and diff / p_two_sided against the same algorithm in
    `baseline` (default: the first directory). Table 3: per directory, its config's
    `tested` algorithm against each of its `baselines`: the mean difference with its
    two-sided 95% Welch CI (diff_low, diff_high) and the one-sided Welch p.
    max_episode: as `run_scores`.
    """
    run_dirs = [Path(d) for d in run_dirs]
    baseline = Path(baseline) if baseline is not None else run_dirs[0]
    loaded = {d: RunDir(d).tables() for d in dict.fromkeys([baseline, *run_dirs])}
    scored = {d: run_scores(tables, window, max_episode) for d, tables in loaded.items()}
    base_scores = scored[baseline][0]
    rows, tests = [], []
    for d in run_dirs:
        scores, schedule = scored[d]
        config = loaded[d].config
        env = paper.paper_env(config.env)
        ref = paper.TABLE2.get(env or "", {})
        by_algo = {a: g.sort_values("seed")["score"].to_numpy() for a, g in scores.groupby("algorithm", sort=False)}
        for algo, x in by_algo.items():
            iqm = stats.iqm_interval(x, reps=reps, rng=np.random.default_rng(seed))
            b = base_scores[base_scores["algorithm"] == algo]["score"].to_numpy()
            w = stats.welch(x, b) if d != baseline else stats.Welch(math.nan, math.nan, math.nan)
            rows.append(dict(
                run_dir=d.name, schedule=schedule, algorithm=algorithm_label(algo), runs=len(x), mean=float(x.mean()),
                std=float(x.std(ddof=1)) if len(x) > 1 else math.nan, iqm=iqm.estimate, ci_low=iqm.low, ci_high=iqm.high,
                paper_mean=ref.get(algorithm_label(algo), (math.nan, None))[0],
                diff_vs_baseline=float(x.mean() - b.mean()) if len(b) and d != baseline else math.nan,
                p_two_sided=w.pvalue,
            ))
        tested = config.tested if config.tested in by_algo else None
        for other in config.baselines:
            if tested is not None and other in by_algo:
                w = stats.welch_greater(by_algo[tested], by_algo[other])
                diff = stats.mean_difference_interval(by_algo[tested], by_algo[other])
                tests.append(dict(run_dir=d.name, hypothesis=f"{algorithm_label(tested)} > {algorithm_label(other)}",
                                  mean_difference=diff.estimate, diff_low=diff.low, diff_high=diff.high,
                                  t=w.statistic, df=w.df, p_value=w.pvalue))
    return pd.DataFrame(rows), pd.DataFrame(tests)


def curves(run_dirs: Sequence[str | Path], *, max_episode: int | None = None, seed: int = 0) -> dict[str, list]:
    """{algorithm: [(run directory name, figures.Curve), ...]}: each run directory's
    learning curve per algorithm on the paper's episode schedule (τ-using algorithms at
    each config's main τ), mean and 95% bootstrap CI across seeds, up to the last
    evaluation every seed reached (or `max_episode`). Algorithms in first-seen order."""
    from vbdsqn_jax.report.figures import episode_curve

    out: dict[str, list] = {}
    for d in map(Path, run_dirs):
        tables = RunDir(d).tables()
        ev = tables.evaluations
        if "episode" not in schedules(ev):
            raise RunDirError(f"{d}: no evaluation every N training episodes (`eval_every_episodes: 0`), so no curve to draw.")
        ev = main_runs(tables.config, ev[ev["schedule"] == "episode"])
        if max_episode is not None:
            ev = ev[ev["episode"] <= max_episode]
        for algo, rows in ev.groupby("algorithm", sort=False):
            curve, _ = episode_curve(rows, "eval_return", "bootstrap", np.random.default_rng(seed))
            if curve is not None:
                out.setdefault(algo, []).append((d.name, curve))
    return out


def figure(run_dirs: Sequence[str | Path], path: str | Path, *, max_episode: int | None = None, seed: int = 0) -> Path:
    """`curves` drawn side by side: one panel per algorithm, one curve per run
    directory (one colour per directory across panels). Returns the path written."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    from vbdsqn_jax.report.figures import plot

    curves_ = curves(run_dirs, max_episode=max_episode, seed=seed)
    if not curves_:
        raise RunDirError("no run directory has an evaluation curve to draw.")
    colors = colormaps["tab10"]
    names = list(dict.fromkeys(n for panel in curves_.values() for n, _ in panel))
    fig = Figure(figsize=(4.2 * len(curves_), 3.8), layout="constrained")
    axes = fig.subplots(1, len(curves_), sharey=True, squeeze=False)[0]
    for ax, (algo, panel) in zip(axes, curves_.items()):
        for name, curve in panel:
            plot(ax, curve, colors(names.index(name) % 10), name, lw=1.4)
        ax.set_title(algorithm_label(algo))
        ax.set_xlabel("training episodes")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("evaluation return (mean and 95% bootstrap CI across seeds)", fontsize=8)
    path = Path(path)
    kind = path.suffix.lstrip(".").lower() or "png"
    if kind not in fig.canvas.get_supported_filetypes():
        raise RunDirError(f"--figure {path}: matplotlib cannot write .{kind} files; "
                          f"give one of {', '.join(sorted(fig.canvas.get_supported_filetypes()))}.")
    make_dirs(path.parent)
    atomic_write(path, lambda p: fig.savefig(p, dpi=120, format=kind))
    return path


def _f(x, spec: str = ".1f") -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def to_markdown(scores: pd.DataFrame, tests: pd.DataFrame, baseline: str) -> str:
    """The two tables as markdown, numbers formatted for reading."""
    shown = pd.DataFrame({
        "run directory": scores["run_dir"], "algorithm": scores["algorithm"], "runs": scores["runs"].astype(str),
        "mean ± std": [f"{_f(m)} ± {_f(s)}" for m, s in zip(scores["mean"], scores["std"])],
        "IQM [95% CI]": [f"{_f(i)} [{_f(lo)}, {_f(hi)}]" for i, lo, hi in zip(scores["iqm"], scores["ci_low"], scores["ci_high"])],
        "paper": scores["paper_mean"].map(_f),
        f"Δ vs {baseline}": scores["diff_vs_baseline"].map(lambda x: _f(x, "+.1f")),
        "p (Welch, two-sided)": scores["p_two_sided"].map(lambda x: _f(x, ".3g")),
    })
    out = [shown.to_markdown(index=False, disable_numparse=True)]
    if len(tests):
        shown = pd.DataFrame({
            "run directory": tests["run_dir"], "H1": tests["hypothesis"],
            "mean diff [95% CI]": [f"{_f(m, '+.1f')} [{_f(lo, '+.1f')}, {_f(hi, '+.1f')}]"
                                   for m, lo, hi in zip(tests["mean_difference"], tests["diff_low"], tests["diff_high"])],
            "Welch t": tests["t"].map(lambda x: _f(x, ".2f")), "p (one-sided)": tests["p_value"].map(lambda x: _f(x, ".3g")),
        })
        out += ["", shown.to_markdown(index=False, disable_numparse=True)]
    return "\n".join(out) + "\n"


def scoring_parser(prog: str, doc: str, run_dirs_help: str, out_help: str) -> argparse.ArgumentParser:
    """The arguments every command that scores run directories takes: the run
    directories, --window, --episodes and --out."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", help=run_dirs_help)
    parser.add_argument("--window", type=float, default=stats.DEFAULT_WINDOW, help="after-convergence window (default 0.2)")
    parser.add_argument("--episodes", type=int, help="score every run on its evaluations up to this training episode")
    parser.add_argument("--out", help=out_help)
    return parser


def write_out(path: str, text: str) -> int:
    """Writes the markdown of `--out` atomically: 0, or, when the file system refuses,
    one sentence and EXIT_WRITE_FAILED (the tables were printed already)."""
    try:
        atomic_write(Path(path), lambda p: p.write_text(text))
    except WriteError as err:
        print(f"error: {err}; the tables above are complete", file=sys.stderr)
        return EXIT_WRITE_FAILED
    return 0


def window_error(window: float) -> bool:
    """Says in one sentence, and returns True, if `window` is not a fraction in (0, 1]."""
    if 0 < window <= 1:
        return False
    print(f"error: --window is {window:g}, but it must be a fraction in (0, 1].", file=sys.stderr)
    return True


def main(argv: Sequence[str] | None = None) -> int:
    parser = scoring_parser("python -m vbdsqn_jax.report.compare", __doc__, "run directories written by the sweep",
                            "also write the tables to this markdown file")
    parser.add_argument("--baseline", help="the run directory the others are tested against (default: the first)")
    parser.add_argument("--figure", help="also draw the learning curves, one panel per algorithm, to this image file")
    args = parser.parse_args(argv)
    if window_error(args.window):
        return 2
    try:
        scores, tests = compare(args.run_dirs, args.baseline, window=args.window, max_episode=args.episodes)
    except RunDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    md = to_markdown(scores, tests, Path(args.baseline or args.run_dirs[0]).name)
    print(md)
    if args.out and write_out(args.out, md):
        return EXIT_WRITE_FAILED
    if args.figure:  # after the tables, so a figure that cannot be written costs nothing else
        try:
            print(f"figure: {figure(args.run_dirs, args.figure, max_episode=args.episodes)}")
        except RunDirError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except WriteError as err:
            print(f"error: {err}; the tables above are complete", file=sys.stderr)
            return EXIT_WRITE_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
