"""The report's tables: Table 2 (score after convergence), the IQM with bootstrap
CIs, Table 3 (one-sided tests), the per-τ scores; as CSV, markdown and report text."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd

from vbdsqn_jax import divergence, paper, stats
from vbdsqn_jax.report.context import Context, algorithm_label, legend, main_runs, uses_tau
from vbdsqn_jax.files import atomic_write
from vbdsqn_jax.rundir import RANDOM_CACHE, TABLES


def random_policy(ctx: Context) -> dict | None:
    """The random-policy baseline, from the cache beside the report or in the run
    directory when it was measured with the same settings, else measured and cached
    beside the report."""
    want = dict(env=ctx.c.env, episodes=ctx.random_episodes, seed=ctx.c.seed)
    if ctx.c.episode_cap is not None:  # caches written before the key existed stay valid
        want["episode_cap"] = ctx.c.episode_cap
    for cache in dict.fromkeys([ctx.out / RANDOM_CACHE, ctx.dir / RANDOM_CACHE]):
        if cache.is_file():
            try:
                cached = json.loads(cache.read_text())
                if all(cached.get(k) == v for k, v in want.items()):
                    return cached
            except (ValueError, OSError):
                pass  # a damaged cache is measured again
    from vbdsqn_jax import envs

    if ctx.c.env not in envs.names():
        ctx.notes.append(f"The random policy was not measured: env {ctx.c.env!r} is not in this installation's registry.")
        return None
    from vbdsqn_jax.baselines import random_policy_returns

    returns = random_policy_returns(ctx.c.env, ctx.random_episodes, ctx.c.seed, ctx.c.episode_cap)
    out = {**want, "mean": float(returns.mean()), "std": float(returns.std(ddof=1)), "returns": returns.tolist()}
    atomic_write(ctx.out / RANDOM_CACHE, lambda p: p.write_text(json.dumps(out, indent=1)))
    return out


def main_scores(ctx: Context) -> dict[str, np.ndarray]:
    main = main_runs(ctx.c, ctx.scores)
    return {a: main[main["algorithm"] == a].sort_values("seed")["score"].to_numpy() for a in ctx.algorithms if (main["algorithm"] == a).any()}


def table2(ctx: Context, scores: dict[str, np.ndarray], random: dict | None) -> pd.DataFrame:
    ref = paper.TABLE2.get(ctx.paper_env or "", {})
    rows = []
    if random is not None or "Random" in ref:
        p = ref.get("Random", (math.nan, None))
        rows.append(dict(
            algorithm="Random", runs=math.nan, episodes=random["episodes"] if random else math.nan,
            mean=random["mean"] if random else math.nan, std=random["std"] if random else math.nan,
            paper_mean=p[0], paper_std=math.nan if p[1] is None else p[1],
        ))
    first = main_runs(ctx.c, ctx.ev).sort_values("env_step", kind="stable").groupby("run").head(1)
    if len(first):
        x = first["eval_return"].to_numpy(dtype=float)
        rows.append(dict(
            algorithm="Untrained (first evaluation)", runs=len(x), episodes=math.nan,
            mean=float(x.mean()), std=float(x.std(ddof=1)) if len(x) > 1 else math.nan,
            paper_mean=math.nan, paper_std=math.nan,
        ))
    for algo, x in scores.items():
        p = ref.get(algorithm_label(algo), (math.nan, math.nan))
        rows.append(dict(
            algorithm=legend(ctx.c, algo), runs=len(x), episodes=math.nan,
            mean=float(x.mean()), std=float(x.std(ddof=1)) if len(x) > 1 else math.nan,
            paper_mean=p[0], paper_std=math.nan if p[1] is None else p[1],
        ))
    return pd.DataFrame(rows, columns=["algorithm", "runs", "episodes", "mean", "std", "paper_mean", "paper_std"])


def iqm_table(ctx: Context, scores: dict[str, np.ndarray]) -> pd.DataFrame:
    rows = []
    for algo, x in scores.items():
        i = stats.iqm_interval(x, reps=ctx.reps, rng=ctx.rng())
        rows.append(dict(algorithm=legend(ctx.c, algo), runs=len(x), iqm=i.estimate, ci_low=i.low, ci_high=i.high, mean=float(x.mean())))
    return pd.DataFrame(rows, columns=["algorithm", "runs", "iqm", "ci_low", "ci_high", "mean"])


def table3(ctx: Context, scores: dict[str, np.ndarray]) -> pd.DataFrame | None:
    tested = algorithm_label(ctx.c.tested)
    if ctx.tested not in scores:
        ctx.notes.append(f"The tested algorithm ({tested}, the config's `tested`) did not run, so Table 3 is skipped.")
        return None
    others = [a for a in ctx.c.baselines if a in scores]
    if not others:
        ctx.notes.append(f"None of the baselines ({', '.join(map(algorithm_label, ctx.c.baselines))}) ran, so Table 3 is skipped.")
        return None
    for a in ctx.c.baselines:
        if a not in scores:
            ctx.notes.append(f"No {algorithm_label(a)} runs, so Table 3 has no {tested} > {algorithm_label(a)} row.")
    ref = paper.TABLE3.get(ctx.paper_env or "", {})
    v = scores[ctx.tested]
    rows = []
    for a in others:
        x = scores[a]
        w = stats.welch_greater(v, x)
        poi = stats.probability_of_improvement(v, x, reps=ctx.reps, rng=ctx.rng())
        h, sig = ref.get(algorithm_label(a), (None, math.nan))
        rows.append(dict(
            hypothesis=f"{tested} > {algorithm_label(a)}", runs_tested=len(v), runs_other=len(x),
            mean_difference=float(v.mean() - x.mean()), t=w.statistic, df=w.df, p_value=w.pvalue,
            reject_at_0_05=(w.pvalue < paper.TABLE3_ALPHA) if not math.isnan(w.pvalue) else None,
            paper_H=h, paper_significance=sig,
            p_improvement=poi.estimate, p_improvement_low=poi.low, p_improvement_high=poi.high,
        ))
    if len(v) < 2 or any(len(scores[a]) < 2 for a in others):
        ctx.notes.append("With a single seed the t-test, std and confidence intervals are undefined (shown as —).")
    return pd.DataFrame(rows)


def tau_table(ctx: Context) -> pd.DataFrame | None:
    if len(ctx.taus) < 2 or ctx.tested is None or not uses_tau(ctx.tested):
        return None
    s = ctx.scores[ctx.scores["algorithm"] == ctx.tested]
    rows = []
    for tau in ctx.taus:
        x = s[np.isclose(s["tau"], tau)]["score"].to_numpy()
        i = stats.iqm_interval(x, reps=ctx.reps, rng=ctx.rng())
        rows.append(dict(tau=tau, main=math.isclose(tau, ctx.c.tau), runs=len(x), mean=float(x.mean()),
                         std=float(x.std(ddof=1)) if len(x) > 1 else math.nan, iqm=i.estimate, ci_low=i.low, ci_high=i.high))
    return pd.DataFrame(rows)


def write_table(ctx: Context, name: str, frame: pd.DataFrame, shown: pd.DataFrame) -> str:
    atomic_write(ctx.out / TABLES / f"{name}.csv", lambda p: frame.to_csv(p, index=False))
    md = shown.to_markdown(index=False, disable_numparse=True)
    atomic_write(ctx.out / TABLES / f"{name}.md", lambda p: p.write_text(md + "\n"))
    return md


def _formatter(spec: str, convert=float):
    """A cell formatter: `convert(x)` in format `spec`, "—" for None and NaN."""

    def fmt(x) -> str:
        return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(convert(x), spec)

    return fmt


def _diverged(ctx: Context) -> pd.DataFrame:
    return divergence.diverged(ctx.t.diagnostics, ctx.c)


def _divergence_marks(ctx: Context) -> dict[str, str]:
    """Table labels of the main runs' algorithms with a diverged run -> " †"."""
    d = main_runs(ctx.c, _diverged(ctx))
    return {legend(ctx.c, a): " †" for a in d["algorithm"].unique()}


def _divergence_note(ctx: Context) -> str:
    return "; ".join(divergence.describe(row, ctx.c) for row in _diverged(ctx).itertuples())


def tables_md(ctx: Context, scores: dict[str, np.ndarray], random: dict | None) -> list[str]:
    f1, fp, f2 = _formatter(".1f"), _formatter(".4g"), _formatter(".2f")
    fi = _formatter("d", int)
    pe = ctx.paper_env or "—"
    out = []

    t2 = table2(ctx, scores, random)
    marks = _divergence_marks(ctx)
    shown = pd.DataFrame({
        "algorithm": [a + marks.get(a, "") for a in t2["algorithm"]],
        "runs": [fi(x) if a != "Random" else f"{fi(e)} episodes" for a, x, e in zip(t2["algorithm"], t2["runs"], t2["episodes"])],
        "ours: mean": t2["mean"].map(f1), "ours: std": t2["std"].map(f1),
        f"paper ({pe}): mean": t2["paper_mean"].map(f1), "paper: std": t2["paper_std"].map(f1),
    })
    out += [f"## Table 2: score after convergence (last {ctx.window:.0%} of evaluation points per run)", "",
            write_table(ctx, "table2", t2, shown), ""]
    lines = []
    if random is not None:
        lines.append(f"Random: uniform random actions measured here ({random['episodes']} episodes); the paper's Random is as printed.")
    lines.append("Untrained: the first evaluation of every run in the table (the greedy policy of the initial network), across those runs.")
    if ctx.paper_env in paper.RANDOM_NOTES:
        lines.append(paper.RANDOM_NOTES[ctx.paper_env])
    if marks:
        lines.append(f"† Runs that diverged, left in the scores: {_divergence_note(ctx)}.")
    out += [" ".join(lines), ""]

    iq = iqm_table(ctx, scores)
    shown = pd.DataFrame({
        "algorithm": [a + marks.get(a, "") for a in iq["algorithm"]], "runs": iq["runs"].map(fi), "IQM": iq["iqm"].map(f1),
        "95% CI": [f"[{f1(lo)}, {f1(hi)}]" if not math.isnan(lo) else "—" for lo, hi in zip(iq["ci_low"], iq["ci_high"])],
        "mean": iq["mean"].map(f1),
    })
    out += ["## Interquartile mean (rliable)", "", write_table(ctx, "iqm", iq, shown), ""]

    t3 = table3(ctx, scores)
    if t3 is not None:
        shown = pd.DataFrame({
            "H1": t3["hypothesis"], "runs": [f"{a} vs {b}" for a, b in zip(t3["runs_tested"], t3["runs_other"])],
            "mean diff": t3["mean_difference"].map(f1), "Welch t": t3["t"].map(f2), "df": t3["df"].map(f1),
            "p (ours)": t3["p_value"].map(fp),
            "reject at 0.05": ["—" if r is None else ("yes" if r else "no") for r in t3["reject_at_0_05"]],
            f"paper ({pe}): (H, significance)": [f"({fi(h)}, {fp(s)})" if h is not None else "—"
                                                  for h, s in zip(t3["paper_H"], t3["paper_significance"])],
            "P(improvement) [95% CI]": [f"{f2(e)} [{f2(lo)}, {f2(hi)}]" if not math.isnan(lo) else f2(e)
                                        for e, lo, hi in zip(t3["p_improvement"], t3["p_improvement_low"], t3["p_improvement_high"])],
        })
        out += ["## Table 3: one-sided tests on the after-convergence scores", "", write_table(ctx, "table3", t3, shown), ""]
        if ctx.paper_env == "CartPole-v1":
            out += ["The paper prints H = 1 (reject) beside significance 0.17 and 0.28 for CartPole-v1; "
                    "read as p-values these would not reject at α = 0.05.", ""]

    tt = tau_table(ctx)
    if tt is not None:
        shown = pd.DataFrame({
            "τ": [f"{t:g}" + (" (main)" if m else "") for t, m in zip(tt["tau"], tt["main"])],
            "runs": tt["runs"].map(fi), "mean": tt["mean"].map(f1), "std": tt["std"].map(f1), "IQM": tt["iqm"].map(f1),
            "95% CI": [f"[{f1(lo)}, {f1(hi)}]" if not math.isnan(lo) else "—" for lo, hi in zip(tt["ci_low"], tt["ci_high"])],
        })
        out += [f"## {algorithm_label(ctx.tested)} after-convergence score per τ", "", write_table(ctx, "tau", tt, shown), ""]

    atomic_write(ctx.out / TABLES / "scores.csv", lambda p: ctx.scores.to_csv(p, index=False))
    out += [f"Per-run scores, with each run's n and window: [`{TABLES}/scores.csv`]({TABLES}/scores.csv).", ""]
    return out
