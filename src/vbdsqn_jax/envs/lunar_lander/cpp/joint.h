// The two revolute joints hull -> leg (b2RevoluteJoint with motor and angle limits),
// mirroring joint.py. Joint j links the hull (body A) to leg body j + 1 (body B).
#pragma once

#include "bodies.h"

namespace ll {

inline constexpr int32_t LIMIT_INACTIVE = 0, LIMIT_LOWER = 1, LIMIT_UPPER = 2, LIMIT_EQUAL = 3;

// Revolute joint state kept between steps (warm starting and limit state).
struct Joints {
  float impulse[2][3];  // point x, point y, limit
  float motor[2];
  int32_t limit[2];
};

// A joint's velocity-constraint data for one step: anchors relative to the centres,
// the symmetric 3x3 mass matrix K, the motor mass and the step's limit state.
struct JointConstraint {
  float rax, ray, rbx, rby;
  float motor_mass;
  int32_t limit;
  float exx, eyx, ezx, eyy, ezy, ezz;
};

// A body's velocity (vx, vy, w).
struct Vel {
  float x, y, w;
};

// A body's position (cx, cy, a).
struct Pos {
  float x, y, a;
};

// World-frame anchor offsets at body angles aa (hull), ab (leg).
inline void anchors(int j, float aa, float ab, float& rax, float& ray, float& rbx, float& rby) {
  float lcbx, lcby;
  local_center(j + 1, lcbx, lcby);
  const float sa = std::sin(aa), ca = std::cos(aa);
  const float sb = std::sin(ab), cb = std::cos(ab);
  const float la0 = 0.0f - HULL_LOCAL_CENTER[0], la1 = 0.0f - HULL_LOCAL_CENTER[1];
  const float lb0 = JOINT_ANCHOR_B[j][0] - lcbx, lb1 = JOINT_ANCHOR_B[j][1] - lcby;
  rax = ca * la0 - sa * la1;
  ray = sa * la0 + ca * la1;
  rbx = cb * lb0 - sb * lb1;
  rby = sb * lb0 + cb * lb1;
}

// b2RevoluteJoint::InitVelocityConstraints: constants, limit state, and the impulses
// scaled for warm starting (in place).
inline JointConstraint init_joint(int j, float impulse[3], float& motor, int32_t limit, float aa, float ab,
                                  float dt_ratio) {
  const MassData A = mass_of(HULL), B = mass_of(j + 1);
  const float ma = A.m, ia = A.i, mb = B.m, ib = B.i;
  JointConstraint k;
  anchors(j, aa, ab, k.rax, k.ray, k.rbx, k.rby);
  k.motor_mass = 1.0f / (ia + ib);
  const float angle = ab - aa - JOINT_REFERENCE[j];
  const bool at_lower = angle <= JOINT_LOWER[j];
  const bool at_upper = !at_lower && angle >= JOINT_UPPER[j];
  k.limit = at_lower ? LIMIT_LOWER : (at_upper ? LIMIT_UPPER : LIMIT_INACTIVE);
  const bool keep_z = (at_lower && limit == LIMIT_LOWER) || (at_upper && limit == LIMIT_UPPER);
  if (!keep_z) impulse[2] = 0.0f;
  for (int i = 0; i < 3; ++i) impulse[i] = impulse[i] * dt_ratio;
  motor = motor * dt_ratio;
  const float rax = k.rax, ray = k.ray, rbx = k.rbx, rby = k.rby;
  k.exx = ma + mb + ray * ray * ia + rby * rby * ib;
  k.eyx = -ray * rax * ia - rby * rbx * ib;
  k.ezx = -ray * ia - rby * ib;
  k.eyy = ma + mb + rax * rax * ia + rbx * rbx * ib;
  k.ezy = rax * ia + rbx * ib;
  k.ezz = ia + ib;
  return k;
}

// The point impulse (px, py) at the anchors plus angular impulses `spins` (added in
// order to both lever terms): the hull gets -P, the leg +P.
inline void apply_impulse(int j, const JointConstraint& k, Vel& va, Vel& vb, float px, float py, const float* spins,
                          int n_spins) {
  const MassData A = mass_of(HULL), B = mass_of(j + 1);
  float lever_a = k.rax * py - k.ray * px;
  float lever_b = k.rbx * py - k.rby * px;
  for (int i = 0; i < n_spins; ++i) {
    lever_a = lever_a + spins[i];
    lever_b = lever_b + spins[i];
  }
  va = {va.x - A.m * px, va.y - A.m * py, va.w - A.i * lever_a};
  vb = {vb.x + B.m * px, vb.y + B.m * py, vb.w + B.i * lever_b};
}

// The warm-start half of InitVelocityConstraints: apply the stored impulses.
inline void warm_joint(int j, const JointConstraint& k, const float impulse[3], float motor, Vel& va, Vel& vb) {
  const float spins[2] = {motor, impulse[2]};
  apply_impulse(j, k, va, vb, impulse[0], impulse[1], spins, 2);
}

// b2Mat33::Solve33 of the symmetric K: K^-1 b (0 where K is singular).
inline void solve33(const JointConstraint& k, float bx, float by, float bz, float& x, float& y, float& z) {
  const float ex[3] = {k.exx, k.eyx, k.ezx};
  const float ey[3] = {k.eyx, k.eyy, k.ezy};
  const float ez[3] = {k.ezx, k.ezy, k.ezz};
  const float bb[3] = {bx, by, bz};
  auto cross = [](const float* a, const float* b, float* o) {
    o[0] = a[1] * b[2] - a[2] * b[1];
    o[1] = a[2] * b[0] - a[0] * b[2];
    o[2] = a[0] * b[1] - a[1] * b[0];
  };
  auto dot = [](const float* a, const float* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; };
  float t[3];
  cross(ey, ez, t);
  float det = dot(ex, t);
  det = det != 0.0f ? 1.0f / det : det;
  x = det * dot(bb, t);
  cross(bb, ez, t);
  y = det * dot(ex, t);
  cross(ey, bb, t);
  z = det * dot(ex, t);
}

// b2Mat22::Solve (0 where the matrix is singular).
inline void solve22(float a11, float a12, float a21, float a22, float bx, float by, float& x, float& y) {
  float det = a11 * a22 - a12 * a21;
  det = det != 0.0f ? 1.0f / det : det;
  x = det * (a22 * bx - a12 * by);
  y = det * (a11 * by - a21 * bx);
}

// b2RevoluteJoint::SolveVelocityConstraints: motor, then limit or point.
inline void solve_joint(int j, const JointConstraint& k, float impulse[3], float& motor, Vel& va, Vel& vb, float dt) {
  const float ia = mass_of(HULL).i, ib = mass_of(j + 1).i;
  // Motor (enabled; limits never equal; rotation never fixed).
  {
    const float cdot = vb.w - va.w - JOINT_MOTOR_SPEED[j];
    float imp = -k.motor_mass * cdot;
    const float old = motor;
    const float max_imp = dt * JOINT_MAX_TORQUE;
    motor = clamp(motor + imp, -max_imp, max_imp);
    imp = motor - old;
    va.w = va.w - ia * imp;
    vb.w = vb.w + ib * imp;
  }
  const float c1x = vb.x + (-vb.w * k.rby) - va.x - (-va.w * k.ray);
  const float c1y = vb.y + vb.w * k.rbx - va.y - va.w * k.rax;
  const float c2 = vb.w - va.w;
  if (k.limit != LIMIT_INACTIVE) {
    // Limit active: 3x3 solve with a one-sided angular impulse.
    float ix, iy, iz;
    solve33(k, c1x, c1y, c2, ix, iy, iz);
    ix = -ix;
    iy = -iy;
    iz = -iz;
    const float new_z = impulse[2] + iz;
    const bool flip = (k.limit == LIMIT_LOWER && new_z < 0.0f) || (k.limit == LIMIT_UPPER && new_z > 0.0f);
    if (flip) {
      const float rhs_x = -c1x + impulse[2] * k.ezx;
      const float rhs_y = -c1y + impulse[2] * k.ezy;
      float redx, redy;
      solve22(k.exx, k.eyx, k.eyx, k.eyy, rhs_x, rhs_y, redx, redy);
      const float spin = -impulse[2];
      impulse[0] = impulse[0] + redx;
      impulse[1] = impulse[1] + redy;
      impulse[2] = 0.0f;
      apply_impulse(j, k, va, vb, redx, redy, &spin, 1);
    } else {
      impulse[0] = impulse[0] + ix;
      impulse[1] = impulse[1] + iy;
      impulse[2] = impulse[2] + iz;
      apply_impulse(j, k, va, vb, ix, iy, &iz, 1);
    }
  } else {
    // Limit inactive: point-to-point only.
    float px, py;
    solve22(k.exx, k.eyx, k.eyx, k.eyy, -c1x, -c1y, px, py);
    impulse[0] = impulse[0] + px;
    impulse[1] = impulse[1] + py;
    impulse[2] = impulse[2] + 0.0f;
    apply_impulse(j, k, va, vb, px, py, nullptr, 0);
  }
}

// b2RevoluteJoint::SolvePositionConstraints. Returns true when the joint was within
// slop before the correction.
inline bool joint_position(int j, int32_t limit, Pos& pa, Pos& pb) {
  const MassData A = mass_of(HULL), B = mass_of(j + 1);
  const float ma = A.m, ia = A.i, mb = B.m, ib = B.i;
  const float motor_mass = 1.0f / (ia + ib);
  const float angle = pb.a - pa.a - JOINT_REFERENCE[j];
  const float c_low = angle - JOINT_LOWER[j];
  const float c_up = angle - JOINT_UPPER[j];
  float ang_err = 0.0f;
  if (limit == LIMIT_LOWER || limit == LIMIT_UPPER) {
    float limit_imp;
    if (limit == LIMIT_LOWER) {
      limit_imp = -motor_mass * clamp(c_low + ANGULAR_SLOP, -MAX_ANGULAR_CORRECTION, 0.0f);
      ang_err = -c_low;
    } else {
      limit_imp = -motor_mass * clamp(c_up - ANGULAR_SLOP, 0.0f, MAX_ANGULAR_CORRECTION);
      ang_err = c_up;
    }
    pa.a = pa.a - ia * limit_imp;
    pb.a = pb.a + ib * limit_imp;
  } else if (limit != LIMIT_INACTIVE) {  // LIMIT_EQUAL never occurs (limits differ)
    const float limit_imp = 0.0f;
    pa.a = pa.a - ia * limit_imp;
    pb.a = pb.a + ib * limit_imp;
  }
  float rax, ray, rbx, rby;
  anchors(j, pa.a, pb.a, rax, ray, rbx, rby);
  const float cx = pb.x + rbx - pa.x - rax;
  const float cy = pb.y + rby - pa.y - ray;
  const float pos_err = std::sqrt(cx * cx + cy * cy);
  const float kxx = ma + mb + ia * ray * ray + ib * rby * rby;
  const float kxy = -ia * rax * ray - ib * rbx * rby;
  const float kyy = ma + mb + ia * rax * rax + ib * rbx * rbx;
  float sx, sy;
  solve22(kxx, kxy, kxy, kyy, cx, cy, sx, sy);
  const float ix = -sx, iy = -sy;
  pa.x = pa.x - ma * ix;
  pa.y = pa.y - ma * iy;
  pa.a = pa.a - ia * (rax * iy - ray * ix);
  pb.x = pb.x + mb * ix;
  pb.y = pb.y + mb * iy;
  pb.a = pb.a + ib * (rbx * iy - rby * ix);
  return pos_err <= LINEAR_SLOP && ang_err <= ANGULAR_SLOP;
}

}  // namespace ll
