"""The report: a real tiny run end to end, known statistics on synthetic runs, edge cases, CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from vbdsqn_jax import Config, report, run_experiment
from vbdsqn_jax.rundir import RunDir


def _saved(results, path):
    """Writes `results` as the run directory `path` and returns the path."""
    RunDir(path).save_results(results)
    return path


PNG = b"\x89PNG\r\n\x1a\n"
ALL_FIGURES = {"learning_curve_episodes.png", "learning_curve_steps.png", "tau_sensitivity.png", "diagnostics.png", "training_returns.png"}


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG, path
    assert len(data) > 10_000, f"{path} is suspiciously small ({len(data)} bytes)"


class FakeResults:
    def __init__(self, config, evaluations, episodes, diagnostics):
        self.config, self._t = config, (evaluations, episodes, diagnostics)

    def evaluations(self):
        return self._t[0]

    def episodes(self):
        return self._t[1]

    def diagnostics(self):
        return self._t[2]


# ---------------------------------------------------------------------------------
# A real (tiny) run through the trainer.


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    config = Config(
        name="tiny", env="CartPole-v1", seeds=2, total_steps=600, chunk_steps=200, hidden=(16, 16), buffer_size=256,
        batch_size=8, learning_starts=50, target_period=20, eval_every_episodes=5, eval_episodes=2, eval_slots=4,
        episode_slots=64, tau_sweep=(1.0,),
    )
    results = run_experiment(config, progress=False)
    run_dir = _saved(results, tmp_path_factory.mktemp("real") / "run")
    path = report.write_report(run_dir, random_episodes=5, reps=200)
    return results, run_dir, path


def test_real_run_writes_report_figures_and_tables(real_run):
    results, run_dir, path = real_run
    assert path == run_dir / "report.md"
    text = path.read_text()
    for needle in ("# tiny: CartPole-v1", "Table 2", "Table 3", "Interquartile mean", "## Definitions"):
        assert needle in text
    assert {p.name for p in (run_dir / "figures").iterdir()} == ALL_FIGURES
    for name in ALL_FIGURES:
        assert f"](figures/{name})" in text
        assert_png(run_dir / "figures" / name)
    t2 = pd.read_csv(run_dir / "tables" / "table2.csv")
    assert list(t2["algorithm"]) == ["Random", "Untrained (first evaluation)", "DQN", "DSN", "VBDSQN (τ = 5)"]
    assert list(t2.columns) == ["algorithm", "runs", "episodes", "mean", "std", "paper_mean", "paper_std"]
    assert list(t2["paper_mean"].fillna(-1)) == [9.6, -1, 907.4, 918.9, 992.3]
    first = results.evaluations().query("schedule == 'episode' and episode == 0")
    first = first[first["algorithm"].ne("vbdsqn") | first["tau"].eq(5.0)]
    assert t2["mean"][1] == pytest.approx(first["eval_return"].mean())
    loaded = RunDir(run_dir).tables().evaluations
    expected = results.evaluations()
    pd.testing.assert_frame_equal(loaded.drop(columns="eval_returns"), expected.drop(columns="eval_returns"), check_dtype=False)
    for got, want in zip(loaded["eval_returns"], expected["eval_returns"]):
        np.testing.assert_array_equal(got, want)
    t3 = pd.read_csv(run_dir / "tables" / "table3.csv")
    assert list(t3["hypothesis"]) == ["VBDSQN > DQN", "VBDSQN > DSN"]
    assert list(t3["paper_significance"]) == [0.1728, 0.2822]
    assert len(pd.read_csv(run_dir / "tables" / "tau.csv")) == 2
    assert len(pd.read_csv(run_dir / "tables" / "scores.csv")) == len(results.runs)
    for name in ("table2", "table3", "iqm", "tau"):
        assert (run_dir / "tables" / f"{name}.md").read_text().startswith("|")
    cached = json.loads((run_dir / "random_policy.json").read_text())
    assert cached["env"] == "CartPole-v1" and len(cached["returns"]) == 5
    assert t2["mean"][0] == pytest.approx(np.mean(cached["returns"]))


def test_the_random_baseline_is_measured_once_then_read_from_the_cache(real_run, monkeypatch):
    _, run_dir, _ = real_run
    import vbdsqn_jax.baselines

    def fail(*args, **kwargs):
        raise AssertionError("the cached random-policy returns should have been used")

    monkeypatch.setattr(vbdsqn_jax.baselines, "random_policy_returns", fail)
    report.write_report(run_dir, random_episodes=5, reps=100, ci="bootstrap")
    assert "95% bootstrap CI" in (run_dir / "report.md").read_text()


# ---------------------------------------------------------------------------------
# Synthetic runs with known after-convergence scores.

GOOD = 0.2  # window


def synthetic_run(tmp_path, scores, *, points=10, schedule="episode", taus=(5.0,), random_episodes=4, name="run",
                  **config_changes):
    """A run directory whose run (algorithm, tau, seed) has after-convergence score s.

    Each run has `points` evaluations: zeros, then 1e4 just before the window, then
    s − 1 and s + 1 — so with window 0.2 and 10 points only a correct window gives s.
    A "final" row of −1e4 must be ignored.
    """
    algorithms = tuple(dict.fromkeys(a for a, _ in scores))
    seeds = max(len(v) for v in scores.values())
    config = Config(
        name="synthetic", env="CartPole-v1", algorithms=algorithms, seeds=seeds, total_steps=10_000, tau=taus[0],
        tau_sweep=tuple(taus[1:]), eval_episodes=2,
        eval_every_episodes=10 if schedule == "episode" else 0, eval_every_steps=0 if schedule == "episode" else 1000,
        **config_changes,
    )
    ev, ep, di = [], [], []
    run = 0
    for (algo, tau), values in scores.items():
        for seed, s in enumerate(values):
            ret = np.r_[np.zeros(points - 3), 1e4, s - 1, s + 1]
            base = dict(run=run, algorithm=algo, label=algo.upper(), tau=np.nan if tau is None else tau, seed=seed)
            for i, r in enumerate(ret):
                ev.append({**base, "schedule": schedule, "episode": 10 * i, "env_step": 1000 * i, "eval_return": r,
                           "eval_std": 0.0, "eval_returns": np.array([r, r])})
            ev.append({**base, "schedule": "final", "episode": 10 * points, "env_step": 10_000, "eval_return": -1e4,
                       "eval_std": 0.0, "eval_returns": np.array([-1e4, -1e4])})
            for i in range(1, 41):
                ep.append({**base, "episode": i, "return": float(i + seed), "length": i, "end_step": 250 * i})
            for k in range(1, 6):
                beta = 0.1 * k / (tau or 1.0) if algo == "vbdsqn" else float(algo == "dsn")
                di.append({**base, "env_step": 2000 * k, "updates": 2000, "loss": 0.1, "beta": beta, "q": float(k)})
            run += 1
    results = FakeResults(config, pd.DataFrame(ev), pd.DataFrame(ep), pd.DataFrame(di))
    run_dir = _saved(results, tmp_path / name)
    rs = np.arange(random_episodes, dtype=float) + 10.0
    random = dict(env="CartPole-v1", episodes=random_episodes, seed=0, mean=rs.mean(), std=rs.std(ddof=1), returns=rs.tolist())
    (run_dir / "random_policy.json").write_text(json.dumps(random))
    return run_dir


V = [250.0, 245.0, 260.0, 240.0, 255.0, 252.0]
Q = [200.0, 230.0, 190.0, 215.0, 205.0]
S = [100.0, 300.0, 150.0, 280.0, 120.0, 140.0, 310.0]


def test_tables_hold_the_known_scores_tests_and_iqm(tmp_path):
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("dsn", None): S, ("vbdsqn", 5.0): V, ("vbdsqn", 1.0): [10.0, 20.0]}, taus=(5.0, 1.0))
    report.write_report(run_dir, window=GOOD, random_episodes=4, reps=500)
    t2 = pd.read_csv(run_dir / "tables" / "table2.csv").set_index("algorithm")
    for label, x in (("DQN", Q), ("DSN", S), ("VBDSQN (τ = 5)", V)):
        assert t2.loc[label, "mean"] == pytest.approx(np.mean(x))
        assert t2.loc[label, "std"] == pytest.approx(np.std(x, ddof=1))
        assert t2.loc[label, "runs"] == len(x)
    assert t2.loc["Random", "mean"] == pytest.approx(11.5)  # from the cache
    assert t2.loc["Untrained (first evaluation)", "mean"] == 0.0

    t3 = pd.read_csv(run_dir / "tables" / "table3.csv").set_index("hypothesis")
    for label, x in (("DQN", Q), ("DSN", S)):
        want = scipy.stats.ttest_ind(V, x, equal_var=False, alternative="greater")
        assert t3.loc[f"VBDSQN > {label}", "p_value"] == pytest.approx(want.pvalue)
        assert t3.loc[f"VBDSQN > {label}", "t"] == pytest.approx(want.statistic)
        u = scipy.stats.mannwhitneyu(V, x, alternative="greater").statistic
        assert t3.loc[f"VBDSQN > {label}", "p_improvement"] == pytest.approx(u / (len(V) * len(x)))
    assert bool(t3.loc["VBDSQN > DQN", "reject_at_0_05"]) is True

    iq = pd.read_csv(run_dir / "tables" / "iqm.csv").set_index("algorithm")
    for label, x in (("DQN", Q), ("DSN", S), ("VBDSQN (τ = 5)", V)):
        assert iq.loc[label, "iqm"] == pytest.approx(scipy.stats.trim_mean(x, 0.25))
        assert iq.loc[label, "ci_low"] <= iq.loc[label, "iqm"] <= iq.loc[label, "ci_high"]

    tau = pd.read_csv(run_dir / "tables" / "tau.csv").set_index("tau")
    assert tau.loc[1.0, "mean"] == pytest.approx(15.0) and tau.loc[5.0, "mean"] == pytest.approx(np.mean(V))
    text = (run_dir / "report.md").read_text()
    assert "k = max(1, ⌈0.2 · n⌉)" in text
    assert "| VBDSQN > DQN" in text


def test_a_wider_window_changes_the_scores(tmp_path):
    run_dir = synthetic_run(tmp_path, {("dqn", None): [100.0, 200.0], ("vbdsqn", 5.0): [300.0, 400.0]})
    report.write_report(run_dir, window=0.3, random_episodes=4, reps=100)  # k = 3 includes the 1e4 point
    t2 = pd.read_csv(run_dir / "tables" / "table2.csv").set_index("algorithm")
    assert t2.loc["DQN", "mean"] == pytest.approx((1e4 + 2 * 150.0) / 3)


def test_single_seed_reports_undefined_statistics_without_crashing(tmp_path):
    run_dir = synthetic_run(tmp_path, {("dqn", None): [100.0], ("dsn", None): [120.0], ("vbdsqn", 5.0): [150.0]})
    report.write_report(run_dir, random_episodes=4, reps=100, ci="bootstrap")
    t2 = pd.read_csv(run_dir / "tables" / "table2.csv").set_index("algorithm")
    assert t2.loc["DQN", "mean"] == 100.0 and math.isnan(t2.loc["DQN", "std"])
    t3 = pd.read_csv(run_dir / "tables" / "table3.csv")
    assert t3["p_value"].isna().all()
    text = (run_dir / "report.md").read_text()
    assert "single seed" in text
    for name in ALL_FIGURES - {"tau_sensitivity.png"}:
        assert_png(run_dir / "figures" / name)


def test_without_vbdsqn_table3_and_tau_figure_are_skipped_with_notes(tmp_path):
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("dsn", None): S})
    report.write_report(run_dir, random_episodes=4, reps=100)
    assert not (run_dir / "tables" / "table3.csv").exists()
    assert not (run_dir / "figures" / "tau_sensitivity.png").exists()
    text = (run_dir / "report.md").read_text()
    assert "The tested algorithm (VBDSQN, the config's `tested`) did not run, so Table 3 is skipped" in text
    assert "## Table 3" not in text


def test_the_comparison_is_the_configs(tmp_path):
    # `tested` and `baselines` decide Table 3: here DSN against DQN, with VBDSQN ignored.
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("dsn", None): S, ("vbdsqn", 5.0): V},
                            tested="dsn", baselines=("dqn",))
    report.write_report(run_dir, random_episodes=4, reps=100)
    table3 = pd.read_csv(run_dir / "tables" / "table3.csv")
    assert list(table3.hypothesis) == ["DSN > DQN"]
    assert "P(DSN > X)" in (run_dir / "report.md").read_text()


def test_one_tau_skips_the_sensitivity_figure_with_a_note(tmp_path):
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V})
    report.write_report(run_dir, random_episodes=4, reps=100)
    assert not (run_dir / "figures" / "tau_sensitivity.png").exists()
    text = (run_dir / "report.md").read_text()
    assert "one τ only" in text
    assert "no VBDSQN > DSN row" in text
    assert len(pd.read_csv(run_dir / "tables" / "table3.csv")) == 1


def test_step_schedule_only_has_no_episode_figure_but_the_same_statistics(tmp_path):
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V, ("vbdsqn", 1.0): V}, schedule="step", taus=(5.0, 1.0))
    report.write_report(run_dir, random_episodes=4, reps=100)
    figures = {p.name for p in (run_dir / "figures").iterdir()}
    assert "learning_curve_episodes.png" not in figures
    assert {"learning_curve_steps.png", "tau_sensitivity.png"} <= figures
    assert "No episode-based evaluation schedule" in (run_dir / "report.md").read_text()
    t2 = pd.read_csv(run_dir / "tables" / "table2.csv").set_index("algorithm")
    assert t2.loc["VBDSQN (τ = 5)", "mean"] == pytest.approx(np.mean(V))


# ---------------------------------------------------------------------------------
# The command line.


def assert_one_sentence_error(rc, err, *words):
    assert rc == 2
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0]


def test_cli_missing_directory_is_exit_2_with_one_sentence(tmp_path, capsys):
    # `python -m vbdsqn_jax.report` is `sys.exit(main())`; test_write_faults.py's
    # read-only tests run that entry point as `python -m` does (exit 2, no traceback).
    assert report.main([str(tmp_path / "missing")]) == 2
    assert_one_sentence_error(2, capsys.readouterr().err, "missing", "no such directory")


def test_cli_bad_inputs_are_exit_2_with_one_sentence(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert report.main([str(tmp_path / "empty")]) == 2
    assert_one_sentence_error(2, capsys.readouterr().err, "not a run directory")
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V})
    (run_dir / "diagnostics.parquet").unlink()
    assert report.main([str(run_dir)]) == 2
    assert_one_sentence_error(2, capsys.readouterr().err, "missing diagnostics.parquet")
    assert report.main([str(tmp_path / "empty"), "--window", "0"]) == 2
    assert_one_sentence_error(2, capsys.readouterr().err, "--window", "(0, 1]")


def test_cli_regenerates_a_report(tmp_path, capsys):
    run_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V})
    assert report.main([str(run_dir), "--ci", "bootstrap", "--window", "0.2", "--random-episodes", "4"]) == 0
    assert capsys.readouterr().out.strip() == str(run_dir / "report.md")
    assert (run_dir / "report.md").is_file()


def test_compare_scores_run_directories_against_a_baseline(tmp_path, capsys):
    from scipy.stats import ttest_ind

    from vbdsqn_jax.report import compare

    base = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V, ("vbdsqn", 1.0): [1e5, 1e5]},
                         taus=(5.0, 1.0), name="base")
    other = synthetic_run(tmp_path, {("dqn", None): S, ("vbdsqn", 5.0): Q}, name="other")
    scores, tests = compare.compare([base, other])
    row = scores.set_index(["run_dir", "algorithm"])
    # Scored at the main τ only (the τ = 1 runs would pull VBDSQN's mean to 1e5).
    np.testing.assert_allclose(row.loc[("base", "VBDSQN"), "mean"], np.mean(V))
    np.testing.assert_allclose(row.loc[("other", "DQN"), "diff_vs_baseline"], np.mean(S) - np.mean(Q))
    np.testing.assert_allclose(row.loc[("other", "DQN"), "p_two_sided"], ttest_ind(S, Q, equal_var=False).pvalue)
    assert np.isnan(row.loc[("base", "DQN"), "p_two_sided"])  # the baseline is not tested against itself
    assert row.loc[("base", "DQN"), "paper_mean"] == 907.4
    t3 = tests.set_index(["run_dir", "hypothesis"])
    np.testing.assert_allclose(t3.loc[("base", "VBDSQN > DQN"), "p_value"],
                               ttest_ind(V, Q, equal_var=False, alternative="greater").pvalue)
    ci = ttest_ind(V, Q, equal_var=False).confidence_interval(0.95)
    np.testing.assert_allclose(t3.loc[("base", "VBDSQN > DQN"), ["diff_low", "diff_high"]].to_numpy(float), [ci.low, ci.high])
    assert compare.main([str(base), str(other), "--out", str(tmp_path / "c.md")]) == 0
    assert f"| VBDSQN > DQN | {np.mean(V) - np.mean(Q):+.1f} [{ci.low:+.1f}, {ci.high:+.1f}] |" in (tmp_path / "c.md").read_text()
    assert compare.main([str(tmp_path / "missing")]) == 2
    assert "error:" in capsys.readouterr().err
    # The first 60 training episodes: points 0..6, whose last 20 % (2 points) are 0 and 0.
    early, _ = compare.compare([other], max_episode=60)
    np.testing.assert_array_equal(early["mean"], 0.0)
    assert compare.main([str(other), "--episodes", "1000"]) == 2
    assert "ended before training episode 1,000" in capsys.readouterr().err


def test_tau_pools_directories_and_tests_the_per_tau_groups(tmp_path, capsys):
    """A main run and a τ sweep trained apart are pooled into one τ test; its numbers
    are scipy's on the known groups (τ = 1: S, 2: Q, 5: V)."""
    from vbdsqn_jax.report import tau

    main_dir = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V}, name="main")
    sweep = synthetic_run(tmp_path, {("vbdsqn", 1.0): S, ("vbdsqn", 2.0): Q}, taus=(1.0, 2.0), name="sweep")
    algorithm, scores = tau.tau_scores([main_dir, sweep], window=GOOD)
    assert algorithm == "vbdsqn" and sorted(scores.tau.unique()) == [1.0, 2.0, 5.0] and len(scores) == len(S + Q + V)
    test = tau.tau_test(scores)
    want_f, want_h = scipy.stats.f_oneway(S, Q, V), scipy.stats.kruskal(S, Q, V)
    assert (test.groups, test.runs) == (3, len(S + Q + V))
    np.testing.assert_allclose([test.f, test.p_anova, test.h, test.p_kruskal],
                               [want_f.statistic, want_f.pvalue, want_h.statistic, want_h.pvalue])
    assert test.spread == pytest.approx(np.mean(V) - np.mean(S))  # the highest per-τ mean and the lowest
    table = tau.per_tau(scores, reps=100).set_index("tau")
    assert table.loc[1.0, "run_dir"] == "sweep" and table.loc[5.0, "run_dir"] == "main"
    np.testing.assert_allclose(table["mean"], [np.mean(S), np.mean(Q), np.mean(V)])
    assert tau.main([str(main_dir), str(sweep), "--window", str(GOOD), "--out", str(tmp_path / "t.md")]) == 0
    text = (tmp_path / "t.md").read_text()
    assert f"F(2, {len(S + Q + V) - 3}) = {want_f.statistic:.2f}, p = {want_f.pvalue:.3g}" in text


def test_tau_refuses_what_cannot_be_pooled_in_one_sentence(tmp_path, capsys):
    from vbdsqn_jax.report import tau

    main_dir = synthetic_run(tmp_path, {("vbdsqn", 5.0): V}, name="main")
    other = synthetic_run(tmp_path, {("vbdsqn", 1.0): S}, taus=(1.0,), name="other", gamma=0.9)
    for args, needle in [
        ([main_dir, main_dir], "pass each run once"),
        ([main_dir, other], "trained with other gamma"),
        ([main_dir], "one τ only"),
        ([main_dir, "--algorithm", "dqn"], "dqn has no τ"),
    ]:
        assert tau.main(list(map(str, args))) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, err


def test_compare_figure_has_a_panel_per_algorithm_and_a_curve_per_directory(tmp_path, capsys):
    from vbdsqn_jax.report import compare

    base = synthetic_run(tmp_path, {("dqn", None): Q, ("vbdsqn", 5.0): V, ("vbdsqn", 1.0): [1e5, 1e5]},
                         taus=(5.0, 1.0), name="base")
    other = synthetic_run(tmp_path, {("dqn", None): S}, name="other")
    panels = compare.curves([base, other])
    assert list(panels) == ["dqn", "vbdsqn"]
    assert [name for name, _ in panels["dqn"]] == ["base", "other"]
    assert [name for name, _ in panels["vbdsqn"]] == ["base"]
    # The main τ only: the τ = 1 runs (ending at 1e5 ± 1) are not in VBDSQN's curve.
    np.testing.assert_allclose(panels["vbdsqn"][0][1].mean[-1], np.mean(V) + 1)
    assert compare.curves([other], max_episode=60)["dqn"][0][1].x.max() <= 60
    out = tmp_path / "figs" / "curves.png"
    assert compare.main([str(base), str(other), "--figure", str(out)]) == 0
    assert out.stat().st_size > 0 and f"figure: {out}" in capsys.readouterr().out
    assert compare.main([str(base), "--figure", str(tmp_path / "curves.nosuchformat")]) == 2
    err = capsys.readouterr().err
    assert "matplotlib cannot write .nosuchformat files" in err and not (tmp_path / "curves.nosuchformat").exists()


def _prefix_of(partial: pd.DataFrame, full: pd.DataFrame, keys: list[str]) -> None:
    """Every row of `partial` is the row of `full` with the same keys, value for value."""
    assert len(partial) > 0
    joined = partial.merge(full, on=keys, how="left", suffixes=("", "_full"), indicator=True)
    assert (joined["_merge"] == "both").all()
    for column in partial.columns.difference(keys):
        if column in ("eval_returns",):
            continue
        np.testing.assert_array_equal(joined[column].to_numpy(), joined[f"{column}_full"].to_numpy(), err_msg=column)


def test_a_stopped_sweep_gets_a_partial_report_of_its_checkpoint(stopped, reference, tmp_path, capsys):
    """A sweep with a checkpoint but no tables: `report` writes a partial report into
    RUN_DIR/partial, from the checkpoint's records, and says how far it is; the commands
    that need finished tables say it has not finished."""
    from vbdsqn_jax.rundir import RunDirError

    with pytest.raises(RunDirError, match="its sweep has not finished .* writes a partial report"):
        RunDir(stopped).tables()
    run_dir = tmp_path / "run"
    import shutil

    shutil.copytree(stopped, run_dir)
    assert report.main([str(run_dir)]) == 0
    assert capsys.readouterr().out.strip() == str(run_dir / "partial" / "report.md")
    text = (run_dir / "partial" / "report.md").read_text()
    assert f"**Partial report** of a sweep that was stopped (`python -m vbdsqn_jax.sweep --resume {run_dir}` continues it)" in text
    assert "from its checkpoint `checkpoint.npz` at env step 120 " in text  # 3 chunks of 40 steps
    assert not (run_dir / "report.md").exists()  # the sweep's own report stays the sweep's
    tables = RunDir(run_dir).tables(partial=True)
    full = RunDir(reference).tables()
    _prefix_of(tables.evaluations, full.evaluations, ["run", "schedule", "env_step"])
    _prefix_of(tables.episodes, full.episodes, ["run", "episode"])
    _prefix_of(tables.diagnostics, full.diagnostics, ["run", "env_step"])
    assert tables.partial.env_step == 120 and not tables.partial.training


def test_a_sweep_still_training_gets_a_partial_report_and_finishes_undisturbed(reference, tmp_path):
    """The report of a live sweep (paused with SIGSTOP after its first checkpoints, so it
    holds its lock and is mid-run): a partial report; the sweep then ends as an
    undisturbed one, with the same tables as `reference`, and removes the partial report."""
    import signal
    import time

    from smoke_runs import MANY_CHUNKS, QUIET, SMOKE

    run_dir = tmp_path / "run"
    sweep = subprocess.Popen([sys.executable, "-m", "vbdsqn_jax.sweep", str(SMOKE), "--set", *MANY_CHUNKS,
                              "--out", str(run_dir), *QUIET], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (run_dir / "checkpoint.prev.npz").is_file() and sweep.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        sweep.send_signal(signal.SIGSTOP)
        assert sweep.poll() is None, "the sweep ended before the report could be taken"
        # In this process: the claim is about the run directory a live sweep holds (the
        # `python -m` entry point is run in test_write_faults.py's read-only tests).
        assert report.main([str(run_dir)]) == 0
        text = (run_dir / "partial" / "report.md").read_text()
        assert "**Partial report** of a sweep that is still training" in text
        assert not (run_dir / "report.md").exists()
    finally:
        sweep.send_signal(signal.SIGCONT)
    assert sweep.wait(timeout=300) == 0, sweep.stderr.read()
    assert not (run_dir / "partial").exists()  # the full results replace it
    ours, theirs = RunDir(run_dir).tables(), RunDir(reference).tables()
    for name in ("evaluations", "episodes", "diagnostics"):
        a, b = getattr(ours, name), getattr(theirs, name)
        pd.testing.assert_frame_equal(a.drop(columns=["eval_returns"], errors="ignore"),
                                      b.drop(columns=["eval_returns"], errors="ignore"))
