"""Box2D 2.3's narrow phase for one terrain edge (static, frame = world) against one
lander polygon: b2CollideEdgeAndPolygon (b2EPCollider), b2ClipSegmentToLine and
b2WorldManifold, from `b2CollideEdge.cpp` and `b2Collision.cpp`.

All terrain edges are lone two-sided segments (gymnasium creates them with
`CreateEdgeFixture`, no ghost vertices), which collapses b2EPCollider's adjacency logic
to the `else` branch: the normal faces the polygon's centroid and no polygon axis is
ever rejected by the normal-range test.

A polygon is a `Shape`: its local vertices `[n, 2]`, normals `[n, 2]`, centroid `[2]`
and vertex count. `HULL` and `LEG` are Box2D's polygons as numpy float32; the step
collides every body through `body_shape(b)`, either polygon padded to `MAX_VERTICES`
rows with copies of vertex 0 and selected by the (traced) body index, so that one
compiled collision serves the hull and the legs (half the narrow phase's and the time
of impact's code in the step's program, which XLA compiles once per batch shape). A
copy of vertex 0 changes no minimum, maximum or first-index scan of Box2D's, so the
padded polygon collides exactly as the polygon does. Functions work on one pair and
return scalars or small fixed-shape arrays; callers vmap them over pairs and worlds.
tests/envs/test_lunar_narrow_phase.py compares them with pybox2d pair by pair.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vbdsqn_jax import lanes
from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander.math2d import first_argmax, first_argmin, mul_t_xf, mul_xf, normalize, take
from vbdsqn_jax.envs.lunar_lander.xla_cpu import fuse_tree

RADIUS = C.POLYGON_RADIUS  # polygon and edge skins are both b2_polygonRadius
TOTAL_RADIUS = np.float32(2.0) * C.POLYGON_RADIUS  # b2EPCollider's m_radius


class Shape(NamedTuple):
    verts: np.ndarray | jax.Array  # f32 [n, 2]
    normals: np.ndarray | jax.Array  # f32 [n, 2]
    centroid: np.ndarray | jax.Array  # f32 [2]
    count: int | jax.Array  # the polygon's vertices: the first `count` rows (int32 [] if traced)


HULL = Shape(C.HULL_VERTS, C.HULL_NORMALS, C.HULL_CENTROID, len(C.HULL_VERTS))
LEG = Shape(C.LEG_VERTS, C.LEG_NORMALS, C.LEG_CENTROID, len(C.LEG_VERTS))
BODY_SHAPES = (HULL, LEG, LEG)  # by body index (bodies.HULL, LEG0, LEG1)
MAX_VERTICES = max(HULL.count, LEG.count)


def padded(shape: Shape) -> Shape:
    """`shape` with MAX_VERTICES rows, the extra ones copies of vertex 0 and its normal."""
    extra = MAX_VERTICES - shape.count
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], extra, axis=0)])  # noqa: E731
    return Shape(pad(shape.verts), pad(shape.normals), shape.centroid, shape.count)


# Every body's padded polygon, stacked by body index: leaves [N_BODIES, ...].
_PADDED = Shape(*(np.stack(leaf) for leaf in zip(*map(padded, BODY_SHAPES))))


def body_shape(b) -> Shape:
    """The padded polygon of body b (an index, static or traced): leaves [MAX_VERTICES, 2],
    [MAX_VERTICES, 2], [2] and an int32 [] count."""
    return Shape(*(take(leaf, b) for leaf in _PADDED))

MANIFOLD_FACE_A = 1
MANIFOLD_FACE_B = 2


class Manifold(NamedTuple):
    """b2Manifold of one edge (A) / polygon (B) pair; unused points are zero.

    count: int32 [] 0, 1 or 2 points. kind: int32 [] 1 (face A) or 2 (face B).
    normal, point: f32 [2] localNormal / localPoint. points: f32 [2, 2] localPoint of
    each manifold point. ids: int32 [2] contact feature keys (-1 when unused).
    """

    count: jax.Array
    kind: jax.Array
    normal: jax.Array
    point: jax.Array
    points: jax.Array
    ids: jax.Array


def empty_manifold(shape=()) -> Manifold:
    """Manifolds with no points, leading axes `shape`."""
    return Manifold(
        count=jnp.zeros(shape, jnp.int32), kind=jnp.ones(shape, jnp.int32),
        normal=jnp.zeros(shape + (2,)), point=jnp.zeros(shape + (2,)),
        points=jnp.zeros(shape + (2, 2)), ids=-jnp.ones(shape + (2,), jnp.int32),
    )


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
      shape: the polygon (`HULL`, `LEG`, or a padded `body_shape`).
      edge: f32 [4] (x1, y1, x2, y2) in world coordinates.
      s, c, px, py: f32 [] the polygon body's transform (sin, cos, origin).
    Returns:
      The Manifold (A = edge, B = polygon), exactly as Box2D's collider builds it.
    """
    n = shape.count  # a padded polygon's next vertex after its last is vertex 0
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


def slot_pools(fn, pred, args, default):
    """fn(body's shape, *args) for the (world, body, slot) entries where pred holds, all
    pooled into one batch of lanes (`lanes.where_lanes`), so that the hull and the legs
    share one compiled fn (on their `body_shape`) and idle entries cost nothing.

    Args:
      fn: (Shape, *per-entry args) -> per-entry pytree.
      pred: bool [N, N_BODIES, 2].
      args: tuple of pytrees with leaves [N, N_BODIES, 2, ...].
      default: m -> the result of m unselected entries (leaves [m, ...]).
    Returns:
      fn's pytree with leaves [N, N_BODIES, 2, ...].
    """
    n, nb, k = pred.shape
    m = n * nb * k
    body = jnp.broadcast_to(jnp.arange(nb, dtype=jnp.int32)[None, :, None], pred.shape)
    flat = lambda x: x.reshape((m,) + x.shape[3:])  # noqa: E731
    res = lanes.where_lanes(
        flat(pred), lambda b, *a: fn(body_shape(b), *a), (flat(body), *jax.tree.map(flat, args)), default(m)
    )
    return jax.tree.map(lambda x: x.reshape((n, nb, k) + x.shape[1:]), res)
