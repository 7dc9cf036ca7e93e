"""Learning curves of the bfloat16-matmul mode beside float32, from two run directories.

    python -m vbdsqn_jax.sweep configs/quickstart.yaml --out runs/quickstart
    python -m vbdsqn_jax.sweep configs/quickstart.yaml --set matmul_dtype=bfloat16 --out runs/quickstart-bf16
    python benchmarks/bf16_learning.py runs/quickstart runs/quickstart-bf16

The two runs must share their config except `matmul_dtype` (same seeds, so the same
initial networks and environment draws). For every algorithm of the main τ it plots
the evaluation return against env steps (latest evaluation so far, mean ± 1 std
across seeds) for both dtypes, and tabulates the after-convergence score (the report's
Table 2 window) with a two-sided Welch test of equal means, and each run's wall time.
Writes benchmarks/results/bf16-learning.{md,png}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import scipy.stats  # noqa: E402

from vbdsqn_jax import rundir, stats  # noqa: E402
from vbdsqn_jax.report import _legend, _main_runs, _plot, _step_curve  # noqa: E402  (the report's own pieces)

RESULTS = Path(__file__).resolve().parent / "results"


def main_runs(tables: rundir.RunTables, schedules=("episode",)) -> pd.DataFrame:
    """Evaluations of the given schedules at the config's main τ (every algorithm)."""
    e = tables.evaluations
    return _main_runs(tables.config, e[e["schedule"].isin(schedules)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("float32_run")
    ap.add_argument("bfloat16_run")
    ap.add_argument("--window", type=float, default=stats.DEFAULT_WINDOW)
    ap.add_argument("--out", default=str(RESULTS / "bf16-learning"))
    a = ap.parse_args(argv)
    runs = {"float32": rundir.load_tables(a.float32_run), "bfloat16": rundir.load_tables(a.bfloat16_run)}
    c32, c16 = (dataclasses.replace(t.config, matmul_dtype="float32", name="") for t in runs.values())
    if c32 != c16:
        raise SystemExit("bf16_learning.py: the two runs' configs differ in more than matmul_dtype.")
    if runs["bfloat16"].config.matmul_dtype != "bfloat16":
        raise SystemExit("bf16_learning.py: the second run directory was not trained with matmul_dtype=bfloat16.")
    cfg = runs["float32"].config
    # Curves as the report draws them against env steps; scores on the episode schedule (Table 2).
    curve_rows = {d: main_runs(t, ("episode", "final")).drop_duplicates(["run", "env_step"], keep="last")
                  for d, t in runs.items()}
    score_rows = {d: main_runs(t) for d, t in runs.items()}
    algos = list(dict.fromkeys(score_rows["float32"]["algorithm"]))
    fig, axes = plt.subplots(1, len(algos), figsize=(4.2 * len(algos), 3.4), sharey=True, squeeze=False)
    rng = np.random.default_rng(0)
    rows = []
    for ax, alg in zip(axes[0], algos):
        scores = {}
        for dtype, color in (("float32", "tab:blue"), ("bfloat16", "tab:red")):
            ev = curve_rows[dtype]
            curve = _step_curve(ev[ev["algorithm"] == alg], "env_step", "eval_return", "std", rng)
            if curve is not None:
                _plot(ax, curve, color, dtype, steps=True)
            ev = score_rows[dtype]
            scores[dtype] = stats.after_convergence(ev[ev["algorithm"] == alg], a.window)["score"].to_numpy()
        p = scipy.stats.ttest_ind(scores["float32"], scores["bfloat16"], equal_var=False).pvalue
        rows.append({
            "algorithm": _legend(cfg, alg),
            "seeds": len(scores["float32"]),
            "float32 mean ± std": f"{scores['float32'].mean():.1f} ± {scores['float32'].std(ddof=1):.1f}",
            "bfloat16 mean ± std": f"{scores['bfloat16'].mean():.1f} ± {scores['bfloat16'].std(ddof=1):.1f}",
            "Welch p (two-sided)": f"{p:.2f}",
        })
        ax.set_title(rows[-1]["algorithm"])
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("evaluation return (greedy)")
    axes[0][0].legend(title="matmul inputs", loc="upper left")
    fig.suptitle(f"{cfg.env}: float32 vs bfloat16 matmuls (float32 accumulation and weights), mean ± 1 std")
    fig.tight_layout()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out.with_suffix(".png"), dpi=130)
    wall = {d: json.loads((Path(t.run_dir) / "status.json").read_text()).get("elapsed_s") for d, t in runs.items()}
    md = [
        f"## bfloat16 matmuls vs float32: {cfg.name or cfg.env}, {cfg.total_steps:,} env steps, {cfg.seeds} seeds",
        "",
        f"Runs: `{a.float32_run}` (float32) and `{a.bfloat16_run}` (bfloat16), same config and seeds. "
        f"Score: mean evaluation return over the last {a.window:.0%} of each run's evaluation points.",
        "",
        pd.DataFrame(rows).to_markdown(index=False),
        "",
        "Wall time of the whole sweep (s): " + ", ".join(f"{d} {w:.0f}" for d, w in wall.items() if w),
        "",
        f"![learning curves]({out.with_suffix('.png').name})",
        "",
    ]
    out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
