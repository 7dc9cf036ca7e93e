"""A gymnax-style client: reset and step vbdsqn-jax's LunarLander under jit, vmap and
scan, as another JAX trainer would, with the backend the package picks by itself."""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs import make

env, params = make("LunarLander-v3")
want = sys.argv[1] if len(sys.argv) > 1 else None
assert want is None or env.backend == want, f"backend {env.backend}, expected {want}"
N, T = 16, 300


@jax.jit
def rollout(key):
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, N), params)

    def step(carry, k):
        obs, state = carry
        actions = jax.random.randint(k, (N,), 0, env.num_actions)
        obs, state, reward, terminated, truncated, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k, N), state, actions, params)
        return (obs, state), (reward, terminated)

    _, (rewards, terminated) = jax.lax.scan(step, (obs, state), jax.random.split(key, T))
    return rewards, terminated


rewards, terminated = rollout(jax.random.key(0))
again, _ = rollout(jax.random.key(0))
assert rewards.shape == (T, N) and np.all(np.isfinite(np.asarray(rewards)))
assert int(jnp.sum(terminated)) > 0, "random play should end some episodes within 300 steps"
np.testing.assert_array_equal(np.asarray(rewards), np.asarray(again))  # deterministic
print(f"gymnax client: {N} LunarLanders x {T} steps on the {env.backend} backend, "
      f"{int(jnp.sum(terminated))} episodes ended")
