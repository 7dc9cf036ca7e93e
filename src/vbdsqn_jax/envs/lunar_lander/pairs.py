"""The contact table of one world: Box2D's contact manager and broad-phase for the
lander's (body, terrain edge) pairs, and the listener events gymnasium reacts to.

What Box2D keeps in linked lists is kept here as a fixed table of every (body, terrain
edge) pair, `Pairs` [N_BODIES, N_EDGES]:

* `exists` is Box2D's "a b2Contact exists": the fat AABBs of the body proxy and the
  edge proxy overlapped when the body's proxy last moved, and the contact has not been
  destroyed since (destruction happens in the next step's Collide).
* `key` orders contacts as Box2D's lists do. New contacts are prepended, so lists run
  newest first; within one FindNewContacts call pairs are created in (edge proxy id,
  body proxy id) order. key = call * 40 + edge * 3 + body grows with creation, and every
  list is walked in decreasing key.
* the manifold (points, ids, impulses) and `touching`.

A body never touches more than two 2-m terrain edges at once (the hull is 1.15 m wide),
so the solvers work on "slots": the two newest contacts of each body (`top2`), with
indices idx int32 [N_BODIES, 2] into the table and ok bool [N_BODIES, 2].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import HULL, N_BODIES, Sweeps, origin
from vbdsqn_jax.envs.lunar_lander.collide import RADIUS, Manifold, body_shape, empty_manifold
from vbdsqn_jax.envs.lunar_lander.contact import Slots
from vbdsqn_jax.envs.lunar_lander.math2d import mul_xf

NE = C.N_EDGES
NB = N_BODIES
KEY_STRIDE = 40  # > 3 * NE


class Pairs(NamedTuple):
    """Per (body, edge) contact data, leading axes [N_BODIES, N_EDGES]."""

    exists: jax.Array  # bool
    key: jax.Array  # int32
    touching: jax.Array  # bool
    count: jax.Array  # int32
    kind: jax.Array  # int32
    normal: jax.Array  # f32 [..., 2]
    point: jax.Array  # f32 [..., 2]
    points: jax.Array  # f32 [..., 2, 2]
    ids: jax.Array  # int32 [..., 2]
    ni: jax.Array  # f32 [..., 2]
    ti: jax.Array  # f32 [..., 2]


def empty_pairs() -> Pairs:
    z = lambda *s, d=jnp.float32: jnp.zeros((NB, NE) + s, d)  # noqa: E731
    return Pairs(
        exists=z(d=bool), key=z(d=jnp.int32), touching=z(d=bool), count=z(d=jnp.int32),
        kind=z(d=jnp.int32), normal=z(2), point=z(2), points=z(2, 2),
        ids=-jnp.ones((NB, NE, 2), jnp.int32), ni=z(2), ti=z(2),
    )


def edge_fat_aabbs(edges):
    """b2EdgeShape::ComputeAABB (skin 0.01) grown by the proxy's 0.1 extension."""
    lo = jnp.minimum(edges[:, 0:2], edges[:, 2:4]) - RADIUS
    hi = jnp.maximum(edges[:, 0:2], edges[:, 2:4]) + RADIUS
    return jnp.concatenate([lo - C.AABB_EXTENSION, hi + C.AABB_EXTENSION], axis=-1)


def body_aabb(b, s, c, px, py):
    """b2PolygonShape::ComputeAABB of body b (an index, static or traced) -> f32 [4]."""
    lv = body_shape(b).verts  # padded with copies of vertex 0: the same min and max
    wx, wy = mul_xf(s, c, px, py, lv[:, 0], lv[:, 1])
    return jnp.stack(
        [jnp.min(wx) - RADIUS, jnp.min(wy) - RADIUS, jnp.max(wx) + RADIUS, jnp.max(wy) + RADIUS]
    )


def initial_fat(b: int, s, c, px, py):
    aabb = body_aabb(b, s, c, px, py)
    return aabb + jnp.array([-1, -1, 1, 1], jnp.float32) * C.AABB_EXTENSION


def fat_overlap(fat_b, fat_e):
    """b2TestOverlap of fat AABBs: [4] x [NE, 4] -> bool [NE]."""
    d1 = fat_e[:, 0:2] - fat_b[2:4]
    d2 = fat_b[0:2] - fat_e[:, 2:4]
    return ~(jnp.any(d1 > 0, axis=-1) | jnp.any(d2 > 0, axis=-1))


def synchronize(b, fat, c0, a0, c1, a1):
    """b2Body::SynchronizeFixtures of body b -> (new fat AABB [4], moved bool []).
    `synchronize_all` does every body in one vmapped call."""
    s0, k0, p0x, p0y = origin(b, c0[0], c0[1], a0)
    s1, k1, p1x, p1y = origin(b, c1[0], c1[1], a1)
    a = body_aabb(b, s0, k0, p0x, p0y)
    bb = body_aabb(b, s1, k1, p1x, p1y)
    aabb = jnp.concatenate([jnp.minimum(a[0:2], bb[0:2]), jnp.maximum(a[2:4], bb[2:4])])
    contained = (fat[0] <= aabb[0]) & (fat[1] <= aabb[1]) & (aabb[2] <= fat[2]) & (aabb[3] <= fat[3])
    dx = C.AABB_MULTIPLIER * (p1x - p0x)
    dy = C.AABB_MULTIPLIER * (p1y - p0y)
    lo = aabb[0:2] - C.AABB_EXTENSION
    hi = aabb[2:4] + C.AABB_EXTENSION
    new = jnp.stack(
        [
            jnp.where(dx < 0, lo[0] + dx, lo[0]),
            jnp.where(dy < 0, lo[1] + dy, lo[1]),
            jnp.where(dx < 0, hi[0], hi[0] + dx),
            jnp.where(dy < 0, hi[1], hi[1] + dy),
        ]
    )
    return jnp.where(contained, fat, new), ~contained


def synchronize_all(fat, c0, a0, c1, a1):
    """`synchronize` of every body (leading axis N_BODIES on each argument):
    (fat f32 [NB, 4], moved bool [NB]). One vmapped call, so the program holds one copy."""
    return jax.vmap(synchronize)(jnp.arange(NB), fat, c0, a0, c1, a1)


def manifold_table(m: Manifold, idx, ok) -> Manifold:
    """Slot manifolds [NB, 2, ...] as a full [NB, NE] table whose entries other than
    the `ok` slots are empty manifolds."""
    m = m._replace(count=jnp.where(ok, m.count, 0), ids=jnp.where(ok[..., None], m.ids, -1))
    return jax.tree.map(lambda full, v: scatter_slots(full, idx, ok, v), empty_manifold((NB, NE)), m)


def match_impulses(old_ids, old_count, old_imp, new_ids):
    """b2Contact::Update: new points take the impulses of old points with equal ids."""
    valid_old = jnp.arange(2) < old_count[..., None]
    eq = (new_ids[..., :, None] == old_ids[..., None, :]) & valid_old[..., None, :]
    # First matching old point wins (break in Box2D's loop).
    first = jnp.argmax(eq, axis=-1)
    hit = jnp.any(eq, axis=-1)
    got = jnp.take_along_axis(old_imp, first, axis=-1)
    return jnp.where(hit, got, 0.0)


def update_pairs(pairs: Pairs, m: Manifold, which):
    """b2Contact::Update on the pairs selected by `which` (bool [NB, NE]).

    Returns (pairs, begin, end) with begin/end bool [NB, NE] listener events.
    """
    ni = match_impulses(pairs.ids, pairs.count, pairs.ni, m.ids)
    ti = match_impulses(pairs.ids, pairs.count, pairs.ti, m.ids)
    touching = m.count > 0
    begin = which & touching & ~pairs.touching
    end = which & ~touching & pairs.touching
    sel = lambda new, old: jnp.where(  # noqa: E731
        which.reshape(which.shape + (1,) * (new.ndim - 2)), new, old
    )
    pairs = pairs._replace(
        touching=sel(touching, pairs.touching),
        count=sel(m.count, pairs.count),
        kind=sel(m.kind, pairs.kind),
        normal=sel(m.normal, pairs.normal),
        point=sel(m.point, pairs.point),
        points=sel(m.points, pairs.points),
        ids=sel(m.ids, pairs.ids),
        ni=sel(ni, pairs.ni),
        ti=sel(ti, pairs.ti),
    )
    return pairs, begin, end


def apply_events(leg_contact, game_over, key, begin, end):
    """ContactDetector: hull begin -> game over; a leg's flag follows the last event.

    Events of one pass are delivered in list order (decreasing key), so the last one
    for a leg is the one with the smallest key.
    """
    game_over = game_over | jnp.any(begin[HULL])
    flags = []
    for i in range(2):
        b = i + 1
        ev = begin[b] | end[b]
        k = jnp.where(ev, key[b], jnp.iinfo(jnp.int32).max)
        last = jnp.argmin(k)
        flags.append(jnp.where(jnp.any(ev), begin[b, last], leg_contact[i]))
    return jnp.stack(flags), game_over


def top2(mask, key):
    """Per body, the two pairs with the largest key among `mask`: (idx [NB,2], ok [NB,2])."""
    k = jnp.where(mask, key, -1)
    i0 = jnp.argmax(k, axis=-1)
    ok0 = jnp.take_along_axis(k, i0[:, None], -1)[:, 0] >= 0
    k1 = jnp.where(jnp.arange(NE)[None, :] == i0[:, None], -1, k)
    i1 = jnp.argmax(k1, axis=-1)
    ok1 = jnp.take_along_axis(k1, i1[:, None], -1)[:, 0] >= 0
    return jnp.stack([i0, i1], -1), jnp.stack([ok0, ok1], -1)


def scatter_slots(full, idx, ok, vals):
    """Write vals [NB, 2, ...] into full [NB, NE, ...] at idx where ok.

    A masked select per slot, not `.at[].set`: `_top2` repeats an index for an unused
    second slot, and a scatter with repeated indices may keep either value.
    """
    for k in range(2):
        hit = (jnp.arange(NE)[None, :] == idx[:, k : k + 1]) & ok[:, k : k + 1]
        hit = hit.reshape(hit.shape + (1,) * (full.ndim - 2))
        full = jnp.where(hit, jnp.expand_dims(vals[:, k], 1), full)
    return full


def gather_slots(pairs: Pairs, idx, ok) -> Slots:
    g = lambda x: x[jnp.arange(NB)[:, None], idx]  # noqa: E731
    return Slots(
        active=ok, count=g(pairs.count), kind=g(pairs.kind), normal=g(pairs.normal),
        point=g(pairs.point), points=g(pairs.points), ni=g(pairs.ni), ti=g(pairs.ti),
    )


def find_new_contacts(pairs: Pairs, counter, fat, edge_fat, moved):
    """b2ContactManager::FindNewContacts for the proxies that moved."""
    counter = counter + 1
    new = []
    for b in range(NB):
        new.append(moved[b] & fat_overlap(fat[b], edge_fat))
    new = jnp.stack(new) & ~pairs.exists
    key = counter * KEY_STRIDE + jnp.arange(NE)[None, :] * 3 + jnp.arange(NB)[:, None]
    fresh = empty_pairs()
    sel = lambda f, o: jnp.where(new.reshape(new.shape + (1,) * (f.ndim - 2)), f, o)  # noqa: E731
    pairs = jax.tree.map(sel, fresh, pairs)
    pairs = pairs._replace(
        exists=pairs.exists | new, key=jnp.where(new, key.astype(jnp.int32), pairs.key)
    )
    return pairs, counter


def swept_reach(sweep: Sweeps, edges, margin=np.float32(0.05)):
    """bool [NB, NE]: body b's swept AABB (start of the remaining sweep and its end,
    with skins, grown by `margin` for rotation between the two) meets edge e's AABB."""

    def one(b, c0, a0, c, a):
        s0, k0, p0x, p0y = origin(b, c0[0], c0[1], a0)
        s1, k1, p1x, p1y = origin(b, c[0], c[1], a)
        aabb0 = body_aabb(b, s0, k0, p0x, p0y)
        aabb1 = body_aabb(b, s1, k1, p1x, p1y)
        lo = jnp.minimum(aabb0[0:2], aabb1[0:2]) - margin
        hi = jnp.maximum(aabb0[2:4], aabb1[2:4]) + margin
        return jnp.all(elo <= hi, -1) & jnp.all(lo <= ehi, -1)

    elo = jnp.minimum(edges[:, 0:2], edges[:, 2:4]) - RADIUS
    ehi = jnp.maximum(edges[:, 0:2], edges[:, 2:4]) + RADIUS
    return jax.vmap(one)(jnp.arange(NB), sweep.c0, sweep.a0, sweep.c, sweep.a)
