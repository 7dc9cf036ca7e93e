"""`python -m vbdsqn_jax.report.sensitivity`: scores and learning speed per value of a
hyperparameter, with their tests checked against scipy and a hand computation."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from test_report import GOOD, Q, S, V, synthetic_run

from vbdsqn_jax.report import sensitivity
from vbdsqn_jax.rundir import RunDirError

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
# Two algorithms × three learning rates; each directory sets its lr alone.
CELLS = {1e-4: {"dqn": Q, "vbdsqn": V}, 3e-4: {"dqn": S, "vbdsqn": Q}, 1e-3: {"dqn": V, "vbdsqn": S}}


def _dirs(tmp_path, **changes):
    return [synthetic_run(tmp_path, {("dqn", None): cell["dqn"], ("vbdsqn", 5.0): cell["vbdsqn"]}, name=f"lr{lr:g}",
                          lr=lr, **changes) for lr, cell in CELLS.items()]


def test_learning_speed_is_the_area_under_the_curve_over_its_episodes():
    curve = pd.DataFrame({"episode": [0, 10, 20, 30], "eval_return": [0.0, 10.0, 10.0, 40.0]})
    assert sensitivity.learning_speed(curve, 20) == pytest.approx((0.5 * 10 * 10 + 10 * 10) / 20)
    assert sensitivity.learning_speed(curve, 30) == pytest.approx((50 + 100 + 250) / 30)
    assert np.isnan(sensitivity.learning_speed(curve, 40))  # the run did not get there


def test_scores_per_value_and_the_one_way_tests_are_scipys(tmp_path):
    pooled = sensitivity.pool(_dirs(tmp_path), "lr", window=GOOD)
    assert sorted(pooled.runs["value"].unique()) == sorted(CELLS)
    table = sensitivity.per_value(pooled, reps=100).set_index(["algorithm", "value"])
    for lr, cell in CELLS.items():
        for algo, scores in cell.items():
            assert table.loc[(algo, lr), "mean"] == pytest.approx(np.mean(scores))
            assert table.loc[(algo, lr), "runs"] == len(scores)
    for algo in ("dqn", "vbdsqn"):
        groups = [CELLS[lr][algo] for lr in sorted(CELLS)]
        t = sensitivity.one_way(pooled.runs[pooled.runs["algorithm"] == algo])
        f, h = scipy.stats.f_oneway(*groups), scipy.stats.kruskal(*groups)
        np.testing.assert_allclose([t.f, t.p_anova, t.h, t.p_kruskal], [f.statistic, f.pvalue, h.statistic, h.pvalue])


def test_the_interaction_is_the_textbook_two_way_anova_on_a_balanced_design(tmp_path):
    rng = np.random.default_rng(0)
    n = 5
    cells = {(a, v): rng.normal(10 * i + (3 * j if a == "vbdsqn" else 0), 2.0, n)
             for i, v in enumerate((1e-4, 3e-4, 1e-3)) for j, a in enumerate(("dqn", "vbdsqn"))}
    runs = pd.DataFrame([dict(algorithm=a, value=v, seed=s, score=x) for (a, v), xs in cells.items()
                         for s, x in enumerate(xs)])
    got = sensitivity.two_way(runs, "vbdsqn", "dqn")
    y = {k: np.asarray(v) for k, v in cells.items()}
    grand = np.mean(np.concatenate(list(y.values())))
    a_mean = {a: np.mean([y[(a, v)] for v in (1e-4, 3e-4, 1e-3)]) for a in ("dqn", "vbdsqn")}
    v_mean = {v: np.mean([y[(a, v)] for a in ("dqn", "vbdsqn")]) for v in (1e-4, 3e-4, 1e-3)}
    ss_int = n * sum((y[(a, v)].mean() - a_mean[a] - v_mean[v] + grand) ** 2 for a, v in y)
    ss_res = sum(((y[k] - y[k].mean()) ** 2).sum() for k in y)
    df_int, df_res = 2, 6 * (n - 1)
    f_int = (ss_int / df_int) / (ss_res / df_res)
    assert (got.df_interaction, got.df_residual) == (df_int, df_res)
    assert got.f_interaction == pytest.approx(f_int)
    assert got.p_interaction == pytest.approx(scipy.stats.f.sf(f_int, df_int, df_res))
    ss_a = 3 * n * sum((a_mean[a] - grand) ** 2 for a in a_mean)
    assert got.f_algorithm == pytest.approx(ss_a / (ss_res / df_res))


def test_the_report_has_a_table_the_tests_and_a_figure(tmp_path, capsys):
    dirs = _dirs(tmp_path)
    out, fig = tmp_path / "lr.md", tmp_path / "lr.png"
    assert sensitivity.main([*map(str, dirs), "--key", "lr", "--window", str(GOOD), "--out", str(out),
                             "--figure", str(fig)]) == 0
    text = out.read_text()
    assert "## The after-convergence score" in text and "## The learning speed" in text
    f = scipy.stats.f_oneway(*(CELLS[lr]["dqn"] for lr in sorted(CELLS)))
    assert f"DQN: one-way ANOVA over the 3 values F(2, {len(Q + S + V) - 3}) = {f.statistic:.2f}" in text
    assert "VBDSQN against DQN, two-way ANOVA (algorithm × lr)" in text and "interaction F(2, " in text
    assert fig.read_bytes().startswith(b"\x89PNG")


def test_what_cannot_be_pooled_is_refused_in_one_sentence(tmp_path, capsys):
    dirs = _dirs(tmp_path)
    other = synthetic_run(tmp_path, {("dqn", None): Q}, name="other", lr=3e-3, gamma=0.9)
    for args, needle in [
        ([dirs[0], dirs[0], "--key", "lr"], "pass each run once"),
        ([dirs[0], other, "--key", "lr"], "trained with other gamma"),
        ([dirs[0], "--key", "hidden"], "is not a key a sensitivity sweeps"),
        ([dirs[0], "--key", "lr"], "one value only"),
        ([*dirs, "--key", "lr", "--speed-episodes", "10000"], "give at most that"),
    ]:
        code = sensitivity.main([*map(str, args), "--window", str(GOOD)])
        err = capsys.readouterr().err
        if needle == "one value only":  # a single value: a table, no test
            assert code == 0
            continue
        assert code == 2 and needle in err and err.count("\n") == 1, err


def test_a_grid_sweep_reports_its_sensitivity(tmp_path, capsys):
    from vbdsqn_jax.sweep import main

    out = tmp_path / "grid"
    assert main([str(CONFIGS / "smoke.yaml"), "--set", "grid={lr: [0.0001, 0.001]}", "total_steps=400", "--out", str(out),
                 "--no-progress", "--no-report"]) == 0
    capsys.readouterr()
    pooled = sensitivity.pool([out], "lr")
    assert sorted(pooled.runs["value"].unique()) == [1e-4, 1e-3]
    assert set(pooled.runs["algorithm"]) == {"dqn", "dsn", "vbdsqn"}
    assert (pooled.runs.groupby(["algorithm", "value"]).size() == 2).all()  # vbdsqn at the main τ only
    assert pooled.speed_episodes and np.isfinite(pooled.runs["speed"]).all()
    assert sensitivity.main([str(out), "--key", "lr"]) == 0
    assert "Sensitivity to lr" in capsys.readouterr().out
    with pytest.raises(RunDirError, match="no runs of"):
        sensitivity.pool([out], "lr", algorithms=["ddqn"])
