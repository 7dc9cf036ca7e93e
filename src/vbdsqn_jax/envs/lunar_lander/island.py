"""Box2D 2.3's island solver for the lander island: ground (static) plus the three
dynamic bodies, the two revolute joints and up to two terrain contacts per body.

Ported from `b2Island.cpp` (Solve, SolveTOI). Velocity iterations are a `fori_loop`
whose body is the Gauss-Seidel sweep unrolled in Box2D's order (joints, then contacts,
in island order), on a packed state (xla_cpu.Pack). Position iterations stop early
once every constraint is within slop, as Box2D's do. Everything is per world with
scalar leaves: callers vmap over worlds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import HULL, INV_MASS, LEG0, LEG1, MASS, N_BODIES, Bodies, integrate, mass_of
from vbdsqn_jax.envs.lunar_lander.contact import (
    SLOTS_PER_BODY,
    Slots,
    init_contact,
    solve_contact,
    solve_contact_position,
    warm_start,
)
from vbdsqn_jax.envs.lunar_lander.joint import Joints, init_joint, joint_position, solve_joint, warm_joint
from vbdsqn_jax.envs.lunar_lander.xla_cpu import Pack

# Island order of b2World::Solve's depth-first search seeded at legs[1] (the newest
# body): legs[1]'s contacts, hull's, legs[0]'s; joints legs[1]'s then legs[0]'s.
ISLAND_BODY_ORDER = (LEG1, HULL, LEG0)
JOINT_ORDER = (1, 0)  # joint j links the hull to leg body j + 1


def _vel_names(b):
    return [("v", b, i) for i in range(3)]


def solve_island(
    bodies: Bodies,
    joints: Joints,
    slots: Slots,
    force,
    dt_ratio,
    velocity_iterations: int,
    position_iterations: int,
    contacts: bool = True,
    merge_bodies: bool = False,
):
    """One b2Island::Solve of the lander island.

    Box2D sweeps the constraints in island order: joints (legs[1]'s, legs[0]'s), then
    the contacts of legs[1], the hull and legs[0], each body's newest contact first.
    The sweep is unrolled over constraints on a packed state (see Pack).

    Args:
      bodies: state at the start of the step (after the engine impulses).
      joints: warm-start impulses and limit states from the last step.
      slots: the touching contacts, [N_BODIES, SLOTS_PER_BODY] (see Slots).
      force: f32 [2] force on the hull (the reset's random push, else zero).
      dt_ratio: f32 [] warm-start scale (0 on a world's first step, else 1).
      velocity_iterations, position_iterations: static Box2D iteration counts.
      contacts: static; False drops the contact code (for a step known to have none).
      merge_bodies: static; solve slot k of the three bodies (independent: the ground
        is static) in one kernel instead of three. The same arithmetic; fewer kernels
        per iteration, which pays at small batches, where a step's latency is its
        kernel count, and costs at large ones.
    Returns:
      (bodies, joints, ni [3, 2, 2], ti [3, 2, 2], position_solved bool []).
    """
    h = C.DT
    n_slots = SLOTS_PER_BODY if contacts else 0
    keys = [(b, k) for b in ISLAND_BODY_ORDER for k in range(n_slots)]
    sl = {(b, k): jax.tree.map(lambda x: x[b, k], slots) for b, k in keys}
    pos = {b: (bodies.c[b, 0], bodies.c[b, 1], bodies.a[b]) for b in range(N_BODIES)}
    vel = {}
    for b in range(N_BODIES):
        fx = force[0] if b == HULL else np.float32(0.0)
        fy = force[1] if b == HULL else np.float32(0.0)
        # Integrate velocities: gravity and the hull force; no damping.
        vel[b] = (
            bodies.v[b, 0] + h * (np.float32(0.0) + INV_MASS[b] * fx),
            bodies.v[b, 1] + h * (np.float32(C.GRAVITY_Y) + INV_MASS[b] * fy),
            bodies.w[b],
        )

    # Contact constraints from the positions at the start of the step, then warm start.
    cons = {bk: init_contact(MASS[bk[0]], sl[bk], *pos[bk[0]], *vel[bk[0]]) for bk in keys}
    ni0 = {bk: (dt_ratio * sl[bk].ni[0], dt_ratio * sl[bk].ni[1]) for bk in keys}
    ti0 = {bk: (dt_ratio * sl[bk].ti[0], dt_ratio * sl[bk].ti[1]) for bk in keys}
    for b, k in keys:
        vel[b] = warm_start(MASS[b], cons[b, k], ni0[b, k], ti0[b, k], *vel[b])
    jcons, jimp, jmot = {}, {}, {}
    for j in JOINT_ORDER:
        b = j + 1
        jc, imp, mot, _ = init_joint(
            j, joints.impulse[j], joints.motor[j], joints.limit[j], pos[HULL][2], pos[b][2],
            dt_ratio, True,
        )
        jcons[j] = jc
        vel[HULL], vel[b] = warm_joint(j, jc, imp, mot, vel[HULL], vel[b])
        jimp[j], jmot[j] = imp, mot

    names = [n for b in range(N_BODIES) for n in _vel_names(b)]
    names += [("j", j, i) for j in range(2) for i in range(4)]
    names += [("c", b, k, i) for b, k in keys for i in range(4)]
    P = Pack(names)
    init = {("v", b, i): vel[b][i] for b in range(N_BODIES) for i in range(3)}
    init.update({("j", j, i): jimp[j][i] for j in range(2) for i in range(3)})
    init.update({("j", j, 3): jmot[j] for j in range(2)})
    for b, k in keys:
        init.update({("c", b, k, 0): ni0[b, k][0], ("c", b, k, 1): ni0[b, k][1],
                     ("c", b, k, 2): ti0[b, k][0], ("c", b, k, 3): ti0[b, k][1]})

    def getv(s, b):
        return tuple(P.get(s, n) for n in _vel_names(b))

    def iteration(_, s):
        for j in JOINT_ORDER:
            b = j + 1
            imp = jnp.stack([P.get(s, ("j", j, i)) for i in range(3)])
            imp, mot, va, vb = solve_joint(
                j, jcons[j], imp, P.get(s, ("j", j, 3)), getv(s, HULL), getv(s, b), h
            )
            upd = {("j", j, i): imp[i] for i in range(3)}
            upd[("j", j, 3)] = mot
            upd.update({("v", HULL, i): va[i] for i in range(3)})
            upd.update({("v", b, i): vb[i] for i in range(3)})
            s = P.update(s, upd)
        # A body's slots run in order; different bodies' contacts do not interact (the
        # ground is static), so one update carries slot k of all three.
        for k in range(n_slots):
            upd = {}
            for b in ISLAND_BODY_ORDER:
                if upd and not merge_bodies:
                    s = P.update(s, upd)
                    upd = {}
                ni = (P.get(s, ("c", b, k, 0)), P.get(s, ("c", b, k, 1)))
                ti = (P.get(s, ("c", b, k, 2)), P.get(s, ("c", b, k, 3)))
                vx, vy, w, ni, ti = solve_contact(MASS[b], cons[b, k], ni, ti, *getv(s, b))
                upd.update({
                    ("v", b, 0): vx, ("v", b, 1): vy, ("v", b, 2): w,
                    ("c", b, k, 0): ni[0], ("c", b, k, 1): ni[1],
                    ("c", b, k, 2): ti[0], ("c", b, k, 3): ti[1],
                })
            s = P.update(s, upd)
        return s

    s = jax.lax.fori_loop(0, velocity_iterations, iteration, P.make(init))
    vel = {b: getv(s, b) for b in range(N_BODIES)}
    jimp = {j: jnp.stack([P.get(s, ("j", j, i)) for i in range(3)]) for j in range(2)}
    jmot = {j: P.get(s, ("j", j, 3)) for j in range(2)}

    # StoreImpulses: only the points the velocity solver used.
    ni_out = slots.ni
    ti_out = slots.ti
    for b, k in keys:
        used1 = cons[b, k].pc == 2
        n1 = jnp.where(used1, P.get(s, ("c", b, k, 1)), sl[b, k].ni[1])
        t1 = jnp.where(used1, P.get(s, ("c", b, k, 3)), sl[b, k].ti[1])
        ni_out = ni_out.at[b, k].set(jnp.stack([P.get(s, ("c", b, k, 0)), n1]))
        ti_out = ti_out.at[b, k].set(jnp.stack([P.get(s, ("c", b, k, 2)), t1]))

    # Integrate positions.
    for b in range(N_BODIES):
        cx, cy, a, vx, vy, w = integrate(h, *pos[b], *vel[b])
        pos[b] = (cx, cy, a)
        vel[b] = (vx, vy, w)

    # Position iterations: contacts then joints, stop once both are within slop.
    Q = Pack([("p", b, i) for b in range(N_BODIES) for i in range(3)] + ["min_sep", "ok"])

    def getp(q, b):
        return tuple(Q.get(q, ("p", b, i)) for i in range(3))

    def pcond(carry):
        i, done, _ = carry
        return (i < position_iterations) & ~done

    def pbody(carry):
        i, _, q = carry
        q = Q.update(q, {"min_sep": 0.0, "ok": 1.0})
        for k in range(n_slots):
            upd = {}
            min_sep = Q.get(q, "min_sep")
            for b in ISLAND_BODY_ORDER:
                cx, cy, a, ms = solve_contact_position(
                    MASS[b], sl[b, k], *getp(q, b), C.BAUMGARTE, Q.get(q, "min_sep")
                )
                upd.update({("p", b, 0): cx, ("p", b, 1): cy, ("p", b, 2): a})
                min_sep = jnp.minimum(min_sep, ms)
            upd["min_sep"] = min_sep
            q = Q.update(q, upd)
        ok = Q.get(q, "min_sep") >= np.float32(-3.0) * C.LINEAR_SLOP
        for j in JOINT_ORDER:
            b = j + 1
            pa, pb, jok = joint_position(j, jcons[j].limit, getp(q, HULL), getp(q, b))
            upd = {("p", HULL, i): pa[i] for i in range(3)}
            upd.update({("p", b, i): pb[i] for i in range(3)})
            q = Q.update(q, upd)
            ok = ok & jok
        return i + 1, ok, q

    q0 = Q.make({**{("p", b, i): pos[b][i] for b in range(N_BODIES) for i in range(3)}, "min_sep": 0.0, "ok": 1.0})
    _, solved, q = jax.lax.while_loop(
        pcond, pbody, (jnp.zeros((), jnp.int32), jnp.zeros((), bool), q0)
    )
    pos = {b: getp(q, b) for b in range(N_BODIES)}
    new_joints = Joints(
        impulse=jnp.stack([jimp[0], jimp[1]]),
        motor=jnp.stack([jmot[0], jmot[1]]),
        limit=jnp.stack([jcons[0].limit, jcons[1].limit]).astype(jnp.int32),
    )
    out = Bodies(
        c=jnp.stack([jnp.stack([pos[b][0], pos[b][1]]) for b in range(N_BODIES)]),
        a=jnp.stack([pos[b][2] for b in range(N_BODIES)]),
        v=jnp.stack([jnp.stack([vel[b][0], vel[b][1]]) for b in range(N_BODIES)]),
        w=jnp.stack([vel[b][2] for b in range(N_BODIES)]),
    )
    return out, new_joints, ni_out, ti_out, solved


# --------------------------------------------------------------------------------------
# TOI sub-step (b2Island::SolveTOI) for one dynamic body against the ground
# --------------------------------------------------------------------------------------


def solve_toi(b, pos, vel, slots: Slots, h, velocity_iterations: int):
    """b2Island::SolveTOI for body b alone with its TOI contacts.

    Args:
      b: body index (may be traced); pos (cx, cy, a) at the time of impact, vel
        (vx, vy, w).
      slots: the island's contacts of body b, leading axis [SLOTS_PER_BODY] in island
        order (the TOI contact first). Impulses start at zero (no warm starting).
      h: f32 [] the sub-step, (1 - alpha) * dt.
    Returns:
      (pos_toi, pos_end, vel): the pose after TOI position correction (Box2D's "leap of
      faith" sweep start), the pose after integrating h, and the new velocity.
    """
    mp = mass_of(b)
    sk = [jax.tree.map(lambda x, k=k: x[k], slots) for k in range(SLOTS_PER_BODY)]
    Q = Pack(["cx", "cy", "a", "min_sep"])

    def pcond(carry):
        i, done, _ = carry
        return (i < C.TOI_POSITION_ITERATIONS) & ~done

    def pbody(carry):
        i, _, q = carry
        q = Q.update(q, {"min_sep": 0.0})
        for k in range(SLOTS_PER_BODY):
            cx, cy, a, min_sep = solve_contact_position(
                mp, sk[k], Q.get(q, "cx"), Q.get(q, "cy"), Q.get(q, "a"), C.TOI_BAUMGARTE,
                Q.get(q, "min_sep"),
            )
            q = Q.update(q, {"cx": cx, "cy": cy, "a": a, "min_sep": min_sep})
        return i + 1, Q.get(q, "min_sep") >= np.float32(-1.5) * C.LINEAR_SLOP, q

    q0 = Q.make({"cx": pos[0], "cy": pos[1], "a": pos[2], "min_sep": 0.0})
    _, _, q = jax.lax.while_loop(pcond, pbody, (jnp.zeros((), jnp.int32), jnp.zeros((), bool), q0))
    pos = (Q.get(q, "cx"), Q.get(q, "cy"), Q.get(q, "a"))
    cons = [init_contact(mp, sk[k], *pos, *vel) for k in range(SLOTS_PER_BODY)]
    P = Pack(["vx", "vy", "w"] + [(k, i) for k in range(SLOTS_PER_BODY) for i in range(4)], group_len=1)

    def iteration(_, s):
        for k in range(SLOTS_PER_BODY):
            vx, vy, w, ni, ti = solve_contact(
                mp, cons[k], (P.get(s, (k, 0)), P.get(s, (k, 1))),
                (P.get(s, (k, 2)), P.get(s, (k, 3))),
                P.get(s, "vx"), P.get(s, "vy"), P.get(s, "w"),
            )
            s = P.update(s, {"vx": vx, "vy": vy, "w": w, (k, 0): ni[0], (k, 1): ni[1],
                             (k, 2): ti[0], (k, 3): ti[1]})
        return s

    s0 = P.make({"vx": vel[0], "vy": vel[1], "w": vel[2], **{(k, i): 0.0 for k in range(SLOTS_PER_BODY) for i in range(4)}})
    s = jax.lax.fori_loop(0, velocity_iterations, iteration, s0)
    vel = (P.get(s, "vx"), P.get(s, "vy"), P.get(s, "w"))
    cx, cy, a, vx, vy, w = integrate(h, *pos, *vel)
    return pos, (cx, cy, a), (vx, vy, w)
