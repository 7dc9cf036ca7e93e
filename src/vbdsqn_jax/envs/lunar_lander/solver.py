"""Box2D 2.3's island solver, specialised to the lander: ground (static) plus three
dynamic bodies (hull 0, legs[0] 1, legs[1] 2), two revolute joints (hull -> leg, motor
and limits), and up to CONTACT_SLOTS contacts between a body and terrain edges.

Ported from `b2Island.cpp` (Solve, SolveTOI), `b2ContactSolver.cpp` and
`b2RevoluteJoint.cpp`. Because the ground has zero mass and sits at the origin, every
term Box2D multiplies by the ground's inverse mass or inertia is dropped (those products
are exact zeros in float32, so the remaining arithmetic is unchanged).

Everything is per environment with scalar leaves: the caller vmaps over environments.
Velocity iterations are a `fori_loop` whose body is the Gauss-Seidel sweep unrolled in
Box2D's order (joints, then contacts, in island order).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.geometry import position_manifold
from vbdsqn_jax.envs.lunar_lander.xla_cpu import Pack

N_BODIES = 3
HULL, LEG0, LEG1 = 0, 1, 2
INV_MASS = (C.HULL_INV_MASS, C.LEG_INV_MASS, C.LEG_INV_MASS)
INV_I = (C.HULL_INV_I, C.LEG_INV_I, C.LEG_INV_I)
LOCAL_CENTER = (C.HULL_LOCAL_CENTER, C.LEG_LOCAL_CENTER, C.LEG_LOCAL_CENTER)
FRICTION = (C.HULL_FRICTION, C.LEG_FRICTION, C.LEG_FRICTION)
# Island order of b2World::Solve's depth-first search seeded at legs[1] (the newest
# body): legs[1]'s contacts, hull's, legs[0]'s; joints legs[1]'s then legs[0]'s.
ISLAND_BODY_ORDER = (LEG1, HULL, LEG0)
JOINT_ORDER = (1, 0)  # joint j links the hull to leg body j + 1
SLOTS_PER_BODY = 2
CONTACT_SLOTS = N_BODIES * SLOTS_PER_BODY

LIMIT_INACTIVE, LIMIT_LOWER, LIMIT_UPPER, LIMIT_EQUAL = 0, 1, 2, 3


class Bodies(NamedTuple):
    """Dynamic body state, f32: c [3, 2] centre of mass, a [3], v [3, 2], w [3]."""

    c: jax.Array
    a: jax.Array
    v: jax.Array
    w: jax.Array


class Joints(NamedTuple):
    """Revolute joint state kept between steps (warm starting and limit state).

    impulse f32 [2, 3], motor f32 [2], limit int32 [2].
    """

    impulse: jax.Array
    motor: jax.Array
    limit: jax.Array


class Slots(NamedTuple):
    """Contacts handed to a solve, SLOTS_PER_BODY per body in solve order.

    Leading axis [N_BODIES, SLOTS_PER_BODY]; within a body, slot 0 is solved first.
    active bool; count int32 manifold points; kind int32; normal/point f32 [..., 2]
    (localNormal/localPoint); points f32 [..., 2, 2]; ni/ti f32 [..., 2] impulses.
    """

    active: jax.Array
    count: jax.Array
    kind: jax.Array
    normal: jax.Array
    point: jax.Array
    points: jax.Array
    ni: jax.Array
    ti: jax.Array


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
    return MassData(*(jnp.asarray([getattr(MASS[k], f) for k in range(N_BODIES)])[b] for f in MassData._fields))


def origin(b, cx, cy, a):
    """Body origin from the centre of mass (b2Body::SynchronizeTransform)."""
    mp = b if isinstance(b, MassData) else mass_of(b)
    s = jnp.sin(a)
    c = jnp.cos(a)
    return s, c, cx - (c * mp.lcx - s * mp.lcy), cy - (s * mp.lcx + c * mp.lcy)


def _clamp(x, lo, hi):
    return jnp.maximum(lo, jnp.minimum(x, hi))


# --------------------------------------------------------------------------------------
# Contacts
# --------------------------------------------------------------------------------------


def _init_contact(mp: MassData, slot, cx, cy, a, vx, vy, w, world_points):
    """InitializeVelocityConstraints for one slot of a body (ground = A, mass 0)."""
    mb = mp.m
    ib = mp.i
    s, c, px, py = origin(mp, cx, cy, a)
    normal, pts = world_points(slot, s, c, px, py)
    nx, ny = normal[0], normal[1]
    tx, ty = ny, -nx  # b2Cross(normal, 1)
    r1x, r1y = pts[0, 0] - cx, pts[0, 1] - cy
    r2x, r2y = pts[1, 0] - cx, pts[1, 1] - cy
    rn1 = r1x * ny - r1y * nx
    rn2 = r2x * ny - r2y * nx
    rt1 = r1x * ty - r1y * tx
    rt2 = r2x * ty - r2y * tx
    kn1 = mb + ib * rn1 * rn1
    kn2 = mb + ib * rn2 * rn2
    kt1 = mb + ib * rt1 * rt1
    kt2 = mb + ib * rt2 * rt2
    nm1 = jnp.where(kn1 > 0, 1.0 / jnp.where(kn1 > 0, kn1, 1.0), 0.0)
    nm2 = jnp.where(kn2 > 0, 1.0 / jnp.where(kn2 > 0, kn2, 1.0), 0.0)
    tm1 = jnp.where(kt1 > 0, 1.0 / jnp.where(kt1 > 0, kt1, 1.0), 0.0)
    tm2 = jnp.where(kt2 > 0, 1.0 / jnp.where(kt2 > 0, kt2, 1.0), 0.0)
    k11 = kn1
    k22 = kn2
    k12 = mb + ib * rn1 * rn2
    two = slot.count == 2
    # Ensure a reasonable condition number, else use one point.
    safe = k11 * k11 < np.float32(1000.0) * (k11 * k22 - k12 * k12)
    det = k11 * k22 - k12 * k12
    det = jnp.where(det != 0, 1.0 / jnp.where(det != 0, det, 1.0), det)
    pc = jnp.where(two & ~safe, 1, slot.count)
    return dict(
        nx=nx, ny=ny, tx=tx, ty=ty, r1x=r1x, r1y=r1y, r2x=r2x, r2y=r2y,
        nm1=nm1, nm2=nm2, tm1=tm1, tm2=tm2, k11=k11, k12=k12, k22=k22,
        i11=det * k22, i12=-det * k12, i22=det * k11, pc=pc,
        active=slot.active & (slot.count > 0),
    )


def _warm_start(mp: MassData, cs, ni, ti, vx, vy, w):
    mb = mp.m
    ib = mp.i
    for j, (rx, ry) in enumerate(((cs["r1x"], cs["r1y"]), (cs["r2x"], cs["r2y"]))):
        use = cs["active"] & (j < cs["pc"])
        px = ni[j] * cs["nx"] + ti[j] * cs["tx"]
        py = ni[j] * cs["ny"] + ti[j] * cs["ty"]
        w = jnp.where(use, w + ib * (rx * py - ry * px), w)
        vx = jnp.where(use, vx + mb * px, vx)
        vy = jnp.where(use, vy + mb * py, vy)
    return vx, vy, w


def _solve_contact(mp: MassData, cs, ni, ti, vx, vy, w):
    """One Gauss-Seidel pass of b2ContactSolver::SolveVelocityConstraints on a slot."""
    mb = mp.m
    ib = mp.i
    friction = mp.friction
    act = cs["active"]
    nx, ny, tx, ty = cs["nx"], cs["ny"], cs["tx"], cs["ty"]
    r = ((cs["r1x"], cs["r1y"]), (cs["r2x"], cs["r2y"]))
    tm = (cs["tm1"], cs["tm2"])
    ni = list(ni)
    ti = list(ti)
    # Tangent constraints first: non-penetration matters more than friction.
    for j in range(2):
        rx, ry = r[j]
        use = act & (j < cs["pc"])
        dvx = vx + (-w * ry)
        dvy = vy + w * rx
        vt = dvx * tx + dvy * ty
        lam = tm[j] * -vt
        max_f = friction * ni[j]
        new = _clamp(ti[j] + lam, -max_f, max_f)
        lam = new - ti[j]
        ti[j] = jnp.where(use, new, ti[j])
        px, py = lam * tx, lam * ty
        vx = jnp.where(use, vx + mb * px, vx)
        vy = jnp.where(use, vy + mb * py, vy)
        w = jnp.where(use, w + ib * (rx * py - ry * px), w)

    # One point.
    r1x, r1y = r[0]
    dvx = vx + (-w * r1y)
    dvy = vy + w * r1x
    vn = dvx * nx + dvy * ny
    lam = -cs["nm1"] * (vn - 0.0)
    new = jnp.maximum(ni[0] + lam, 0.0)
    lam = new - ni[0]
    px, py = lam * nx, lam * ny
    s_vx = vx + mb * px
    s_vy = vy + mb * py
    s_w = w + ib * (r1x * py - r1y * px)
    s_n0 = new

    # Two points: Box2D's block solver (total enumeration of the 2D LCP).
    r2x, r2y = r[1]
    ax_, ay_ = ni[0], ni[1]
    dv1x = vx + (-w * r1y)
    dv1y = vy + w * r1x
    dv2x = vx + (-w * r2y)
    dv2y = vy + w * r2x
    vn1 = dv1x * nx + dv1y * ny
    vn2 = dv2x * nx + dv2y * ny
    bx = (vn1 - 0.0) - (cs["k11"] * ax_ + cs["k12"] * ay_)
    by = (vn2 - 0.0) - (cs["k12"] * ax_ + cs["k22"] * ay_)
    x1x = -(cs["i11"] * bx + cs["i12"] * by)
    x1y = -(cs["i12"] * bx + cs["i22"] * by)
    case1 = (x1x >= 0.0) & (x1y >= 0.0)
    x2x = -cs["nm1"] * bx
    c2_vn2 = cs["k12"] * x2x + by
    case2 = (x2x >= 0.0) & (c2_vn2 >= 0.0)
    x3y = -cs["nm2"] * by
    c3_vn1 = cs["k12"] * x3y + bx
    case3 = (x3y >= 0.0) & (c3_vn1 >= 0.0)
    case4 = (bx >= 0.0) & (by >= 0.0)
    xx = jnp.where(case1, x1x, jnp.where(case2, x2x, 0.0))
    xy = jnp.where(case1, x1y, jnp.where(case2, 0.0, jnp.where(case3, x3y, 0.0)))
    apply = case1 | case2 | case3 | case4
    dx = xx - ax_
    dy = xy - ay_
    p1x, p1y = dx * nx, dx * ny
    p2x, p2y = dy * nx, dy * ny
    b_vx = vx + mb * (p1x + p2x)
    b_vy = vy + mb * (p1y + p2y)
    b_w = w + ib * ((r1x * p1y - r1y * p1x) + (r2x * p2y - r2y * p2x))
    b_vx = jnp.where(apply, b_vx, vx)
    b_vy = jnp.where(apply, b_vy, vy)
    b_w = jnp.where(apply, b_w, w)
    b_n0 = jnp.where(apply, xx, ni[0])
    b_n1 = jnp.where(apply, xy, ni[1])

    one = cs["pc"] == 1
    vx = jnp.where(act, jnp.where(one, s_vx, b_vx), vx)
    vy = jnp.where(act, jnp.where(one, s_vy, b_vy), vy)
    w = jnp.where(act, jnp.where(one, s_w, b_w), w)
    ni[0] = jnp.where(act, jnp.where(one, s_n0, b_n0), ni[0])
    ni[1] = jnp.where(act & ~one, b_n1, ni[1])
    return vx, vy, w, tuple(ni), tuple(ti)


def _solve_contact_position(mp: MassData, slot, cx, cy, a, baumgarte, min_sep):
    """b2ContactSolver::SolvePositionConstraints on one slot (sequential points)."""
    mb = mp.m
    ib = mp.i
    act = slot.active & (slot.count > 0)
    for j in range(2):
        use = act & (j < slot.count)
        s, c, px, py = origin(mp, cx, cy, a)
        nx, ny, ptx, pty, sep = position_manifold(
            slot.kind, slot.normal[0], slot.normal[1], slot.point[0], slot.point[1],
            slot.points[j, 0], slot.points[j, 1], s, c, px, py,
        )
        rbx = ptx - cx
        rby = pty - cy
        min_sep = jnp.where(use, jnp.minimum(min_sep, sep), min_sep)
        cc = _clamp(baumgarte * (sep + C.LINEAR_SLOP), -C.MAX_LINEAR_CORRECTION, 0.0)
        rnb = rbx * ny - rby * nx
        k = mb + ib * rnb * rnb
        imp = jnp.where(k > 0, -cc / jnp.where(k > 0, k, 1.0), 0.0)
        qx, qy = imp * nx, imp * ny
        cx = jnp.where(use, cx + mb * qx, cx)
        cy = jnp.where(use, cy + mb * qy, cy)
        a = jnp.where(use, a + ib * (rbx * qy - rby * qx), a)
    return cx, cy, a, min_sep


# --------------------------------------------------------------------------------------
# Revolute joints (bodyA = hull, bodyB = leg)
# --------------------------------------------------------------------------------------


def _init_joint(j, impulse, motor, limit, aa, ab, dt_ratio, warm):
    """b2RevoluteJoint::InitVelocityConstraints (constants, limit state, warm start)."""
    b = j + 1
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[b], INV_I[b]
    lca, lcb = LOCAL_CENTER[HULL], LOCAL_CENTER[b]
    anchor_b = C.JOINT_ANCHOR_B[j]
    sa, ca = jnp.sin(aa), jnp.cos(aa)
    sb, cb = jnp.sin(ab), jnp.cos(ab)
    la = (np.float32(0.0) - lca[0], np.float32(0.0) - lca[1])
    lb = (anchor_b[0] - lcb[0], anchor_b[1] - lcb[1])
    rax, ray = ca * la[0] - sa * la[1], sa * la[0] + ca * la[1]
    rbx, rby = cb * lb[0] - sb * lb[1], sb * lb[0] + cb * lb[1]
    k = dict(
        exx=ma + mb + ray * ray * ia + rby * rby * ib,
        eyx=-ray * rax * ia - rby * rbx * ib,
        ezx=-ray * ia - rby * ib,
        eyy=ma + mb + rax * rax * ia + rbx * rbx * ib,
        ezy=rax * ia + rbx * ib,
        ezz=np.float32(ia + ib),
    )
    motor_mass = np.float32(1.0) / np.float32(ia + ib)
    angle = ab - aa - C.JOINT_REFERENCE[j]
    lower, upper = C.JOINT_LOWER[j], C.JOINT_UPPER[j]
    at_lower = angle <= lower
    at_upper = ~at_lower & (angle >= upper)
    new_limit = jnp.where(at_lower, LIMIT_LOWER, jnp.where(at_upper, LIMIT_UPPER, LIMIT_INACTIVE))
    keep_z = (at_lower & (limit == LIMIT_LOWER)) | (at_upper & (limit == LIMIT_UPPER))
    impulse = impulse.at[2].set(jnp.where(keep_z, impulse[2], 0.0))
    impulse = jnp.where(warm, impulse * dt_ratio, jnp.zeros_like(impulse))
    motor = jnp.where(warm, motor * dt_ratio, 0.0)
    cons = dict(rax=rax, ray=ray, rbx=rbx, rby=rby, motor_mass=motor_mass, limit=new_limit, **k)
    return cons, impulse, motor, new_limit


def _warm_joint(j, cons, impulse, motor, va, vb):
    """The warm-start half of InitVelocityConstraints: apply stored impulses."""
    b = j + 1
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[b], INV_I[b]
    (vax, vay, wa), (vbx, vby, wb) = va, vb
    px, py = impulse[0], impulse[1]
    vax = vax - ma * px
    vay = vay - ma * py
    wa = wa - ia * ((cons["rax"] * py - cons["ray"] * px) + motor + impulse[2])
    vbx = vbx + mb * px
    vby = vby + mb * py
    wb = wb + ib * ((cons["rbx"] * py - cons["rby"] * px) + motor + impulse[2])
    return (vax, vay, wa), (vbx, vby, wb)


def _solve33(k, bx, by, bz):
    # det = dot(ex, cross(ey, ez)) with columns ex=(exx,eyx,ezx), ey=(eyx,eyy,ezy),
    # ez=(ezx,ezy,ezz) (symmetric).
    exx, exy, exz = k["exx"], k["eyx"], k["ezx"]
    eyx, eyy, eyz = k["eyx"], k["eyy"], k["ezy"]
    ezx, ezy, ezz = k["ezx"], k["ezy"], k["ezz"]

    def cross(a, b):
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    ex, ey, ez, bb = (exx, exy, exz), (eyx, eyy, eyz), (ezx, ezy, ezz), (bx, by, bz)
    det = dot(ex, cross(ey, ez))
    det = jnp.where(det != 0, 1.0 / jnp.where(det != 0, det, 1.0), det)
    return (
        det * dot(bb, cross(ey, ez)),
        det * dot(ex, cross(bb, ez)),
        det * dot(ex, cross(ey, bb)),
    )


def _solve22(a11, a12, a21, a22, bx, by):
    det = a11 * a22 - a12 * a21
    det = jnp.where(det != 0, 1.0 / jnp.where(det != 0, det, 1.0), det)
    return det * (a22 * bx - a12 * by), det * (a11 * by - a21 * bx)


def _solve_joint(j, cons, impulse, motor, va, vb, dt):
    """b2RevoluteJoint::SolveVelocityConstraints: motor, then limit or point."""
    b = j + 1
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[b], INV_I[b]
    (vax, vay, wa), (vbx, vby, wb) = va, vb
    # Motor (enabled; limits never equal; rotation never fixed).
    cdot = wb - wa - C.JOINT_MOTOR_SPEED[j]
    imp = -cons["motor_mass"] * cdot
    old = motor
    max_imp = dt * C.JOINT_MAX_TORQUE
    motor = _clamp(motor + imp, -max_imp, max_imp)
    imp = motor - old
    wa = wa - ia * imp
    wb = wb + ib * imp

    rax, ray, rbx, rby = cons["rax"], cons["ray"], cons["rbx"], cons["rby"]
    c1x = vbx + (-wb * rby) - vax - (-wa * ray)
    c1y = vby + wb * rbx - vay - wa * rax
    c2 = wb - wa
    limit = cons["limit"]

    # Limit active: 3x3 solve with a one-sided angular impulse.
    ix, iy, iz = _solve33(cons, c1x, c1y, c2)
    ix, iy, iz = -ix, -iy, -iz
    new_z = impulse[2] + iz
    flip = ((limit == LIMIT_LOWER) & (new_z < 0.0)) | ((limit == LIMIT_UPPER) & (new_z > 0.0))
    rhs_x = -c1x + impulse[2] * cons["ezx"]
    rhs_y = -c1y + impulse[2] * cons["ezy"]
    redx, redy = _solve22(cons["exx"], cons["eyx"], cons["eyx"], cons["eyy"], rhs_x, rhs_y)
    l_ix = jnp.where(flip, redx, ix)
    l_iy = jnp.where(flip, redy, iy)
    l_iz = jnp.where(flip, -impulse[2], iz)
    l_imp = jnp.where(
        flip,
        jnp.stack([impulse[0] + redx, impulse[1] + redy, jnp.zeros((), impulse.dtype)]),
        impulse + jnp.stack([ix, iy, iz]),
    )
    l_vax = vax - ma * l_ix
    l_vay = vay - ma * l_iy
    l_wa = wa - ia * ((rax * l_iy - ray * l_ix) + l_iz)
    l_vbx = vbx + mb * l_ix
    l_vby = vby + mb * l_iy
    l_wb = wb + ib * ((rbx * l_iy - rby * l_ix) + l_iz)

    # Limit inactive: point-to-point only.
    px, py = _solve22(cons["exx"], cons["eyx"], cons["eyx"], cons["eyy"], -c1x, -c1y)
    p_imp = impulse + jnp.stack([px, py, jnp.zeros((), impulse.dtype)])
    p_vax = vax - ma * px
    p_vay = vay - ma * py
    p_wa = wa - ia * (rax * py - ray * px)
    p_vbx = vbx + mb * px
    p_vby = vby + mb * py
    p_wb = wb + ib * (rbx * py - rby * px)

    on = limit != LIMIT_INACTIVE
    sel = lambda x, y: jnp.where(on, x, y)  # noqa: E731
    impulse = jnp.where(on, l_imp, p_imp)
    va = (sel(l_vax, p_vax), sel(l_vay, p_vay), sel(l_wa, p_wa))
    vb = (sel(l_vbx, p_vbx), sel(l_vby, p_vby), sel(l_wb, p_wb))
    return impulse, motor, va, vb


def _joint_position(j, limit, pa, pb):
    """b2RevoluteJoint::SolvePositionConstraints. Returns (pa, pb, ok)."""
    b = j + 1
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[b], INV_I[b]
    lca, lcb = LOCAL_CENTER[HULL], LOCAL_CENTER[b]
    anchor_b = C.JOINT_ANCHOR_B[j]
    (cax, cay, aa), (cbx, cby, ab) = pa, pb
    motor_mass = np.float32(1.0) / np.float32(ia + ib)

    angle = ab - aa - C.JOINT_REFERENCE[j]
    c_low = angle - C.JOINT_LOWER[j]
    c_up = angle - C.JOINT_UPPER[j]
    low_imp = -motor_mass * _clamp(c_low + C.ANGULAR_SLOP, -C.MAX_ANGULAR_CORRECTION, 0.0)
    up_imp = -motor_mass * _clamp(c_up - C.ANGULAR_SLOP, 0.0, C.MAX_ANGULAR_CORRECTION)
    limit_imp = jnp.where(limit == LIMIT_LOWER, low_imp, jnp.where(limit == LIMIT_UPPER, up_imp, 0.0))
    ang_err = jnp.where(limit == LIMIT_LOWER, -c_low, jnp.where(limit == LIMIT_UPPER, c_up, 0.0))
    on = limit != LIMIT_INACTIVE
    aa = jnp.where(on, aa - ia * limit_imp, aa)
    ab = jnp.where(on, ab + ib * limit_imp, ab)

    sa, ca = jnp.sin(aa), jnp.cos(aa)
    sb, cb = jnp.sin(ab), jnp.cos(ab)
    la = (np.float32(0.0) - lca[0], np.float32(0.0) - lca[1])
    lb = (anchor_b[0] - lcb[0], anchor_b[1] - lcb[1])
    rax, ray = ca * la[0] - sa * la[1], sa * la[0] + ca * la[1]
    rbx, rby = cb * lb[0] - sb * lb[1], sb * lb[0] + cb * lb[1]
    cx_ = cbx + rbx - cax - rax
    cy_ = cby + rby - cay - ray
    pos_err = jnp.sqrt(cx_ * cx_ + cy_ * cy_)
    kxx = ma + mb + ia * ray * ray + ib * rby * rby
    kxy = -ia * rax * ray - ib * rbx * rby
    kyy = ma + mb + ia * rax * rax + ib * rbx * rbx
    sx, sy = _solve22(kxx, kxy, kxy, kyy, cx_, cy_)
    ix, iy = -sx, -sy
    cax = cax - ma * ix
    cay = cay - ma * iy
    aa = aa - ia * (rax * iy - ray * ix)
    cbx = cbx + mb * ix
    cby = cby + mb * iy
    ab = ab + ib * (rbx * iy - rby * ix)
    ok = (pos_err <= C.LINEAR_SLOP) & (ang_err <= C.ANGULAR_SLOP)
    return (cax, cay, aa), (cbx, cby, ab), ok


# --------------------------------------------------------------------------------------
# Integration
# --------------------------------------------------------------------------------------


def _integrate(h, cx, cy, a, vx, vy, w):
    """Position update with Box2D's per-step translation and rotation clamps."""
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


# --------------------------------------------------------------------------------------
# Island solve (b2Island::Solve)
# --------------------------------------------------------------------------------------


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
    world_points,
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
      world_points: geometry.world_points.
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
    cons = {bk: _init_contact(MASS[bk[0]], sl[bk], *pos[bk[0]], *vel[bk[0]], world_points) for bk in keys}
    ni0 = {bk: (dt_ratio * sl[bk].ni[0], dt_ratio * sl[bk].ni[1]) for bk in keys}
    ti0 = {bk: (dt_ratio * sl[bk].ti[0], dt_ratio * sl[bk].ti[1]) for bk in keys}
    for b, k in keys:
        vel[b] = _warm_start(MASS[b], cons[b, k], ni0[b, k], ti0[b, k], *vel[b])
    jcons, jimp, jmot = {}, {}, {}
    for j in JOINT_ORDER:
        b = j + 1
        jc, imp, mot, _ = _init_joint(
            j, joints.impulse[j], joints.motor[j], joints.limit[j], pos[HULL][2], pos[b][2],
            dt_ratio, True,
        )
        jcons[j] = jc
        vel[HULL], vel[b] = _warm_joint(j, jc, imp, mot, vel[HULL], vel[b])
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
            imp, mot, va, vb = _solve_joint(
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
                vx, vy, w, ni, ti = _solve_contact(MASS[b], cons[b, k], ni, ti, *getv(s, b))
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
        used1 = cons[b, k]["pc"] == 2
        n1 = jnp.where(used1, P.get(s, ("c", b, k, 1)), sl[b, k].ni[1])
        t1 = jnp.where(used1, P.get(s, ("c", b, k, 3)), sl[b, k].ti[1])
        ni_out = ni_out.at[b, k].set(jnp.stack([P.get(s, ("c", b, k, 0)), n1]))
        ti_out = ti_out.at[b, k].set(jnp.stack([P.get(s, ("c", b, k, 2)), t1]))

    # Integrate positions.
    for b in range(N_BODIES):
        cx, cy, a, vx, vy, w = _integrate(h, *pos[b], *vel[b])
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
                cx, cy, a, ms = _solve_contact_position(
                    MASS[b], sl[b, k], *getp(q, b), C.BAUMGARTE, Q.get(q, "min_sep")
                )
                upd.update({("p", b, 0): cx, ("p", b, 1): cy, ("p", b, 2): a})
                min_sep = jnp.minimum(min_sep, ms)
            upd["min_sep"] = min_sep
            q = Q.update(q, upd)
        ok = Q.get(q, "min_sep") >= np.float32(-3.0) * C.LINEAR_SLOP
        for j in JOINT_ORDER:
            b = j + 1
            pa, pb, jok = _joint_position(j, jcons[j]["limit"], getp(q, HULL), getp(q, b))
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
        limit=jnp.stack([jcons[0]["limit"], jcons[1]["limit"]]).astype(jnp.int32),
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


def solve_toi(b, pos, vel, slots: Slots, h, velocity_iterations: int, world_points):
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
            cx, cy, a, min_sep = _solve_contact_position(
                mp, sk[k], Q.get(q, "cx"), Q.get(q, "cy"), Q.get(q, "a"), C.TOI_BAUMGARTE,
                Q.get(q, "min_sep"),
            )
            q = Q.update(q, {"cx": cx, "cy": cy, "a": a, "min_sep": min_sep})
        return i + 1, Q.get(q, "min_sep") >= np.float32(-1.5) * C.LINEAR_SLOP, q

    q0 = Q.make({"cx": pos[0], "cy": pos[1], "a": pos[2], "min_sep": 0.0})
    _, _, q = jax.lax.while_loop(pcond, pbody, (jnp.zeros((), jnp.int32), jnp.zeros((), bool), q0))
    pos = (Q.get(q, "cx"), Q.get(q, "cy"), Q.get(q, "a"))
    cons = [_init_contact(mp, sk[k], *pos, *vel, world_points) for k in range(SLOTS_PER_BODY)]
    P = Pack(["vx", "vy", "w"] + [(k, i) for k in range(SLOTS_PER_BODY) for i in range(4)], group_len=1)

    def iteration(_, s):
        for k in range(SLOTS_PER_BODY):
            vx, vy, w, ni, ti = _solve_contact(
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
    cx, cy, a, vx, vy, w = _integrate(h, *pos, *vel)
    return pos, (cx, cy, a), (vx, vy, w)
