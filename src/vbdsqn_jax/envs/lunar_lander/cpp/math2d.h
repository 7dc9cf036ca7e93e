// Small 2-D helpers (Box2D's b2Math), mirroring math2d.py. Operation order follows
// Box2D where float32 rounding depends on it.
#pragma once

#include <cmath>
#include <cstdint>

#include "constants.h"

namespace ll {

// A body transform: rotation (sin, cos) and origin.
struct Xf {
  float s, c, px, py;
};

// b2Mul(transform, v).
inline void mul_xf(const Xf& t, float vx, float vy, float& ox, float& oy) {
  ox = (t.c * vx - t.s * vy) + t.px;
  oy = (t.s * vx + t.c * vy) + t.py;
}

// b2MulT(transform, v).
inline void mul_t_xf(const Xf& t, float vx, float vy, float& ox, float& oy) {
  const float dx = vx - t.px;
  const float dy = vy - t.py;
  ox = t.c * dx + t.s * dy;
  oy = -t.s * dx + t.c * dy;
}

// b2Vec2::Normalize: unchanged when shorter than FLT_EPSILON.
inline void normalize(float x, float y, float& ox, float& oy) {
  const float length = std::sqrt(x * x + y * y);
  if (length < EPSILON) {
    ox = x;
    oy = y;
    return;
  }
  const float inv = 1.0f / length;
  ox = x * inv;
  oy = y * inv;
}

// jnp.minimum / jnp.maximum: NaN propagates, as in the JAX port.
inline float fmin_nan(float a, float b) { return (a != a || b != b) ? NAN : (a < b ? a : b); }
inline float fmax_nan(float a, float b) { return (a != a || b != b) ? NAN : (a > b ? a : b); }

// b2Clamp.
inline float clamp(float x, float lo, float hi) { return fmax_nan(lo, fmin_nan(x, hi)); }

// (index, value) of the first minimum of v[0..n) (a strict '<' scan).
inline int first_argmin(const float* v, int n, float* value = nullptr) {
  int best_i = 0;
  float best = v[0];
  for (int k = 1; k < n; ++k) {
    if (v[k] < best) {
      best = v[k];
      best_i = k;
    }
  }
  if (value) *value = best;
  return best_i;
}

// (index, value) of the first maximum of v[0..n) (a strict '>' scan).
inline int first_argmax(const float* v, int n, float* value = nullptr) {
  int best_i = 0;
  float best = v[0];
  for (int k = 1; k < n; ++k) {
    if (v[k] > best) {
      best = v[k];
      best_i = k;
    }
  }
  if (value) *value = best;
  return best_i;
}

}  // namespace ll
