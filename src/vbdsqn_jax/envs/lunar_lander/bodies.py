"""The lander's three dynamic bodies (b2Body): state, mass data, transforms, sweeps.

Bodies are indexed hull 0, legs[0] 1, legs[1] 2. The ground is static at the origin
and has no entry: every term Box2D multiplies by its zero inverse mass is dropped.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.math2d import take

N_BODIES = 3
HULL, LEG0, LEG1 = 0, 1, 2
INV_MASS = (C.HULL_INV_MASS, C.LEG_INV_MASS, C.LEG_INV_MASS)
INV_I = (C.HULL_INV_I, C.LEG_INV_I, C.LEG_INV_I)
LOCAL_CENTER = (C.HULL_LOCAL_CENTER, C.LEG_LOCAL_CENTER, C.LEG_LOCAL_CENTER)
FRICTION = (C.HULL_FRICTION, C.LEG_FRICTION, C.LEG_FRICTION)  # against the terrain


class Bodies(NamedTuple):
    """Dynamic body state, f32: c [3, 2] centre of mass, a [3], v [3, 2], w [3]."""

    c: jax.Array
    a: jax.Array
    v: jax.Array
    w: jax.Array


class MassData(NamedTuple):
    """Inverse mass, inverse inertia about the centre, local centre (x, y), friction
    against the terrain: numpy constants for a static body, or traced scalars."""

    m: object
    i: object
    lcx: object
    lcy: object
    friction: object


MASS = tuple(
    MassData(INV_MASS[b], INV_I[b], LOCAL_CENTER[b][0], LOCAL_CENTER[b][1], FRICTION[b])
    for b in range(N_BODIES)
)


def mass_of(b) -> MassData:
    """MassData of body b; b may be a traced index."""
    if isinstance(b, int):
        return MASS[b]
    # A chain of selects rather than a gather, which XLA:CPU does not fuse (math2d.take).
    return MassData(*(take(jnp.asarray([getattr(MASS[k], f) for k in range(N_BODIES)]), b) for f in MassData._fields))


def origin(b, cx, cy, a):
    """Body origin from the centre of mass (b2Body::SynchronizeTransform).

    b: a body index or its MassData. Returns the transform (sin, cos, px, py)."""
    mp = b if isinstance(b, MassData) else mass_of(b)
    s = jnp.sin(a)
    c = jnp.cos(a)
    return s, c, cx - (c * mp.lcx - s * mp.lcy), cy - (s * mp.lcx + c * mp.lcy)


def integrate(h, cx, cy, a, vx, vy, w):
    """Position update with Box2D's per-step translation and rotation clamps.

    Returns (cx, cy, a, vx, vy, w): the clamps also scale the velocity."""
    tx, ty = h * vx, h * vy
    tt = tx * tx + ty * ty
    big = tt > C.MAX_TRANSLATION_SQ
    ratio = C.MAX_TRANSLATION / jnp.sqrt(jnp.where(big, tt, 1.0))
    vx = jnp.where(big, vx * ratio, vx)
    vy = jnp.where(big, vy * ratio, vy)
    rot = h * w
    big_r = rot * rot > C.MAX_ROTATION_SQ
    w = jnp.where(big_r, w * (C.MAX_ROTATION / jnp.where(big_r, jnp.abs(rot), 1.0)), w)
    return cx + h * vx, cy + h * vy, a + h * w, vx, vy, w


class Sweep(NamedTuple):
    """b2Sweep of one body: local centre [2], c0 [2], a0 [], c [2], a [], alpha0 []."""

    lc: jax.Array
    c0: jax.Array
    a0: jax.Array
    c: jax.Array
    a: jax.Array
    alpha0: jax.Array


def sweep_transform(sw: Sweep, beta):
    """b2Sweep::GetTransform -> (s, c, px, py)."""
    one_m = 1.0 - beta
    px = one_m * sw.c0[0] + beta * sw.c[0]
    py = one_m * sw.c0[1] + beta * sw.c[1]
    ang = one_m * sw.a0 + beta * sw.a
    s = jnp.sin(ang)
    c = jnp.cos(ang)
    px = px - (c * sw.lc[0] - s * sw.lc[1])
    py = py - (s * sw.lc[0] + c * sw.lc[1])
    return s, c, px, py


class Sweeps(NamedTuple):
    """The sweeps of all three bodies during a step's TOI phase, leading axis [3]:
    c0 [3, 2], a0 [3], c [3, 2], a [3], alpha0 [3]. `body_sweep` picks one."""

    c0: jax.Array
    a0: jax.Array
    c: jax.Array
    a: jax.Array
    alpha0: jax.Array


def body_sweep(sweeps: Sweeps, b: int) -> Sweep:
    return Sweep(
        lc=jnp.asarray(LOCAL_CENTER[b]), c0=sweeps.c0[b], a0=sweeps.a0[b],
        c=sweeps.c[b], a=sweeps.a[b], alpha0=sweeps.alpha0[b],
    )

