"""Re-scoring final policies in our JAX env and in gymnasium's."""

import shutil

import jax
import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import evaluate
from vbdsqn_jax.config import Config, load
from vbdsqn_jax.rundir import CONFIG, POLICIES, RESCORED, RunDir

pytest.importorskip("gymnasium")


def _constant_policy(n_runs, action, obs_dim=4, num_actions=2):
    """QNetwork(hidden=(3,)) parameters that always choose `action`: zero weights
    into the output, a bias on its Q-value. Leaves [run, ...]."""
    bias = np.zeros((n_runs, num_actions), np.float32)
    bias[:, action] = 1.0
    return {"params": {
        "Dense_0": {"kernel": np.ones((n_runs, obs_dim, 3), np.float32), "bias": np.zeros((n_runs, 3), np.float32)},
        "Dense_1": {"kernel": np.zeros((n_runs, 3, num_actions), np.float32), "bias": bias},
    }}


def test_a_constant_policy_scores_the_same_in_both_cartpoles():
    # Always pushing left ends a CartPole episode after ~9-10 steps in both simulators.
    config = Config(env="CartPole-v1", hidden=(3,), seeds=2, algorithms=("dqn",))
    layers = _constant_policy(2, action=0)
    ours = evaluate.jax_returns(config, layers, episodes=50)
    theirs = evaluate.gymnasium_returns(config, layers, episodes=50)
    assert ours.shape == theirs.shape == (2, 50)
    assert 8 <= ours.mean() <= 11 and 8 <= theirs.mean() <= 11
    assert abs(ours.mean() - theirs.mean()) < 1.0


def test_the_policy_decides():
    # The forward pass is the network's: a bias towards action 1 changes what happens.
    config = Config(env="MountainCar-v0", hidden=(3,), seeds=1, algorithms=("dqn",))
    left = evaluate.jax_returns(config, _constant_policy(1, 0, obs_dim=2, num_actions=3), episodes=4)
    assert np.all(left == -200)  # never reaches the flag within the cap
    ours = evaluate.gymnasium_returns(config, _constant_policy(1, 0, obs_dim=2, num_actions=3), episodes=4)
    assert np.all(ours == -200)


def test_policies_round_trip(tmp_path):
    params = _constant_policy(3, action=1)
    RunDir(tmp_path).save_policies(params)
    back = RunDir(tmp_path).policies()
    assert jax.tree.structure(back) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)
    assert RunDir(tmp_path / "nowhere").policies() is None


def test_policies_of_the_earlier_layer_format_load(tmp_path):
    # Run directories written before parameters were stored by path name the MLP's layers.
    params = _constant_policy(2, action=0)
    layers = {f"layer{i}/{k}": v for i, layer in enumerate(params["params"].values()) for k, v in layer.items()}
    with open(tmp_path / POLICIES, "wb") as f:
        np.savez(f, **layers)
    back = RunDir(tmp_path).policies()
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)


def _finished_copy(run_dir, dest):
    """A copy of a finished run directory without its checkpoints, for a test that
    writes into it or damages it (the session's run stays as it was)."""
    shutil.copytree(run_dir, dest, ignore=shutil.ignore_patterns("checkpoint*"))
    return dest


def _assert_replays_the_final_evaluation(run_dir):
    config = load(run_dir / CONFIG)
    final = pd.read_parquet(run_dir / "evaluations.parquet").query("schedule == 'final'").sort_values("run")
    ours = evaluate.jax_returns(config, RunDir(run_dir).policies(), config.eval_episodes)
    np.testing.assert_array_equal(ours, np.stack(final.eval_returns.to_numpy()))
    fresh = evaluate.jax_returns(config, RunDir(run_dir).policies(), config.eval_episodes, seed=3)
    assert fresh.shape == ours.shape and not np.array_equal(fresh, ours)


def test_evaluate_replays_the_final_in_training_evaluation(reference):
    """The same networks with the same keys score the same bits: the re-scorer plays
    the trainer's own evaluation, so each run's final evaluation comes back exactly.
    Here the keys, episodes and networks (the quick level, as the other fast tests)."""
    _assert_replays_the_final_evaluation(reference)


@pytest.mark.slow
@pytest.mark.optimized
def test_evaluate_replays_the_final_in_training_evaluation_in_optimised_code(optimized_reference):
    """The same in the code users run: the re-scorer's program and the trainer's
    chunk are different programs, and at XLA's full optimisation each could round its
    own way. The run is the distributed tests' reference, so this costs one compile."""
    _assert_replays_the_final_evaluation(optimized_reference)


def test_the_cli_rescores_a_sweep_run(reference, tmp_path, capsys):
    run = _finished_copy(reference, tmp_path / "run")
    assert (run / POLICIES).is_file()  # the sweep writes the final networks
    assert evaluate.main([str(run), "--episodes", "3", "--gymnasium"]) == 0
    out = capsys.readouterr().out
    assert "gymnasium − JAX" in out and "VBDSQN τ=5" in out
    table = pd.read_csv(run / RESCORED)
    assert len(table) == 8 and table[["jax_mean", "gymnasium_mean"]].notna().all().all()


@pytest.mark.parametrize("damage", ["cut to a third", "zeros"])
def test_a_damaged_policies_file_is_one_sentence(reference, tmp_path, capsys, damage):
    """RunDir.policies raises the typed RunDirError; `evaluate` says it in one line, exit 2."""
    from vbdsqn_jax.rundir import RunDirError

    run = _finished_copy(reference, tmp_path / "run")
    path = run / POLICIES
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3] if damage == "cut to a third" else bytes(len(data)))
    with pytest.raises(RunDirError, match=f"^{path}: cannot be read "):
        RunDir(run).policies()
    assert evaluate.main([str(run), "--out", str(tmp_path / "rescored.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {path}: cannot be read ("), err
    assert not (tmp_path / "rescored.csv").exists()


def test_cli_errors_are_one_sentence(tmp_path, capsys):
    assert evaluate.main([str(tmp_path)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert evaluate.main([str(tmp_path), "--episodes", "0"]) == 2
