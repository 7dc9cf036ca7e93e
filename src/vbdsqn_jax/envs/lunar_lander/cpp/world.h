// One b2World::Step of the lander scene, mirroring world.py: contact update and
// listener callbacks (Collide), the island solve, sleep, broad-phase bookkeeping and
// continuous collision. The bottom edge (0, 0)-(W, 0) is left out, as in the port.
#pragma once

#include "continuous.h"

namespace ll {

// Everything Box2D carries from one Step to the next for this scene.
struct World {
  Bodies bodies;
  Joints joints;
  Pairs pairs;
  float fat[NB][4];
  float sleep_time[NB];
  bool awake;
  bool leg_contact[2];
  bool game_over;
  int32_t key_counter;  // FindNewContacts calls so far
  bool stepped;         // false before the world's first Step (dtRatio 0)
};

// Edge fixtures from the smoothed heights: (x1, y1, x2, y2) per edge.
inline void terrain_edges(const float smooth_y[CHUNKS], float edges[NE][4]) {
  for (int e = 0; e < NE; ++e) {
    edges[e][0] = CHUNK_X[e];
    edges[e][1] = smooth_y[e];
    edges[e][2] = CHUNK_X[e + 1];
    edges[e][3] = smooth_y[e + 1];
  }
}

// Collide: destroy pairs whose fat AABBs separated, update the rest (the narrow phase
// runs on each body's two newest pairs within reach; the others get an empty
// manifold), and deliver the listener events.
inline void collide(World& w, const float edges[NE][4], const float edge_fat[NE][4]) {
  Pairs& p = w.pairs;
  bool destroy[NB][NE], update[NB][NE], cand[NB][NE];
  Sweeps here;
  for (int b = 0; b < NB; ++b) {
    for (int i = 0; i < 2; ++i) here.c0[b][i] = here.c[b][i] = w.bodies.c[b][i];
    here.a0[b] = here.a[b] = w.bodies.a[b];
    here.alpha0[b] = 0.0f;
  }
  for (int b = 0; b < NB; ++b) {
    bool reach[NE];
    swept_reach(b, here, edges, 0.01f, reach);
    for (int e = 0; e < NE; ++e) {
      const bool overlap = fat_overlap(w.fat[b], edge_fat[e]);
      destroy[b][e] = w.awake && p.exists[b][e] && !overlap;
      update[b][e] = w.awake && p.exists[b][e] && overlap;
      cand[b][e] = update[b][e] && reach[e];
    }
  }
  const Top2 t2 = top2(cand, p.key);
  Manifold m[NB][NE];
  for (int b = 0; b < NB; ++b) {
    for (int e = 0; e < NE; ++e) m[b][e] = empty_manifold();
    const Xf xf = origin(b, w.bodies.c[b][0], w.bodies.c[b][1], w.bodies.a[b]);
    for (int k = 0; k < 2; ++k)
      if (t2.ok[b][k]) m[b][t2.idx[b][k]] = collide_edge_polygon(body_shape(b), edges[t2.idx[b][k]], xf);
  }
  Events ev;
  clear_events(ev);
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e)
      if (update[b][e]) update_pair(p, b, e, m[b][e], ev.begin[b][e], ev.end[b][e]);
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e) ev.end[b][e] = ev.end[b][e] || (destroy[b][e] && p.touching[b][e]);
  apply_events(w.leg_contact, w.game_over, p.key, ev);
  for (int b = 0; b < NB; ++b)
    for (int e = 0; e < NE; ++e)
      if (destroy[b][e]) p.exists[b][e] = p.touching[b][e] = false;
}

// b2World::Step(1/50, velocity_iterations, position_iterations) for the lander, in
// place: the world before the step (engine impulses applied), the terrain, and the
// force on the hull consumed by this step.
inline void world_step(World& w, const float edges[NE][4], const float force[2], int velocity_iterations,
                       int position_iterations) {
  float edge_fat[NE][4];
  edge_fat_aabbs(edges, edge_fat);
  const bool awake = w.awake;
  collide(w, edges, edge_fat);

  // The island: each body's two newest touching contacts.
  const Top2 t2 = top2(w.pairs.touching, w.pairs.key);
  Slot slots[NB][SLOTS_PER_BODY];
  for (int b = 0; b < NB; ++b)
    for (int k = 0; k < SLOTS_PER_BODY; ++k) slots[b][k] = slot_of(w.pairs, b, t2.idx[b][k], t2.ok[b][k]);
  const float dt_ratio = w.stepped ? 1.0f : 0.0f;
  const Bodies before = w.bodies;
  if (awake) {
    const IslandResult r = solve_island(w.bodies, w.joints, slots, force, dt_ratio, velocity_iterations, position_iterations);
    for (int b = 0; b < NB; ++b)
      for (int k = 0; k < SLOTS_PER_BODY; ++k) {
        if (!t2.ok[b][k]) continue;
        const int e = t2.idx[b][k];
        for (int i = 0; i < 2; ++i) {
          w.pairs.ni[b][e][i] = r.ni[b][k][i];
          w.pairs.ti[b][e][i] = r.ti[b][k][i];
        }
      }
    // Sleep: every body slow for b2_timeToSleep and the position solve converged.
    float min_sleep = INFINITY;
    for (int b = 0; b < NB; ++b) {
      const float vx = r.bodies.v[b][0], vy = r.bodies.v[b][1], om = r.bodies.w[b];
      const bool slow = om * om <= ANG_TOL_SQ && vx * vx + vy * vy <= LIN_TOL_SQ;
      w.sleep_time[b] = slow ? w.sleep_time[b] + DT : 0.0f;
      min_sleep = fmin_nan(min_sleep, slow ? w.sleep_time[b] : 0.0f);
    }
    const bool fall_asleep = min_sleep >= TIME_TO_SLEEP && r.solved;
    w.bodies = r.bodies;
    w.joints = r.joints;
    if (fall_asleep) {
      for (int b = 0; b < NB; ++b) {
        w.bodies.v[b][0] = w.bodies.v[b][1] = w.bodies.w[b] = 0.0f;
        w.sleep_time[b] = 0.0f;
      }
      w.awake = false;
    }
  }

  // Broad-phase: synchronize the moved proxies, then look for new pairs.
  bool moved[NB] = {false, false, false};
  if (awake)
    for (int b = 0; b < NB; ++b) moved[b] = synchronize(b, w.fat[b], before.c[b], before.a[b], w.bodies.c[b], w.bodies.a[b]);
  find_new_contacts(w.pairs, w.key_counter, w.fat, edge_fat, moved);

  // Continuous collision.
  ToiLoop st;
  st.pairs = w.pairs;
  for (int b = 0; b < NB; ++b) {
    for (int i = 0; i < 4; ++i) st.fat[b][i] = w.fat[b][i];
    for (int i = 0; i < 2; ++i) {
      st.v[b][i] = w.bodies.v[b][i];
      st.sweep.c0[b][i] = before.c[b][i];
      st.sweep.c[b][i] = w.bodies.c[b][i];
    }
    st.w[b] = w.bodies.w[b];
    st.sweep.a0[b] = before.a[b];
    st.sweep.a[b] = w.bodies.a[b];
    st.sweep.alpha0[b] = 0.0f;
    for (int e = 0; e < NE; ++e) {
      st.enabled[b][e] = true;
      st.valid[b][e] = false;
      st.toi[b][e] = 1.0f;
      st.count[b][e] = 0;
    }
  }
  st.counter = w.key_counter;
  st.leg_contact[0] = w.leg_contact[0];
  st.leg_contact[1] = w.leg_contact[1];
  st.game_over = w.game_over;
  st.events = 0;
  st.done = !w.awake || !any_toi_candidate(st.pairs, st.sweep, edges);
  while (!st.done && st.events < MAX_TOI_EVENTS) toi_event(st, edges, edge_fat, velocity_iterations);

  // finish_step
  w.pairs = st.pairs;
  for (int b = 0; b < NB; ++b) {
    for (int i = 0; i < 4; ++i) w.fat[b][i] = st.fat[b][i];
    for (int i = 0; i < 2; ++i) {
      w.bodies.c[b][i] = st.sweep.c[b][i];
      w.bodies.v[b][i] = st.v[b][i];
    }
    w.bodies.a[b] = st.sweep.a[b];
    w.bodies.w[b] = st.w[b];
  }
  w.leg_contact[0] = st.leg_contact[0];
  w.leg_contact[1] = st.leg_contact[1];
  w.game_over = st.game_over;
  w.key_counter = st.counter;
  w.stepped = true;
}

}  // namespace ll
