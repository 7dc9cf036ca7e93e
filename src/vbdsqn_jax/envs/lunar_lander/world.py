"""One `b2World::Step` of the lander scene: contact update and listener callbacks
(Collide), the island solve, sleep, broad-phase bookkeeping and continuous collision.

The modules of the port follow Box2D's structure:

* `bodies`: the three dynamic bodies, mass data, transforms and sweeps;
* `collide`: the edge / polygon narrow phase (manifolds); `toi`: time of impact;
* `contact`, `joint`: the contact and revolute-joint constraints;
* `island`: the island solver (b2Island::Solve and SolveTOI);
* `pairs`: the (body, edge) contact table, broad-phase and listener events;
* `continuous`: b2World::SolveTOI's event loop;
* `xla_cpu`: code-generation helpers that keep XLA:CPU's kernels fused.

The bottom edge (0, 0)-(W, 0) that gymnasium also creates is left out: terrain heights
are 0.33 * (sum of three U(0, H/2)), so the terrain stays at least a skin above it
except with probability ~1e-9 per chunk, and no body reaches it without first passing
through the terrain, which TOI prevents.

`world_step` steps one world; `world_step_batch` steps a batch and runs the rare,
expensive parts (narrow phase, contact solve, TOI) only for the worlds that need them,
giving each world the bits `world_step` gives it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import lanes
from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import N_BODIES, Bodies, Sweeps, origin
from vbdsqn_jax.envs.lunar_lander.collide import (
    Manifold,
    body_shape,
    collide_edge_polygon,
    empty_manifold,
    slot_pools,
)
from vbdsqn_jax.envs.lunar_lander.continuous import ToiLoop, start_toi_loop, toi_event, toi_loop_batch, toi_pending
from vbdsqn_jax.envs.lunar_lander.island import solve_island
from vbdsqn_jax.envs.lunar_lander.joint import Joints
from vbdsqn_jax.envs.lunar_lander.pairs import (
    Pairs,
    apply_events,
    edge_fat_aabbs,
    fat_overlap,
    find_new_contacts,
    gather_slots,
    manifold_table,
    scatter_slots,
    swept_reach,
    synchronize_all,
    top2,
    update_pairs,
)

NB = N_BODIES
# Contact solves of at most this many worlds at once put the three bodies' contacts in
# one kernel per slot (island.solve_island's merge_bodies).
MERGE_BODIES_UP_TO = 32
# Batches of at most this many worlds solve their contacts all at once rather than in
# sub-batches (measured at 50 worlds: acting 1.5x faster late in training, 1.6x from
# the start; benchmarks/README.md).
WHOLE_BATCH_UP_TO = 64


class World(NamedTuple):
    """Everything Box2D carries from one Step to the next for this scene."""

    bodies: Bodies
    joints: Joints
    pairs: Pairs
    fat: jax.Array  # f32 [N_BODIES, 4] fat AABB (lower x, lower y, upper x, upper y)
    sleep_time: jax.Array  # f32 [N_BODIES]
    awake: jax.Array  # bool []
    leg_contact: jax.Array  # bool [2] legs[i].ground_contact
    game_over: jax.Array  # bool []
    key_counter: jax.Array  # int32 [] FindNewContacts calls so far
    stepped: jax.Array  # bool [] false before the world's first Step (dtRatio 0)


class _AfterSolve(NamedTuple):
    """What `finish_step` needs from the solve besides the TOI loop's carry."""

    joints: Joints
    sleep_time: jax.Array
    awake: jax.Array


def terrain_edges(smooth_y):
    """Edge fixtures from the smoothed heights: f32 [N_EDGES, 4] (x1, y1, x2, y2)."""
    x = jnp.asarray(C.CHUNK_X, jnp.float32)
    return jnp.stack([x[:-1], smooth_y[:-1], x[1:], smooth_y[1:]], axis=-1)


def _slot_manifolds(bodies: Bodies, edges, idx) -> Manifold:
    """Manifolds of the pairs (b, idx[b, k]): leaves [NB, 2, ...]."""
    xf = jax.vmap(origin)(jnp.arange(NB), bodies.c[:, 0], bodies.c[:, 1], bodies.a)
    per_slot = lambda x: jnp.repeat(x, 2, axis=0)  # noqa: E731  [NB] -> [NB * 2]: each body's value for its two slots
    m = jax.vmap(lambda b, e, *x: collide_edge_polygon(body_shape(b), e, *x))(
        per_slot(jnp.arange(NB)), edges[idx.reshape(-1)], *map(per_slot, xf)
    )
    return jax.tree.map(lambda x: x.reshape((NB, 2) + x.shape[1:]), m)


def _slot_manifolds_batch(bodies: Bodies, edges, idx, ok) -> Manifold:
    """`_slot_manifolds` of a batch of worlds, computed for the `ok` slots only (the
    others are left empty): leaves [N, NB, 2, ...]."""
    n = idx.shape[0]
    s, c, px, py = jax.vmap(jax.vmap(origin))(
        jnp.broadcast_to(jnp.arange(NB), (n, NB)), bodies.c[..., 0], bodies.c[..., 1], bodies.a
    )
    xf = jnp.broadcast_to(jnp.stack([s, c, px, py], -1)[:, :, None], (n, NB, 2, 4))
    e = edges[jnp.arange(n)[:, None, None], idx]  # [N, NB, 2, 4]
    return slot_pools(
        lambda shape, ed, x: collide_edge_polygon(shape, ed, x[0], x[1], x[2], x[3]),
        ok, (e, xf), lambda m: empty_manifold((m,)),
    )


def _collide_begin(world: World, edges):
    """Collide, first half: which pairs are destroyed, updated, and which of the
    updated ones can have manifold points (two per body at most)."""
    edge_fat = edge_fat_aabbs(edges)
    pairs = world.pairs
    awake = world.awake
    # Destroy pairs whose fat AABBs separated, update the rest.
    overlap = jnp.stack([fat_overlap(world.fat[b], edge_fat) for b in range(NB)])
    destroy = awake & pairs.exists & ~overlap
    update = awake & pairs.exists & overlap
    # Only pairs whose AABBs (skins included) meet can have manifold points; the
    # others get Box2D's result for them, an empty manifold.
    b = world.bodies
    here = Sweeps(c0=b.c, a0=b.a, c=b.c, a=b.a, alpha0=jnp.zeros(NB, jnp.float32))
    reach = swept_reach(here, edges, np.float32(0.01))
    idx, ok = top2(update & reach, pairs.key)
    return idx, ok, (destroy, update)


def _collide_end(world: World, idx, ok, m: Manifold, aux):
    """Collide, second half: contact updates and listener events from the slot
    manifolds m (leaves [NB, 2, ...])."""
    destroy, update = aux
    m = manifold_table(m, idx, ok)
    pairs, begin, end = update_pairs(world.pairs, m, update)
    end = end | (destroy & pairs.touching)
    leg_contact, game_over = apply_events(
        world.leg_contact, world.game_over, pairs.key, begin, end
    )
    pairs = pairs._replace(exists=pairs.exists & ~destroy, touching=pairs.touching & ~destroy)
    return pairs, leg_contact, game_over


def _island_inputs(world: World, pairs: Pairs, force):
    """Arguments of `island.solve_island` (bodies, joints, slots, force, dt_ratio) and
    the slot indices (idx, ok) the impulses go back to."""
    idx, ok = top2(pairs.touching, pairs.key)
    slots = gather_slots(pairs, idx, ok)
    dt_ratio = jnp.where(world.stepped, np.float32(1.0), np.float32(0.0))
    return world.bodies, world.joints, slots, force, dt_ratio, idx, ok


def _after_island(world: World, edges, pairs: Pairs, leg_contact, game_over, island, solved):
    """Sleep, broad-phase and the TOI loop's initial carry after the island solve."""
    edge_fat = edge_fat_aabbs(edges)
    awake = world.awake
    idx, ok = island[5], island[6]
    bodies, joints, ni, ti, solved = solved
    ok = ok & awake
    pairs = pairs._replace(ni=scatter_slots(pairs.ni, idx, ok, ni), ti=scatter_slots(pairs.ti, idx, ok, ti))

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
    new_fat, moved = synchronize_all(world.fat, world.bodies.c, world.bodies.a, bodies.c, bodies.a)
    fat = jnp.where(awake, new_fat, world.fat)
    pairs, counter = find_new_contacts(pairs, world.key_counter, fat, edge_fat, awake & moved)
    awake_after = awake & ~fall_asleep

    # Continuous collision (its loop runs between this and `finish_step`).
    sweep = Sweeps(
        c0=world.bodies.c, a0=world.bodies.a, c=bodies.c, a=bodies.a,
        alpha0=jnp.zeros(NB, jnp.float32),
    )
    toi_loop = start_toi_loop(
        pairs, fat, counter, bodies.v, bodies.w, sweep, leg_contact, game_over, awake_after,
        edges, edge_fat,
    )
    return toi_loop, _AfterSolve(joints=joints, sleep_time=sleep_time, awake=awake_after)


def solve_step(
    world: World, edges, force, velocity_iterations: int, position_iterations: int,
    contacts: bool = True,
) -> tuple[ToiLoop, _AfterSolve]:
    """The part of `world_step` before continuous collision: Collide, the island
    solve, sleep and the broad-phase. Returns (toi_loop, rest) for `finish_step`."""
    if contacts:
        idx, ok, aux = _collide_begin(world, edges)
        m = _slot_manifolds(world.bodies, edges, idx)
        pairs, leg_contact, game_over = _collide_end(world, idx, ok, m, aux)
    else:
        pairs, leg_contact, game_over = world.pairs, world.leg_contact, world.game_over
    island = _island_inputs(world, pairs, force)
    solved = solve_island(*island[:5], velocity_iterations, position_iterations, contacts)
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
        return lambda *a: solve_island(
            *a, velocity_iterations, position_iterations, contacts, merge_bodies,
        )

    n = touching.shape[0]
    if n <= WHOLE_BATCH_UP_TO:
        # A small batch is latency-bound: a solve costs its kernel count, nearly
        # whatever its width, so one solve with contacts for every world (a no-op
        # for those without) beats the joints-only solve plus sub-batches; and
        # when no world touches, the joints-only solve is enough.
        solved = jax.lax.cond(
            jnp.any(touching),
            lambda args: jax.vmap(solve(True, n <= MERGE_BODIES_UP_TO))(*args),
            lambda args: jax.vmap(solve(False))(*args),
            island[:5],
        )
    else:
        # Every world gets the joints-only solve at once; the few that touch the
        # terrain get the full one, `capacity` at a time (small sub-batches are
        # latency-bound: fewer, fatter kernels win there).
        free = jax.vmap(solve(False))(*island[:5])
        capacity = lanes.default_capacity(n)
        merge = capacity <= MERGE_BODIES_UP_TO
        solved = lanes.where_lanes(touching, solve(True, merge), island[:5], free, capacity)
    return jax.vmap(_after_island)(world, edges, pairs, leg_contact, game_over, island, solved)


def finish_step(toi_loop: ToiLoop, rest: _AfterSolve) -> World:
    """The World after the TOI loop has run on `toi_loop`."""
    sw = toi_loop.sweep
    return World(
        bodies=Bodies(c=sw.c, a=sw.a, v=toi_loop.v, w=toi_loop.w),
        joints=rest.joints, pairs=toi_loop.pairs, fat=toi_loop.fat,
        sleep_time=rest.sleep_time, awake=rest.awake, leg_contact=toi_loop.leg_contact,
        game_over=toi_loop.game_over, key_counter=toi_loop.counter,
        stepped=jnp.ones((), bool),
    )


def world_step(
    world: World, edges, force, velocity_iterations: int, position_iterations: int,
    contacts: bool = True,
) -> World:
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
    toi_loop, rest = solve_step(world, edges, force, velocity_iterations, position_iterations, contacts)
    if contacts:
        toi_loop = jax.lax.while_loop(
            toi_pending, lambda st: toi_event(st, velocity_iterations), toi_loop
        )
    return finish_step(toi_loop, rest)


def world_step_batch(
    world: World, edges, force, velocity_iterations: int, position_iterations: int,
    capacity=None,
) -> World:
    """`world_step` for a batch of worlds (leading axis N on every leaf).

    The expensive parts run only where they are needed (`solve_step_batch`,
    `continuous.toi_loop_batch`); the result of each world is the one `world_step`
    gives it, bit for bit (tested).
    """
    toi_loop, rest = solve_step_batch(world, edges, force, velocity_iterations, position_iterations)
    toi_loop = toi_loop_batch(toi_loop, velocity_iterations, capacity)
    return jax.vmap(finish_step)(toi_loop, rest)
