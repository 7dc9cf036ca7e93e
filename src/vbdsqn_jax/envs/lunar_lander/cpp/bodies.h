// The lander's three dynamic bodies (b2Body), mirroring bodies.py: state, mass data,
// transforms, sweeps. Bodies are indexed hull 0, legs[0] 1, legs[1] 2; the ground is
// static at the origin and has no entry.
#pragma once

#include "math2d.h"

namespace ll {

inline constexpr int N_BODIES = 3;
inline constexpr int HULL = 0, LEG0 = 1, LEG1 = 2;

// Dynamic body state: centre of mass c, angle a, velocity v, angular velocity w.
struct Bodies {
  float c[N_BODIES][2];
  float a[N_BODIES];
  float v[N_BODIES][2];
  float w[N_BODIES];
};

// Inverse mass, inverse inertia about the centre, local centre, friction against
// the terrain.
struct MassData {
  float m, i, lcx, lcy, friction;
};

inline MassData mass_of(int b) {
  if (b == HULL) return {HULL_INV_MASS, HULL_INV_I, HULL_LOCAL_CENTER[0], HULL_LOCAL_CENTER[1], HULL_FRICTION};
  return {LEG_INV_MASS, LEG_INV_I, LEG_LOCAL_CENTER[0], LEG_LOCAL_CENTER[1], LEG_FRICTION};
}

inline void local_center(int b, float& x, float& y) {
  const MassData m = mass_of(b);
  x = m.lcx;
  y = m.lcy;
}

// Body origin from the centre of mass (b2Body::SynchronizeTransform).
inline Xf origin(const MassData& mp, float cx, float cy, float a) {
  const float s = std::sin(a);
  const float c = std::cos(a);
  return {s, c, cx - (c * mp.lcx - s * mp.lcy), cy - (s * mp.lcx + c * mp.lcy)};
}

inline Xf origin(int b, float cx, float cy, float a) { return origin(mass_of(b), cx, cy, a); }

// Position update with Box2D's per-step translation and rotation clamps (which also
// scale the velocity).
inline void integrate(float h, float& cx, float& cy, float& a, float& vx, float& vy, float& w) {
  const float tx = h * vx, ty = h * vy;
  const float tt = tx * tx + ty * ty;
  if (tt > MAX_TRANSLATION_SQ) {
    const float ratio = MAX_TRANSLATION / std::sqrt(tt);
    vx = vx * ratio;
    vy = vy * ratio;
  }
  const float rot = h * w;
  if (rot * rot > MAX_ROTATION_SQ) w = w * (MAX_ROTATION / std::fabs(rot));
  cx = cx + h * vx;
  cy = cy + h * vy;
  a = a + h * w;
}

// b2Sweep of one body.
struct Sweep {
  float lc[2];
  float c0[2];
  float a0;
  float c[2];
  float a;
  float alpha0;
};

// b2Sweep::GetTransform.
inline Xf sweep_transform(const Sweep& sw, float beta) {
  const float one_m = 1.0f - beta;
  float px = one_m * sw.c0[0] + beta * sw.c[0];
  float py = one_m * sw.c0[1] + beta * sw.c[1];
  const float ang = one_m * sw.a0 + beta * sw.a;
  const float s = std::sin(ang);
  const float c = std::cos(ang);
  px = px - (c * sw.lc[0] - s * sw.lc[1]);
  py = py - (s * sw.lc[0] + c * sw.lc[1]);
  return {s, c, px, py};
}

// The sweeps of all three bodies during a step's TOI phase.
struct Sweeps {
  float c0[N_BODIES][2];
  float a0[N_BODIES];
  float c[N_BODIES][2];
  float a[N_BODIES];
  float alpha0[N_BODIES];
};

inline Sweep body_sweep(const Sweeps& s, int b) {
  Sweep out;
  local_center(b, out.lc[0], out.lc[1]);
  out.c0[0] = s.c0[b][0];
  out.c0[1] = s.c0[b][1];
  out.a0 = s.a0[b];
  out.c[0] = s.c[b][0];
  out.c[1] = s.c[b][1];
  out.a = s.a[b];
  out.alpha0 = s.alpha0[b];
  return out;
}

}  // namespace ll
