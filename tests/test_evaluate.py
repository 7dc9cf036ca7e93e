"""Re-scoring final policies in our JAX env and in gymnasium's."""

import numpy as np
import pandas as pd
import pytest

from vbdsqn_jax import evaluate
from vbdsqn_jax.config import Config
from vbdsqn_jax.rundir import POLICIES, load_policies, save_policies

from test_sweep import reference  # noqa: F401 (a fixture)

pytest.importorskip("gymnasium")


def _constant_policy(n_runs, action, obs_dim=4, num_actions=2):
    """Networks that always choose `action`: zero weights, a bias on its Q-value."""
    bias = np.zeros((n_runs, num_actions), np.float32)
    bias[:, action] = 1.0
    return [
        (np.ones((n_runs, obs_dim, 3), np.float32), np.zeros((n_runs, 3), np.float32)),
        (np.zeros((n_runs, 3, num_actions), np.float32), bias),
    ]


def test_a_constant_policy_scores_the_same_in_both_cartpoles():
    # Always pushing left ends a CartPole episode after ~9-10 steps in both simulators.
    config = Config(env="CartPole-v1")
    layers = _constant_policy(2, action=0)
    ours = evaluate.jax_returns(config, layers, episodes=50)
    theirs = evaluate.gymnasium_returns(config, layers, episodes=50)
    assert ours.shape == theirs.shape == (2, 50)
    assert 8 <= ours.mean() <= 11 and 8 <= theirs.mean() <= 11
    assert abs(ours.mean() - theirs.mean()) < 1.0


def test_the_policy_decides():
    # The forward pass is the network's: a bias towards action 1 changes what happens.
    config = Config(env="MountainCar-v0")
    left = evaluate.jax_returns(config, _constant_policy(1, 0, obs_dim=2, num_actions=3), episodes=4)
    assert np.all(left == -200)  # never reaches the flag within the cap
    ours = evaluate.gymnasium_returns(config, _constant_policy(1, 0, obs_dim=2, num_actions=3), episodes=4)
    assert np.all(ours == -200)


def test_policies_round_trip(tmp_path):
    layers = _constant_policy(3, action=1)
    save_policies(tmp_path, layers)
    back = load_policies(tmp_path)
    for (k, b), (k2, b2) in zip(layers, back):
        np.testing.assert_array_equal(k, k2)
        np.testing.assert_array_equal(b, b2)
    assert load_policies(tmp_path / "nowhere") is None


def test_the_cli_rescores_a_sweep_run(reference, capsys):  # noqa: F811
    assert (reference / POLICIES).is_file()  # the sweep writes the final networks
    assert evaluate.main([str(reference), "--episodes", "3", "--gymnasium"]) == 0
    out = capsys.readouterr().out
    assert "gymnasium − JAX" in out and "VBDSQN τ=5" in out
    table = pd.read_csv(reference / evaluate.RESCORED)
    assert len(table) == 8 and table[["jax_mean", "gymnasium_mean"]].notna().all().all()


def test_cli_errors_are_one_sentence(tmp_path, capsys):
    assert evaluate.main([str(tmp_path)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert evaluate.main([str(tmp_path), "--episodes", "0"]) == 2
