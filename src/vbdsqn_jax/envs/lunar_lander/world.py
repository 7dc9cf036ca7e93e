"""One `b2World::Step` of the lander scene: contact update and listener callbacks,
island solve, sleep, broad-phase bookkeeping and continuous collision (TOI).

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

The bottom edge (0, 0)-(W, 0) that gymnasium also creates is left out: terrain heights
are 0.33 * (sum of three U(0, H/2)), so the terrain stays at least a skin above it
except with probability ~1e-9 per chunk, and no body reaches it without first passing
through the terrain, which TOI prevents.

A body never touches more than two 2-m terrain edges at once (the hull is 1.15 m wide);
the solver and TOI work on the two newest existing/touching contacts of each body.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander import geometry as G
from vbdsqn_jax.envs.lunar_lander import solver as S
from vbdsqn_jax import lanes

NE = C.N_EDGES
NB = S.N_BODIES
SHAPES = (G.HULL, G.LEG, G.LEG)
KEY_STRIDE = 40  # > 3 * NE
MAX_TOI_EVENTS = 16  # per step; Box2D allows 9 per contact, real steps need 0-3
# Contact solves of at most this many worlds at once put the three bodies' contacts in
# one kernel per slot (solver.solve_island's merge_bodies).
MERGE_BODIES_UP_TO = 32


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


class World(NamedTuple):
    """Everything Box2D carries from one Step to the next for this scene."""

    bodies: S.Bodies
    joints: S.Joints
    pairs: Pairs
    fat: jax.Array  # f32 [N_BODIES, 4] fat AABB (lower x, lower y, upper x, upper y)
    sleep_time: jax.Array  # f32 [N_BODIES]
    awake: jax.Array  # bool []
    leg_contact: jax.Array  # bool [2] legs[i].ground_contact
    game_over: jax.Array  # bool []
    key_counter: jax.Array  # int32 [] FindNewContacts calls so far
    stepped: jax.Array  # bool [] false before the world's first Step (dtRatio 0)


def empty_pairs() -> Pairs:
    z = lambda *s, d=jnp.float32: jnp.zeros((NB, NE) + s, d)  # noqa: E731
    return Pairs(
        exists=z(d=bool), key=z(d=jnp.int32), touching=z(d=bool), count=z(d=jnp.int32),
        kind=z(d=jnp.int32), normal=z(2), point=z(2), points=z(2, 2),
        ids=-jnp.ones((NB, NE, 2), jnp.int32), ni=z(2), ti=z(2),
    )


def terrain_edges(smooth_y):
    """Edge fixtures from the smoothed heights: f32 [N_EDGES, 4] (x1, y1, x2, y2)."""
    x = jnp.asarray(C.CHUNK_X, jnp.float32)
    return jnp.stack([x[:-1], smooth_y[:-1], x[1:], smooth_y[1:]], axis=-1)


def edge_fat_aabbs(edges):
    """b2EdgeShape::ComputeAABB (skin 0.01) grown by the proxy's 0.1 extension."""
    lo = jnp.minimum(edges[:, 0:2], edges[:, 2:4]) - G.RADIUS
    hi = jnp.maximum(edges[:, 0:2], edges[:, 2:4]) + G.RADIUS
    return jnp.concatenate([lo - C.AABB_EXTENSION, hi + C.AABB_EXTENSION], axis=-1)


def body_aabb(b: int, s, c, px, py):
    """b2PolygonShape::ComputeAABB -> f32 [4]."""
    lv = SHAPES[b].verts
    wx, wy = G.mul_xf(s, c, px, py, jnp.asarray(lv[:, 0]), jnp.asarray(lv[:, 1]))
    return jnp.stack(
        [jnp.min(wx) - G.RADIUS, jnp.min(wy) - G.RADIUS, jnp.max(wx) + G.RADIUS, jnp.max(wy) + G.RADIUS]
    )


def initial_fat(b: int, s, c, px, py):
    aabb = body_aabb(b, s, c, px, py)
    return aabb + jnp.array([-1, -1, 1, 1], jnp.float32) * C.AABB_EXTENSION


def _overlap(fat_b, fat_e):
    """b2TestOverlap of fat AABBs: [4] x [NE, 4] -> bool [NE]."""
    d1 = fat_e[:, 0:2] - fat_b[2:4]
    d2 = fat_b[0:2] - fat_e[:, 2:4]
    return ~(jnp.any(d1 > 0, axis=-1) | jnp.any(d2 > 0, axis=-1))


def synchronize(b: int, fat, c0, a0, c1, a1):
    """b2Body::SynchronizeFixtures -> (new fat AABB [4], moved bool [])."""
    s0, k0, p0x, p0y = S.origin(b, c0[0], c0[1], a0)
    s1, k1, p1x, p1y = S.origin(b, c1[0], c1[1], a1)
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


def _slot_manifolds(bodies: S.Bodies, edges, idx) -> G.Manifold:
    """Manifolds of the pairs (b, idx[b, k]): leaves [NB, 2, ...]."""
    s, c, px, py = jax.vmap(S.origin)(jnp.arange(NB), bodies.c[:, 0], bodies.c[:, 1], bodies.a)
    hull = jax.vmap(lambda e: G.collide_edge_polygon(G.HULL, e, s[0], c[0], px[0], py[0]))(edges[idx[0]])
    legs = jax.vmap(
        lambda e, s_, c_, x_, y_: G.collide_edge_polygon(G.LEG, e, s_, c_, x_, y_)
    )(edges[idx[1:].reshape(-1)], jnp.repeat(s[1:], 2), jnp.repeat(c[1:], 2),
      jnp.repeat(px[1:], 2), jnp.repeat(py[1:], 2))
    return jax.tree.map(
        lambda h, l: jnp.concatenate([h[None], l.reshape((2, 2) + l.shape[1:])]), hull, legs
    )


def _empty_manifold(shape=()) -> G.Manifold:
    return G.Manifold(
        count=jnp.zeros(shape, jnp.int32), kind=jnp.ones(shape, jnp.int32),
        normal=jnp.zeros(shape + (2,)), point=jnp.zeros(shape + (2,)),
        points=jnp.zeros(shape + (2, 2)), ids=-jnp.ones(shape + (2,), jnp.int32),
    )


def _slot_manifolds_batch(bodies: S.Bodies, edges, idx, ok) -> G.Manifold:
    """`_slot_manifolds` of a batch of worlds, computed for the `ok` slots only (the
    others are left empty): leaves [N, NB, 2, ...]."""
    n = idx.shape[0]
    s, c, px, py = jax.vmap(jax.vmap(S.origin))(
        jnp.broadcast_to(jnp.arange(NB), (n, NB)), bodies.c[..., 0], bodies.c[..., 1], bodies.a
    )
    xf = jnp.stack([s, c, px, py], -1)  # [N, NB, 4]
    e = edges[jnp.arange(n)[:, None, None], idx]  # [N, NB, 2, 4]
    out = []
    for shape, bodies_ in ((G.HULL, [S.HULL]), (G.LEG, [S.LEG0, S.LEG1])):
        nb = len(bodies_)
        flat_e = e[:, bodies_].reshape(-1, 4)
        flat_xf = jnp.repeat(xf[:, bodies_], 2, axis=1).reshape(-1, 4)
        m = lanes.where_lanes(
            ok[:, bodies_].reshape(-1),
            lambda ed, x, shape=shape: G.collide_edge_polygon(shape, ed, x[0], x[1], x[2], x[3]),
            (flat_e, flat_xf),
            _empty_manifold((n * nb * 2,)),
        )
        out.append(jax.tree.map(lambda x, nb=nb: x.reshape((n, nb, 2) + x.shape[1:]), m))
    return jax.tree.map(lambda h, l: jnp.concatenate([h, l], axis=1), *out)


def _manifold_table(m: G.Manifold, idx, ok) -> G.Manifold:
    """Slot manifolds [NB, 2, ...] as a full [NB, NE] table whose entries other than
    the `ok` slots are empty manifolds."""
    m = m._replace(count=jnp.where(ok, m.count, 0), ids=jnp.where(ok[..., None], m.ids, -1))
    return jax.tree.map(lambda full, v: _scatter(full, idx, ok, v), _empty_manifold((NB, NE)), m)


def _match_impulses(old_ids, old_count, old_imp, new_ids):
    """b2Contact::Update: new points take the impulses of old points with equal ids."""
    valid_old = jnp.arange(2) < old_count[..., None]
    eq = (new_ids[..., :, None] == old_ids[..., None, :]) & valid_old[..., None, :]
    # First matching old point wins (break in Box2D's loop).
    first = jnp.argmax(eq, axis=-1)
    hit = jnp.any(eq, axis=-1)
    got = jnp.take_along_axis(old_imp, first, axis=-1)
    return jnp.where(hit, got, 0.0)


def _update_pairs(pairs: Pairs, m: G.Manifold, which):
    """b2Contact::Update on the pairs selected by `which` (bool [NB, NE]).

    Returns (pairs, begin, end) with begin/end bool [NB, NE] listener events.
    """
    ni = _match_impulses(pairs.ids, pairs.count, pairs.ni, m.ids)
    ti = _match_impulses(pairs.ids, pairs.count, pairs.ti, m.ids)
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


def _apply_events(leg_contact, game_over, key, begin, end):
    """ContactDetector: hull begin -> game over; a leg's flag follows the last event.

    Events of one pass are delivered in list order (decreasing key), so the last one
    for a leg is the one with the smallest key.
    """
    game_over = game_over | jnp.any(begin[S.HULL])
    flags = []
    for i in range(2):
        b = i + 1
        ev = begin[b] | end[b]
        k = jnp.where(ev, key[b], jnp.iinfo(jnp.int32).max)
        last = jnp.argmin(k)
        flags.append(jnp.where(jnp.any(ev), begin[b, last], leg_contact[i]))
    return jnp.stack(flags), game_over


def _top2(mask, key):
    """Per body, the two pairs with the largest key among `mask`: (idx [NB,2], ok [NB,2])."""
    k = jnp.where(mask, key, -1)
    i0 = jnp.argmax(k, axis=-1)
    ok0 = jnp.take_along_axis(k, i0[:, None], -1)[:, 0] >= 0
    k1 = jnp.where(jnp.arange(NE)[None, :] == i0[:, None], -1, k)
    i1 = jnp.argmax(k1, axis=-1)
    ok1 = jnp.take_along_axis(k1, i1[:, None], -1)[:, 0] >= 0
    return jnp.stack([i0, i1], -1), jnp.stack([ok0, ok1], -1)


def _scatter(full, idx, ok, vals):
    """Write vals [NB, 2, ...] into full [NB, NE, ...] at idx where ok.

    A masked select per slot, not `.at[].set`: `_top2` repeats an index for an unused
    second slot, and a scatter with repeated indices may keep either value.
    """
    for k in range(2):
        hit = (jnp.arange(NE)[None, :] == idx[:, k : k + 1]) & ok[:, k : k + 1]
        hit = hit.reshape(hit.shape + (1,) * (full.ndim - 2))
        full = jnp.where(hit, jnp.expand_dims(vals[:, k], 1), full)
    return full


def _gather(pairs: Pairs, idx, ok) -> S.Slots:
    g = lambda x: x[jnp.arange(NB)[:, None], idx]  # noqa: E731
    return S.Slots(
        active=ok, count=g(pairs.count), kind=g(pairs.kind), normal=g(pairs.normal),
        point=g(pairs.point), points=g(pairs.points), ni=g(pairs.ni), ti=g(pairs.ti),
    )


def _find_new_contacts(pairs: Pairs, counter, fat, edge_fat, moved):
    """b2ContactManager::FindNewContacts for the proxies that moved."""
    counter = counter + 1
    new = []
    for b in range(NB):
        new.append(moved[b] & _overlap(fat[b], edge_fat))
    new = jnp.stack(new) & ~pairs.exists
    key = counter * KEY_STRIDE + jnp.arange(NE)[None, :] * 3 + jnp.arange(NB)[:, None]
    fresh = empty_pairs()
    sel = lambda f, o: jnp.where(new.reshape(new.shape + (1,) * (f.ndim - 2)), f, o)  # noqa: E731
    pairs = jax.tree.map(sel, fresh, pairs)
    pairs = pairs._replace(
        exists=pairs.exists | new, key=jnp.where(new, key.astype(jnp.int32), pairs.key)
    )
    return pairs, counter


def solve_step(
    world: World, edges, force, velocity_iterations: int, position_iterations: int,
    contacts: bool = True,
):
    """The part of `world_step` before continuous collision: Collide, the island
    solve, sleep and the broad-phase. Returns (toi_state, rest) for `finish_step`."""
    if contacts:
        idx, ok, aux = _collide_begin(world, edges)
        m = _slot_manifolds(world.bodies, edges, idx)
        pairs, leg_contact, game_over = _collide_end(world, idx, ok, m, aux)
    else:
        pairs, leg_contact, game_over = world.pairs, world.leg_contact, world.game_over
    island = _island_inputs(world, pairs, force)
    solved = S.solve_island(
        *island[:5], velocity_iterations, position_iterations, G.world_points, contacts
    )
    return _after_island(world, edges, pairs, leg_contact, game_over, island, solved)


def solve_step_batch(world: World, edges, force, velocity_iterations: int, position_iterations: int):
    """`solve_step` for a batch of worlds: the narrow phase runs on the pairs that
    can touch, and the island solve of a world without touching contacts drops
    the contact constraints (which are no-ops for it)."""
    idx, ok, aux = jax.vmap(_collide_begin)(world, edges)
    m = _slot_manifolds_batch(world.bodies, edges, idx, ok)
    pairs, leg_contact, game_over = jax.vmap(_collide_end)(world, idx, ok, m, aux)
    island = jax.vmap(_island_inputs)(world, pairs, force)
    touching = jnp.any(island[2].active, axis=(1, 2))

    def solve(contacts, merge_bodies=False):
        return lambda *a: S.solve_island(
            *a, velocity_iterations, position_iterations, G.world_points, contacts,
            merge_bodies,
        )

    n = touching.shape[0]
    capacity = lanes.default_capacity(n)
    # Small (sub-)batches are latency-bound: fewer, fatter kernels win there.
    merge = capacity <= MERGE_BODIES_UP_TO
    if capacity >= n:
        # A small batch: one solve with contacts (a no-op for the others) has the
        # fewest kernels.
        solved = jax.vmap(solve(True, merge))(*island[:5])
    else:
        # Every world gets the joints-only solve at once; the few that touch the
        # terrain get the full one, `capacity` at a time.
        free = jax.vmap(solve(False))(*island[:5])
        solved = lanes.where_lanes(touching, solve(True, merge), island[:5], free, capacity)
    return jax.vmap(_after_island)(world, edges, pairs, leg_contact, game_over, island, solved)


def _collide_begin(world: World, edges):
    """Collide, first half: which pairs are destroyed, updated, and which of the
    updated ones can have manifold points (two per body at most)."""
    edge_fat = edge_fat_aabbs(edges)
    pairs = world.pairs
    awake = world.awake
    # Destroy pairs whose fat AABBs separated, update the rest.
    overlap = jnp.stack([_overlap(world.fat[b], edge_fat) for b in range(NB)])
    destroy = awake & pairs.exists & ~overlap
    update = awake & pairs.exists & overlap
    # Only pairs whose AABBs (skins included) meet can have manifold points; the
    # others get Box2D's result for them, an empty manifold.
    here = dict(c0=world.bodies.c, a0=world.bodies.a, c=world.bodies.c, a=world.bodies.a)
    reach = jnp.stack([_swept_reach(b, here, edges, np.float32(0.01)) for b in range(NB)])
    idx, ok = _top2(update & reach, pairs.key)
    return idx, ok, (destroy, update)


def _collide_end(world: World, idx, ok, m: G.Manifold, aux):
    """Collide, second half: contact updates and listener events from the slot
    manifolds m (leaves [NB, 2, ...])."""
    destroy, update = aux
    m = _manifold_table(m, idx, ok)
    pairs, begin, end = _update_pairs(world.pairs, m, update)
    end = end | (destroy & pairs.touching)
    leg_contact, game_over = _apply_events(
        world.leg_contact, world.game_over, pairs.key, begin, end
    )
    pairs = pairs._replace(exists=pairs.exists & ~destroy, touching=pairs.touching & ~destroy)
    return pairs, leg_contact, game_over


def _island_inputs(world: World, pairs: Pairs, force):
    """Arguments of `solver.solve_island` (bodies, joints, slots, force, dt_ratio) and
    the slot indices (idx, ok) the impulses go back to."""
    idx, ok = _top2(pairs.touching, pairs.key)
    slots = _gather(pairs, idx, ok)
    dt_ratio = jnp.where(world.stepped, np.float32(1.0), np.float32(0.0))
    return world.bodies, world.joints, slots, force, dt_ratio, idx, ok


def _after_island(world: World, edges, pairs: Pairs, leg_contact, game_over, island, solved):
    """Sleep, broad-phase and the TOI loop's initial state after the island solve."""
    edge_fat = edge_fat_aabbs(edges)
    awake = world.awake
    idx, ok = island[5], island[6]
    bodies, joints, ni, ti, solved = solved
    ok = ok & awake
    pairs = pairs._replace(ni=_scatter(pairs.ni, idx, ok, ni), ti=_scatter(pairs.ti, idx, ok, ti))

    # Sleep: every body slow for b2_timeToSleep and the position solve converged.
    h = C.DT
    slow = (bodies.w * bodies.w <= C.ANG_TOL_SQ) & (jnp.sum(bodies.v * bodies.v, -1) <= C.LIN_TOL_SQ)
    # Box2D sums v.x*v.x + v.y*v.y in that order; jnp.sum over two terms does the same.
    sleep_time = jnp.where(slow, world.sleep_time + h, 0.0)
    min_sleep = jnp.min(jnp.where(slow, sleep_time, 0.0))
    fall_asleep = (min_sleep >= C.TIME_TO_SLEEP) & solved
    bodies = jax.tree.map(lambda new, old: jnp.where(awake, new, old), bodies, world.bodies)
    joints = jax.tree.map(lambda new, old: jnp.where(awake, new, old), joints, world.joints)
    sleep_time = jnp.where(awake, sleep_time, world.sleep_time)
    asleep_now = awake & fall_asleep
    bodies = bodies._replace(
        v=jnp.where(asleep_now, 0.0, bodies.v), w=jnp.where(asleep_now, 0.0, bodies.w)
    )
    sleep_time = jnp.where(asleep_now, 0.0, sleep_time)

    # Broad-phase: synchronize the moved proxies, then look for new pairs.
    fat = world.fat
    moved = []
    new_fat = []
    for b in range(NB):
        f, mv = synchronize(b, fat[b], world.bodies.c[b], world.bodies.a[b], bodies.c[b], bodies.a[b])
        new_fat.append(jnp.where(awake, f, fat[b]))
        moved.append(awake & mv)
    fat = jnp.stack(new_fat)
    pairs, counter = _find_new_contacts(pairs, world.key_counter, fat, edge_fat, jnp.stack(moved))
    awake_after = awake & ~fall_asleep

    # --- Continuous collision (its loop lives in `finish_step`).
    sweep = dict(
        c0=world.bodies.c, a0=world.bodies.a, c=bodies.c, a=bodies.a,
        alpha0=jnp.zeros(NB, jnp.float32),
    )
    toi_state = dict(
        pairs=pairs, fat=fat, counter=counter, v=bodies.v, w=bodies.w, sweep=sweep,
        leg_contact=leg_contact, game_over=game_over,
        enabled=jnp.ones((NB, NE), bool), valid=jnp.zeros((NB, NE), bool),
        toi=jnp.ones((NB, NE), jnp.float32), count=jnp.zeros((NB, NE), jnp.int32),
        done=~awake_after | ~_any_toi_candidate(pairs, sweep, edges),
        events=jnp.zeros((), jnp.int32), edges=edges, edge_fat=edge_fat,
    )
    rest = dict(joints=joints, sleep_time=sleep_time, awake=awake_after)
    return toi_state, rest


def toi_pending(st) -> jax.Array:
    """bool []: the TOI loop of this world has another event to look for."""
    return ~st["done"] & (st["events"] < MAX_TOI_EVENTS)


def finish_step(toi_state, rest) -> World:
    """The World after the TOI loop has run on `toi_state`."""
    sw = toi_state["sweep"]
    bodies = S.Bodies(c=sw["c"], a=sw["a"], v=toi_state["v"], w=toi_state["w"])
    return World(
        bodies=bodies, joints=rest["joints"], pairs=toi_state["pairs"], fat=toi_state["fat"],
        sleep_time=rest["sleep_time"], awake=rest["awake"], leg_contact=toi_state["leg_contact"],
        game_over=toi_state["game_over"], key_counter=toi_state["counter"],
        stepped=jnp.ones((), bool),
    )


def world_step(
    world: World, edges, force, velocity_iterations: int, position_iterations: int,
    contacts: bool = True,
):
    """b2World::Step(1/50, velocity_iterations, position_iterations) for the lander.

    Args:
      world: the World before the step (engine impulses already applied).
      edges: f32 [N_EDGES, 4] terrain segments.
      force: f32 [2] force on the hull, consumed by this step.
      contacts: static. False skips Collide, contact constraints and TOI: exact for a
        step in which no contact can exist (reset's first step, bodies 6 m above the
        highest terrain), and much cheaper.
    Returns:
      The World after the step.
    """
    toi_state, rest = solve_step(world, edges, force, velocity_iterations, position_iterations, contacts)
    if contacts:
        toi_state = jax.lax.while_loop(
            toi_pending, lambda st: toi_event(st, velocity_iterations), toi_state
        )
    return finish_step(toi_state, rest)


def world_step_batch(
    world: World, edges, force, velocity_iterations: int, position_iterations: int,
    capacity=None,
):
    """`world_step` for a batch of worlds (leading axis N on every leaf).

    The expensive parts run only where they are needed (`solve_step_batch`,
    `toi_loop_batch`); the result of each world is the one `world_step` gives it,
    bit for bit (tested).
    """
    toi_state, rest = solve_step_batch(world, edges, force, velocity_iterations, position_iterations)
    toi_state = toi_loop_batch(toi_state, velocity_iterations, capacity)
    return jax.vmap(finish_step)(toi_state, rest)


def toi_loop_batch(st, velocity_iterations: int, capacity=None):
    """The TOI loop of a batch of worlds (leading axis N), paying for busy ones.

    Each turn gathers up to `capacity` worlds whose loop goes on, computes the times
    of impact their turn needs (only the uncached ones, pair by pair, on a pool of
    pairs: `lanes.where_lanes`), resolves the turn of each, and scatters them back.
    Every world goes through the same turns as in `world_step`.
    """
    n = jax.tree.leaves(st)[0].shape[0]
    kw = capacity or lanes.default_capacity(n)

    def shape_tois(shape, sub, idx, need, bodies):
        # Flatten (world, body, slot) for the bodies sharing `shape`.
        nb = len(bodies)
        e = sub["edges"][jnp.arange(kw)[:, None, None], idx[:, bodies]]  # [kw, nb, 2, 4]
        sw = jax.vmap(lambda s: jax.tree.map(
            lambda *x: jnp.repeat(jnp.stack(x), 2, axis=0),
            *[_body_sweep(s, b) for b in bodies]))(sub["sweep"])
        flat = lambda x: x.reshape((kw * nb * 2,) + x.shape[2:])  # noqa: E731
        default = (
            jnp.full((kw * nb * 2,), G.TOI_SEPARATED, jnp.int32),
            jnp.ones((kw * nb * 2,), jnp.float32),
        )
        state, t = lanes.where_lanes(
            need[:, bodies].reshape(-1),
            lambda ed, swp: G.time_of_impact(shape, ed, swp),
            (e.reshape(-1, 4), jax.tree.map(flat, sw)),
            default,
        )
        return state.reshape(kw, nb, 2), t.reshape(kw, nb, 2)

    def turn(st):
        pending = jax.vmap(toi_pending)(st)
        idx_w, valid_w = lanes._compact(pending, kw)
        sub = lanes._gather(st, idx_w)
        busy = jax.vmap(toi_pending)(sub) & valid_w
        idx, ok, need = jax.vmap(_toi_candidates)(sub)
        need = need & busy[:, None, None]
        hull_s, hull_t = shape_tois(G.HULL, sub, idx, need, [S.HULL])
        legs_s, legs_t = shape_tois(G.LEG, sub, idx, need, [S.LEG0, S.LEG1])
        toi_s = jnp.concatenate([hull_s, legs_s], axis=1)
        toi_t = jnp.concatenate([hull_t, legs_t], axis=1)
        new = jax.vmap(
            lambda *a: _toi_resolve(*a, velocity_iterations)
        )(sub, idx, ok, need, toi_s, toi_t)
        return lanes._scatter(st, idx_w, lanes._select(busy, new, sub))

    return jax.lax.while_loop(lambda st: jnp.any(jax.vmap(toi_pending)(st)), turn, st)


def _any_toi_candidate(pairs: Pairs, sweep, edges) -> jax.Array:
    """bool []: some existing pair is within reach of its body's sweep.

    Without one, the first turn of the TOI loop finds no candidate and ends it; this
    is that turn's answer, without its cost.
    """
    reach = jnp.stack([_swept_reach(b, sweep, edges) for b in range(NB)])
    return jnp.any(pairs.exists & reach)


def _swept_reach(b: int, sweep, edges, margin=np.float32(0.05)):
    """bool [NE]: the body's swept AABB (start of the remaining sweep and its end, with
    skins, grown by `margin` for rotation between the two) meets edge e's AABB."""
    s0, k0, p0x, p0y = S.origin(b, sweep["c0"][b, 0], sweep["c0"][b, 1], sweep["a0"][b])
    s1, k1, p1x, p1y = S.origin(b, sweep["c"][b, 0], sweep["c"][b, 1], sweep["a"][b])
    a = body_aabb(b, s0, k0, p0x, p0y)
    bb = body_aabb(b, s1, k1, p1x, p1y)
    lo = jnp.minimum(a[0:2], bb[0:2]) - margin
    hi = jnp.maximum(a[2:4], bb[2:4]) + margin
    elo = jnp.minimum(edges[:, 0:2], edges[:, 2:4]) - G.RADIUS
    ehi = jnp.maximum(edges[:, 0:2], edges[:, 2:4]) + G.RADIUS
    return jnp.all(elo <= hi, -1) & jnp.all(lo <= ehi, -1)


def _body_sweep(sweep, b):
    return G.Sweep(
        lc=jnp.asarray(S.LOCAL_CENTER[b]), c0=sweep["c0"][b], a0=sweep["a0"][b],
        c=sweep["c"][b], a=sweep["a"][b], alpha0=sweep["alpha0"][b],
    )


def _toi_candidates(st):
    """Which contacts of this world take part in the next TOI turn.

    Returns (idx int32 [NB, 2], ok bool [NB, 2], need bool [NB, 2]): each body's two
    newest existing pairs within reach of its sweep, and those of them whose time of
    impact is not cached yet.
    """
    pairs = st["pairs"]
    eligible = pairs.exists & st["enabled"] & (st["count"] <= C.MAX_SUB_STEPS)
    # Only pairs the body can reach during its sweep can have a time of impact: the
    # TOI target (0.005 m between cores) lies inside both skins, so the swept AABB must
    # meet the edge's AABB. Box2D also visits existing pairs that fail this test (their
    # result is "separated"); leaving them out keeps at most two per body.
    reach = jnp.stack([_swept_reach(b, st["sweep"], st["edges"]) for b in range(NB)])
    idx, ok = _top2(pairs.exists & reach, pairs.key)
    rows = jnp.arange(NB)[:, None]
    need = ok & ~st["valid"][rows, idx] & eligible[rows, idx]
    return idx, ok, need


def _all_tois(st, idx):
    """Times of impact of all slots: (state int32 [NB, 2], t f32 [NB, 2])."""
    # The legs share one shape: one vmapped call covers both.
    sws = [_body_sweep(st["sweep"], b) for b in range(NB)]
    legs_sw = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), 2, axis=0), sws[1], sws[2])
    edges = st["edges"]
    hull_st, hull_t = jax.vmap(lambda ed: G.time_of_impact(G.HULL, ed, sws[0]))(edges[idx[0]])
    legs_st, legs_t = jax.vmap(lambda ed, sw: G.time_of_impact(G.LEG, ed, sw))(
        edges[idx[1:].reshape(-1)], legs_sw
    )
    state = jnp.concatenate([hull_st[None], legs_st.reshape(2, 2)])
    t = jnp.concatenate([hull_t[None], legs_t.reshape(2, 2)])
    return state, t


def toi_event(st, velocity_iterations: int):
    """One turn of b2World::SolveTOI's loop: find the earliest TOI and resolve it.

    A function of the carry alone (it holds the world's edges)."""
    idx, ok, need = _toi_candidates(st)
    toi_state, toi_t = _all_tois(st, idx)
    return _toi_resolve(st, idx, ok, need, toi_state, toi_t, velocity_iterations)


def _toi_resolve(st, idx, ok, need, toi_state, toi_t, velocity_iterations):
    """The rest of a TOI turn, given the times of impact of the `need` slots."""
    pairs = st["pairs"]
    sweep = st["sweep"]
    edges, edge_fat = st["edges"], st["edge_fat"]
    eligible = pairs.exists & st["enabled"] & (st["count"] <= C.MAX_SUB_STEPS)
    alpha0 = sweep["alpha0"][:, None]
    alphas = jnp.where(
        toi_state == G.TOI_TOUCHING, jnp.minimum(alpha0 + (1.0 - alpha0) * toi_t, 1.0), 1.0
    )
    toi = _scatter(st["toi"], idx, need, alphas)
    valid = _scatter(st["valid"], idx, need, jnp.ones((NB, 2), bool))
    in_table = _scatter(jnp.zeros((NB, NE), bool), idx, ok, jnp.ones((NB, 2), bool))
    cand = eligible & valid & in_table

    # Earliest TOI; ties go to the first contact in list order (largest key).
    alpha = jnp.where(cand, toi, 2.0)
    min_alpha = jnp.min(alpha)
    tie = cand & (alpha == min_alpha)
    flat = jnp.argmax(jnp.where(tie, pairs.key, -1).reshape(-1))
    eb, ee = flat // NE, flat % NE
    finished = ~jnp.any(cand) | (np.float32(1.0) - np.float32(10.0) * C.EPSILON < min_alpha)

    # Advance the body to the TOI (b2Body::Advance).
    c0 = sweep["c0"][eb]
    a0 = sweep["a0"][eb]
    c1 = sweep["c"][eb]
    a1 = sweep["a"][eb]
    al0 = sweep["alpha0"][eb]
    beta = (jnp.where(finished, al0, min_alpha) - al0) / (1.0 - al0)
    ca = (1.0 - beta) * c0 + beta * c1
    aa = (1.0 - beta) * a0 + beta * a1

    # Update the TOI contact at the advanced pose.
    def manifold_at(e, cx, cy, ang):
        # The legs share a shape and mass data: two collisions cover the three bodies.
        ms = [
            G.collide_edge_polygon(SHAPES[bb], edges[e], *S.origin(bb, cx, cy, ang))
            for bb in (S.HULL, S.LEG0)
        ]
        return jax.tree.map(lambda *x: jnp.stack(x)[jnp.minimum(eb, 1)], *ms)

    m = manifold_at(ee, ca[0], ca[1], aa)
    one = jnp.zeros((NB, NE), bool).at[eb, ee].set(True)
    m_full = jax.tree.map(lambda x: jnp.broadcast_to(x, (NB, NE) + x.shape), m)
    pairs2, begin, end = _update_pairs(pairs, m_full, one)
    leg_contact, game_over = _apply_events(st["leg_contact"], st["game_over"], pairs.key, begin, end)
    count = st["count"].at[eb, ee].add(1)
    valid = valid.at[eb, ee].set(False)
    touching = pairs2.touching[eb, ee]

    # Not touching: disable the contact for the rest of this step, keep the sweep.
    enabled = st["enabled"].at[eb, ee].set(touching)

    # Touching: the island is this body and its other touching contacts.
    other = jnp.where(idx[eb, 0] == ee, idx[eb, 1], idx[eb, 0])
    has_other = jnp.where(idx[eb, 0] == ee, ok[eb, 1], ok[eb, 0]) & touching
    mo = manifold_at(other, ca[0], ca[1], aa)
    # Box2D re-enables any contact it updates.
    mo_full = jax.tree.map(lambda x: jnp.broadcast_to(x, (NB, NE) + x.shape), mo)
    one_o = jnp.zeros((NB, NE), bool).at[eb, other].set(has_other)
    pairs3, begin_o, end_o = _update_pairs(pairs2, mo_full, one_o)
    leg_contact3, game_over3 = _apply_events(leg_contact, game_over, pairs.key, begin_o, end_o)
    enabled = jnp.where(one_o, True, enabled)
    other_touch = has_other & pairs3.touching[eb, other]

    h = (1.0 - jnp.where(finished, np.float32(0.0), min_alpha)) * C.DT
    vel = (st["v"][eb, 0], st["v"][eb, 1], st["w"][eb])
    sl = lambda x: jnp.stack([x[eb, ee], x[eb, other]])  # noqa: E731
    toi_slots = S.Slots(
        active=jnp.stack([jnp.ones((), bool), other_touch]),
        count=sl(pairs3.count), kind=sl(pairs3.kind), normal=sl(pairs3.normal),
        point=sl(pairs3.point), points=sl(pairs3.points),
        ni=jnp.zeros((2, 2), jnp.float32), ti=jnp.zeros((2, 2), jnp.float32),
    )
    p_toi, p_end, v_new = S.solve_toi(
        eb, (ca[0], ca[1], aa), vel, toi_slots, h, velocity_iterations, G.world_points
    )

    # Commit (only when the contact is solid and an event was found).
    act = ~finished & touching
    upd = lambda arr, val: arr.at[eb].set(jnp.where(act, val, arr[eb]))  # noqa: E731
    sweep_n = dict(
        c0=upd(sweep["c0"], jnp.stack(p_toi[:2])),
        a0=upd(sweep["a0"], p_toi[2]),
        c=upd(sweep["c"], jnp.stack(p_end[:2])),
        a=upd(sweep["a"], p_end[2]),
        alpha0=upd(sweep["alpha0"], min_alpha),
    )
    v = upd(st["v"], jnp.stack(v_new[:2]))
    w = upd(st["w"], v_new[2])

    fats = []
    moves = []
    for b in range(NB):
        f, mv = synchronize(
            b, st["fat"][b], sweep_n["c0"][b], sweep_n["a0"][b], sweep_n["c"][b], sweep_n["a"][b]
        )
        fats.append(f)
        moves.append(mv)
    is_b = jnp.arange(NB) == eb
    fat = jnp.where((act & is_b)[:, None], jnp.stack(fats), st["fat"])
    moved = act & is_b & jnp.stack(moves)
    pairs_c, counter = _find_new_contacts(pairs3, st["counter"], fat, edge_fat, moved)
    # The TOI contacts of the displaced body must be recomputed.
    valid_c = jnp.where((act & is_b)[:, None], False, valid)

    # Select what the turn produced: nothing (finished), a disabled contact, or a solve.
    def choose(solid, disabled, none):
        return jax.tree.map(
            lambda s_, d_, n_: jnp.where(finished, n_, jnp.where(touching, s_, d_)),
            solid, disabled, none,
        )

    out = dict(st)
    out["pairs"] = choose(pairs_c, pairs2, pairs)
    out["leg_contact"] = choose(leg_contact3, leg_contact, st["leg_contact"])
    out["game_over"] = choose(game_over3, game_over, st["game_over"])
    out["counter"] = choose(counter, st["counter"], st["counter"])
    out["fat"] = choose(fat, st["fat"], st["fat"])
    out["sweep"] = choose(sweep_n, sweep, sweep)
    out["v"] = choose(v, st["v"], st["v"])
    out["w"] = choose(w, st["w"], st["w"])
    out["enabled"] = choose(enabled, enabled, st["enabled"])
    out["valid"] = choose(valid_c, valid, st["valid"])
    out["toi"] = choose(toi, toi, st["toi"])
    out["count"] = choose(count, count, st["count"])
    out["done"] = finished
    out["events"] = st["events"] + jnp.where(finished, 0, 1)
    return out
