"""A uniform replay buffer as a pytree of fixed-size arrays.

Hand-written rather than flashbax: the trainer needs exactly a circular write and a
uniform `randint` sample, both O(batch) and in place under `lax.scan` / `while_loop`
(`.at[i].set` on a carried array lowers to an in-place dynamic-update-slice), and a
per-run buffer must vmap with a leading `[run]` axis. That is ~40 lines here;
flashbax's item buffer would add a dependency and an extra layer of state for the
same two operations.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One row, or a batch of rows with a leading axis.

    obs [.., obs_dim], action [..] int32, reward [..], next_obs [.., obs_dim] (on a
    truncated step this is the pre-reset final observation), terminated [..] bool.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


@struct.dataclass
class ReplayBuffer:
    """`data` holds `capacity` rows; `position` is the next row written; `size` counts valid rows."""

    data: Transition
    position: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return self.data.action.shape[0]


def init(capacity: int, obs_shape: tuple[int, ...], obs_dtype=jnp.float32) -> ReplayBuffer:
    """An empty buffer of `capacity` rows for observations of shape `obs_shape`."""
    data = Transition(
        obs=jnp.zeros((capacity, *obs_shape), obs_dtype),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, *obs_shape), obs_dtype),
        terminated=jnp.zeros((capacity,), jnp.bool_),
    )
    return ReplayBuffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def add(buffer: ReplayBuffer, row: Transition) -> ReplayBuffer:
    """Writes one row (no leading axis) at `position`, overwriting the oldest when full."""
    chex.assert_rank(row.action, 0)
    data = jax.tree.map(lambda store, x: store.at[buffer.position].set(x), buffer.data, row)
    capacity = buffer.capacity
    return ReplayBuffer(
        data=data,
        position=(buffer.position + 1) % capacity,
        size=jnp.minimum(buffer.size + 1, capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Draws `batch_size` rows uniformly, with replacement, from the valid rows.

    Returns a `Transition` whose leaves have a leading [batch_size] axis. On an empty
    buffer it returns row 0 (zeros); the trainer masks updates until learning starts.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda store: store[idx], buffer.data)
