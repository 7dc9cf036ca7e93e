"""The one evaluation rollout: whole episodes of a fixed policy, many jobs at once.

Used by the trainer's in-training evaluation (`evaluation.evaluate`), by
`python -m vbdsqn_jax.evaluate` and by the random-policy baseline
(`baselines.random_policy_returns`), so all three play episodes the same way, and
the same network with the same keys scores the same bits in each.

A job is one policy (one set of parameters) playing `episodes` episodes. All
episodes of all jobs are one flat batch of lanes: the policy runs per job on its
lanes, and the environment steps only the lanes whose episode is still running
(`lanes.where_lanes`), in sub-batches of `capacity` lanes, so a few long episodes do
not pay for the whole pool. Every registered env has a time limit, so the loop ends.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from vbdsqn_jax import lanes
from vbdsqn_jax.agent import epsilon_greedy

ApplyFn = Callable[[Any, jax.Array], jax.Array]  # (one job's params, obs [episodes, obs_dim]) -> Q [episodes, A]


def snapshot_keys(eval_key: jax.Array, env_step: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(play key, reset key) of the evaluation of a policy taken at `env_step`.

    One snapshot: eval_key [] (the run's constant evaluation key), env_step [] int32;
    vmap for more. A function of the run and the step only, never of where a chunk
    happened to end, so a run's scores do not depend on the runs beside it.
    """
    keys = jax.random.split(jax.random.fold_in(eval_key, env_step))
    return keys[0], keys[1]


def lane_capacity(capacity: int | None, n_lanes: int) -> int | None:
    """The sub-batch width for stepping `n_lanes` lanes of an env whose `EnvSpec` has
    `lane_capacity` `capacity` (never wider than needed, always whole vectors:
    `lanes.sub_batch_width`); None for an env without one (`lanes.where_lanes`'
    default: all lanes at once)."""
    return lanes.sub_batch_width(n_lanes, capacity) if capacity else None


def returns(
    apply_fn: ApplyFn,
    params: Any,
    env: Any,
    env_params: Any,
    keys: jax.Array,
    reset_keys: jax.Array,
    episodes: int,
    eps: jax.Array,
    valid: jax.Array | None = None,
    capacity: int | None = None,
) -> jax.Array:
    """Undiscounted returns of `episodes` ε-greedy episodes per job.

    Args:
      apply_fn: the Q-function of one job, `(params, obs [episodes, obs_dim]) -> [episodes, A]`.
      params: pytree with leaves [jobs, ...].
      env, env_params: a gymnax-style environment (auto-reset `step`, `reset`).
      keys: [jobs] keys of the episodes' actions and env steps (`snapshot_keys`).
      reset_keys: [jobs] keys of the episodes' initial states.
      episodes: static, episodes per job.
      eps: f32 [jobs], ε of each job's policy (0: greedy).
      valid: bool [jobs], the jobs to play (default all); the others score 0 and
        step nothing.
      capacity: static env sub-batch width (see `lane_capacity`).
    Returns:
      f32 [jobs, episodes]. A job's returns depend on its params and keys only, not
      on the other jobs it is played with.
    """
    n_jobs = keys.shape[0]
    n_lanes = n_jobs * episodes
    valid = jnp.ones((n_jobs,), bool) if valid is None else valid
    flat = lambda x: x.reshape((n_lanes,) + x.shape[2:])  # noqa: E731  [jobs, episodes, ...] -> [lanes, ...]
    grouped = lambda x: x.reshape((n_jobs, episodes) + x.shape[1:])  # noqa: E731
    split_per_episode = jax.vmap(lambda k: jax.random.split(k, episodes))
    reset = lambda k: env.reset(k, env_params)  # noqa: E731
    policy = jax.vmap(apply_fn)  # [jobs]: [episodes, obs] -> [episodes, A]
    greedy = jax.vmap(epsilon_greedy)

    def step(key, env_state, action):
        obs, env_state, reward, terminated, truncated, _ = env.step(key, env_state, action, env_params)
        return obs, env_state, reward.astype(jnp.float32), terminated | truncated

    alive = flat(jnp.broadcast_to(valid[:, None], (n_jobs, episodes)))
    lane_reset_keys = flat(split_per_episode(reset_keys))
    blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(jax.vmap(reset), lane_reset_keys))
    obs, env_state = lanes.where_lanes(alive, reset, (lane_reset_keys,), blank, capacity)

    def body(carry):
        # One key per job and iteration, split for all its episodes at once: few
        # PRNG call sites keep the program quick to compile.
        obs, env_state, keys, alive, total = carry
        keys, k_act, k_env = jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, 3))(keys), 1, 0)
        q = policy(params, grouped(obs).astype(jnp.float32))  # [jobs, episodes, A]
        action = flat(greedy(k_act, q, eps))
        stay = (obs, env_state, jnp.zeros((n_lanes,), jnp.float32), ~alive)
        obs, env_state, reward, done = lanes.where_lanes(
            alive, step, (flat(split_per_episode(k_env)), env_state, action), stay, capacity
        )
        total = total + jnp.where(alive, reward, 0.0)
        return obs, env_state, keys, alive & ~done, total

    carry = (obs, env_state, keys, alive, jnp.zeros((n_lanes,), jnp.float32))
    total = jax.lax.while_loop(lambda carry: jnp.any(carry[3]), body, carry)[4]
    return grouped(total)
