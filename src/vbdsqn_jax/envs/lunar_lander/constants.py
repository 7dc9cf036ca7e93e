"""Scene constants of gymnasium's LunarLander-v3 and the Box2D 2.3 settings it runs under.

Everything physical is float32 because Box2D's `float32` is a C `float`: the port
does its arithmetic in the same precision and, where it matters, in the same order.
Shape and mass data are computed here with numpy float32 ports of Box2D's
`b2PolygonShape::Set`, `ComputeCentroid` and `ComputeMass`, so the vertex order (which
names the contact features), the centroid and the inertia are the ones pybox2d builds;
`tests/envs/test_lunar_lander.py` checks them against pybox2d itself.
"""

from __future__ import annotations

import numpy as np

f32 = np.float32

# --- gymnasium/envs/box2d/lunar_lander.py -------------------------------------------
FPS = 50
SCALE = 30.0
MAIN_ENGINE_POWER = 13.0
SIDE_ENGINE_POWER = 0.6
INITIAL_RANDOM = 1000.0
LANDER_POLY = [(-14, +17), (-17, 0), (-17, -10), (+17, -10), (+17, 0), (+14, +17)]
LEG_AWAY = 20
LEG_DOWN = 18
LEG_W, LEG_H = 2, 8
LEG_SPRING_TORQUE = 40
SIDE_ENGINE_HEIGHT = 14
SIDE_ENGINE_AWAY = 12
MAIN_ENGINE_Y_LOCATION = 4
VIEWPORT_W = 600
VIEWPORT_H = 400

W = VIEWPORT_W / SCALE  # 20 m
H = VIEWPORT_H / SCALE  # 13.333 m
CHUNKS = 11
HELIPAD_X1 = W / (CHUNKS - 1) * (CHUNKS // 2 - 1)  # 8 m
HELIPAD_X2 = W / (CHUNKS - 1) * (CHUNKS // 2 + 1)  # 12 m
HELIPAD_Y = H / 4
CHUNK_X = np.array([W / (CHUNKS - 1) * i for i in range(CHUNKS)], dtype=np.float64)
N_EDGES = CHUNKS - 1  # terrain edge fixtures; see world.py for the bottom edge at y = 0

GRAVITY_Y = -10.0
INITIAL_X = VIEWPORT_W / SCALE / 2
INITIAL_Y = VIEWPORT_H / SCALE

# --- Box2D 2.3 b2Settings.h ------------------------------------------------------------
B2_PI = f32(3.14159265359)
LINEAR_SLOP = f32(0.005)
ANGULAR_SLOP = f32(f32(2.0) / f32(180.0)) * B2_PI
POLYGON_RADIUS = f32(2.0) * LINEAR_SLOP
AABB_EXTENSION = f32(0.1)
AABB_MULTIPLIER = f32(2.0)
MAX_SUB_STEPS = 8
MAX_POLYGON_VERTICES = 16  # pybox2d builds Box2D with 16 (TOI push-back bound)
MAX_LINEAR_CORRECTION = f32(0.2)
MAX_ANGULAR_CORRECTION = f32(f32(8.0) / f32(180.0)) * B2_PI
MAX_TRANSLATION = f32(2.0)
MAX_TRANSLATION_SQ = MAX_TRANSLATION * MAX_TRANSLATION
MAX_ROTATION = f32(0.5) * B2_PI
MAX_ROTATION_SQ = MAX_ROTATION * MAX_ROTATION
BAUMGARTE = f32(0.2)
TOI_BAUMGARTE = f32(0.75)
TIME_TO_SLEEP = f32(0.5)
LINEAR_SLEEP_TOL = f32(0.01)
ANGULAR_SLEEP_TOL = f32(f32(2.0) / f32(180.0)) * B2_PI
LIN_TOL_SQ = LINEAR_SLEEP_TOL * LINEAR_SLEEP_TOL
ANG_TOL_SQ = ANGULAR_SLEEP_TOL * ANGULAR_SLEEP_TOL
EPSILON = f32(np.finfo(np.float32).eps)
TOI_TARGET = max(LINEAR_SLOP, f32(POLYGON_RADIUS + POLYGON_RADIUS) - f32(3.0) * LINEAR_SLOP)
TOI_TOLERANCE = f32(0.25) * LINEAR_SLOP
TOI_POSITION_ITERATIONS = 20  # b2World::SolveTOI's sub-step
TOI_MAX_ITERATIONS = 20  # b2TimeOfImpact k_maxIterations
TOI_MAX_ROOT_ITERATIONS = 50

DT = f32(1.0 / FPS)  # world.Step(1.0 / FPS, ...) receives a float32

# Manifold point ids: b2ContactFeature {indexA, indexB, typeA, typeB} packed like its
# uint32 `key`; only equality is ever used.
FEATURE_VERTEX = 0
FEATURE_FACE = 1


def feature_key(index_a, index_b, type_a, type_b):
    return index_a + 256 * index_b + 65536 * type_a + 16777216 * type_b


# --- Box2D shape and mass data, ported to numpy float32 -------------------------------
def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _normalize(v):
    length = np.sqrt(f32(v[0] * v[0] + v[1] * v[1]))
    if length < EPSILON:
        return v
    inv = f32(1.0) / length
    return np.array([v[0] * inv, v[1] * inv], dtype=np.float32)


def polygon_set(points):
    """b2PolygonShape::Set: gift-wrapped hull (vertex order), normals, centroid."""
    ps = [np.array(p, dtype=np.float32) for p in points]
    n = len(ps)
    i0 = 0
    x0 = ps[0][0]
    for i in range(1, n):
        x = ps[i][0]
        if x > x0 or (x == x0 and ps[i][1] < ps[i0][1]):
            i0, x0 = i, x
    hull = []
    ih = i0
    while True:
        hull.append(ih)
        ie = 0
        for j in range(1, n):
            if ie == ih:
                ie = j
                continue
            r = ps[ie] - ps[hull[-1]]
            v = ps[j] - ps[hull[-1]]
            c = _cross(r, v)
            if c < 0:
                ie = j
            if c == 0 and (v[0] * v[0] + v[1] * v[1]) > (r[0] * r[0] + r[1] * r[1]):
                ie = j
        ih = ie
        if ie == i0:
            break
    verts = np.array([ps[i] for i in hull], dtype=np.float32)
    m = len(verts)
    normals = []
    for i in range(m):
        edge = verts[(i + 1) % m] - verts[i]
        normals.append(_normalize(np.array([edge[1], -edge[0]], dtype=np.float32)))
    return verts, np.array(normals, dtype=np.float32), _centroid(verts)


def box(hx, hy):
    """b2PolygonShape::SetAsBox(hx, hy)."""
    hx, hy = f32(hx), f32(hy)
    verts = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]], dtype=np.float32)
    normals = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], dtype=np.float32)
    return verts, normals, np.zeros(2, np.float32)


def _centroid(vs):
    c = np.zeros(2, np.float32)
    area = f32(0)
    inv3 = f32(1.0) / f32(3.0)
    p1 = np.zeros(2, np.float32)
    for i in range(len(vs)):
        p2 = vs[i]
        p3 = vs[(i + 1) % len(vs)]
        d = _cross(p2 - p1, p3 - p1)
        tri = f32(0.5) * d
        area = f32(area + tri)
        c = c + (tri * inv3) * (p1 + p2 + p3)
    return (c * (f32(1.0) / area)).astype(np.float32)


def body_mass(verts, density):
    """b2PolygonShape::ComputeMass followed by b2Body::ResetMassData.

    Returns (mass, inv_mass, local_center, I about the centre, inv_I), float32.
    """
    density = f32(density)
    n = len(verts)
    s = np.zeros(2, np.float32)
    for v in verts:
        s = s + v
    s = s * (f32(1.0) / f32(n))
    center = np.zeros(2, np.float32)
    area = f32(0)
    inertia = f32(0)
    k_inv3 = f32(1.0) / f32(3.0)
    for i in range(n):
        e1 = verts[i] - s
        e2 = verts[(i + 1) % n] - s
        d = _cross(e1, e2)
        tri = f32(0.5) * d
        area = f32(area + tri)
        center = center + (tri * k_inv3) * (e1 + e2)
        intx2 = e1[0] * e1[0] + e2[0] * e1[0] + e2[0] * e2[0]
        inty2 = e1[1] * e1[1] + e2[1] * e1[1] + e2[1] * e2[1]
        inertia = f32(inertia + (f32(0.25) * k_inv3 * d) * (intx2 + inty2))
    mass = f32(density * area)
    center = center * (f32(1.0) / area)
    mcenter = (center + s).astype(np.float32)
    i_origin = f32(density * inertia)
    i_origin = f32(i_origin + mass * (f32(np.dot(mcenter, mcenter)) - f32(np.dot(center, center))))
    # ResetMassData (single fixture): localCenter = center * (mass / mass).
    inv_mass = f32(1.0) / mass
    local_center = (mass * mcenter * inv_mass).astype(np.float32)
    i_center = f32(i_origin - mass * f32(np.dot(local_center, local_center)))
    return mass, inv_mass, local_center, i_center, f32(1.0) / i_center


HULL_VERTS, HULL_NORMALS, HULL_CENTROID = polygon_set(
    [(x / SCALE, y / SCALE) for x, y in LANDER_POLY]
)
LEG_VERTS, LEG_NORMALS, LEG_CENTROID = box(LEG_W / SCALE, LEG_H / SCALE)
HULL_MASS, HULL_INV_MASS, HULL_LOCAL_CENTER, HULL_I, HULL_INV_I = body_mass(HULL_VERTS, 5.0)
LEG_MASS, LEG_INV_MASS, LEG_LOCAL_CENTER, LEG_I, LEG_INV_I = body_mass(LEG_VERTS, 1.0)

# Friction is mixed as sqrt(fA * fB) in float32 (b2MixFriction): hull 0.1, legs 0.2
# (fixtureDef default), terrain edges 0.1.
HULL_FRICTION = np.sqrt(f32(0.1) * f32(0.1))
LEG_FRICTION = np.sqrt(f32(0.2) * f32(0.1))

# Legs: i = -1 is legs[0] (drawn on the right, obs[6]); i = +1 is legs[1] (obs[7]).
LEG_SIGNS = (-1, +1)
LEG_ANGLE0 = tuple(f32(i * 0.05) for i in LEG_SIGNS)
LEG_X0 = tuple(f32(INITIAL_X - i * LEG_AWAY / SCALE) for i in LEG_SIGNS)
JOINT_ANCHOR_B = tuple(
    np.array([i * LEG_AWAY / SCALE, LEG_DOWN / SCALE], dtype=np.float32) for i in LEG_SIGNS
)
# pybox2d sets referenceAngle = bodyB.angle - bodyA.angle when it is not given.
JOINT_REFERENCE = tuple(f32(a - f32(0.0)) for a in LEG_ANGLE0)
JOINT_LOWER = (f32(0.9 - 0.5), f32(-0.9))
JOINT_UPPER = (f32(0.9), f32(-0.9 + 0.5))
JOINT_MOTOR_SPEED = tuple(f32(0.3 * i) for i in LEG_SIGNS)
JOINT_MAX_TORQUE = f32(LEG_SPRING_TORQUE)
