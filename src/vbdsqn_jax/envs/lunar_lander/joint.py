"""The two revolute joints hull -> leg (b2RevoluteJoint, motor and angle limits).

Ported from `b2RevoluteJoint.cpp`. Joint j links the hull (body A) to leg body j + 1
(body B); both bodies are dynamic, so every mass term is kept.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import HULL, INV_I, INV_MASS, LOCAL_CENTER
from vbdsqn_jax.envs.lunar_lander.math2d import clamp

LIMIT_INACTIVE, LIMIT_LOWER, LIMIT_UPPER, LIMIT_EQUAL = 0, 1, 2, 3


class Joints(NamedTuple):
    """Revolute joint state kept between steps (warm starting and limit state).

    impulse f32 [2, 3] (point x, point y, limit), motor f32 [2], limit int32 [2].
    """

    impulse: jax.Array
    motor: jax.Array
    limit: jax.Array


class JointConstraint(NamedTuple):
    """A joint's velocity-constraint data for one step, scalars: anchors ra / rb
    relative to the bodies' centres, the symmetric 3x3 mass matrix K (exx, eyx, ezx,
    eyy, ezy, ezz), the motor mass and the step's limit state."""

    rax: jax.Array
    ray: jax.Array
    rbx: jax.Array
    rby: jax.Array
    motor_mass: object
    limit: jax.Array
    exx: jax.Array
    eyx: jax.Array
    ezx: jax.Array
    eyy: jax.Array
    ezy: jax.Array
    ezz: object


def _anchors(j, aa, ab):
    """World-frame anchor offsets (rax, ray, rbx, rby) at body angles aa, ab."""
    b = j + 1
    lca, lcb = LOCAL_CENTER[HULL], LOCAL_CENTER[b]
    anchor_b = C.JOINT_ANCHOR_B[j]
    sa, ca = jnp.sin(aa), jnp.cos(aa)
    sb, cb = jnp.sin(ab), jnp.cos(ab)
    la = (np.float32(0.0) - lca[0], np.float32(0.0) - lca[1])
    lb = (anchor_b[0] - lcb[0], anchor_b[1] - lcb[1])
    rax, ray = ca * la[0] - sa * la[1], sa * la[0] + ca * la[1]
    rbx, rby = cb * lb[0] - sb * lb[1], sb * lb[0] + cb * lb[1]
    return rax, ray, rbx, rby


def init_joint(j, impulse, motor, limit, aa, ab, dt_ratio, warm):
    """b2RevoluteJoint::InitVelocityConstraints (constants, limit state, warm start).

    Args: joint j (static), its impulse f32 [3], motor f32 [] and limit int32 [] from
    the last step, the body angles aa (hull) and ab (leg), dt_ratio f32 [], warm bool.
    Returns (JointConstraint, impulse, motor, limit) with the impulses scaled for warm
    starting.
    """
    b = j + 1
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[b], INV_I[b]
    rax, ray, rbx, rby = _anchors(j, aa, ab)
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
    cons = JointConstraint(
        rax=rax, ray=ray, rbx=rbx, rby=rby, motor_mass=motor_mass, limit=new_limit,
        exx=ma + mb + ray * ray * ia + rby * rby * ib,
        eyx=-ray * rax * ia - rby * rbx * ib,
        ezx=-ray * ia - rby * ib,
        eyy=ma + mb + rax * rax * ia + rbx * rbx * ib,
        ezy=rax * ia + rbx * ib,
        ezz=np.float32(ia + ib),
    )
    return cons, impulse, motor, new_limit


def _apply_impulse(j, cons: JointConstraint, va, vb, px, py, spins=()):
    """The velocities after the point impulse (px, py) at the anchors, plus the
    angular impulses `spins` (added, in order, to both bodies' lever terms): the hull
    (va) gets −P, the leg (vb) +P. va, vb: (vx, vy, w). Returns the new (va, vb)."""
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[j + 1], INV_I[j + 1]
    (vax, vay, wa), (vbx, vby, wb) = va, vb
    lever_a = cons.rax * py - cons.ray * px
    lever_b = cons.rbx * py - cons.rby * px
    for spin in spins:
        lever_a, lever_b = lever_a + spin, lever_b + spin
    return (vax - ma * px, vay - ma * py, wa - ia * lever_a), (vbx + mb * px, vby + mb * py, wb + ib * lever_b)


def warm_joint(j, cons: JointConstraint, impulse, motor, va, vb):
    """The warm-start half of InitVelocityConstraints: apply stored impulses.

    va, vb: (vx, vy, w) of the hull and the leg. Returns the new (va, vb)."""
    return _apply_impulse(j, cons, va, vb, impulse[0], impulse[1], spins=(motor, impulse[2]))


def solve33(k: JointConstraint, bx, by, bz):
    """b2Mat33::Solve33 of the symmetric K in k: K^-1 b (0 where K is singular)."""
    # det = dot(ex, cross(ey, ez)) with columns ex=(exx,eyx,ezx), ey=(eyx,eyy,ezy),
    # ez=(ezx,ezy,ezz) (symmetric).
    exx, exy, exz = k.exx, k.eyx, k.ezx
    eyx, eyy, eyz = k.eyx, k.eyy, k.ezy
    ezx, ezy, ezz = k.ezx, k.ezy, k.ezz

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


def solve22(a11, a12, a21, a22, bx, by):
    """b2Mat22::Solve (0 where the matrix is singular)."""
    det = a11 * a22 - a12 * a21
    det = jnp.where(det != 0, 1.0 / jnp.where(det != 0, det, 1.0), det)
    return det * (a22 * bx - a12 * by), det * (a11 * by - a21 * bx)


def solve_joint(j, cons: JointConstraint, impulse, motor, va, vb, dt):
    """b2RevoluteJoint::SolveVelocityConstraints: motor, then limit or point.

    Returns (impulse f32 [3], motor, va, vb)."""
    ia, ib = INV_I[HULL], INV_I[j + 1]
    (vax, vay, wa), (vbx, vby, wb) = va, vb
    # Motor (enabled; limits never equal; rotation never fixed).
    cdot = wb - wa - C.JOINT_MOTOR_SPEED[j]
    imp = -cons.motor_mass * cdot
    old = motor
    max_imp = dt * C.JOINT_MAX_TORQUE
    motor = clamp(motor + imp, -max_imp, max_imp)
    imp = motor - old
    wa = wa - ia * imp
    wb = wb + ib * imp

    rax, ray, rbx, rby = cons.rax, cons.ray, cons.rbx, cons.rby
    c1x = vbx + (-wb * rby) - vax - (-wa * ray)
    c1y = vby + wb * rbx - vay - wa * rax
    c2 = wb - wa
    limit = cons.limit

    # Limit active: 3x3 solve with a one-sided angular impulse.
    ix, iy, iz = solve33(cons, c1x, c1y, c2)
    ix, iy, iz = -ix, -iy, -iz
    new_z = impulse[2] + iz
    flip = ((limit == LIMIT_LOWER) & (new_z < 0.0)) | ((limit == LIMIT_UPPER) & (new_z > 0.0))
    rhs_x = -c1x + impulse[2] * cons.ezx
    rhs_y = -c1y + impulse[2] * cons.ezy
    redx, redy = solve22(cons.exx, cons.eyx, cons.eyx, cons.eyy, rhs_x, rhs_y)
    l_ix = jnp.where(flip, redx, ix)
    l_iy = jnp.where(flip, redy, iy)
    l_iz = jnp.where(flip, -impulse[2], iz)
    l_imp = jnp.where(
        flip,
        jnp.stack([impulse[0] + redx, impulse[1] + redy, jnp.zeros((), impulse.dtype)]),
        impulse + jnp.stack([ix, iy, iz]),
    )
    l_va, l_vb = _apply_impulse(j, cons, (vax, vay, wa), (vbx, vby, wb), l_ix, l_iy, spins=(l_iz,))

    # Limit inactive: point-to-point only.
    px, py = solve22(cons.exx, cons.eyx, cons.eyx, cons.eyy, -c1x, -c1y)
    p_imp = impulse + jnp.stack([px, py, jnp.zeros((), impulse.dtype)])
    p_va, p_vb = _apply_impulse(j, cons, (vax, vay, wa), (vbx, vby, wb), px, py)

    on = limit != LIMIT_INACTIVE
    impulse = jnp.where(on, l_imp, p_imp)
    va = tuple(jnp.where(on, x, y) for x, y in zip(l_va, p_va))
    vb = tuple(jnp.where(on, x, y) for x, y in zip(l_vb, p_vb))
    return impulse, motor, va, vb


def joint_position(j, limit, pa, pb):
    """b2RevoluteJoint::SolvePositionConstraints.

    pa, pb: (cx, cy, a) of the hull and the leg. Returns (pa, pb, ok) with ok true
    when the joint was within slop before the correction."""
    b = j + 1
    ma, ia = INV_MASS[HULL], INV_I[HULL]
    mb, ib = INV_MASS[b], INV_I[b]
    (cax, cay, aa), (cbx, cby, ab) = pa, pb
    motor_mass = np.float32(1.0) / np.float32(ia + ib)

    angle = ab - aa - C.JOINT_REFERENCE[j]
    c_low = angle - C.JOINT_LOWER[j]
    c_up = angle - C.JOINT_UPPER[j]
    low_imp = -motor_mass * clamp(c_low + C.ANGULAR_SLOP, -C.MAX_ANGULAR_CORRECTION, 0.0)
    up_imp = -motor_mass * clamp(c_up - C.ANGULAR_SLOP, 0.0, C.MAX_ANGULAR_CORRECTION)
    limit_imp = jnp.where(limit == LIMIT_LOWER, low_imp, jnp.where(limit == LIMIT_UPPER, up_imp, 0.0))
    ang_err = jnp.where(limit == LIMIT_LOWER, -c_low, jnp.where(limit == LIMIT_UPPER, c_up, 0.0))
    on = limit != LIMIT_INACTIVE
    aa = jnp.where(on, aa - ia * limit_imp, aa)
    ab = jnp.where(on, ab + ib * limit_imp, ab)

    rax, ray, rbx, rby = _anchors(j, aa, ab)
    cx_ = cbx + rbx - cax - rax
    cy_ = cby + rby - cay - ray
    pos_err = jnp.sqrt(cx_ * cx_ + cy_ * cy_)
    kxx = ma + mb + ia * ray * ray + ib * rby * rby
    kxy = -ia * rax * ray - ib * rbx * rby
    kyy = ma + mb + ia * rax * rax + ib * rbx * rbx
    sx, sy = solve22(kxx, kxy, kxy, kyy, cx_, cy_)
    ix, iy = -sx, -sy
    cax = cax - ma * ix
    cay = cay - ma * iy
    aa = aa - ia * (rax * iy - ray * ix)
    cbx = cbx + mb * ix
    cby = cby + mb * iy
    ab = ab + ib * (rbx * iy - rby * ix)
    ok = (pos_err <= C.LINEAR_SLOP) & (ang_err <= C.ANGULAR_SLOP)
    return (cax, cay, aa), (cbx, cby, ab), ok
