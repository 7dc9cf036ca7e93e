"""Reference policies measured in the registry's environments (the paper's "Random").

    >>> returns = random_policy_returns("CartPole-v1", episodes=100, seed=0)  # [100]
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import envs, rollout


@functools.lru_cache(maxsize=None)
def _rollouts(env_name: str, episodes: int, episode_cap: int | None):
    """Compiled `key -> [episodes]` returns of the uniform random policy: the
    evaluation rollout (`rollout.returns`) with ε = 1, so every action is uniform."""
    env, params = envs.make(env_name, episode_cap)
    num_actions = env.action_space(params).n

    def uniform(_, obs):  # Q-values that are never read: with ε = 1 every action is a uniform draw
        return jnp.zeros((*obs.shape[:-1], num_actions), jnp.float32)

    def play(key):
        k_play, k_reset = jax.random.split(key)
        out = rollout.returns(uniform, jnp.zeros((1,)), env, params, k_play[None], k_reset[None], episodes,
                              jnp.ones((1,), jnp.float32), capacity=rollout.lane_capacity(envs.spec(env_name).lane_capacity, episodes))
        return out[0]

    return jax.jit(play)


def random_policy_returns(
    env_name: str, episodes: int = 100, seed: int = 0, episode_cap: int | None = None
) -> np.ndarray:
    """Returns of `episodes` episodes of the uniformly random policy in `env_name`.

    The env comes from `vbdsqn_jax.envs.make`, so its episode cap is the one the
    agents train under (CartPole-v1: 1000 steps). The episodes are played by the
    evaluation's own rollout (`rollout.returns`); one compile per (env, episodes).

    Args:
      env_name: a registered environment name.
      episodes: how many episodes (>= 1).
      seed: the PRNG seed.
      episode_cap: the episode cap (None: the env's registered one).
    Returns:
      float64 [episodes] undiscounted episode returns.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, not {episodes}")
    returns = _rollouts(env_name, int(episodes), episode_cap)(jax.random.key(seed))
    return np.asarray(jax.device_get(returns), dtype=np.float64)
