"""A uniform replay buffer as a pytree of fixed-size arrays.

Hand-written rather than flashbax: the trainer needs exactly a circular write and a
uniform `randint` sample, both O(batch), in place inside the compiled loop, and a
per-run buffer that vmaps with a leading `[run]` axis. Every run writes one row per
env step, so the write position and the fill level are functions of the step
counter (`step % capacity`, `min(step, capacity)`) and are not stored; with the step
shared by all runs, `jax.vmap(add, in_axes=(0, 0, None))` keeps the write a
`dynamic_update_slice` (in place) instead of a scatter. flashbax's item buffer would
add a dependency and per-run position state for the same two operations.
"""

from __future__ import annotations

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


def init(capacity: int, obs_shape: tuple[int, ...], obs_dtype=jnp.float32) -> Transition:
    """An empty buffer: a Transition whose leaves have a leading [capacity] axis."""
    return Transition(
        obs=jnp.zeros((capacity, *obs_shape), obs_dtype),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, *obs_shape), obs_dtype),
        terminated=jnp.zeros((capacity,), jnp.bool_),
    )


def capacity(buffer: Transition) -> int:
    return buffer.action.shape[0]


def add(buffer: Transition, row: Transition, step: jax.Array) -> Transition:
    """Writes `row` (no leading axis) as the `step`-th row ever written (0-based).

    It lands at `step % capacity`, overwriting the oldest row once the buffer is full.
    """
    index = step % capacity(buffer)
    return jax.tree.map(
        lambda store, x: jax.lax.dynamic_update_index_in_dim(store, x.astype(store.dtype), index, 0),
        buffer,
        row,
    )


def size(buffer: Transition, rows_written: jax.Array) -> jax.Array:
    """Valid rows after `rows_written` calls of `add`."""
    return jnp.minimum(rows_written, capacity(buffer))


def sample(buffer: Transition, key: jax.Array, batch_size: int, rows_written: jax.Array) -> Transition:
    """Draws `batch_size` rows uniformly, with replacement, from the valid rows.

    Returns a Transition with leaves [batch_size, ...]. With nothing written it
    returns row 0 (zeros); the trainer does not update before learning starts.
    """
    high = jnp.maximum(size(buffer, rows_written), 1)
    idx = jax.random.randint(key, (batch_size,), 0, high)
    return jax.tree.map(lambda store: store[idx], buffer)
