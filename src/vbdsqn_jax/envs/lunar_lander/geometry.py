"""Box2D 2.3 narrow phase for one edge (static, frame = world) against one polygon.

Ported from `b2CollideEdge.cpp` (b2EPCollider), `b2Collision.cpp` (b2ClipSegmentToLine,
b2WorldManifold), `b2TimeOfImpact.cpp` (b2SeparationFunction, b2TimeOfImpact) and the
parts of `b2Distance.cpp` that TOI uses. Functions here work on one pair and return
scalars or small fixed-shape arrays; callers `vmap` them over pairs and environments.

All terrain edges are lone two-sided segments (gymnasium creates them with
`CreateEdgeFixture`, no ghost vertices), which collapses b2EPCollider's adjacency logic
to the `else` branch: the normal faces the polygon's centroid and no polygon axis is
ever rejected by the normal-range test.

A polygon is given by a `Shape`: its local vertices `[n, 2]`, normals `[n, 2]` and
centroid `[2]`, all numpy float32 (static, so `n` fixes shapes).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.xla_cpu import BARRIER, fuse_tree

F32 = jnp.float32
RADIUS = C.POLYGON_RADIUS  # polygon and edge skins are both b2_polygonRadius
TOTAL_RADIUS = np.float32(2.0) * C.POLYGON_RADIUS  # b2EPCollider's m_radius


class Shape(NamedTuple):
    verts: np.ndarray  # [n, 2]
    normals: np.ndarray  # [n, 2]
    centroid: np.ndarray  # [2]


HULL = Shape(C.HULL_VERTS, C.HULL_NORMALS, C.HULL_CENTROID)
LEG = Shape(C.LEG_VERTS, C.LEG_NORMALS, C.LEG_CENTROID)

MANIFOLD_FACE_A = 1
MANIFOLD_FACE_B = 2


class Manifold(NamedTuple):
    """b2Manifold of one edge (A) / polygon (B) pair; unused points are zero.

    count: int32 [] 0, 1 or 2 points. kind: int32 [] 1 (face A) or 2 (face B).
    normal, point: f32 [2] localNormal / localPoint. points: f32 [2, 2] localPoint of
    each manifold point. ids: int32 [2] contact feature keys.
    """

    count: jax.Array
    kind: jax.Array
    normal: jax.Array
    point: jax.Array
    points: jax.Array
    ids: jax.Array


def take(x, i):
    """x[i] along a small static leading axis, as a chain of selects.

    Under vmap a traced index becomes a gather, which XLA:CPU does not fuse; selects
    over <= 6 entries fuse with their neighbours.
    """
    x = jnp.asarray(x)
    out = x[-1]
    for k in range(x.shape[0] - 2, -1, -1):
        out = jnp.where(i == k, x[k], out)
    return out


def first_argmin(v):
    """(index, value) of the first minimum of a small vector (a strict '<' scan)."""
    best_i = jnp.zeros((), jnp.int32)
    best = v[0]
    for k in range(1, v.shape[0]):
        better = v[k] < best
        best = jnp.where(better, v[k], best)
        best_i = jnp.where(better, k, best_i)
    return best_i, best


def first_argmax(v):
    """(index, value) of the first maximum of a small vector (a strict '>' scan)."""
    i, m = first_argmin(-v)
    return i, -m


def mul_xf(s, c, px, py, vx, vy):
    """b2Mul(transform, v), same operation order as Box2D."""
    return (c * vx - s * vy) + px, (s * vx + c * vy) + py


def mul_t_xf(s, c, px, py, vx, vy):
    """b2MulT(transform, v)."""
    dx = vx - px
    dy = vy - py
    return c * dx + s * dy, -s * dx + c * dy


def normalize(x, y):
    """b2Vec2::Normalize: unchanged when shorter than FLT_EPSILON."""
    length = jnp.sqrt(x * x + y * y)
    small = length < C.EPSILON
    inv = 1.0 / jnp.where(small, 1.0, length)
    return jnp.where(small, x, x * inv), jnp.where(small, y, y * inv)


def _clip(v, ida, idb, ta, tb, nx, ny, offset, vertex_index_a):
    """b2ClipSegmentToLine on 2 input points. Returns (count, v [2,2], id parts [2] x4)."""
    d0 = (nx * v[0, 0] + ny * v[0, 1]) - offset
    d1 = (nx * v[1, 0] + ny * v[1, 1]) - offset
    in0 = d0 <= 0.0
    in1 = d1 <= 0.0
    cross = d0 * d1 < 0.0
    interp = d0 / jnp.where(cross, d0 - d1, 1.0)
    xv = v[0] + interp * (v[1] - v[0])
    # The new point names the reference vertex it was clipped at and vIn[0]'s indexB.
    x_ida, x_idb, x_ta, x_tb = vertex_index_a, idb[0], C.FEATURE_VERTEX, C.FEATURE_FACE
    count = in0.astype(jnp.int32) + in1.astype(jnp.int32) + cross.astype(jnp.int32)

    def pick(first, second, third):
        # out[0]: v0 if in0 else (v1 if in1 else X); out[1]: v1 if in0 & in1 else X.
        o0 = jnp.where(in0, first, jnp.where(in1, second, third))
        o1 = jnp.where(in0 & in1, second, third)
        return o0, o1

    v0, v1 = pick(v[0], v[1], xv)
    a0, a1 = pick(ida[0], ida[1], x_ida)
    b0, b1 = pick(idb[0], idb[1], x_idb)
    s0, s1 = pick(ta[0], ta[1], x_ta)
    t0, t1 = pick(tb[0], tb[1], x_tb)
    return (
        count,
        jnp.stack([v0, v1]),
        jnp.stack([a0, a1]),
        jnp.stack([b0, b1]),
        jnp.stack([s0, s1]),
        jnp.stack([t0, t1]),
    )


def collide_edge_polygon(shape: Shape, edge, s, c, px, py) -> Manifold:
    """b2CollideEdgeAndPolygon for a lone edge at the world origin.

    Args:
      shape: the polygon (static numpy data).
      edge: f32 [4] (x1, y1, x2, y2) in world coordinates.
      s, c, px, py: f32 [] the polygon body's transform (sin, cos, origin).
    Returns:
      The Manifold (A = edge, B = polygon), exactly as Box2D's collider builds it.
    """
    n = shape.verts.shape[0]
    lv = jnp.asarray(shape.verts)
    ln = jnp.asarray(shape.normals)
    v1x, v1y, v2x, v2y = edge[0], edge[1], edge[2], edge[3]

    cbx, cby = mul_xf(s, c, px, py, shape.centroid[0], shape.centroid[1])
    e1x, e1y = normalize(v2x - v1x, v2y - v1y)
    n1x, n1y = e1y, -e1x
    offset1 = n1x * (cbx - v1x) + n1y * (cby - v1y)
    front = offset1 >= 0.0
    nx = jnp.where(front, n1x, -n1x)
    ny = jnp.where(front, n1y, -n1y)

    # Polygon B in frame A (= world).
    wvx, wvy = mul_xf(s, c, px, py, lv[:, 0], lv[:, 1])
    wnx = c * ln[:, 0] - s * ln[:, 1]
    wny = s * ln[:, 0] + c * ln[:, 1]

    edge_sep = jnp.min(nx * (wvx - v1x) + ny * (wvy - v1y))
    pnx, pny = -wnx, -wny
    s1 = pnx * (wvx - v1x) + pny * (wvy - v1y)
    s2 = pnx * (wvx - v2x) + pny * (wvy - v2y)
    poly_s = jnp.minimum(s1, s2)
    poly_index, poly_sep = first_argmax(poly_s)  # the strict '>' scan keeps the first
    # Any polygon axis beyond the radius ends ComputePolygonSeparation with a separation
    # above the radius, and Collide returns without points.
    separated = (edge_sep > TOTAL_RADIUS) | jnp.any(poly_s > TOTAL_RADIUS)

    # Hysteresis: k_relativeTol = 0.98, k_absoluteTol = 0.001.
    use_poly = poly_sep > np.float32(0.98) * edge_sep + np.float32(0.001)

    # Incident edge / reference face, face A (edge) case.
    best, _ = first_argmin(nx * wnx + ny * wny)
    i2 = jnp.where(best + 1 < n, best + 1, 0)
    ie_a = jnp.stack([jnp.stack([take(wvx, best), take(wvy, best)]), jnp.stack([take(wvx, i2), take(wvy, i2)])])
    ida_a = jnp.array([0, 0], jnp.int32)
    idb_a = jnp.stack([best, i2]).astype(jnp.int32)
    rf_a_i1 = jnp.where(front, 0, 1)
    rf_a_i2 = jnp.where(front, 1, 0)
    rf_a_v1 = jnp.where(front, jnp.stack([v1x, v1y]), jnp.stack([v2x, v2y]))
    rf_a_v2 = jnp.where(front, jnp.stack([v2x, v2y]), jnp.stack([v1x, v1y]))
    rf_a_n = jnp.stack([nx, ny])  # normal1 when front, -normal1 otherwise

    # Face B (polygon) case.
    pi1 = poly_index
    pi2 = jnp.where(pi1 + 1 < n, pi1 + 1, 0)
    ie_b = jnp.stack([jnp.stack([v1x, v1y]), jnp.stack([v2x, v2y])])
    ida_b = jnp.array([0, 0], jnp.int32)
    idb_b = jnp.stack([pi1, pi1]).astype(jnp.int32)
    rf_b_v1 = jnp.stack([take(wvx, pi1), take(wvy, pi1)])
    rf_b_v2 = jnp.stack([take(wvx, pi2), take(wvy, pi2)])
    rf_b_n = jnp.stack([take(wnx, pi1), take(wny, pi1)])

    ie = jnp.where(use_poly, ie_b, ie_a)
    ida = jnp.where(use_poly, ida_b, ida_a)
    idb = jnp.where(use_poly, idb_b, idb_a)
    ta = jnp.where(use_poly, C.FEATURE_VERTEX, C.FEATURE_FACE) * jnp.ones(2, jnp.int32)
    tb = jnp.where(use_poly, C.FEATURE_FACE, C.FEATURE_VERTEX) * jnp.ones(2, jnp.int32)
    rf_i1 = jnp.where(use_poly, pi1, rf_a_i1).astype(jnp.int32)
    rf_i2 = jnp.where(use_poly, pi2, rf_a_i2).astype(jnp.int32)
    rf_v1 = jnp.where(use_poly, rf_b_v1, rf_a_v1)
    rf_v2 = jnp.where(use_poly, rf_b_v2, rf_a_v2)
    rf_n = jnp.where(use_poly, rf_b_n, rf_a_n)

    sn1x, sn1y = rf_n[1], -rf_n[0]
    sn2x, sn2y = -sn1x, -sn1y
    so1 = sn1x * rf_v1[0] + sn1y * rf_v1[1]
    so2 = sn2x * rf_v2[0] + sn2y * rf_v2[1]

    k1, cp1, a1, b1, ta1, tb1 = _clip(ie, ida, idb, ta, tb, sn1x, sn1y, so1, rf_i1)
    k2, cp2, a2, b2, ta2, tb2 = _clip(cp1, a1, b1, ta1, tb1, sn2x, sn2y, so2, rf_i2)
    clipped_ok = (k1 >= 2) & (k2 >= 2)

    sep = rf_n[0] * (cp2[:, 0] - rf_v1[0]) + rf_n[1] * (cp2[:, 1] - rf_v1[1])
    keep = (sep <= TOTAL_RADIUS) & clipped_ok & ~separated

    # Face A: points go to B's frame, ids as clipped. Face B: points stay in frame A,
    # ids swapped (A <-> B).
    lpx, lpy = mul_t_xf(s, c, px, py, cp2[:, 0], cp2[:, 1])
    pts_a = jnp.stack([lpx, lpy], axis=-1)
    pts = jnp.where(use_poly, cp2, pts_a)
    ids_a = C.feature_key(a2, b2, ta2, tb2)
    ids_b = C.feature_key(b2, a2, tb2, ta2)
    ids = jnp.where(use_poly, ids_b, ids_a).astype(jnp.int32)

    # Compact: a rejected first point lets the second become point 0.
    first_is_1 = ~keep[0] & keep[1]
    pts = jnp.where(first_is_1, jnp.stack([pts[1], pts[0]]), pts)
    ids = jnp.where(first_is_1, jnp.stack([ids[1], ids[0]]), ids)
    count = keep.sum().astype(jnp.int32)
    valid = jnp.arange(2) < count
    pts = jnp.where(valid[:, None], pts, 0.0)
    ids = jnp.where(valid, ids, -1)

    local_normal = jnp.where(use_poly, take(ln, pi1), rf_a_n)
    local_point = jnp.where(use_poly, take(lv, pi1), rf_a_v1)
    kind = jnp.where(use_poly, MANIFOLD_FACE_B, MANIFOLD_FACE_A).astype(jnp.int32)
    return fuse_tree(Manifold(count, kind, local_normal, local_point, pts, ids))


def world_points(m: Manifold, s, c, px, py):
    """b2WorldManifold::Initialize with A = identity and both skins RADIUS.

    Args:
      m: the manifold; s, c, px, py: body B's transform.
    Returns:
      normal f32 [2] (from A to B) and points f32 [2, 2], world coordinates.
    """
    ra = RADIUS
    rb = RADIUS
    # face A: the normal and plane point are already world vectors.
    cpx, cpy = mul_xf(s, c, px, py, m.points[:, 0], m.points[:, 1])
    nax, nay = m.normal[0], m.normal[1]
    d_a = (cpx - m.point[0]) * nax + (cpy - m.point[1]) * nay
    pax = 0.5 * ((cpx + (ra - d_a) * nax) + (cpx - rb * nax))
    pay = 0.5 * ((cpy + (ra - d_a) * nay) + (cpy - rb * nay))
    # face B: normal and plane point on B, clip points in A (world).
    nbx = c * m.normal[0] - s * m.normal[1]
    nby = s * m.normal[0] + c * m.normal[1]
    ppx, ppy = mul_xf(s, c, px, py, m.point[0], m.point[1])
    qx, qy = m.points[:, 0], m.points[:, 1]
    d_b = (qx - ppx) * nbx + (qy - ppy) * nby
    pbx = 0.5 * ((qx - ra * nbx) + (qx + (rb - d_b) * nbx))
    pby = 0.5 * ((qy - ra * nby) + (qy + (rb - d_b) * nby))
    is_a = m.kind == MANIFOLD_FACE_A
    normal = jnp.where(is_a, jnp.stack([nax, nay]), jnp.stack([-nbx, -nby]))
    points = jnp.where(is_a, jnp.stack([pax, pay], -1), jnp.stack([pbx, pby], -1))
    return normal, points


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


# --------------------------------------------------------------------------------------
# Continuous collision: b2TimeOfImpact for a static edge and a swept polygon.
# --------------------------------------------------------------------------------------


class Sweep(NamedTuple):
    """b2Sweep of a body: local centre [2], c0 [2], a0 [], c [2], a [], alpha0 []."""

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


def _distance_features(wvx, wvy, edge):
    """Core distance between polygon (world vertices) and segment, and the closest
    features in the form of b2SimplexCache: (dist, count, iA0, iA1, iB0, iB1).

    Replaces GJK (b2Distance) for this pair: it finds the same distance and names the
    same closest features in all non-degenerate cases; where two features tie
    (parallel faces) both give the same separating axis.
    """
    n = wvx.shape[0]
    ax, ay, bx, by = edge[0], edge[1], edge[2], edge[3]
    # polygon vertex j against the segment
    d1, u1 = _point_segment(wvx, wvy, ax, ay, bx, by)
    # segment endpoints against polygon edge (j, j+1)
    nxt = jnp.asarray(np.roll(np.arange(n), -1))
    d2a, u2a = _point_segment(ax, ay, wvx, wvy, wvx[nxt], wvy[nxt])
    d2b, u2b = _point_segment(bx, by, wvx, wvy, wvx[nxt], wvy[nxt])
    all_d = jnp.concatenate([d1, d2a, d2b])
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


TOI_UNKNOWN, TOI_FAILED, TOI_OVERLAPPED, TOI_TOUCHING, TOI_SEPARATED = 0, 1, 2, 3, 4
_SEP_POINTS, _SEP_FACE_A, _SEP_FACE_B = 0, 1, 2
_PH_OUTER, _PH_PUSH, _PH_ROOT, _PH_DONE = 0, 1, 2, 3


def time_of_impact(shape: Shape, edge, sw: Sweep, max_steps: int = 256):
    """b2TimeOfImpact(edge A fixed at identity, polygon B swept), tMax = 1.

    The nested loops of Box2D (20 outer iterations, <= 16 push-backs, <= 50 root
    iterations) run as one state machine, one micro-step per `while_loop` turn, so a
    batch of pairs advances together. `max_steps` caps the turns; a pair still running
    then is reported as failed (no TOI), which Box2D would only reach after hundreds of
    root-finder iterations.

    Returns (state int32 [], t f32 []).
    """
    lv = jnp.asarray(shape.verts)
    ln = jnp.asarray(shape.normals)
    target = C.TOI_TARGET
    tol = C.TOI_TOLERANCE
    # b2Sweep::Normalize on the copy.
    two_pi = np.float32(2.0) * C.B2_PI
    d = two_pi * jnp.floor(sw.a0 / two_pi)
    sw = sw._replace(a0=sw.a0 - d, a=sw.a - d)
    ax, ay, bx, by = edge[0], edge[1], edge[2], edge[3]
    ev = jnp.stack([jnp.stack([ax, ay]), jnp.stack([bx, by])])  # A's 2 vertices

    def world_poly(t):
        s, c, px, py = sweep_transform(sw, t)
        wvx, wvy = mul_xf(s, c, px, py, lv[:, 0], lv[:, 1])
        return s, c, px, py, wvx, wvy

    def support_a(dx, dy):
        return jnp.where(ev[1, 0] * dx + ev[1, 1] * dy > ev[0, 0] * dx + ev[0, 1] * dy, 1, 0)

    def support_b(dx, dy):
        return first_argmax(lv[:, 0] * dx + lv[:, 1] * dy)[0]

    def find_min(ftype, axis, lp, t):
        s, c, px, py, wvx, wvy = world_poly(t)
        # points
        p_ia = support_a(axis[0], axis[1])
        bax, bay = c * -axis[0] + s * -axis[1], -s * -axis[0] + c * -axis[1]
        p_ib = support_b(bax, bay)
        pa = take(ev, p_ia)
        p_sep = (take(wvx, p_ib) - pa[0]) * axis[0] + (take(wvy, p_ib) - pa[1]) * axis[1]
        # face A
        fa_ib = p_ib  # axisB = MulT(qB, -normal) with normal = axis (A is identity)
        fa_sep = (take(wvx, fa_ib) - lp[0]) * axis[0] + (take(wvy, fa_ib) - lp[1]) * axis[1]
        # face B
        nbx = c * axis[0] - s * axis[1]
        nby = s * axis[0] + c * axis[1]
        pbx, pby = mul_xf(s, c, px, py, lp[0], lp[1])
        fb_ia = support_a(-nbx, -nby)
        fa_pt = take(ev, fb_ia)
        fb_sep = (fa_pt[0] - pbx) * nbx + (fa_pt[1] - pby) * nby
        sep = jnp.where(ftype == _SEP_POINTS, p_sep, jnp.where(ftype == _SEP_FACE_A, fa_sep, fb_sep))
        ia = jnp.where(ftype == _SEP_FACE_B, fb_ia, jnp.where(ftype == _SEP_POINTS, p_ia, -1))
        ib = jnp.where(ftype == _SEP_FACE_B, -1, p_ib)
        return sep, ia, ib

    def evaluate(ftype, axis, lp, ia, ib, t):
        s, c, px, py, wvx, wvy = world_poly(t)
        ia_c = jnp.clip(ia, 0, 1)
        ib_c = jnp.clip(ib, 0, lv.shape[0] - 1)
        pa = take(ev, ia_c)
        bx_, by_ = take(wvx, ib_c), take(wvy, ib_c)
        p_sep = (bx_ - pa[0]) * axis[0] + (by_ - pa[1]) * axis[1]
        fa_sep = (bx_ - lp[0]) * axis[0] + (by_ - lp[1]) * axis[1]
        nbx = c * axis[0] - s * axis[1]
        nby = s * axis[0] + c * axis[1]
        pbx, pby = mul_xf(s, c, px, py, lp[0], lp[1])
        fb_sep = (pa[0] - pbx) * nbx + (pa[1] - pby) * nby
        return jnp.where(ftype == _SEP_POINTS, p_sep, jnp.where(ftype == _SEP_FACE_A, fa_sep, fb_sep))

    def init_fcn(t1):
        s, c, px, py, wvx, wvy = world_poly(t1)
        wnx = c * ln[:, 0] - s * ln[:, 1]
        wny = s * ln[:, 0] + c * ln[:, 1]
        dist, count, iA0, iA1, iB0, iB1 = _distance_features(wvx, wvy, edge)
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

    z = jnp.zeros((), F32)
    zi = jnp.zeros((), jnp.int32)
    carry0 = dict(
        phase=zi + _PH_OUTER, steps=zi, t1=z, t2=z + 1.0, it=zi, push=zi, root=zi,
        a1=z, a2=z, s1=z, s2=z, ia=zi, ib=zi, ftype=zi, axis=jnp.zeros(2, F32),
        lp=jnp.zeros(2, F32), state=zi + TOI_UNKNOWN, t=z + 1.0,
    )

    def outer_end(k, t1):
        # ++iter; on k_maxIterations the root finder got stuck: failed at t1.
        it = k["it"] + 1
        stuck = it == C.TOI_MAX_ITERATIONS
        return dict(
            it=it,
            phase=jnp.where(stuck, _PH_DONE, _PH_OUTER),
            state=jnp.where(stuck, TOI_FAILED, k["state"]),
            t=jnp.where(stuck, t1, k["t"]),
        )

    def body(k):
        ph = k["phase"]
        # --- outer: distance at t1 and a new separating axis
        dist, ftype, axis, lp = init_fcn(k["t1"])
        o_over = dist <= 0.0
        o_touch = dist < target + tol
        outer = dict(k)
        outer.update(
            phase=jnp.where(o_over | o_touch, _PH_DONE, _PH_PUSH),
            state=jnp.where(o_over, TOI_OVERLAPPED, jnp.where(o_touch, TOI_TOUCHING, k["state"])),
            t=jnp.where(o_over, 0.0, jnp.where(o_touch, k["t1"], k["t"])),
            ftype=ftype, axis=axis, lp=lp, t2=jnp.ones((), F32), push=zi,
        )
        # --- push-back: deepest point at t2
        s2, ia, ib = find_min(k["ftype"], k["axis"], k["lp"], k["t2"])
        s1 = evaluate(k["ftype"], k["axis"], k["lp"], ia, ib, k["t1"])
        p_sep = s2 > target + tol
        p_adv = ~p_sep & (s2 > target - tol)
        p_fail = ~p_sep & ~p_adv & (s1 < target - tol)
        p_touch = ~p_sep & ~p_adv & ~p_fail & (s1 <= target + tol)
        p_root = ~p_sep & ~p_adv & ~p_fail & ~p_touch
        adv = outer_end(k, k["t2"])
        push = dict(k)
        push.update(
            s2=s2, s1=s1, ia=ia, ib=ib, a1=k["t1"], a2=k["t2"], root=zi,
            t1=jnp.where(p_adv, k["t2"], k["t1"]),
            it=jnp.where(p_adv, adv["it"], k["it"]),
            phase=jnp.where(
                p_sep | p_fail | p_touch, _PH_DONE, jnp.where(p_adv, adv["phase"], _PH_ROOT)
            ),
            state=jnp.where(
                p_sep, TOI_SEPARATED,
                jnp.where(p_fail, TOI_FAILED, jnp.where(p_touch, TOI_TOUCHING,
                          jnp.where(p_adv, adv["state"], k["state"]))),
            ),
            t=jnp.where(
                p_sep, 1.0,
                jnp.where(p_fail | p_touch, k["t1"], jnp.where(p_adv, adv["t"], k["t"])),
            ),
        )
        # --- root finder: one bisection or secant iteration
        secant = (k["root"] & 1) == 1
        den = k["s2"] - k["s1"]
        t_sec = k["a1"] + (target - k["s1"]) * (k["a2"] - k["a1"]) / jnp.where(den == 0, 1.0, den)
        t_bis = 0.5 * (k["a1"] + k["a2"])
        t = jnp.where(secant, t_sec, t_bis)
        root_n = k["root"] + 1
        s = evaluate(k["ftype"], k["axis"], k["lp"], k["ia"], k["ib"], t)
        hit = jnp.abs(s - target) < tol
        above = s > target
        exhausted = ~hit & (root_n == C.TOI_MAX_ROOT_ITERATIONS)
        leave = hit | exhausted
        t2_new = jnp.where(hit, t, k["t2"])
        push_n = k["push"] + 1
        push_out = push_n == C.MAX_POLYGON_VERTICES
        r_end = outer_end(k, k["t1"])
        root = dict(k)
        root.update(
            root=root_n,
            a1=jnp.where(~hit & above, t, k["a1"]),
            s1=jnp.where(~hit & above, s, k["s1"]),
            a2=jnp.where(~hit & ~above, t, k["a2"]),
            s2=jnp.where(~hit & ~above, s, k["s2"]),
            t2=t2_new,
            push=jnp.where(leave, push_n, k["push"]),
            it=jnp.where(leave & push_out, r_end["it"], k["it"]),
            phase=jnp.where(
                leave, jnp.where(push_out, r_end["phase"], _PH_PUSH), _PH_ROOT
            ),
            state=jnp.where(leave & push_out, r_end["state"], k["state"]),
            t=jnp.where(leave & push_out, r_end["t"], k["t"]),
        )
        out = jax.tree.map(
            lambda o, p, r: jnp.where(ph == _PH_OUTER, o, jnp.where(ph == _PH_PUSH, p, r)),
            outer, push, root,
        )
        out["steps"] = k["steps"] + 1
        return BARRIER(fuse_tree(out))

    def cond(k):
        return (k["phase"] != _PH_DONE) & (k["steps"] < max_steps)

    k = jax.lax.while_loop(cond, body, carry0)
    state = jnp.where(k["phase"] == _PH_DONE, k["state"], TOI_FAILED)
    return state, k["t"]
