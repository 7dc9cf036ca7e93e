// The contact table of one world, mirroring pairs.py: Box2D's contact manager and
// broad-phase for the lander's (body, terrain edge) pairs, and the listener events.
// Every (body, edge) pair has an entry; `key` orders contacts as Box2D's lists do
// (newest first), and solvers work on each body's two newest contacts ("slots").
#pragma once

#include <climits>

#include "contact.h"

namespace ll {

inline constexpr int NE = N_EDGES;
inline constexpr int NB = N_BODIES;
inline constexpr int32_t KEY_STRIDE = 40;  // > 3 * NE

struct Pairs {
  bool exists[NB][NE];
  int32_t key[NB][NE];
  bool touching[NB][NE];
  int32_t count[NB][NE];
  int32_t kind[NB][NE];
  float normal[NB][NE][2];
  float point[NB][NE][2];
  float points[NB][NE][2][2];
  int32_t ids[NB][NE][2];
  float ni[NB][NE][2];
  float ti[NB][NE][2];
};

// Each body's two newest pairs among a mask: indices into the table and whether used.
struct Top2 {
  int idx[NB][2];
  bool ok[NB][2];
};

// The fresh entry of a pair (empty_pairs()).
inline void reset_pair(Pairs& p, int b, int e) {
  p.exists[b][e] = false;
  p.key[b][e] = 0;
  p.touching[b][e] = false;
  p.count[b][e] = 0;
  p.kind[b][e] = 0;
  for (int i = 0; i < 2; ++i) {
    p.normal[b][e][i] = 0.0f;
    p.point[b][e][i] = 0.0f;
    p.points[b][e][i][0] = 0.0f;
    p.points[b][e][i][1] = 0.0f;
    p.ids[b][e][i] = -1;
    p.ni[b][e][i] = 0.0f;
    p.ti[b][e][i] = 0.0f;
  }
}

inline void empty_pairs(Pairs& p) {
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e) reset_pair(p, b, e);
}

// b2EdgeShape::ComputeAABB (skin) grown by the proxy's extension: [NE][4].
inline void edge_fat_aabbs(const float edges[NE][4], float out[NE][4]) {
  for (int e = 0; e < NE; ++e) {
    for (int i = 0; i < 2; ++i) {
      const float lo = fmin_nan(edges[e][i], edges[e][2 + i]) - RADIUS;
      const float hi = fmax_nan(edges[e][i], edges[e][2 + i]) + RADIUS;
      out[e][i] = lo - AABB_EXTENSION;
      out[e][2 + i] = hi + AABB_EXTENSION;
    }
  }
}

// b2PolygonShape::ComputeAABB: (lower x, lower y, upper x, upper y).
inline void body_aabb(int b, const Xf& xf, float out[4]) {
  const Shape& sh = body_shape(b);
  float lx, ly, hx, hy;
  mul_xf(xf, sh.verts[0][0], sh.verts[0][1], lx, ly);
  hx = lx;
  hy = ly;
  for (int i = 1; i < sh.n; ++i) {
    float x, y;
    mul_xf(xf, sh.verts[i][0], sh.verts[i][1], x, y);
    lx = fmin_nan(lx, x);
    ly = fmin_nan(ly, y);
    hx = fmax_nan(hx, x);
    hy = fmax_nan(hy, y);
  }
  out[0] = lx - RADIUS;
  out[1] = ly - RADIUS;
  out[2] = hx + RADIUS;
  out[3] = hy + RADIUS;
}

inline void initial_fat(int b, const Xf& xf, float out[4]) {
  body_aabb(b, xf, out);
  out[0] = out[0] + -AABB_EXTENSION;
  out[1] = out[1] + -AABB_EXTENSION;
  out[2] = out[2] + AABB_EXTENSION;
  out[3] = out[3] + AABB_EXTENSION;
}

// b2TestOverlap of two fat AABBs.
inline bool fat_overlap(const float fat_b[4], const float fat_e[4]) {
  const float d1x = fat_e[0] - fat_b[2], d1y = fat_e[1] - fat_b[3];
  const float d2x = fat_b[0] - fat_e[2], d2y = fat_b[1] - fat_e[3];
  return !(d1x > 0.0f || d1y > 0.0f || d2x > 0.0f || d2y > 0.0f);
}

// b2Body::SynchronizeFixtures: the proxy's fat AABB after a move from (c0, a0) to
// (c1, a1), in place. Returns whether the proxy moved.
inline bool synchronize(int b, float fat[4], const float c0[2], float a0, const float c1[2], float a1) {
  const Xf x0 = origin(b, c0[0], c0[1], a0);
  const Xf x1 = origin(b, c1[0], c1[1], a1);
  float a[4], bb[4];
  body_aabb(b, x0, a);
  body_aabb(b, x1, bb);
  const float aabb[4] = {fmin_nan(a[0], bb[0]), fmin_nan(a[1], bb[1]), fmax_nan(a[2], bb[2]), fmax_nan(a[3], bb[3])};
  const bool contained = fat[0] <= aabb[0] && fat[1] <= aabb[1] && aabb[2] <= fat[2] && aabb[3] <= fat[3];
  if (contained) return false;
  const float dx = AABB_MULTIPLIER * (x1.px - x0.px);
  const float dy = AABB_MULTIPLIER * (x1.py - x0.py);
  const float lo0 = aabb[0] - AABB_EXTENSION, lo1 = aabb[1] - AABB_EXTENSION;
  const float hi0 = aabb[2] + AABB_EXTENSION, hi1 = aabb[3] + AABB_EXTENSION;
  fat[0] = dx < 0.0f ? lo0 + dx : lo0;
  fat[1] = dy < 0.0f ? lo1 + dy : lo1;
  fat[2] = dx < 0.0f ? hi0 : hi0 + dx;
  fat[3] = dy < 0.0f ? hi1 : hi1 + dy;
  return true;
}

// b2Contact::Update's impulse matching: new point j takes the impulse of the first
// old point with an equal id, else 0.
inline void match_impulses(const int32_t old_ids[2], int32_t old_count, const float old_imp[2],
                           const int32_t new_ids[2], float out[2]) {
  for (int j = 0; j < 2; ++j) {
    out[j] = 0.0f;
    for (int i = 0; i < 2; ++i) {
      if (i < old_count && new_ids[j] == old_ids[i]) {
        out[j] = old_imp[i];
        break;
      }
    }
  }
}

// b2Contact::Update of pair (b, e) with its new manifold m; sets the listener events.
inline void update_pair(Pairs& p, int b, int e, const Manifold& m, bool& begin, bool& end) {
  float ni[2], ti[2];
  match_impulses(p.ids[b][e], p.count[b][e], p.ni[b][e], m.ids, ni);
  match_impulses(p.ids[b][e], p.count[b][e], p.ti[b][e], m.ids, ti);
  const bool touching = m.count > 0;
  begin = touching && !p.touching[b][e];
  end = !touching && p.touching[b][e];
  p.touching[b][e] = touching;
  p.count[b][e] = m.count;
  p.kind[b][e] = m.kind;
  for (int i = 0; i < 2; ++i) {
    p.normal[b][e][i] = m.normal[i];
    p.point[b][e][i] = m.point[i];
    p.points[b][e][i][0] = m.points[i][0];
    p.points[b][e][i][1] = m.points[i][1];
    p.ids[b][e][i] = m.ids[i];
    p.ni[b][e][i] = ni[i];
    p.ti[b][e][i] = ti[i];
  }
}

// Listener events of one pass over the contact list.
struct Events {
  bool begin[NB][NE];
  bool end[NB][NE];
};

inline void clear_events(Events& ev) {
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e) ev.begin[b][e] = ev.end[b][e] = false;
}

// ContactDetector: a hull begin -> game over; a leg's flag follows its last event.
// Events of one pass are delivered in list order (decreasing key), so the last one
// for a leg is the one with the smallest key.
inline void apply_events(bool leg_contact[2], bool& game_over, const int32_t key[NB][NE], const Events& ev) {
  for (int e = 0; e < NE; ++e) game_over = game_over || ev.begin[HULL][e];
  for (int i = 0; i < 2; ++i) {
    const int b = i + 1;
    int32_t best = INT_MAX;
    int last = -1;
    for (int e = 0; e < NE; ++e) {
      if (!(ev.begin[b][e] || ev.end[b][e])) continue;
      if (last < 0 || key[b][e] < best) {
        best = key[b][e];
        last = e;
      }
    }
    if (last >= 0) leg_contact[i] = ev.begin[b][last];
  }
}

// Per body, the two pairs with the largest key among `mask`.
inline Top2 top2(const bool mask[NB][NE], const int32_t key[NB][NE]) {
  Top2 t;
  for (int b = 0; b < NB; ++b) {
    int32_t k[NE];
    for (int e = 0; e < NE; ++e) k[e] = mask[b][e] ? key[b][e] : -1;
    int i0 = 0;
    for (int e = 1; e < NE; ++e)
      if (k[e] > k[i0]) i0 = e;
    t.idx[b][0] = i0;
    t.ok[b][0] = k[i0] >= 0;
    k[i0] = -1;
    int i1 = 0;
    for (int e = 1; e < NE; ++e)
      if (k[e] > k[i1]) i1 = e;
    t.idx[b][1] = i1;
    t.ok[b][1] = k[i1] >= 0;
  }
  return t;
}

// The contact slot of pair (b, e).
inline Slot slot_of(const Pairs& p, int b, int e, bool active) {
  Slot s;
  s.active = active;
  s.count = p.count[b][e];
  s.kind = p.kind[b][e];
  for (int i = 0; i < 2; ++i) {
    s.normal[i] = p.normal[b][e][i];
    s.point[i] = p.point[b][e][i];
    s.points[i][0] = p.points[b][e][i][0];
    s.points[i][1] = p.points[b][e][i][1];
    s.ni[i] = p.ni[b][e][i];
    s.ti[i] = p.ti[b][e][i];
  }
  return s;
}

// b2ContactManager::FindNewContacts for the proxies that moved.
inline void find_new_contacts(Pairs& p, int32_t& counter, const float fat[NB][4], const float edge_fat[NE][4],
                              const bool moved[NB]) {
  counter = counter + 1;
  for (int b = 0; b < NB; ++b) {
    if (!moved[b]) continue;
    for (int e = 0; e < NE; ++e) {
      if (p.exists[b][e] || !fat_overlap(fat[b], edge_fat[e])) continue;
      reset_pair(p, b, e);
      p.exists[b][e] = true;
      p.key[b][e] = counter * KEY_STRIDE + e * 3 + b;
    }
  }
}

// Whether the body's swept AABB (start and end of the sweep, with skins, grown by
// `margin` for rotation between the two) meets each edge's AABB.
inline void swept_reach(int b, const Sweeps& sw, const float edges[NE][4], float margin, bool out[NE]) {
  const Xf x0 = origin(b, sw.c0[b][0], sw.c0[b][1], sw.a0[b]);
  const Xf x1 = origin(b, sw.c[b][0], sw.c[b][1], sw.a[b]);
  float a[4], bb[4];
  body_aabb(b, x0, a);
  body_aabb(b, x1, bb);
  const float lo0 = fmin_nan(a[0], bb[0]) - margin, lo1 = fmin_nan(a[1], bb[1]) - margin;
  const float hi0 = fmax_nan(a[2], bb[2]) + margin, hi1 = fmax_nan(a[3], bb[3]) + margin;
  for (int e = 0; e < NE; ++e) {
    const float elo0 = fmin_nan(edges[e][0], edges[e][2]) - RADIUS;
    const float elo1 = fmin_nan(edges[e][1], edges[e][3]) - RADIUS;
    const float ehi0 = fmax_nan(edges[e][0], edges[e][2]) + RADIUS;
    const float ehi1 = fmax_nan(edges[e][1], edges[e][3]) + RADIUS;
    out[e] = elo0 <= hi0 && elo1 <= hi1 && lo0 <= ehi0 && lo1 <= ehi1;
  }
}

}  // namespace ll
