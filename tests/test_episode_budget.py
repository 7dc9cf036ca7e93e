"""`total_episodes`: each run trains until it has that many training episodes, then
stops stepping and learning, masked inside the one compiled program."""

import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import Config, ConfigError, run_experiment

BASE = dict(
    env="CartPole-v1", algorithms=("dqn", "vbdsqn"), seeds=2, hidden=(16, 16), buffer_size=256, batch_size=8,
    learning_starts=50, target_period=20, eval_every_episodes=4, eval_episodes=2, eval_slots=4, episode_slots=32,
    chunk_steps=150, eps_decay_steps=400, devices=1,
)


def test_an_episode_budget_needs_a_stated_epsilon_schedule():
    with pytest.raises(ConfigError, match="eps_decay_steps") as err:
        Config(total_episodes=10)
    assert str(err.value).count(".") >= 1 and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="total_episodes"):
        Config(total_episodes=0, eps_decay_steps=100)


@pytest.mark.optimized
@pytest.mark.slow
def test_runs_stop_at_their_episode_budget_and_match_the_step_budget_run_until_then():
    budget = run_experiment(Config(**BASE, total_episodes=12, total_steps=5_000), progress=False)
    steps = run_experiment(Config(**BASE, total_steps=1_500), progress=False)
    ep = budget.episodes()
    # Every run has exactly its 12 episodes, and ends at a different env step.
    assert (ep.groupby("run").size() == 12).all()
    last = ep.groupby("run").end_step.max()
    assert last.nunique() > 1 and (last < 5_000).all()
    # A finished run stops learning: no update is logged after its last episode...
    diag = budget.diagnostics()
    assert (diag.groupby("run").env_step.max() <= last.reindex(diag.run.unique()).to_numpy() + BASE["chunk_steps"]).all()
    # ... and its final evaluation comes when its last episode ends.
    final = budget.evaluations().query("schedule == 'final'").set_index("run")
    np.testing.assert_array_equal(final.env_step.sort_index(), last.sort_index())
    assert (final.episode == 12).all()
    # Until a run's budget ends, it is the very run the step budget trains (same keys,
    # same arithmetic): the episode budget masks finished runs and changes nothing else.
    first = steps.episodes().groupby("run").head(12).reset_index(drop=True)
    covered = first.groupby("run").size() == 12  # runs the step budget took that far
    for run in covered[covered].index:
        pd.testing.assert_frame_equal(ep[ep.run == run].reset_index(drop=True), first[first.run == run].reset_index(drop=True))
    assert covered.sum() >= 2
    periodic = budget.evaluations().query("schedule == 'episode'")
    periodic_steps = steps.evaluations().query("schedule == 'episode' and episode <= 12")
    merged = periodic.merge(periodic_steps, on=["run", "episode"], suffixes=("", "_s"))
    merged = merged[merged.run.isin(covered[covered].index)]
    assert len(merged) > 0 and (merged.eval_return == merged.eval_return_s).all()


def test_the_report_states_the_episode_budget(tmp_path):
    from vbdsqn_jax import report
    from vbdsqn_jax.rundir import RunDir

    results = run_experiment(Config(**BASE, total_episodes=6, total_steps=5_000), progress=False)
    assert (results.episodes().groupby("run").size() == 6).all()  # each run stopped at its budget
    RunDir(tmp_path).save_results(results)
    text = report.write_report(tmp_path, reps=50).read_text()
    assert "6 training episodes per run (at most 5,000 env steps)" in text
    assert "provisional" not in text
