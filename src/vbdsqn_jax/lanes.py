"""Control flow over a batch of independent lanes whose cost follows the busy lanes.

Under `jax.vmap` a `lax.while_loop` runs until its slowest lane is done and a
`lax.cond` computes both branches for every lane: a batch of 1024 simulations in which
three need a rare, expensive step pays for 1024. The functions here take per-lane
functions, like `vmap`, and work on the batched pytree (leading axis N): when few
lanes need work they are gathered into a sub-batch of fixed capacity (stream
compaction), worked on there and scattered back; when many do, the whole batch runs
with the others masked.

Each lane gets exactly the arithmetic it would get alone: a lane's result never
depends on which other lanes share its batch (tests check this bit for bit).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

Tree = Any


def _size(tree: Tree) -> int:
    return jax.tree.leaves(tree)[0].shape[0]


def select(pred: jax.Array, on_true: Tree, on_false: Tree) -> Tree:
    """Per-lane select of two batched pytrees: pred bool [N] (or [] for one lane),
    leaves [N, ...]."""

    def sel(a, b):
        return jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(sel, on_true, on_false)


def _compact(pred: jax.Array, capacity: int) -> tuple[jax.Array, jax.Array]:
    """Indices of the first `capacity` lanes where pred holds, padded with N.

    Returns (idx int32 [capacity], valid bool [capacity]).
    """
    n = pred.shape[0]
    (idx,) = jnp.nonzero(pred, size=capacity, fill_value=n)
    return idx.astype(jnp.int32), idx < n


def _gather(tree: Tree, idx: jax.Array) -> Tree:
    n = _size(tree)
    safe = jnp.minimum(idx, n - 1)  # padding reads the last lane; its result is dropped
    return jax.tree.map(lambda a: a[safe], tree)


def _scatter(tree: Tree, idx: jax.Array, sub: Tree) -> Tree:
    # Padding indices are N: out of bounds, dropped.
    return jax.tree.map(
        lambda a, s: a.at[idx].set(s, mode="drop", unique_indices=True), tree, sub
    )


VECTOR_LANES = 16  # float32 lanes of an AVX-512 register (two of AVX2's)


def whole_vectors(n: int) -> int:
    """n rounded up to a whole number of `VECTOR_LANES`-wide vectors.

    XLA:CPU runs the lanes past the last whole vector through scalar remainder
    code, which can round reductions differently; a sub-batch that is a whole
    number of vectors runs every lane through the same vector code, so a lane's
    bits do not depend on how many lanes share its batch.
    """
    return -(-n // VECTOR_LANES) * VECTOR_LANES


def sub_batch_width(n: int, limit: int) -> int:
    """The sub-batch width for a batch of n lanes, at most `limit`: no wider than
    the batch needs, and whole vectors (`whole_vectors`) either way."""
    return min(whole_vectors(limit), whole_vectors(n))


def default_capacity(n: int) -> int:
    """Sub-batch size for a batch of n lanes: n / 8 in whole vectors, at least one.

    It may exceed n (for n < 16): the padding lanes repeat the last lane and their
    results are dropped.
    """
    return max(VECTOR_LANES, whole_vectors(-(-n // 8)))


def where_lanes(
    pred: jax.Array,
    fn: Callable[..., Tree],
    args: Tree,
    default: Tree,
    capacity: int | None = None,
) -> Tree:
    """out[i] = fn(*args[i]) where pred[i], else default[i]; fn runs on the selected
    lanes only, `capacity` at a time.

    Args:
      pred: bool [N], which lanes need fn.
      fn: per-lane function of the leaves of `args` (a tuple), returning a pytree
        shaped like one lane of `default`.
      args: tuple of batched pytrees (leading axis N).
      default: batched pytree, the result where pred is false.
      capacity: static sub-batch size (default `default_capacity(N)`); keep it a
        multiple of `VECTOR_LANES` (see `whole_vectors`).
    Returns:
      A batched pytree like `default`.
    """
    n = pred.shape[0]
    capacity = capacity or default_capacity(n)
    vfn = jax.vmap(fn)

    def piece(carry):
        out, todo = carry
        idx, _ = _compact(todo, capacity)
        out = _scatter(out, idx, vfn(*_gather(args, idx)))
        return out, todo.at[idx].set(False, mode="drop", unique_indices=True)

    out, _ = jax.lax.while_loop(lambda c: jnp.any(c[1]), piece, (default, pred))
    return out


def while_lanes(
    cond: Callable[[Tree], jax.Array],
    body: Callable[..., Tree],
    carry: Tree,
    capacity: int | None = None,
    *,
    batched_body: bool = False,
) -> Tree:
    """`jax.vmap(lambda c: lax.while_loop(cond, body, c))(carry)`, paying for busy lanes.

    cond and body are per-lane functions. Each turn gathers up to `capacity` busy
    lanes into a sub-batch and runs body there; the sub-batch stays resident (its
    lanes loop on) while no other lane waits or while more than half of it is busy,
    then it is scattered back and the next busy lanes are gathered. The body is one
    compiled computation at one shape whatever the number of busy lanes, so a lane's
    arithmetic never depends on the others.

    Args:
      cond: one lane's carry -> bool [] (keep going). Evaluated on every lane each
        outer turn, so it should be cheap (read a flag).
      body: one lane's carry -> carry; or, with `batched_body`, (sub-batch of
        `capacity` carries, busy bool [capacity]) -> sub-batch, for a body that is
        cheaper written for the batch (it may skip the work of lanes that are not
        busy: their results are dropped).
      carry: batched pytree, leading axis N.
      capacity: static sub-batch size (default `default_capacity(N)`); keep it a
        multiple of `VECTOR_LANES` (see `whole_vectors`).
      batched_body: static, see body.
    Returns:
      The batched carry after every lane's loop has ended.
    """
    n = _size(carry)
    capacity = capacity or default_capacity(n)
    vcond = jax.vmap(cond)
    vbody = body if batched_body else lambda sub, busy: jax.vmap(body)(sub)

    def turn(c):
        busy = vcond(c)
        idx, valid = _compact(busy, capacity)
        waiting = jnp.sum(busy) - jnp.sum(valid)

        def inner_cond(state):
            sub, first = state
            b = vcond(sub) & valid
            # At least one turn: every gathered lane is busy.
            return first | (jnp.any(b) & ((waiting == 0) | (2 * jnp.sum(b) > capacity)))

        def inner_body(state):
            sub, _ = state
            busy = vcond(sub) & valid
            return select(busy, vbody(sub, busy), sub), jnp.zeros((), bool)

        sub, _ = jax.lax.while_loop(
            inner_cond, inner_body, (_gather(c, idx), jnp.ones((), bool))
        )
        return _scatter(c, idx, sub)

    return jax.lax.while_loop(lambda c: jnp.any(vcond(c)), turn, carry)
