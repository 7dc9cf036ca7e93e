"""Box2D 2.3's time of impact for a static terrain edge and a swept lander polygon:
b2TimeOfImpact and b2SeparationFunction from `b2TimeOfImpact.cpp`, with the closest
features that b2Distance (GJK) would name computed directly for this pair.

Box2D's nested loops (up to 20 outer iterations, each pushing back the separating
axis up to 16 times, each push a root finder of up to 50 steps) run here as one state
machine, one micro-step of one phase per `while_loop` turn, so a batch of pairs in
different phases advances together. tests/envs/test_lunar_narrow_phase.py compares it
with pybox2d's b2TimeOfImpact pair by pair.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.bodies import Sweep, sweep_transform
from vbdsqn_jax.envs.lunar_lander.collide import Shape
from vbdsqn_jax.envs.lunar_lander.math2d import first_argmax, first_argmin, mul_xf, normalize, take
from vbdsqn_jax.envs.lunar_lander.xla_cpu import BARRIER, fuse_tree

F32 = jnp.float32
TOI_UNKNOWN, TOI_FAILED, TOI_OVERLAPPED, TOI_TOUCHING, TOI_SEPARATED = 0, 1, 2, 3, 4
# b2SeparationFunction types.
_SEP_POINTS, _SEP_FACE_A, _SEP_FACE_B = 0, 1, 2
# Phases of the state machine: Box2D's outer loop (distance and a new separating
# axis), the push-back loop (deepest point at t2), the root finder, done.
_PH_OUTER, _PH_PUSH, _PH_ROOT, _PH_DONE = 0, 1, 2, 3


def _point_segment(px, py, ax, ay, bx, by):
    """Squared distance from a point to a segment and the clamped parameter (0..1)."""
    ex = bx - ax
    ey = by - ay
    ee = ex * ex + ey * ey
    u = ((px - ax) * ex + (py - ay) * ey) / jnp.where(ee > 0, ee, 1.0)
    u = jnp.clip(u, 0.0, 1.0)
    qx = ax + u * ex
    qy = ay + u * ey
    return (px - qx) ** 2 + (py - qy) ** 2, u


def _distance_features(wvx, wvy, edge, count):
    """Core distance between polygon (world vertices, the first `count` real) and
    segment, and the closest features in the form of b2SimplexCache: (dist, count,
    iA0, iA1, iB0, iB1).

    Replaces GJK (b2Distance) for this pair: it finds the same distance and names the
    same closest features in all non-degenerate cases; where two features tie
    (parallel faces) both give the same separating axis.
    """
    n = wvx.shape[0]
    ax, ay, bx, by = edge[0], edge[1], edge[2], edge[3]
    # polygon vertex j against the segment
    d1, u1 = _point_segment(wvx, wvy, ax, ay, bx, by)
    # segment endpoints against polygon edge (j, j+1). A padded polygon's row `count`
    # is a copy of vertex 0, so its last edge closes it; the rows past it (vertex 0
    # again, zero-length edges) are left out.
    nxt = jnp.asarray(np.roll(np.arange(n), -1))
    d2a, u2a = _point_segment(ax, ay, wvx, wvy, wvx[nxt], wvy[nxt])
    d2b, u2b = _point_segment(bx, by, wvx, wvy, wvx[nxt], wvy[nxt])
    real = jnp.tile(jnp.arange(n) < count, 3)
    all_d = jnp.where(real, jnp.concatenate([d1, d2a, d2b]), jnp.inf)
    k, d_min = first_argmin(all_d)
    dist = jnp.sqrt(d_min)
    j = k % n
    group = k // n
    u = take(jnp.concatenate([u1, u2a, u2b]), k)
    interior = (u > 0.0) & (u < 1.0)
    # group 0: polygon vertex j vs segment; interior -> face A, else vertex-vertex.
    g0_iA0 = jnp.where(interior, 0, jnp.where(u <= 0.0, 0, 1))
    # group 1/2: segment endpoint (0/1) vs polygon edge j; interior -> face B.
    end = group - 1
    jb = jnp.where(u >= 1.0, take(nxt, j), j)
    count = jnp.where(interior, 2, 1)
    iA0 = jnp.where(group == 0, g0_iA0, end)
    iA1 = jnp.where(group == 0, jnp.where(interior, 1, g0_iA0), end)
    iB0 = jnp.where(group == 0, j, jnp.where(interior, j, jb))
    iB1 = jnp.where(group == 0, j, jnp.where(interior, take(nxt, j), jb))

    # Overlap (GJK's distance 0): no separating axis among the polygon normals and the
    # segment normal.
    return dist, count, iA0, iA1, iB0, iB1


def _overlap(wvx, wvy, wnx, wny, edge):
    ax, ay, bx, by = edge[0], edge[1], edge[2], edge[3]
    da = wnx * (ax - wvx) + wny * (ay - wvy)
    db = wnx * (bx - wvx) + wny * (by - wvy)
    sep_poly = jnp.any((da > 0) & (db > 0))
    ex, ey = bx - ax, by - ay
    side = ex * (wvy - ay) - ey * (wvx - ax)
    sep_edge = jnp.all(side > 0) | jnp.all(side < 0)
    return ~(sep_poly | sep_edge)


class _Pair(NamedTuple):
    """The pair one time_of_impact works on: the polygon (a `Shape`), the edge's two
    vertices ev f32 [2, 2], the edge f32 [4] and the polygon's normalized sweep."""

    shape: Shape
    ev: jax.Array
    edge: jax.Array
    sweep: Sweep


class _Search(NamedTuple):
    """The state machine's carry: Box2D's loop variables, all scalars except
    axis / lp f32 [2] (the separation function's axis and local point)."""

    phase: jax.Array  # int32, one of _PH_*
    steps: jax.Array  # int32 turns so far
    t1: jax.Array  # f32 the outer loop's time
    t2: jax.Array  # f32 the push-back target time
    it: jax.Array  # int32 outer iterations (Box2D's iter)
    push: jax.Array  # int32 push-back iterations
    root: jax.Array  # int32 root-finder iterations
    a1: jax.Array  # f32 root bracket [a1, a2] with separations s1, s2
    a2: jax.Array
    s1: jax.Array
    s2: jax.Array
    ia: jax.Array  # int32 deepest points' indices on A and B
    ib: jax.Array
    ftype: jax.Array  # int32 separation function type
    axis: jax.Array
    lp: jax.Array
    state: jax.Array  # int32 TOI_* result
    t: jax.Array  # f32 result time


def _world_poly(p: _Pair, t):
    s, c, px, py = sweep_transform(p.sweep, t)
    lv = jnp.asarray(p.shape.verts)
    wvx, wvy = mul_xf(s, c, px, py, lv[:, 0], lv[:, 1])
    return s, c, px, py, wvx, wvy


def _support_a(p: _Pair, dx, dy):
    ev = p.ev
    return jnp.where(ev[1, 0] * dx + ev[1, 1] * dy > ev[0, 0] * dx + ev[0, 1] * dy, 1, 0)


def _support_b(p: _Pair, dx, dy):
    lv = jnp.asarray(p.shape.verts)
    return first_argmax(lv[:, 0] * dx + lv[:, 1] * dy)[0]


def _find_min(p: _Pair, ftype, axis, lp, t):
    """b2SeparationFunction::FindMinSeparation at t -> (separation, ia, ib)."""
    s, c, px, py, wvx, wvy = _world_poly(p, t)
    # points
    p_ia = _support_a(p, axis[0], axis[1])
    bax, bay = c * -axis[0] + s * -axis[1], -s * -axis[0] + c * -axis[1]
    p_ib = _support_b(p, bax, bay)
    pa = take(p.ev, p_ia)
    p_sep = (take(wvx, p_ib) - pa[0]) * axis[0] + (take(wvy, p_ib) - pa[1]) * axis[1]
    # face A
    fa_ib = p_ib  # axisB = MulT(qB, -normal) with normal = axis (A is identity)
    fa_sep = (take(wvx, fa_ib) - lp[0]) * axis[0] + (take(wvy, fa_ib) - lp[1]) * axis[1]
    # face B
    nbx = c * axis[0] - s * axis[1]
    nby = s * axis[0] + c * axis[1]
    pbx, pby = mul_xf(s, c, px, py, lp[0], lp[1])
    fb_ia = _support_a(p, -nbx, -nby)
    fa_pt = take(p.ev, fb_ia)
    fb_sep = (fa_pt[0] - pbx) * nbx + (fa_pt[1] - pby) * nby
    sep = jnp.where(ftype == _SEP_POINTS, p_sep, jnp.where(ftype == _SEP_FACE_A, fa_sep, fb_sep))
    ia = jnp.where(ftype == _SEP_FACE_B, fb_ia, jnp.where(ftype == _SEP_POINTS, p_ia, -1))
    ib = jnp.where(ftype == _SEP_FACE_B, -1, p_ib)
    return sep, ia, ib


def _evaluate(p: _Pair, ftype, axis, lp, ia, ib, t):
    """b2SeparationFunction::Evaluate of the points (ia, ib) at t."""
    s, c, px, py, wvx, wvy = _world_poly(p, t)
    ia_c = jnp.clip(ia, 0, 1)
    ib_c = jnp.clip(ib, 0, p.shape.verts.shape[0] - 1)
    pa = take(p.ev, ia_c)
    bx_, by_ = take(wvx, ib_c), take(wvy, ib_c)
    p_sep = (bx_ - pa[0]) * axis[0] + (by_ - pa[1]) * axis[1]
    fa_sep = (bx_ - lp[0]) * axis[0] + (by_ - lp[1]) * axis[1]
    nbx = c * axis[0] - s * axis[1]
    nby = s * axis[0] + c * axis[1]
    pbx, pby = mul_xf(s, c, px, py, lp[0], lp[1])
    fb_sep = (pa[0] - pbx) * nbx + (pa[1] - pby) * nby
    return jnp.where(ftype == _SEP_POINTS, p_sep, jnp.where(ftype == _SEP_FACE_A, fa_sep, fb_sep))


def _separation_function(p: _Pair, t1):
    """The distance at t1 and b2SeparationFunction::Initialize from its closest
    features -> (dist, ftype, axis [2], lp [2])."""
    lv = jnp.asarray(p.shape.verts)
    ln = jnp.asarray(p.shape.normals)
    ev, edge = p.ev, p.edge
    s, c, px, py, wvx, wvy = _world_poly(p, t1)
    wnx = c * ln[:, 0] - s * ln[:, 1]
    wny = s * ln[:, 0] + c * ln[:, 1]
    dist, count, iA0, iA1, iB0, iB1 = _distance_features(wvx, wvy, edge, p.shape.count)
    overlapped = _overlap(wvx, wvy, wnx, wny, edge)
    dist = jnp.where(overlapped, 0.0, dist)
    # e_points
    a0_ = take(ev, iA0)
    wb0x, wb0y = take(wvx, iB0), take(wvy, iB0)
    p_axx, p_axy = normalize(wb0x - a0_[0], wb0y - a0_[1])
    # e_faceB: two points on B, one on A
    b1 = take(lv, iB0)
    b2 = take(lv, iB1)
    fbx, fby = normalize(b2[1] - b1[1], -(b2[0] - b1[0]))
    nbx = c * fbx - s * fby
    nby = s * fbx + c * fby
    fb_lp = 0.5 * (b1 + b2)
    pbx, pby = mul_xf(s, c, px, py, fb_lp[0], fb_lp[1])
    fb_s = (a0_[0] - pbx) * nbx + (a0_[1] - pby) * nby
    fb_flip = fb_s < 0.0
    # e_faceA: two points on A
    a1 = a0_
    a2 = take(ev, iA1)
    fax, fay = normalize(a2[1] - a1[1], -(a2[0] - a1[0]))
    fa_lp = 0.5 * (a1 + a2)
    fa_s = (wb0x - fa_lp[0]) * fax + (wb0y - fa_lp[1]) * fay
    fa_flip = fa_s < 0.0
    face_b = (count == 2) & (iA0 == iA1)
    ftype = jnp.where(count == 1, _SEP_POINTS, jnp.where(face_b, _SEP_FACE_B, _SEP_FACE_A))
    axis = jnp.where(
        ftype == _SEP_POINTS,
        jnp.stack([p_axx, p_axy]),
        jnp.where(
            ftype == _SEP_FACE_B,
            jnp.where(fb_flip, -1.0, 1.0) * jnp.stack([fbx, fby]),
            jnp.where(fa_flip, -1.0, 1.0) * jnp.stack([fax, fay]),
        ),
    )
    lp = jnp.where(ftype == _SEP_FACE_B, fb_lp, fa_lp)
    return dist, ftype.astype(jnp.int32), axis, lp


def _end_iteration(k: _Search, t1):
    """++iter at the end of an outer iteration -> (it, phase, state, t). On
    k_maxIterations the root finder got stuck: failed at t1."""
    it = k.it + 1
    stuck = it == C.TOI_MAX_ITERATIONS
    return (
        it,
        jnp.where(stuck, _PH_DONE, _PH_OUTER),
        jnp.where(stuck, TOI_FAILED, k.state),
        jnp.where(stuck, t1, k.t),
    )


def _outer_turn(p: _Pair, k: _Search) -> _Search:
    """Outer loop: the distance at t1 ends the search (overlapped / touching) or gives
    a new separating axis to push back along."""
    target, tol = C.TOI_TARGET, C.TOI_TOLERANCE
    dist, ftype, axis, lp = _separation_function(p, k.t1)
    over = dist <= 0.0
    touch = dist < target + tol
    return k._replace(
        phase=jnp.where(over | touch, _PH_DONE, _PH_PUSH),
        state=jnp.where(over, TOI_OVERLAPPED, jnp.where(touch, TOI_TOUCHING, k.state)),
        t=jnp.where(over, 0.0, jnp.where(touch, k.t1, k.t)),
        ftype=ftype, axis=axis, lp=lp, t2=jnp.ones((), F32), push=jnp.zeros((), jnp.int32),
    )


def _push_turn(p: _Pair, k: _Search) -> _Search:
    """Push-back loop: the deepest points at t2 decide between separated, advancing
    t1 to t2, failed, touching at t1, or a root search on [t1, t2]."""
    target, tol = C.TOI_TARGET, C.TOI_TOLERANCE
    s2, ia, ib = _find_min(p, k.ftype, k.axis, k.lp, k.t2)
    s1 = _evaluate(p, k.ftype, k.axis, k.lp, ia, ib, k.t1)
    sep = s2 > target + tol
    adv = ~sep & (s2 > target - tol)
    fail = ~sep & ~adv & (s1 < target - tol)
    touch = ~sep & ~adv & ~fail & (s1 <= target + tol)
    a_it, a_phase, a_state, a_t = _end_iteration(k, k.t2)
    return k._replace(
        s2=s2, s1=s1, ia=ia, ib=ib, a1=k.t1, a2=k.t2, root=jnp.zeros((), jnp.int32),
        t1=jnp.where(adv, k.t2, k.t1),
        it=jnp.where(adv, a_it, k.it),
        phase=jnp.where(sep | fail | touch, _PH_DONE, jnp.where(adv, a_phase, _PH_ROOT)),
        state=jnp.where(
            sep, TOI_SEPARATED,
            jnp.where(fail, TOI_FAILED, jnp.where(touch, TOI_TOUCHING, jnp.where(adv, a_state, k.state))),
        ),
        t=jnp.where(sep, 1.0, jnp.where(fail | touch, k.t1, jnp.where(adv, a_t, k.t))),
    )


def _root_turn(p: _Pair, k: _Search) -> _Search:
    """One root-finder iteration (bisection and secant alternate) on [a1, a2]."""
    target, tol = C.TOI_TARGET, C.TOI_TOLERANCE
    secant = (k.root & 1) == 1
    den = k.s2 - k.s1
    t_sec = k.a1 + (target - k.s1) * (k.a2 - k.a1) / jnp.where(den == 0, 1.0, den)
    t_bis = 0.5 * (k.a1 + k.a2)
    t = jnp.where(secant, t_sec, t_bis)
    root_n = k.root + 1
    s = _evaluate(p, k.ftype, k.axis, k.lp, k.ia, k.ib, t)
    hit = jnp.abs(s - target) < tol
    above = s > target
    exhausted = ~hit & (root_n == C.TOI_MAX_ROOT_ITERATIONS)
    leave = hit | exhausted
    push_n = k.push + 1
    push_out = push_n == C.MAX_POLYGON_VERTICES
    e_it, e_phase, e_state, e_t = _end_iteration(k, k.t1)
    return k._replace(
        root=root_n,
        a1=jnp.where(~hit & above, t, k.a1),
        s1=jnp.where(~hit & above, s, k.s1),
        a2=jnp.where(~hit & ~above, t, k.a2),
        s2=jnp.where(~hit & ~above, s, k.s2),
        t2=jnp.where(hit, t, k.t2),
        push=jnp.where(leave, push_n, k.push),
        it=jnp.where(leave & push_out, e_it, k.it),
        phase=jnp.where(leave, jnp.where(push_out, e_phase, _PH_PUSH), _PH_ROOT),
        state=jnp.where(leave & push_out, e_state, k.state),
        t=jnp.where(leave & push_out, e_t, k.t),
    )


def time_of_impact(shape: Shape, edge, sw: Sweep, max_steps: int = 256):
    """b2TimeOfImpact(edge A fixed at identity, polygon B swept), tMax = 1.

    Args:
      shape: the polygon (`collide.HULL`, `LEG`, or a padded `body_shape`);
      edge: f32 [4] (x1, y1, x2, y2);
      sw: the polygon body's sweep.
      max_steps: static cap on the state machine's turns; a pair still running then is
        reported as failed (no TOI), which Box2D would only reach after hundreds of
        root-finder iterations.
    Returns:
      (state int32 [] one of TOI_*, t f32 [] in [0, 1]).
    """
    # b2Sweep::Normalize on the copy.
    two_pi = np.float32(2.0) * C.B2_PI
    d = two_pi * jnp.floor(sw.a0 / two_pi)
    sw = sw._replace(a0=sw.a0 - d, a=sw.a - d)
    ev = jnp.stack([jnp.stack([edge[0], edge[1]]), jnp.stack([edge[2], edge[3]])])
    pair = _Pair(shape, ev, edge, sw)

    z = jnp.zeros((), F32)
    zi = jnp.zeros((), jnp.int32)
    carry0 = _Search(
        phase=zi + _PH_OUTER, steps=zi, t1=z, t2=z + 1.0, it=zi, push=zi, root=zi,
        a1=z, a2=z, s1=z, s2=z, ia=zi, ib=zi, ftype=zi, axis=jnp.zeros(2, F32),
        lp=jnp.zeros(2, F32), state=zi + TOI_UNKNOWN, t=z + 1.0,
    )

    def body(k: _Search) -> _Search:
        # Under vmap the lanes are in different phases: every turn computes the three
        # and keeps the one of the lane's phase.
        outer, push, root = _outer_turn(pair, k), _push_turn(pair, k), _root_turn(pair, k)
        out = jax.tree.map(
            lambda o, p, r: jnp.where(k.phase == _PH_OUTER, o, jnp.where(k.phase == _PH_PUSH, p, r)),
            outer, push, root,
        )
        return BARRIER(fuse_tree(out._replace(steps=k.steps + 1)))

    def cond(k: _Search):
        return (k.phase != _PH_DONE) & (k.steps < max_steps)

    k = jax.lax.while_loop(cond, body, carry0)
    state = jnp.where(k.phase == _PH_DONE, k.state, TOI_FAILED)
    return state, k.t
