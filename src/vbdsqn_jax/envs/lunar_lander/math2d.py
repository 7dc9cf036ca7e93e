"""Small 2-D helpers (Box2D's b2Math) written for XLA:CPU under vmap.

Every function works on scalars or tiny fixed-size vectors of one world; callers vmap.
Operation order follows Box2D where float32 rounding depends on it.
"""

from __future__ import annotations

import jax.numpy as jnp

from vbdsqn_jax.envs.lunar_lander import constants as C


def take(x, i):
    """x[i] along a small static leading axis, as a chain of selects.

    Under vmap a traced index becomes a gather, which XLA:CPU does not fuse; selects
    over <= 6 entries fuse with their neighbours.
    """
    x = jnp.asarray(x)
    out = x[-1]
    for k in range(x.shape[0] - 2, -1, -1):
        out = jnp.where(i == k, x[k], out)
    return out


def first_argmin(v):
    """(index, value) of the first minimum of a small vector (a strict '<' scan)."""
    best_i = jnp.zeros((), jnp.int32)
    best = v[0]
    for k in range(1, v.shape[0]):
        better = v[k] < best
        best = jnp.where(better, v[k], best)
        best_i = jnp.where(better, k, best_i)
    return best_i, best


def first_argmax(v):
    """(index, value) of the first maximum of a small vector (a strict '>' scan)."""
    i, m = first_argmin(-v)
    return i, -m


def mul_xf(s, c, px, py, vx, vy):
    """b2Mul(transform, v), same operation order as Box2D."""
    return (c * vx - s * vy) + px, (s * vx + c * vy) + py


def mul_t_xf(s, c, px, py, vx, vy):
    """b2MulT(transform, v)."""
    dx = vx - px
    dy = vy - py
    return c * dx + s * dy, -s * dx + c * dy


def normalize(x, y):
    """b2Vec2::Normalize: unchanged when shorter than FLT_EPSILON."""
    length = jnp.sqrt(x * x + y * y)
    small = length < C.EPSILON
    inv = 1.0 / jnp.where(small, 1.0, length)
    return jnp.where(small, x, x * inv), jnp.where(small, y, y * inv)


def clamp(x, lo, hi):
    """b2Clamp."""
    return jnp.maximum(lo, jnp.minimum(x, hi))
