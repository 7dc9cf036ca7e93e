"""The random-policy baseline: measured in the registry env, deterministic per seed."""

import numpy as np

from vbdsqn_jax.baselines import random_policy_returns


def test_random_cartpole_scores_like_a_random_policy_and_is_seeded():
    returns = random_policy_returns("CartPole-v1", episodes=64, seed=0)
    assert returns.shape == (64,) and returns.dtype == np.float64
    assert np.all(returns >= 1) and np.all(returns == np.round(returns))
    assert 12 < returns.mean() < 35  # a uniform random policy averages about 22
    np.testing.assert_array_equal(returns, random_policy_returns("CartPole-v1", episodes=64, seed=0))
    assert not np.array_equal(returns, random_policy_returns("CartPole-v1", episodes=64, seed=1))


def test_random_mountain_car_hits_the_200_step_cap():
    returns = random_policy_returns("MountainCar-v0", episodes=8, seed=0)
    np.testing.assert_array_equal(returns, np.full(8, -200.0))


def test_episode_cap_replaces_the_registered_one():
    # A random MountainCar car never reaches the flag in 50 steps: every step costs 1.
    np.testing.assert_array_equal(random_policy_returns("MountainCar-v0", episodes=4, seed=0, episode_cap=50), np.full(4, -50.0))
    from vbdsqn_jax import envs

    assert envs.make("MountainCar-v0")[1].max_steps_in_episode == 200
    assert envs.make("MountainCar-v0", 600)[1].max_steps_in_episode == 600
    assert envs.make("LunarLander-v2", 300)[1].max_steps_in_episode == 300
