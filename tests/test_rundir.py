"""The run directory (`RunDir`): the tables' round trip and one-sentence errors."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import Config
from vbdsqn_jax.rundir import RunDir, RunDirError

ROOT = Path(__file__).resolve().parents[1]


def _saved(results, path):
    """Writes `results` as the run directory `path` and returns the path."""
    RunDir(path).save_results(results)
    return path


class FakeResults:
    """What `RunDir.save_results` reads from a `Results`: the config and three tables."""

    def __init__(self, config, evaluations, episodes, diagnostics):
        self.config = config
        self._tables = evaluations, episodes, diagnostics

    def evaluations(self):
        return self._tables[0]

    def episodes(self):
        return self._tables[1]

    def diagnostics(self):
        return self._tables[2]


def tiny_results():
    config = Config(env="CartPole-v1", algorithms=("dqn", "vbdsqn"), seeds=1, total_steps=100, tau_sweep=(2.0,))
    runs = dict(run=[0, 1, 2], algorithm=["dqn", "vbdsqn", "vbdsqn"], label=["DQN", "VBDSQN", "VBDSQN"], tau=[np.nan, 5.0, 2.0], seed=[0, 0, 0])
    ev = pd.DataFrame({**runs, "schedule": "episode", "episode": [0, 0, 0], "env_step": [0, 0, 0], "eval_return": [1.5, 2.0, 3.0],
                       "eval_std": [0.5, 0.0, 1.0], "eval_returns": [np.array([1.0, 2.0]), np.array([2.0, 2.0]), np.array([2.0, 4.0])]})
    ep = pd.DataFrame({**runs, "episode": [1, 1, 1], "return": [9.0, 10.0, 11.0], "length": [9, 10, 11], "end_step": [9, 10, 11]})
    di = pd.DataFrame({**runs, "env_step": [100] * 3, "updates": [50] * 3, "loss": [0.1] * 3, "beta": [0.0, 0.2, 0.3], "q": [1.0] * 3})
    return FakeResults(config, ev, ep, di)


def test_round_trip_keeps_config_tables_and_the_list_column(tmp_path):
    results = tiny_results()
    run_dir = _saved(results, tmp_path / "run")
    assert sorted(p.name for p in run_dir.iterdir()) == ["config.yaml", "diagnostics.parquet", "episodes.parquet", "evaluations.parquet"]
    t = RunDir(run_dir).tables()
    assert t.config == results.config
    ev = t.evaluations
    assert list(ev.columns) == list(results.evaluations().columns)
    np.testing.assert_array_equal(ev["eval_return"], [1.5, 2.0, 3.0])
    assert np.isnan(ev["tau"][0]) and ev["tau"][2] == 2.0
    for got, want in zip(ev["eval_returns"], results.evaluations()["eval_returns"]):
        assert isinstance(got, np.ndarray)
        np.testing.assert_array_equal(got, want)
    pd.testing.assert_frame_equal(t.episodes, results.episodes(), check_dtype=False)
    pd.testing.assert_frame_equal(t.diagnostics, results.diagnostics(), check_dtype=False)
    _saved(results, run_dir)  # rewriting in place (the sweep does, per chunk) leaves no temporaries
    assert not any(p.name.startswith(".") for p in run_dir.iterdir())


def _one_sentence(err: RunDirError, *words: str) -> None:
    text = str(err)
    assert "\n" not in text and text.endswith((".", ")."))
    for w in words:
        assert w in text


def test_missing_or_foreign_directories_raise_one_sentence(tmp_path):
    with pytest.raises(RunDirError) as e:
        RunDir(tmp_path / "nope").tables()
    _one_sentence(e.value, "nope", "no such directory")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirError) as e:
        RunDir(tmp_path / "empty").tables()
    _one_sentence(e.value, "not a run directory", "config.yaml")
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunDirError) as e:
        RunDir(tmp_path / "file").tables()
    _one_sentence(e.value, "not a directory")


def test_missing_damaged_or_incomplete_files_raise_one_sentence(tmp_path):
    run_dir = _saved(tiny_results(), tmp_path / "run")
    (run_dir / "episodes.parquet").unlink()
    with pytest.raises(RunDirError) as e:
        RunDir(run_dir).tables()
    _one_sentence(e.value, "missing episodes.parquet")

    run_dir = _saved(tiny_results(), tmp_path / "run2")
    (run_dir / "evaluations.parquet").write_bytes(b"not parquet")
    with pytest.raises(RunDirError) as e:
        RunDir(run_dir).tables()
    _one_sentence(e.value, "evaluations.parquet", "cannot be read as Parquet")

    run_dir = _saved(tiny_results(), tmp_path / "run3")
    tiny_results().diagnostics().drop(columns=["beta"]).to_parquet(run_dir / "diagnostics.parquet")
    with pytest.raises(RunDirError) as e:
        RunDir(run_dir).tables()
    _one_sentence(e.value, "diagnostics.parquet", "beta")

    run_dir = _saved(tiny_results(), tmp_path / "run4")
    (run_dir / "config.yaml").write_text("tau: -1\n")
    with pytest.raises(RunDirError) as e:
        RunDir(run_dir).tables()
    _one_sentence(e.value, "config.yaml", "tau")


# Run directories committed under docs/results/ from before three format changes: the
# readers keep them loading (CHANGELOG.md says what was dropped instead).
OLD_POLICIES = ROOT / "docs" / "results" / "readings" / "cartpole-default"
NO_BACKEND = ROOT / "docs" / "results" / "mountaincar-paper"


def test_policies_stored_by_layer_number_load_as_the_mlps_dense_layers():
    with np.load(OLD_POLICIES / "policies.npz") as data:
        assert all(k.startswith("layer") for k in data.files)  # the old naming, still committed
        kernel0 = data["layer0/kernel"]
    params = RunDir(OLD_POLICIES).policies()
    assert sorted(params["params"]) == ["Dense_0", "Dense_1", "Dense_2"]
    np.testing.assert_array_equal(params["params"]["Dense_0"]["kernel"], kernel0)


def test_a_config_from_before_the_backend_key_reports_the_jax_step():
    from vbdsqn_jax.config import load
    from vbdsqn_jax.report import _backend_line

    assert "backend" not in (NO_BACKEND / "config.yaml").read_text()
    config = load(NO_BACKEND / "config.yaml")
    assert config.backend == "auto"
    assert _backend_line(config).startswith("JAX (a run from before the backend was recorded")


def test_a_random_policy_cache_from_before_episode_cap_stays_valid_for_an_uncapped_run(tmp_path, monkeypatch):
    import json

    import vbdsqn_jax.baselines
    from vbdsqn_jax.report.context import Context
    from vbdsqn_jax.report.tables import random_policy

    cached = json.loads((OLD_POLICIES / "random_policy.json").read_text())
    assert "episode_cap" not in cached

    def measure(*args, **kwargs):
        raise AssertionError("the committed cache should have been used")

    monkeypatch.setattr(vbdsqn_jax.baselines, "random_policy_returns", measure)
    ctx = Context(RunDir(OLD_POLICIES).tables(), "std", 0.2, cached["episodes"], 100, out=tmp_path)
    assert ctx.c.episode_cap is None and random_policy(ctx)["returns"] == cached["returns"]
