// Box2D 2.3's time of impact for a static terrain edge and a swept lander polygon,
// mirroring toi.py: b2TimeOfImpact and b2SeparationFunction, with the closest
// features that b2Distance (GJK) would name computed directly for this pair. The
// nested loops run as the JAX port's state machine (outer loop, push-back, root
// finder), one micro-step per turn, with the same cap on turns.
#pragma once

#include "collide.h"

namespace ll {

inline constexpr int32_t TOI_UNKNOWN = 0, TOI_FAILED = 1, TOI_OVERLAPPED = 2, TOI_TOUCHING = 3, TOI_SEPARATED = 4;
inline constexpr int SEP_POINTS = 0, SEP_FACE_A = 1, SEP_FACE_B = 2;
inline constexpr int PH_OUTER = 0, PH_PUSH = 1, PH_ROOT = 2, PH_DONE = 3;
inline constexpr int TOI_MAX_STEPS = 256;

// Squared distance from a point to a segment and the clamped parameter (0..1).
inline float point_segment(float px, float py, float ax, float ay, float bx, float by, float& u) {
  const float ex = bx - ax, ey = by - ay;
  const float ee = ex * ex + ey * ey;
  u = ((px - ax) * ex + (py - ay) * ey) / (ee > 0.0f ? ee : 1.0f);
  u = fmin_nan(fmax_nan(u, 0.0f), 1.0f);
  const float qx = ax + u * ex, qy = ay + u * ey;
  return (px - qx) * (px - qx) + (py - qy) * (py - qy);
}

// The pair one time_of_impact works on: the polygon, the edge and the normalized sweep.
struct ToiPair {
  const Shape* shape;
  float ev[2][2];
  Sweep sweep;
};

struct WorldPoly {
  Xf xf;
  float wvx[MAX_SHAPE_VERTS] = {}, wvy[MAX_SHAPE_VERTS] = {};
};

inline WorldPoly world_poly(const ToiPair& p, float t) {
  WorldPoly w;
  w.xf = sweep_transform(p.sweep, t);
  for (int i = 0; i < p.shape->n; ++i) mul_xf(w.xf, p.shape->verts[i][0], p.shape->verts[i][1], w.wvx[i], w.wvy[i]);
  return w;
}

inline int support_a(const ToiPair& p, float dx, float dy) {
  return p.ev[1][0] * dx + p.ev[1][1] * dy > p.ev[0][0] * dx + p.ev[0][1] * dy ? 1 : 0;
}

inline int support_b(const ToiPair& p, float dx, float dy) {
  float d[MAX_SHAPE_VERTS] = {};
  for (int i = 0; i < p.shape->n; ++i) d[i] = p.shape->verts[i][0] * dx + p.shape->verts[i][1] * dy;
  return first_argmax(d, p.shape->n);
}

// The search's loop variables.
struct Search {
  int phase, steps;
  float t1, t2;
  int it, push, root;
  float a1, a2, s1, s2;
  int ia, ib, ftype;
  float axis[2], lp[2];
  int32_t state;
  float t;
};

// b2SeparationFunction::FindMinSeparation at t -> separation, and the deepest points.
inline float find_min(const ToiPair& p, const Search& k, float t, int& ia, int& ib) {
  const WorldPoly w = world_poly(p, t);
  const float s = w.xf.s, c = w.xf.c;
  const float* axis = k.axis;
  if (k.ftype == SEP_POINTS) {
    ia = support_a(p, axis[0], axis[1]);
    const float bax = c * -axis[0] + s * -axis[1], bay = -s * -axis[0] + c * -axis[1];
    ib = support_b(p, bax, bay);
    return (w.wvx[ib] - p.ev[ia][0]) * axis[0] + (w.wvy[ib] - p.ev[ia][1]) * axis[1];
  }
  if (k.ftype == SEP_FACE_A) {
    const float bax = c * -axis[0] + s * -axis[1], bay = -s * -axis[0] + c * -axis[1];
    ib = support_b(p, bax, bay);
    ia = -1;
    return (w.wvx[ib] - k.lp[0]) * axis[0] + (w.wvy[ib] - k.lp[1]) * axis[1];
  }
  const float nbx = c * axis[0] - s * axis[1], nby = s * axis[0] + c * axis[1];
  float pbx, pby;
  mul_xf(w.xf, k.lp[0], k.lp[1], pbx, pby);
  ia = support_a(p, -nbx, -nby);
  ib = -1;
  return (p.ev[ia][0] - pbx) * nbx + (p.ev[ia][1] - pby) * nby;
}

// b2SeparationFunction::Evaluate of the points (ia, ib) at t.
inline float evaluate(const ToiPair& p, const Search& k, int ia, int ib, float t) {
  const WorldPoly w = world_poly(p, t);
  const int ia_c = ia < 0 ? 0 : (ia > 1 ? 1 : ia);
  const int ib_c = ib < 0 ? 0 : (ib > p.shape->n - 1 ? p.shape->n - 1 : ib);
  const float* pa = p.ev[ia_c];
  const float* axis = k.axis;
  if (k.ftype == SEP_POINTS) return (w.wvx[ib_c] - pa[0]) * axis[0] + (w.wvy[ib_c] - pa[1]) * axis[1];
  if (k.ftype == SEP_FACE_A) return (w.wvx[ib_c] - k.lp[0]) * axis[0] + (w.wvy[ib_c] - k.lp[1]) * axis[1];
  const float nbx = w.xf.c * axis[0] - w.xf.s * axis[1], nby = w.xf.s * axis[0] + w.xf.c * axis[1];
  float pbx, pby;
  mul_xf(w.xf, k.lp[0], k.lp[1], pbx, pby);
  return (pa[0] - pbx) * nbx + (pa[1] - pby) * nby;
}

// The distance at t1 and b2SeparationFunction::Initialize from its closest features.
inline float separation_function(const ToiPair& p, float t1, int& ftype, float axis[2], float lp[2]) {
  const Shape& sh = *p.shape;
  const int n = sh.n;
  const WorldPoly w = world_poly(p, t1);
  const float s = w.xf.s, c = w.xf.c;
  const float ax = p.ev[0][0], ay = p.ev[0][1], bx = p.ev[1][0], by = p.ev[1][1];

  // Closest features (the form of b2SimplexCache), replacing GJK for this pair.
  float all_d[3 * MAX_SHAPE_VERTS] = {}, all_u[3 * MAX_SHAPE_VERTS] = {};
  for (int j = 0; j < n; ++j) {
    const int nx = j + 1 < n ? j + 1 : 0;
    all_d[j] = point_segment(w.wvx[j], w.wvy[j], ax, ay, bx, by, all_u[j]);
    all_d[n + j] = point_segment(ax, ay, w.wvx[j], w.wvy[j], w.wvx[nx], w.wvy[nx], all_u[n + j]);
    all_d[2 * n + j] = point_segment(bx, by, w.wvx[j], w.wvy[j], w.wvx[nx], w.wvy[nx], all_u[2 * n + j]);
  }
  float d_min;
  const int kk = first_argmin(all_d, 3 * n, &d_min);
  float dist = std::sqrt(d_min);
  const int j = kk % n, group = kk / n;
  const int nxt_j = j + 1 < n ? j + 1 : 0;
  const float u = all_u[kk];
  const bool interior = u > 0.0f && u < 1.0f;
  const int g0_ia0 = interior ? 0 : (u <= 0.0f ? 0 : 1);
  const int end = group - 1;
  const int jb = u >= 1.0f ? nxt_j : j;
  const int count = interior ? 2 : 1;
  const int ia0 = group == 0 ? g0_ia0 : end;
  const int ia1 = group == 0 ? (interior ? 1 : g0_ia0) : end;
  const int ib0 = group == 0 ? j : (interior ? j : jb);
  const int ib1 = group == 0 ? j : (interior ? nxt_j : jb);

  // Overlap (GJK's distance 0): no separating axis among the polygon normals and the
  // segment normal.
  bool sep_poly = false, all_pos = true, all_neg = true;
  for (int i = 0; i < n; ++i) {
    const float wnx = c * sh.normals[i][0] - s * sh.normals[i][1];
    const float wny = s * sh.normals[i][0] + c * sh.normals[i][1];
    const float da = wnx * (ax - w.wvx[i]) + wny * (ay - w.wvy[i]);
    const float db = wnx * (bx - w.wvx[i]) + wny * (by - w.wvy[i]);
    sep_poly = sep_poly || (da > 0.0f && db > 0.0f);
    const float side = (bx - ax) * (w.wvy[i] - ay) - (by - ay) * (w.wvx[i] - ax);
    all_pos = all_pos && side > 0.0f;
    all_neg = all_neg && side < 0.0f;
  }
  if (!(sep_poly || all_pos || all_neg)) dist = 0.0f;

  const float* a0 = p.ev[ia0];
  const float wb0x = w.wvx[ib0], wb0y = w.wvy[ib0];
  const bool face_b = count == 2 && ia0 == ia1;
  ftype = count == 1 ? SEP_POINTS : (face_b ? SEP_FACE_B : SEP_FACE_A);
  if (ftype == SEP_POINTS) {
    normalize(wb0x - a0[0], wb0y - a0[1], axis[0], axis[1]);
    // lp is face A's (unused for points), as in the port.
  }
  // e_faceB: two points on B, one on A.
  const float* b1 = sh.verts[ib0];
  const float* b2 = sh.verts[ib1];
  float fbx, fby;
  normalize(b2[1] - b1[1], -(b2[0] - b1[0]), fbx, fby);
  // e_faceA: two points on A.
  const float* a2 = p.ev[ia1];
  float fax, fay;
  normalize(a2[1] - a0[1], -(a2[0] - a0[0]), fax, fay);
  const float fa_lp0 = 0.5f * (a0[0] + a2[0]), fa_lp1 = 0.5f * (a0[1] + a2[1]);
  if (ftype == SEP_FACE_B) {
    const float nbx = c * fbx - s * fby, nby = s * fbx + c * fby;
    lp[0] = 0.5f * (b1[0] + b2[0]);
    lp[1] = 0.5f * (b1[1] + b2[1]);
    float pbx, pby;
    mul_xf(w.xf, lp[0], lp[1], pbx, pby);
    const float fb_s = (a0[0] - pbx) * nbx + (a0[1] - pby) * nby;
    const float sign = fb_s < 0.0f ? -1.0f : 1.0f;
    axis[0] = sign * fbx;
    axis[1] = sign * fby;
  } else {
    lp[0] = fa_lp0;
    lp[1] = fa_lp1;
    if (ftype == SEP_FACE_A) {
      const float fa_s = (wb0x - fa_lp0) * fax + (wb0y - fa_lp1) * fay;
      const float sign = fa_s < 0.0f ? -1.0f : 1.0f;
      axis[0] = sign * fax;
      axis[1] = sign * fay;
    }
  }
  return dist;
}

// The search ends with `state` at time t.
inline void finish(Search& k, int32_t state, float t) {
  k.phase = PH_DONE;
  k.state = state;
  k.t = t;
}

// ++iter at the end of an outer iteration; on k_maxIterations the root finder got
// stuck: failed at t_fail.
inline void end_iteration(Search& k, float t_fail) {
  k.it = k.it + 1;
  if (k.it == TOI_MAX_ITERATIONS) {
    finish(k, TOI_FAILED, t_fail);
  } else {
    k.phase = PH_OUTER;
  }
}

inline void outer_turn(const ToiPair& p, Search& k) {
  const float target = TOI_TARGET, tol = TOI_TOLERANCE;
  const float dist = separation_function(p, k.t1, k.ftype, k.axis, k.lp);
  k.t2 = 1.0f;
  k.push = 0;
  if (dist <= 0.0f) {
    finish(k, TOI_OVERLAPPED, 0.0f);
  } else if (dist < target + tol) {
    finish(k, TOI_TOUCHING, k.t1);
  } else {
    k.phase = PH_PUSH;
  }
}

inline void push_turn(const ToiPair& p, Search& k) {
  const float target = TOI_TARGET, tol = TOI_TOLERANCE;
  int ia, ib;
  const float s2 = find_min(p, k, k.t2, ia, ib);
  const float s1 = evaluate(p, k, ia, ib, k.t1);
  k.s2 = s2;
  k.s1 = s1;
  k.ia = ia;
  k.ib = ib;
  k.a1 = k.t1;
  k.a2 = k.t2;
  k.root = 0;
  if (s2 > target + tol) {  // separated
    finish(k, TOI_SEPARATED, 1.0f);
  } else if (s2 > target - tol) {  // advance the sweep
    k.t1 = k.t2;
    end_iteration(k, k.t2);
  } else if (s1 < target - tol) {  // failed
    finish(k, TOI_FAILED, k.t1);
  } else if (s1 <= target + tol) {  // touching at t1
    finish(k, TOI_TOUCHING, k.t1);
  } else {
    k.phase = PH_ROOT;
  }
}

inline void root_turn(const ToiPair& p, Search& k) {
  const float target = TOI_TARGET, tol = TOI_TOLERANCE;
  const bool secant = (k.root & 1) == 1;
  const float den = k.s2 - k.s1;
  const float t = secant ? k.a1 + (target - k.s1) * (k.a2 - k.a1) / (den == 0.0f ? 1.0f : den) : 0.5f * (k.a1 + k.a2);
  k.root = k.root + 1;
  const float s = evaluate(p, k, k.ia, k.ib, t);
  const bool hit = std::fabs(s - target) < tol;
  if (!hit) {
    if (s > target) {
      k.a1 = t;
      k.s1 = s;
    } else {
      k.a2 = t;
      k.s2 = s;
    }
  } else {
    k.t2 = t;
  }
  const bool exhausted = !hit && k.root == TOI_MAX_ROOT_ITERATIONS;
  if (!(hit || exhausted)) return;  // stay in the root finder
  k.push = k.push + 1;
  if (k.push == MAX_POLYGON_VERTICES) {
    end_iteration(k, k.t1);
  } else {
    k.phase = PH_PUSH;
  }
}

// b2TimeOfImpact (edge A fixed at identity, polygon B swept), tMax = 1. Returns the
// TOI_* state and writes the time.
inline int32_t time_of_impact(const Shape& shape, const float edge[4], Sweep sw, float& t_out) {
  // b2Sweep::Normalize on the copy.
  const float two_pi = 2.0f * B2_PI;
  const float d = two_pi * std::floor(sw.a0 / two_pi);
  sw.a0 = sw.a0 - d;
  sw.a = sw.a - d;
  ToiPair p{&shape, {{edge[0], edge[1]}, {edge[2], edge[3]}}, sw};
  Search k{};
  k.phase = PH_OUTER;
  k.t1 = 0.0f;
  k.t2 = 1.0f;
  k.state = TOI_UNKNOWN;
  k.t = 1.0f;
  while (k.phase != PH_DONE && k.steps < TOI_MAX_STEPS) {
    switch (k.phase) {
      case PH_OUTER: outer_turn(p, k); break;
      case PH_PUSH: push_turn(p, k); break;
      default: root_turn(p, k); break;
    }
    k.steps += 1;
  }
  t_out = k.t;
  return k.phase == PH_DONE ? k.state : TOI_FAILED;
}

}  // namespace ll
