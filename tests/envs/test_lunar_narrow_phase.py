"""LunarLander's narrow phase and time of impact, pair by pair, against pybox2d.

The episode-level fidelity checks (test_lunar_lander.py) see a contact only through
its effect on the trajectory. These compare the two collision routines directly with
the Box2D 2.3 that gymnasium runs, on a few hundred random edge / polygon
configurations per lander shape: `b2CollideEdgeAndPolygon` (manifold type, normal,
reference point, clip points, feature ids) and `b2TimeOfImpact` (state and time), for
the JAX port and for the native step's C++ (through its test entry points).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbdsqn_jax.envs.lunar_lander import constants as C
from vbdsqn_jax.envs.lunar_lander import bodies, collide as G, native, toi

# Minutes (make test-all), against Box2D's own routines at the optimisation level users run.
pytestmark = [pytest.mark.slow, pytest.mark.optimized]

B2 = pytest.importorskip("Box2D")

N = 300
SHAPES = {"hull": (G.HULL, C.HULL_LOCAL_CENTER), "leg": (G.LEG, C.LEG_LOCAL_CENTER)}
# The step collides each body through its padded `body_shape`, chosen by the traced
# body index: the JAX port is compared in that form (one body of each shape).
BODY = {"hull": bodies.HULL, "leg": bodies.LEG0}
IMPLEMENTATIONS = ["jax", pytest.param("native", marks=pytest.mark.skipif(
    not native.available(), reason=f"native step unavailable: {native.unavailable_reason()}"))]


def _b2_polygon(shape: G.Shape):
    # gymnasium builds the hull from its vertex list and the legs with SetAsBox; the
    # two orderings differ, and the feature ids name vertices by index.
    if shape is G.LEG:
        poly = B2.b2PolygonShape(box=tuple(map(float, shape.verts[2])))
    else:
        poly = B2.b2PolygonShape(vertices=[tuple(map(float, v)) for v in shape.verts])
    np.testing.assert_allclose(np.array(poly.vertices, np.float32), shape.verts, atol=1e-7)
    return poly


def _b2_edge(edge):
    return B2.b2EdgeShape(vertices=[tuple(map(float, edge[:2])), tuple(map(float, edge[2:]))])


def _random_edge(rng):
    """A terrain-like segment: anywhere in the viewport, 1-2.5 m long, slopes to ±1.2 rad.

    Returns the edge f32 [4], its unit normal [2] and a point-on-edge function.
    """
    x1, y1 = rng.uniform(0, 18), rng.uniform(0, 6)
    length, slope = rng.uniform(1.0, 2.5), rng.uniform(-1.2, 1.2)
    x2, y2 = x1 + length * np.cos(slope), y1 + length * np.sin(slope)
    normal = np.array([-(y2 - y1), x2 - x1]) / length
    along = lambda u: np.array([x1 + u * (x2 - x1), y1 + u * (y2 - y1)])  # noqa: E731
    return np.float32([x1, y1, x2, y2]), normal, along


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("name", SHAPES)
def test_collide_edge_polygon_matches_box2d(name, impl):
    shape, _ = SHAPES[name]
    rng = np.random.default_rng(0)
    reach = np.abs(shape.verts).max()
    edges, poses = [], []
    for _ in range(N):
        edge, normal, along = _random_edge(rng)
        # Mostly on the front side, within touching distance or overlapping, some
        # behind the edge and some past its ends (u outside [0, 1]).
        offset = rng.uniform(-0.3 * reach, 1.2 * reach) * (1 if rng.random() < 0.85 else -1)
        centre = along(rng.uniform(-0.2, 1.2)) + offset * normal
        edges.append(edge)
        poses.append(np.float32([*centre, rng.uniform(-np.pi, np.pi)]))
    edges, poses = np.stack(edges), np.stack(poses)
    s, c = np.sin(poses[:, 2]), np.cos(poses[:, 2])

    if impl == "native":
        xf = np.stack([s, c, poses[:, 0], poses[:, 1]], -1).astype(np.float32)
        ours = jax.device_get(native.collide_edge_polygon(name, edges, xf))
    else:
        collide = jax.jit(jax.vmap(lambda b, *a: G.collide_edge_polygon(G.body_shape(b), *a)))
        ours = jax.device_get(collide(np.full(N, BODY[name], np.int32), edges, s, c, poses[:, 0], poses[:, 1]))

    poly = _b2_polygon(shape)
    xf_a = B2.b2Transform()
    xf_a.SetIdentity()
    counts, kinds = np.zeros(3, int), np.zeros(3, int)
    for i in range(N):
        xf_b = B2.b2Transform()
        xf_b.Set(tuple(map(float, poses[i, :2])), float(poses[i, 2]))
        ref = B2.b2Manifold()
        B2.b2CollideEdgeAndPolygon(ref, _b2_edge(edges[i]), xf_a, poly, xf_b)
        n = ref.pointCount
        counts[n] += 1
        assert ours.count[i] == n, f"case {i}: {ours.count[i]} points, Box2D {n}"
        if n == 0:
            continue
        kinds[ref.type_] += 1
        assert ours.kind[i] == ref.type_, f"case {i}"
        np.testing.assert_allclose(ours.normal[i], tuple(ref.localNormal), atol=1e-5, err_msg=f"case {i}")
        np.testing.assert_allclose(ours.point[i], tuple(ref.localPoint), atol=1e-5, err_msg=f"case {i}")
        for k in range(n):
            point = ref.points[k]
            np.testing.assert_allclose(ours.points[i, k], tuple(point.localPoint), atol=1e-5, err_msg=f"case {i}")
            assert ours.ids[i, k] == point.id.key, f"case {i} point {k}"
    # The draw covers every branch: no contact, one and two points, both reference faces.
    assert counts.min() >= 20 and kinds[G.MANIFOLD_FACE_A] >= 20 and kinds[G.MANIFOLD_FACE_B] >= 20, (counts, kinds)


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("name", SHAPES)
def test_time_of_impact_matches_box2d(name, impl):
    shape, local_center = SHAPES[name]
    rng = np.random.default_rng(1)
    sweeps = []
    for _ in range(N):
        edge, normal, along = _random_edge(rng)
        # From up to 1.5 m in front of the edge to up to 1 m behind it (tunnelling),
        # turning up to ±0.6 rad: misses, grazes, hits and starts in overlap.
        c0 = along(rng.uniform(-0.3, 1.3)) + rng.uniform(0.0, 1.5) * normal
        c1 = along(rng.uniform(-0.3, 1.3)) + rng.uniform(-1.0, 0.6) * normal
        a0 = rng.uniform(-np.pi, np.pi)
        sweeps.append(np.float32([*edge, *c0, a0, *c1, a0 + rng.uniform(-0.6, 0.6)]))
    sweeps = np.stack(sweeps)

    def impact(b, row):
        sweep = bodies.Sweep(jnp.asarray(local_center), row[4:6], row[6], row[7:9], row[9], jnp.float32(0.0))
        return toi.time_of_impact(G.body_shape(b), row[:4], sweep)

    if impl == "native":
        # (local centre, c0, a0, c, a, alpha0) per row
        rows = np.concatenate([np.broadcast_to(local_center, (N, 2)), sweeps[:, 4:10], np.zeros((N, 1))], -1)
        state, t = jax.device_get(native.time_of_impact(name, sweeps[:, :4], rows.astype(np.float32)))
    else:
        state, t = jax.device_get(jax.jit(jax.vmap(impact))(np.full(N, BODY[name], np.int32), sweeps))

    poly = _b2_polygon(shape)
    fixed = B2.b2Sweep(localCenter=(0, 0), c0=(0, 0), c=(0, 0), a0=0, a=0, alpha0=0)
    seen = {}
    for i, row in enumerate(sweeps.astype(float)):
        swept = B2.b2Sweep(localCenter=tuple(map(float, local_center)), c0=tuple(row[4:6]), a0=row[6],
                           c=tuple(row[7:9]), a=row[9], alpha0=0)
        ref_state, ref_t = B2.b2TimeOfImpact(shapeA=_b2_edge(row[:4]), shapeB=poly, sweepA=fixed,
                                             sweepB=swept, tMax=1.0)
        seen[ref_state] = seen.get(ref_state, 0) + 1
        assert state[i] == ref_state, f"case {i}: state {state[i]}, Box2D {ref_state}"
        assert abs(t[i] - ref_t) <= 1e-5, f"case {i}: t {t[i]}, Box2D {ref_t}"
    # Touching (a hit at t in [0, 1]), separated and overlapped all occur.
    for s in (toi.TOI_TOUCHING, toi.TOI_SEPARATED, toi.TOI_OVERLAPPED):
        assert seen.get(s, 0) >= 5, seen
