"""Contact constraints between a lander body and the ground (b2ContactSolver).

Ported from `b2ContactSolver.cpp`: velocity constraints with Box2D's two-point block
solver, warm starting, and the position correction with b2PositionSolverManifold. The
ground is body A, static at the origin, so only body B's mass terms remain.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import MassData, origin
from vbdsqn_jax.envs.lunar_lander.collide import MANIFOLD_FACE_A, RADIUS, world_points
from vbdsqn_jax.envs.lunar_lander.math2d import clamp, mul_xf

SLOTS_PER_BODY = 2  # a body never touches more than two terrain edges at once


class Slots(NamedTuple):
    """Contacts handed to a solve, SLOTS_PER_BODY per body in solve order.

    Leading axes [N_BODIES, SLOTS_PER_BODY] (or [SLOTS_PER_BODY] for one body); within
    a body, slot 0 is solved first. active bool; count int32 manifold points; kind
    int32; normal/point f32 [..., 2] (localNormal/localPoint); points f32 [..., 2, 2];
    ni/ti f32 [..., 2] normal / tangent impulses.
    """

    active: jax.Array
    count: jax.Array
    kind: jax.Array
    normal: jax.Array
    point: jax.Array
    points: jax.Array
    ni: jax.Array
    ti: jax.Array


class ContactConstraint(NamedTuple):
    """b2ContactVelocityConstraint of one slot, scalars: normal (nx, ny), tangent
    (tx, ty), anchors r1 / r2 relative to body B's centre, normal / tangent masses of
    each point, the block solver's K = [[k11, k12], [k12, k22]] and its inverse
    (i11, i12, i22), pc the points it solves (1 where K is ill-conditioned), active."""

    nx: jax.Array
    ny: jax.Array
    tx: jax.Array
    ty: jax.Array
    r1x: jax.Array
    r1y: jax.Array
    r2x: jax.Array
    r2y: jax.Array
    nm1: jax.Array
    nm2: jax.Array
    tm1: jax.Array
    tm2: jax.Array
    k11: jax.Array
    k12: jax.Array
    k22: jax.Array
    i11: jax.Array
    i12: jax.Array
    i22: jax.Array
    pc: jax.Array
    active: jax.Array


def init_contact(mp: MassData, slot: Slots, cx, cy, a, vx, vy, w) -> ContactConstraint:
    """InitializeVelocityConstraints for one slot of a body (ground = A, mass 0).

    slot: one entry of Slots (scalar leaves); (cx, cy, a) the body's position and
    (vx, vy, w) its velocity.
    """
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
    return ContactConstraint(
        nx=nx, ny=ny, tx=tx, ty=ty, r1x=r1x, r1y=r1y, r2x=r2x, r2y=r2y,
        nm1=nm1, nm2=nm2, tm1=tm1, tm2=tm2, k11=k11, k12=k12, k22=k22,
        i11=det * k22, i12=-det * k12, i22=det * k11, pc=pc,
        active=slot.active & (slot.count > 0),
    )


def warm_start(mp: MassData, cs: ContactConstraint, ni, ti, vx, vy, w):
    """Apply the stored impulses ni, ti (2-tuples) of a slot -> (vx, vy, w)."""
    mb = mp.m
    ib = mp.i
    for j, (rx, ry) in enumerate(((cs.r1x, cs.r1y), (cs.r2x, cs.r2y))):
        use = cs.active & (j < cs.pc)
        px = ni[j] * cs.nx + ti[j] * cs.tx
        py = ni[j] * cs.ny + ti[j] * cs.ty
        w = jnp.where(use, w + ib * (rx * py - ry * px), w)
        vx = jnp.where(use, vx + mb * px, vx)
        vy = jnp.where(use, vy + mb * py, vy)
    return vx, vy, w


def solve_contact(mp: MassData, cs: ContactConstraint, ni, ti, vx, vy, w):
    """One Gauss-Seidel pass of b2ContactSolver::SolveVelocityConstraints on a slot.

    Returns (vx, vy, w, ni, ti) with the impulses as 2-tuples."""
    mb = mp.m
    ib = mp.i
    friction = mp.friction
    act = cs.active
    nx, ny, tx, ty = cs.nx, cs.ny, cs.tx, cs.ty
    r = ((cs.r1x, cs.r1y), (cs.r2x, cs.r2y))
    tm = (cs.tm1, cs.tm2)
    ni = list(ni)
    ti = list(ti)
    # Tangent constraints first: non-penetration matters more than friction.
    for j in range(2):
        rx, ry = r[j]
        use = act & (j < cs.pc)
        dvx = vx + (-w * ry)
        dvy = vy + w * rx
        vt = dvx * tx + dvy * ty
        lam = tm[j] * -vt
        max_f = friction * ni[j]
        new = clamp(ti[j] + lam, -max_f, max_f)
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
    lam = -cs.nm1 * (vn - 0.0)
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
    bx = (vn1 - 0.0) - (cs.k11 * ax_ + cs.k12 * ay_)
    by = (vn2 - 0.0) - (cs.k12 * ax_ + cs.k22 * ay_)
    x1x = -(cs.i11 * bx + cs.i12 * by)
    x1y = -(cs.i12 * bx + cs.i22 * by)
    case1 = (x1x >= 0.0) & (x1y >= 0.0)
    x2x = -cs.nm1 * bx
    c2_vn2 = cs.k12 * x2x + by
    case2 = (x2x >= 0.0) & (c2_vn2 >= 0.0)
    x3y = -cs.nm2 * by
    c3_vn1 = cs.k12 * x3y + bx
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

    one = cs.pc == 1
    vx = jnp.where(act, jnp.where(one, s_vx, b_vx), vx)
    vy = jnp.where(act, jnp.where(one, s_vy, b_vy), vy)
    w = jnp.where(act, jnp.where(one, s_w, b_w), w)
    ni[0] = jnp.where(act, jnp.where(one, s_n0, b_n0), ni[0])
    ni[1] = jnp.where(act & ~one, b_n1, ni[1])
    return vx, vy, w, tuple(ni), tuple(ti)


def position_manifold(kind, lnx, lny, lpx, lpy, qx, qy, s, c, px, py):
    """b2PositionSolverManifold for one manifold point, A = identity, scalars.

    (lnx, lny) localNormal, (lpx, lpy) localPoint, (qx, qy) the point's localPoint,
    (s, c, px, py) body B's transform. Returns (nx, ny, point_x, point_y, separation).
    """
    is_a = kind == MANIFOLD_FACE_A
    # face A
    cpx, cpy = mul_xf(s, c, px, py, qx, qy)
    sep_a = ((cpx - lpx) * lnx + (cpy - lpy) * lny - RADIUS) - RADIUS
    # face B
    nbx = c * lnx - s * lny
    nby = s * lnx + c * lny
    ppx, ppy = mul_xf(s, c, px, py, lpx, lpy)
    sep_b = ((qx - ppx) * nbx + (qy - ppy) * nby - RADIUS) - RADIUS
    nx = jnp.where(is_a, lnx, -nbx)
    ny = jnp.where(is_a, lny, -nby)
    ptx = jnp.where(is_a, cpx, qx)
    pty = jnp.where(is_a, cpy, qy)
    return nx, ny, ptx, pty, jnp.where(is_a, sep_a, sep_b)


def solve_contact_position(mp: MassData, slot: Slots, cx, cy, a, baumgarte, min_sep):
    """b2ContactSolver::SolvePositionConstraints on one slot (sequential points).

    Returns (cx, cy, a, min_sep) with min_sep the smallest separation seen so far."""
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
        cc = clamp(baumgarte * (sep + C.LINEAR_SLOP), -C.MAX_LINEAR_CORRECTION, 0.0)
        rnb = rbx * ny - rby * nx
        k = mb + ib * rnb * rnb
        imp = jnp.where(k > 0, -cc / jnp.where(k > 0, k, 1.0), 0.0)
        qx, qy = imp * nx, imp * ny
        cx = jnp.where(use, cx + mb * qx, cx)
        cy = jnp.where(use, cy + mb * qy, cy)
        a = jnp.where(use, a + ib * (rbx * qy - rby * qx), a)
    return cx, cy, a, min_sep
