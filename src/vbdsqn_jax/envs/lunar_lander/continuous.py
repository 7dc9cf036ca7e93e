"""Continuous collision of one world step: b2World::SolveTOI's event loop.

After the island solve every body has swept from its old pose to its new one. The loop
finds the earliest time of impact among the contacts a body can reach during its
sweep, moves that body back to it, solves a sub-step island of the body and its
contacts (`island.solve_toi`) and repeats, until no contact has an impact before the
end of the step. Times of impact are cached per pair until the body moves again.

`toi_event` is one turn for one world; `toi_loop_batch` runs the loop of a batch of
worlds, paying only for the worlds (and the pairs) that need a turn.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import lanes
from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import LOCAL_CENTER, N_BODIES, Sweep, Sweeps, body_sweep, origin
from vbdsqn_jax.envs.lunar_lander.collide import body_shape, collide_edge_polygon, slot_pools
from vbdsqn_jax.envs.lunar_lander.contact import Slots
from vbdsqn_jax.envs.lunar_lander.island import solve_toi
from vbdsqn_jax.envs.lunar_lander.pairs import (
    NE,
    Pairs,
    apply_events,
    find_new_contacts,
    scatter_slots,
    swept_reach,
    synchronize_all,
    top2,
    update_pairs,
)
from vbdsqn_jax.envs.lunar_lander.toi import TOI_SEPARATED, TOI_TOUCHING, time_of_impact

NB = N_BODIES
MAX_TOI_EVENTS = 16  # per step; Box2D allows 9 per contact, real steps need 0-3


class ToiLoop(NamedTuple):
    """The carry of one world's TOI loop.

    pairs, fat f32 [NB, 4], counter int32 [] (FindNewContacts calls), the bodies'
    velocities v f32 [NB, 2] and w f32 [NB] and sweeps, the listener flags leg_contact
    bool [2] and game_over bool []; per pair [NB, NE]: enabled bool (not disabled this
    step), valid bool (toi is cached), toi f32 (cached time), count int32 (sub-steps
    taken); done bool [], events int32 [] (turns that resolved an impact); the world's
    edges f32 [NE, 4] and their fat AABBs edge_fat f32 [NE, 4].
    """

    pairs: Pairs
    fat: jax.Array
    counter: jax.Array
    v: jax.Array
    w: jax.Array
    sweep: Sweeps
    leg_contact: jax.Array
    game_over: jax.Array
    enabled: jax.Array
    valid: jax.Array
    toi: jax.Array
    count: jax.Array
    done: jax.Array
    events: jax.Array
    edges: jax.Array
    edge_fat: jax.Array


def start_toi_loop(pairs: Pairs, fat, counter, v, w, sweep: Sweeps, leg_contact, game_over,
                   awake, edges, edge_fat) -> ToiLoop:
    """The loop's carry after the island solve; already done for a world that fell
    asleep or has no contact within reach of a sweep."""
    return ToiLoop(
        pairs=pairs, fat=fat, counter=counter, v=v, w=w, sweep=sweep,
        leg_contact=leg_contact, game_over=game_over,
        enabled=jnp.ones((NB, NE), bool), valid=jnp.zeros((NB, NE), bool),
        toi=jnp.ones((NB, NE), jnp.float32), count=jnp.zeros((NB, NE), jnp.int32),
        done=~awake | ~any_toi_candidate(pairs, sweep, edges),
        events=jnp.zeros((), jnp.int32), edges=edges, edge_fat=edge_fat,
    )


def toi_pending(st: ToiLoop) -> jax.Array:
    """bool []: the TOI loop of this world has another event to look for."""
    return ~st.done & (st.events < MAX_TOI_EVENTS)


def any_toi_candidate(pairs: Pairs, sweep: Sweeps, edges) -> jax.Array:
    """bool []: some existing pair is within reach of its body's sweep.

    Without one, the first turn of the TOI loop finds no candidate and ends it; this
    is that turn's answer, without its cost.
    """
    reach = swept_reach(sweep, edges)
    return jnp.any(pairs.exists & reach)


def _eligible(st: ToiLoop):
    """bool [NB, NE]: pairs that may still get a TOI event this step (existing,
    enabled, and under Box2D's limit of sub-steps per contact)."""
    return st.pairs.exists & st.enabled & (st.count <= C.MAX_SUB_STEPS)


def toi_candidates(st: ToiLoop):
    """Which contacts of this world take part in the next TOI turn.

    Returns (idx int32 [NB, 2], ok bool [NB, 2], need bool [NB, 2]): each body's two
    newest existing pairs within reach of its sweep, and those of them whose time of
    impact is not cached yet.
    """
    pairs = st.pairs
    eligible = _eligible(st)
    # Only pairs the body can reach during its sweep can have a time of impact: the
    # TOI target (0.005 m between cores) lies inside both skins, so the swept AABB must
    # meet the edge's AABB. Box2D also visits existing pairs that fail this test (their
    # result is "separated"); leaving them out keeps at most two per body.
    reach = swept_reach(st.sweep, st.edges)
    idx, ok = top2(pairs.exists & reach, pairs.key)
    rows = jnp.arange(NB)[:, None]
    need = ok & ~st.valid[rows, idx] & eligible[rows, idx]
    return idx, ok, need


def _all_tois(st: ToiLoop, idx):
    """Times of impact of all slots: (state int32 [NB, 2], t f32 [NB, 2])."""
    # One vmapped call covers every body's slots, each on its body's padded shape.
    sws = [body_sweep(st.sweep, b) for b in range(NB)]
    slot_sw = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), 2, axis=0), *sws)
    state, t = jax.vmap(lambda b, ed, sw: time_of_impact(body_shape(b), ed, sw))(
        jnp.repeat(jnp.arange(NB), 2), st.edges[idx.reshape(-1)], slot_sw
    )
    return state.reshape(NB, 2), t.reshape(NB, 2)


def toi_event(st: ToiLoop, velocity_iterations: int) -> ToiLoop:
    """One turn of b2World::SolveTOI's loop: find the earliest TOI and resolve it."""
    idx, ok, need = toi_candidates(st)
    toi_state, toi_t = _all_tois(st, idx)
    return toi_resolve(st, idx, ok, need, toi_state, toi_t, velocity_iterations)


def _unstack2(tree):
    """A pytree with leading axis 2 -> its two entries."""
    return jax.tree.map(lambda x: x[0], tree), jax.tree.map(lambda x: x[1], tree)


def toi_resolve(st: ToiLoop, idx, ok, need, toi_state, toi_t, velocity_iterations: int) -> ToiLoop:
    """The rest of a TOI turn, given the times of impact of the `need` slots
    (toi_state int32 [NB, 2], toi_t f32 [NB, 2]; the other slots' entries are unused)."""
    pairs = st.pairs
    sweep = st.sweep
    edges, edge_fat = st.edges, st.edge_fat
    eligible = _eligible(st)
    alpha0 = sweep.alpha0[:, None]
    alphas = jnp.where(
        toi_state == TOI_TOUCHING, jnp.minimum(alpha0 + (1.0 - alpha0) * toi_t, 1.0), 1.0
    )
    toi = scatter_slots(st.toi, idx, need, alphas)
    valid = scatter_slots(st.valid, idx, need, jnp.ones((NB, 2), bool))
    in_table = scatter_slots(jnp.zeros((NB, NE), bool), idx, ok, jnp.ones((NB, 2), bool))
    cand = eligible & valid & in_table

    # Earliest TOI; ties go to the first contact in list order (largest key).
    alpha = jnp.where(cand, toi, 2.0)
    min_alpha = jnp.min(alpha)
    tie = cand & (alpha == min_alpha)
    flat = jnp.argmax(jnp.where(tie, pairs.key, -1).reshape(-1))
    eb, ee = flat // NE, flat % NE
    finished = ~jnp.any(cand) | (np.float32(1.0) - np.float32(10.0) * C.EPSILON < min_alpha)

    # Advance the body to the TOI (b2Body::Advance).
    c0 = sweep.c0[eb]
    a0 = sweep.a0[eb]
    c1 = sweep.c[eb]
    a1 = sweep.a[eb]
    al0 = sweep.alpha0[eb]
    beta = (jnp.where(finished, al0, min_alpha) - al0) / (1.0 - al0)
    ca = (1.0 - beta) * c0 + beta * c1
    aa = (1.0 - beta) * a0 + beta * a1

    # The TOI contact and the body's other slot at the advanced pose (one collision
    # call for both; the other is used only if the contact touches).
    other = jnp.where(idx[eb, 0] == ee, idx[eb, 1], idx[eb, 0])
    xf = origin(eb, ca[0], ca[1], aa)
    m, mo = _unstack2(jax.vmap(lambda e: collide_edge_polygon(body_shape(eb), edges[e], *xf))(jnp.stack([ee, other])))

    # Update the TOI contact.
    one = jnp.zeros((NB, NE), bool).at[eb, ee].set(True)
    m_full = jax.tree.map(lambda x: jnp.broadcast_to(x, (NB, NE) + x.shape), m)
    pairs2, begin, end = update_pairs(pairs, m_full, one)
    leg_contact, game_over = apply_events(st.leg_contact, st.game_over, pairs.key, begin, end)
    count = st.count.at[eb, ee].add(1)
    valid = valid.at[eb, ee].set(False)
    touching = pairs2.touching[eb, ee]

    # Not touching: disable the contact for the rest of this step, keep the sweep.
    enabled = st.enabled.at[eb, ee].set(touching)

    # Touching: the island is this body and its other touching contacts.
    has_other = jnp.where(idx[eb, 0] == ee, ok[eb, 1], ok[eb, 0]) & touching
    # Box2D re-enables any contact it updates.
    mo_full = jax.tree.map(lambda x: jnp.broadcast_to(x, (NB, NE) + x.shape), mo)
    one_o = jnp.zeros((NB, NE), bool).at[eb, other].set(has_other)
    pairs3, begin_o, end_o = update_pairs(pairs2, mo_full, one_o)
    leg_contact3, game_over3 = apply_events(leg_contact, game_over, pairs.key, begin_o, end_o)
    enabled = jnp.where(one_o, True, enabled)
    other_touch = has_other & pairs3.touching[eb, other]

    h = (1.0 - jnp.where(finished, np.float32(0.0), min_alpha)) * C.DT
    vel = (st.v[eb, 0], st.v[eb, 1], st.w[eb])
    sl = lambda x: jnp.stack([x[eb, ee], x[eb, other]])  # noqa: E731
    toi_slots = Slots(
        active=jnp.stack([jnp.ones((), bool), other_touch]),
        count=sl(pairs3.count), kind=sl(pairs3.kind), normal=sl(pairs3.normal),
        point=sl(pairs3.point), points=sl(pairs3.points),
        ni=jnp.zeros((2, 2), jnp.float32), ti=jnp.zeros((2, 2), jnp.float32),
    )
    p_toi, p_end, v_new = solve_toi(eb, (ca[0], ca[1], aa), vel, toi_slots, h, velocity_iterations)

    # Commit (only when the contact is solid and an event was found).
    act = ~finished & touching
    upd = lambda arr, val: arr.at[eb].set(jnp.where(act, val, arr[eb]))  # noqa: E731
    sweep_n = Sweeps(
        c0=upd(sweep.c0, jnp.stack(p_toi[:2])),
        a0=upd(sweep.a0, p_toi[2]),
        c=upd(sweep.c, jnp.stack(p_end[:2])),
        a=upd(sweep.a, p_end[2]),
        alpha0=upd(sweep.alpha0, min_alpha),
    )
    v = upd(st.v, jnp.stack(v_new[:2]))
    w = upd(st.w, v_new[2])

    fats, moves = synchronize_all(st.fat, sweep_n.c0, sweep_n.a0, sweep_n.c, sweep_n.a)
    is_b = jnp.arange(NB) == eb
    fat = jnp.where((act & is_b)[:, None], fats, st.fat)
    moved = act & is_b & moves
    pairs_c, counter = find_new_contacts(pairs3, st.counter, fat, edge_fat, moved)
    # The TOI contacts of the displaced body must be recomputed.
    valid_c = jnp.where((act & is_b)[:, None], False, valid)

    # Select what the turn produced: nothing (finished), a disabled contact, or a solve.
    def choose(solid, disabled, none):
        return jax.tree.map(
            lambda s_, d_, n_: jnp.where(finished, n_, jnp.where(touching, s_, d_)),
            solid, disabled, none,
        )

    return st._replace(
        pairs=choose(pairs_c, pairs2, pairs),
        leg_contact=choose(leg_contact3, leg_contact, st.leg_contact),
        game_over=choose(game_over3, game_over, st.game_over),
        counter=choose(counter, st.counter, st.counter),
        fat=choose(fat, st.fat, st.fat),
        sweep=choose(sweep_n, sweep, sweep),
        v=choose(v, st.v, st.v),
        w=choose(w, st.w, st.w),
        enabled=choose(enabled, enabled, st.enabled),
        valid=choose(valid_c, valid, st.valid),
        toi=choose(toi, toi, st.toi),
        count=choose(count, count, st.count),
        done=finished,
        events=st.events + jnp.where(finished, 0, 1),
    )


def toi_loop_batch(st: ToiLoop, velocity_iterations: int, capacity=None) -> ToiLoop:
    """The TOI loop of a batch of worlds (leading axis N), paying for busy ones.

    The worlds whose loop goes on are gathered, up to `capacity` at a time
    (`lanes.while_lanes`); each turn computes the times of impact the busy ones need
    (only the uncached ones, pair by pair, on a pool of pairs: `lanes.where_lanes`) and
    resolves their turn. Every world goes through the same turns as in `toi_event`'s
    loop.
    """
    n = jax.tree.leaves(st)[0].shape[0]
    kw = capacity or lanes.default_capacity(n)

    lc = jnp.asarray(np.stack(LOCAL_CENTER))  # [NB, 2]

    def slot_tois(sub: ToiLoop, idx, need):
        # Each (world, body, slot) entry: the slot's edge and the body's sweep.
        per_slot = lambda x: jnp.broadcast_to(x[:, :, None], x.shape[:2] + (2,) + x.shape[2:])  # noqa: E731
        e = sub.edges[jnp.arange(kw)[:, None, None], idx]  # [kw, NB, 2, 4]
        sw = Sweep(per_slot(jnp.broadcast_to(lc, (kw, NB, 2))), *map(per_slot, sub.sweep))
        return slot_pools(
            lambda shape, ed, swp: time_of_impact(shape, ed, swp), need, (e, sw),
            lambda m: (jnp.full((m,), TOI_SEPARATED, jnp.int32), jnp.ones((m,), jnp.float32)),
        )

    def turn(sub: ToiLoop, busy):
        idx, ok, need = jax.vmap(toi_candidates)(sub)
        need = need & busy[:, None, None]
        toi_s, toi_t = slot_tois(sub, idx, need)
        return jax.vmap(lambda *a: toi_resolve(*a, velocity_iterations))(sub, idx, ok, need, toi_s, toi_t)

    return lanes.while_lanes(toi_pending, turn, st, kw, batched_body=True)
