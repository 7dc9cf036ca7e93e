"""Reference policies measured in the registry's environments (the paper's "Random").

    >>> returns = random_policy_returns("CartPole-v1", episodes=100, seed=0)  # [100]
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import envs


@functools.lru_cache(maxsize=None)
def _rollouts(env_name: str, episodes: int, episode_cap: int | None):
    """Compiled `key -> [episodes]` returns of the uniform random policy."""
    env, params = envs.make(env_name, episode_cap)
    num_actions = env.action_space(params).n

    def one_episode(key: jax.Array) -> jax.Array:
        reset_key, key = jax.random.split(key)
        _, state = env.reset(reset_key, params)

        def body(carry):
            state, key, ret, alive = carry
            key, k_act, k_env = jax.random.split(key, 3)
            action = jax.random.randint(k_act, (), 0, num_actions)
            _, state, reward, terminated, truncated, _ = env.step(k_env, state, action, params)
            return state, key, ret + reward, ~(terminated | truncated)

        # Every registered env has a time limit, so the loop ends.
        carry = (state, key, jnp.zeros((), jnp.float32), jnp.ones((), bool))
        return jax.lax.while_loop(lambda c: c[3], body, carry)[2]

    return jax.jit(lambda key: jax.vmap(one_episode)(jax.random.split(key, episodes)))


def random_policy_returns(
    env_name: str, episodes: int = 100, seed: int = 0, episode_cap: int | None = None
) -> np.ndarray:
    """Returns of `episodes` episodes of the uniformly random policy in `env_name`.

    The env comes from `vbdsqn_jax.envs.make`, so its episode cap is the one the
    agents train under (CartPole-v1: 1000 steps). Episodes are vmapped, each a
    `lax.while_loop` to its end; one compile per (env, episodes).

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
