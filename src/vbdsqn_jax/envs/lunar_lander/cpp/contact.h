// Contact constraints between a lander body and the ground (b2ContactSolver),
// mirroring contact.py: velocity constraints with Box2D's two-point block solver,
// warm starting, and position correction. The ground is body A (static, at the
// origin), so only body B's mass terms remain.
#pragma once

#include "collide.h"

namespace ll {

inline constexpr int SLOTS_PER_BODY = 2;  // a body never touches more than two edges at once

// A contact handed to a solve: manifold, impulses, and whether it takes part.
struct Slot {
  bool active;
  int32_t count;
  int32_t kind;
  float normal[2];
  float point[2];
  float points[2][2];
  float ni[2];
  float ti[2];
};

// b2ContactVelocityConstraint of one slot.
struct ContactConstraint {
  float nx, ny, tx, ty;
  float r1x, r1y, r2x, r2y;
  float nm1, nm2, tm1, tm2;
  float k11, k12, k22;
  float i11, i12, i22;
  int32_t pc;  // points the velocity solver uses (1 where K is ill-conditioned)
  bool active;
};

// InitializeVelocityConstraints for one slot of a body at pose (cx, cy, a).
inline ContactConstraint init_contact(const MassData& mp, const Slot& slot, float cx, float cy, float a) {
  const float mb = mp.m, ib = mp.i;
  const Xf xf = origin(mp, cx, cy, a);
  float normal[2], pts[2][2];
  world_points(slot.kind, slot.normal, slot.point, slot.points, xf, normal, pts);
  ContactConstraint k;
  k.nx = normal[0];
  k.ny = normal[1];
  k.tx = k.ny;  // b2Cross(normal, 1)
  k.ty = -k.nx;
  k.r1x = pts[0][0] - cx;
  k.r1y = pts[0][1] - cy;
  k.r2x = pts[1][0] - cx;
  k.r2y = pts[1][1] - cy;
  const float rn1 = k.r1x * k.ny - k.r1y * k.nx;
  const float rn2 = k.r2x * k.ny - k.r2y * k.nx;
  const float rt1 = k.r1x * k.ty - k.r1y * k.tx;
  const float rt2 = k.r2x * k.ty - k.r2y * k.tx;
  const float kn1 = mb + ib * rn1 * rn1;
  const float kn2 = mb + ib * rn2 * rn2;
  const float kt1 = mb + ib * rt1 * rt1;
  const float kt2 = mb + ib * rt2 * rt2;
  k.nm1 = kn1 > 0.0f ? 1.0f / kn1 : 0.0f;
  k.nm2 = kn2 > 0.0f ? 1.0f / kn2 : 0.0f;
  k.tm1 = kt1 > 0.0f ? 1.0f / kt1 : 0.0f;
  k.tm2 = kt2 > 0.0f ? 1.0f / kt2 : 0.0f;
  k.k11 = kn1;
  k.k22 = kn2;
  k.k12 = mb + ib * rn1 * rn2;
  // Ensure a reasonable condition number, else use one point.
  const bool safe = k.k11 * k.k11 < 1000.0f * (k.k11 * k.k22 - k.k12 * k.k12);
  float det = k.k11 * k.k22 - k.k12 * k.k12;
  det = det != 0.0f ? 1.0f / det : det;
  k.pc = (slot.count == 2 && !safe) ? 1 : slot.count;
  k.i11 = det * k.k22;
  k.i12 = -det * k.k12;
  k.i22 = det * k.k11;
  k.active = slot.active && slot.count > 0;
  return k;
}

// Apply the stored impulses ni, ti of a slot to the body's velocity.
inline void warm_start(const MassData& mp, const ContactConstraint& cs, const float ni[2], const float ti[2], float& vx,
                       float& vy, float& w) {
  if (!cs.active) return;
  const float rs[2][2] = {{cs.r1x, cs.r1y}, {cs.r2x, cs.r2y}};
  for (int j = 0; j < cs.pc; ++j) {
    const float rx = rs[j][0], ry = rs[j][1];
    const float px = ni[j] * cs.nx + ti[j] * cs.tx;
    const float py = ni[j] * cs.ny + ti[j] * cs.ty;
    w = w + mp.i * (rx * py - ry * px);
    vx = vx + mp.m * px;
    vy = vy + mp.m * py;
  }
}

// One Gauss-Seidel pass of b2ContactSolver::SolveVelocityConstraints on a slot.
inline void solve_contact(const MassData& mp, const ContactConstraint& cs, float ni[2], float ti[2], float& vx,
                          float& vy, float& w) {
  if (!cs.active) return;
  const float mb = mp.m, ib = mp.i, friction = mp.friction;
  const float nx = cs.nx, ny = cs.ny, tx = cs.tx, ty = cs.ty;
  const float rs[2][2] = {{cs.r1x, cs.r1y}, {cs.r2x, cs.r2y}};
  const float tm[2] = {cs.tm1, cs.tm2};
  // Tangent constraints first: non-penetration matters more than friction.
  for (int j = 0; j < cs.pc; ++j) {
    const float rx = rs[j][0], ry = rs[j][1];
    const float dvx = vx + (-w * ry);
    const float dvy = vy + w * rx;
    const float vt = dvx * tx + dvy * ty;
    float lam = tm[j] * -vt;
    const float max_f = friction * ni[j];
    const float nw = clamp(ti[j] + lam, -max_f, max_f);
    lam = nw - ti[j];
    ti[j] = nw;
    const float px = lam * tx, py = lam * ty;
    vx = vx + mb * px;
    vy = vy + mb * py;
    w = w + ib * (rx * py - ry * px);
  }

  const float r1x = cs.r1x, r1y = cs.r1y;
  if (cs.pc == 1) {  // one point
    const float dvx = vx + (-w * r1y);
    const float dvy = vy + w * r1x;
    const float vn = dvx * nx + dvy * ny;
    float lam = -cs.nm1 * (vn - 0.0f);
    const float nw = fmax_nan(ni[0] + lam, 0.0f);
    lam = nw - ni[0];
    const float px = lam * nx, py = lam * ny;
    vx = vx + mb * px;
    vy = vy + mb * py;
    w = w + ib * (r1x * py - r1y * px);
    ni[0] = nw;
    return;
  }

  // Two points: Box2D's block solver (total enumeration of the 2D LCP).
  const float r2x = cs.r2x, r2y = cs.r2y;
  const float ax = ni[0], ay = ni[1];
  const float dv1x = vx + (-w * r1y);
  const float dv1y = vy + w * r1x;
  const float dv2x = vx + (-w * r2y);
  const float dv2y = vy + w * r2x;
  const float vn1 = dv1x * nx + dv1y * ny;
  const float vn2 = dv2x * nx + dv2y * ny;
  const float bx = (vn1 - 0.0f) - (cs.k11 * ax + cs.k12 * ay);
  const float by = (vn2 - 0.0f) - (cs.k12 * ax + cs.k22 * ay);
  const float x1x = -(cs.i11 * bx + cs.i12 * by);
  const float x1y = -(cs.i12 * bx + cs.i22 * by);
  const bool case1 = x1x >= 0.0f && x1y >= 0.0f;
  const float x2x = -cs.nm1 * bx;
  const float c2_vn2 = cs.k12 * x2x + by;
  const bool case2 = x2x >= 0.0f && c2_vn2 >= 0.0f;
  const float x3y = -cs.nm2 * by;
  const float c3_vn1 = cs.k12 * x3y + bx;
  const bool case3 = x3y >= 0.0f && c3_vn1 >= 0.0f;
  const bool case4 = bx >= 0.0f && by >= 0.0f;
  if (!(case1 || case2 || case3 || case4)) return;
  const float xx = case1 ? x1x : (case2 ? x2x : 0.0f);
  const float xy = case1 ? x1y : (case2 ? 0.0f : (case3 ? x3y : 0.0f));
  const float dx = xx - ax, dy = xy - ay;
  const float p1x = dx * nx, p1y = dx * ny;
  const float p2x = dy * nx, p2y = dy * ny;
  vx = vx + mb * (p1x + p2x);
  vy = vy + mb * (p1y + p2y);
  w = w + ib * ((r1x * p1y - r1y * p1x) + (r2x * p2y - r2y * p2x));
  ni[0] = xx;
  ni[1] = xy;
}

// b2PositionSolverManifold for one manifold point (qx, qy), A = identity.
inline void position_manifold(int32_t kind, float lnx, float lny, float lpx, float lpy, float qx, float qy, const Xf& xf,
                              float& nx, float& ny, float& ptx, float& pty, float& sep) {
  if (kind == MANIFOLD_FACE_A) {
    float cpx, cpy;
    mul_xf(xf, qx, qy, cpx, cpy);
    sep = ((cpx - lpx) * lnx + (cpy - lpy) * lny - RADIUS) - RADIUS;
    nx = lnx;
    ny = lny;
    ptx = cpx;
    pty = cpy;
  } else {
    const float nbx = xf.c * lnx - xf.s * lny;
    const float nby = xf.s * lnx + xf.c * lny;
    float ppx, ppy;
    mul_xf(xf, lpx, lpy, ppx, ppy);
    sep = ((qx - ppx) * nbx + (qy - ppy) * nby - RADIUS) - RADIUS;
    nx = -nbx;
    ny = -nby;
    ptx = qx;
    pty = qy;
  }
}

// b2ContactSolver::SolvePositionConstraints on one slot (sequential points); min_sep
// keeps the smallest separation seen.
inline void solve_contact_position(const MassData& mp, const Slot& slot, float& cx, float& cy, float& a,
                                   float baumgarte, float& min_sep) {
  if (!(slot.active && slot.count > 0)) return;
  const float mb = mp.m, ib = mp.i;
  for (int j = 0; j < slot.count; ++j) {
    const Xf xf = origin(mp, cx, cy, a);
    float nx, ny, ptx, pty, sep;
    position_manifold(slot.kind, slot.normal[0], slot.normal[1], slot.point[0], slot.point[1], slot.points[j][0],
                      slot.points[j][1], xf, nx, ny, ptx, pty, sep);
    const float rbx = ptx - cx, rby = pty - cy;
    min_sep = fmin_nan(min_sep, sep);
    const float cc = clamp(baumgarte * (sep + LINEAR_SLOP), -MAX_LINEAR_CORRECTION, 0.0f);
    const float rnb = rbx * ny - rby * nx;
    const float k = mb + ib * rnb * rnb;
    const float imp = k > 0.0f ? -cc / k : 0.0f;
    const float qx = imp * nx, qy = imp * ny;
    cx = cx + mb * qx;
    cy = cy + mb * qy;
    a = a + ib * (rbx * qy - rby * qx);
  }
}

}  // namespace ll
