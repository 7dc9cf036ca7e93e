"""The evaluation protocol (`vbdsqn_jax.evaluation`): schedules, snapshots, records, table."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from test_train import tiny

from vbdsqn_jax import evaluation, run_experiment
from vbdsqn_jax.report.context import schedules
from vbdsqn_jax.rundir import COLUMNS, EVALUATIONS, RUN_COLUMNS, RunDir
from vbdsqn_jax.runs import make_budget, make_hparams, run_specs

# test_train's tiny config: its program is theirs, compiled once a test session.
TINY = tiny()


def _moment(config, **at):
    hp = make_hparams(config, run_specs(config))
    one = type(hp)(**{f.name: getattr(hp, f.name)[0] for f in dataclasses.fields(hp)})
    values = dict(done=jnp.bool_(False), episodes=jnp.int32(0), step=jnp.int32(1)) | at
    return evaluation.Moment(one, make_budget(config), values["done"], values["episodes"], values["step"],
                             config.episode_budget)


def test_each_schedule_sets_its_own_bit():
    c = TINY.replace(eval_every_steps=100)
    assert [evaluation.bit(n) for n in evaluation.names()] == [1, 2, 4]
    assert int(evaluation.flags(_moment(c, step=jnp.int32(7)))) == 0
    assert int(evaluation.flags(_moment(c, done=jnp.bool_(True), episodes=jnp.int32(10), step=jnp.int32(7)))) == 1
    assert int(evaluation.flags(_moment(c, done=jnp.bool_(True), episodes=jnp.int32(9), step=jnp.int32(7)))) == 0
    assert int(evaluation.flags(_moment(c, step=jnp.int32(200)))) == 2
    assert int(evaluation.flags(_moment(c, step=jnp.int32(300)))) == 2 | 4  # the last step is also a step point
    assert int(evaluation.first_flags(_moment(c).hp)) == 1 | 2  # the untrained policy: point 0 of both periodic ones
    assert int(evaluation.flags(_moment(c.replace(eval_final=False), step=jnp.int32(300)))) == 2
    with pytest.raises(KeyError, match="the schedules are episode, step, final"):
        evaluation.bit("weekly")


def test_the_evaluations_table_has_the_columns_the_run_directory_names():
    results = run_experiment(TINY, progress=False)
    ev = results.evaluations()
    assert list(ev.columns) == COLUMNS[EVALUATIONS] == [*RUN_COLUMNS, *evaluation.COLUMNS]
    empty = evaluation.table({c: [] for c in ("run", "episode", "env_step", "flags", "returns")},
                             results._run_columns)
    assert list(empty.columns) == list(ev.columns) and len(empty) == 0


def test_a_schedule_added_in_the_evaluation_module_alone_is_trained_recorded_and_tabled(monkeypatch, tmp_path):
    """One `Schedule` in `evaluation.SCHEDULES`, and nothing else: the trainer takes its
    snapshots, the records, the run directory and the report carry it, and the other
    schedules' points keep their bits."""
    before = run_experiment(TINY, progress=False).evaluations()
    at_learning = evaluation.Schedule("learning_start", lambda m: m.step == m.budget.learning_starts)
    monkeypatch.setattr(evaluation, "SCHEDULES", (*evaluation.SCHEDULES, at_learning))
    results = run_experiment(TINY, progress=False)
    ev = results.evaluations()
    new = ev[ev.schedule == "learning_start"]
    assert len(new) == len(results.runs) and (new.env_step == TINY.learning_starts).all()
    assert np.isfinite(new.eval_return).all() and (new.eval_returns.map(len) == TINY.eval_episodes).all()
    old = ev[ev.schedule != "learning_start"].reset_index(drop=True)
    pd.testing.assert_frame_equal(old.drop(columns="eval_returns"), before.drop(columns="eval_returns"))
    run_dir = RunDir(tmp_path / "run")
    run_dir.save_results(results)
    back = run_dir.tables().evaluations
    assert (back.schedule == "learning_start").sum() == len(new)
    assert schedules(back) == ["episode", "final", "learning_start"]  # in the registry's order
