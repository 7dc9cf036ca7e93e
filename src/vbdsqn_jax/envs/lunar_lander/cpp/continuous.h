// Continuous collision of one world step, mirroring continuous.py: b2World::SolveTOI's
// event loop. After the island solve every body has swept from its old pose to its
// new one; the loop finds the earliest time of impact among the contacts a body can
// reach, moves that body back to it, solves a sub-step island of the body and its
// contacts, and repeats until no contact has an impact before the end of the step.
#pragma once

#include "island.h"
#include "pairs.h"
#include "toi.h"

namespace ll {

inline constexpr int MAX_TOI_EVENTS = 16;  // per step; Box2D allows 9 per contact, real steps need 0-3

// The carry of one world's TOI loop (see continuous.py's ToiLoop).
struct ToiLoop {
  Pairs pairs;
  float fat[NB][4];
  int32_t counter;
  float v[NB][2];
  float w[NB];
  Sweeps sweep;
  bool leg_contact[2];
  bool game_over;
  bool enabled[NB][NE];
  bool valid[NB][NE];
  float toi[NB][NE];
  int32_t count[NB][NE];
  bool done;
  int32_t events;
};

// Whether some existing pair is within reach of its body's sweep.
inline bool any_toi_candidate(const Pairs& pairs, const Sweeps& sweep, const float edges[NE][4]) {
  for (int b = 0; b < NB; ++b) {
    bool reach[NE];
    swept_reach(b, sweep, edges, 0.05f, reach);
    for (int e = 0; e < NE; ++e)
      if (pairs.exists[b][e] && reach[e]) return true;
  }
  return false;
}

// One turn of b2World::SolveTOI's loop: find the earliest TOI and resolve it.
inline void toi_event(ToiLoop& st, const float edges[NE][4], const float edge_fat[NE][4], int velocity_iterations) {
  Pairs& pairs = st.pairs;
  Sweeps& sweep = st.sweep;
  // Candidates: each body's two newest existing pairs within reach of its sweep (the
  // TOI target lies inside both skins, so the swept AABB must meet the edge's).
  bool mask[NB][NE], eligible[NB][NE];
  for (int b = 0; b < NB; ++b) {
    bool reach[NE];
    swept_reach(b, sweep, edges, 0.05f, reach);
    for (int e = 0; e < NE; ++e) {
      mask[b][e] = pairs.exists[b][e] && reach[e];
      eligible[b][e] = pairs.exists[b][e] && st.enabled[b][e] && st.count[b][e] <= MAX_SUB_STEPS;
    }
  }
  const Top2 t2 = top2(mask, pairs.key);
  bool in_table[NB][NE] = {};
  for (int b = 0; b < NB; ++b) {
    for (int k = 0; k < 2; ++k) {
      if (!t2.ok[b][k]) continue;
      const int e = t2.idx[b][k];
      in_table[b][e] = true;
      if (st.valid[b][e] || !eligible[b][e]) continue;  // cached, or not a candidate
      float t;
      const int32_t state = time_of_impact(body_shape(b), edges[e], body_sweep(sweep, b), t);
      const float alpha0 = sweep.alpha0[b];
      st.toi[b][e] = state == TOI_TOUCHING ? fmin_nan(alpha0 + (1.0f - alpha0) * t, 1.0f) : 1.0f;
      st.valid[b][e] = true;
    }
  }

  // Earliest TOI; ties go to the first contact in list order (largest key).
  bool any = false;
  float min_alpha = 2.0f;
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e)
      if (eligible[b][e] && st.valid[b][e] && in_table[b][e]) {
        any = true;
        min_alpha = fmin_nan(min_alpha, st.toi[b][e]);
      }
  int eb = 0, ee = 0;
  int32_t best_key = -1;
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e)
      if (eligible[b][e] && st.valid[b][e] && in_table[b][e] && st.toi[b][e] == min_alpha && pairs.key[b][e] > best_key) {
        best_key = pairs.key[b][e];
        eb = b;
        ee = e;
      }
  const bool finished = !any || (1.0f - 10.0f * EPSILON < min_alpha);
  if (finished) {
    st.done = true;
    return;
  }

  // Advance the body to the TOI (b2Body::Advance).
  const float al0 = sweep.alpha0[eb];
  const float beta = (min_alpha - al0) / (1.0f - al0);
  const float ca0 = (1.0f - beta) * sweep.c0[eb][0] + beta * sweep.c[eb][0];
  const float ca1 = (1.0f - beta) * sweep.c0[eb][1] + beta * sweep.c[eb][1];
  const float aa = (1.0f - beta) * sweep.a0[eb] + beta * sweep.a[eb];
  const Xf xf = origin(eb, ca0, ca1, aa);

  // Update the TOI contact at the advanced pose.
  Events ev;
  clear_events(ev);
  update_pair(pairs, eb, ee, collide_edge_polygon(body_shape(eb), edges[ee], xf), ev.begin[eb][ee], ev.end[eb][ee]);
  apply_events(st.leg_contact, st.game_over, pairs.key, ev);
  st.count[eb][ee] += 1;
  st.valid[eb][ee] = false;
  const bool touching = pairs.touching[eb][ee];
  st.enabled[eb][ee] = touching;
  st.events += 1;
  if (!touching) return;  // disabled for the rest of this step; the sweep is kept

  // The island is this body and its other touching contact.
  const bool first = t2.idx[eb][0] == ee;
  const int other = first ? t2.idx[eb][1] : t2.idx[eb][0];
  const bool has_other = first ? t2.ok[eb][1] : t2.ok[eb][0];
  if (has_other) {
    clear_events(ev);
    update_pair(pairs, eb, other, collide_edge_polygon(body_shape(eb), edges[other], xf), ev.begin[eb][other],
                ev.end[eb][other]);
    apply_events(st.leg_contact, st.game_over, pairs.key, ev);
    st.enabled[eb][other] = true;  // Box2D re-enables any contact it updates
  }
  const bool other_touch = has_other && pairs.touching[eb][other];

  const float h = (1.0f - min_alpha) * DT;
  Slot slots[SLOTS_PER_BODY] = {slot_of(pairs, eb, ee, true), slot_of(pairs, eb, other, other_touch)};
  for (int k = 0; k < SLOTS_PER_BODY; ++k)
    for (int i = 0; i < 2; ++i) slots[k].ni[i] = slots[k].ti[i] = 0.0f;
  Vel vel{st.v[eb][0], st.v[eb][1], st.w[eb]};
  Pos p_toi, p_end;
  solve_toi(eb, Pos{ca0, ca1, aa}, vel, slots, h, velocity_iterations, p_toi, p_end);

  sweep.c0[eb][0] = p_toi.x;
  sweep.c0[eb][1] = p_toi.y;
  sweep.a0[eb] = p_toi.a;
  sweep.c[eb][0] = p_end.x;
  sweep.c[eb][1] = p_end.y;
  sweep.a[eb] = p_end.a;
  sweep.alpha0[eb] = min_alpha;
  st.v[eb][0] = vel.x;
  st.v[eb][1] = vel.y;
  st.w[eb] = vel.w;

  bool moved[NB] = {false, false, false};
  moved[eb] = synchronize(eb, st.fat[eb], sweep.c0[eb], sweep.a0[eb], sweep.c[eb], sweep.a[eb]);
  find_new_contacts(pairs, st.counter, st.fat, edge_fat, moved);
  // The TOI contacts of the displaced body must be recomputed.
  for (int e = 0; e < NE; ++e) st.valid[eb][e] = false;
}

}  // namespace ll
