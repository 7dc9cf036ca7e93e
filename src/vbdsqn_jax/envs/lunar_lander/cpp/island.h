// Box2D 2.3's island solver for the lander island (ground, three dynamic bodies, two
// revolute joints, up to two terrain contacts per body), mirroring island.py:
// b2Island::Solve and b2Island::SolveTOI.
#pragma once

#include "contact.h"
#include "joint.h"

namespace ll {

// Island order of b2World::Solve's depth-first search seeded at legs[1] (the newest
// body): legs[1]'s contacts, the hull's, legs[0]'s; joints legs[1]'s then legs[0]'s.
inline constexpr int ISLAND_BODY_ORDER[3] = {LEG1, HULL, LEG0};
inline constexpr int JOINT_ORDER[2] = {1, 0};

struct IslandResult {
  Bodies bodies;
  Joints joints;
  float ni[N_BODIES][SLOTS_PER_BODY][2];
  float ti[N_BODIES][SLOTS_PER_BODY][2];
  bool solved;  // position iterations converged
};

// One b2Island::Solve of the lander island. slots: the touching contacts, in solve
// order per body; force: the force on the hull (the reset's push, else zero);
// dt_ratio: warm-start scale (0 on a world's first step, else 1).
inline IslandResult solve_island(const Bodies& bodies, const Joints& joints, const Slot slots[N_BODIES][SLOTS_PER_BODY],
                                 const float force[2], float dt_ratio, int velocity_iterations,
                                 int position_iterations) {
  const float h = DT;
  IslandResult out;
  Pos pos[N_BODIES];
  Vel vel[N_BODIES];
  for (int b = 0; b < N_BODIES; ++b) {
    const float inv_m = mass_of(b).m;
    const float fx = b == HULL ? force[0] : 0.0f;
    const float fy = b == HULL ? force[1] : 0.0f;
    pos[b] = {bodies.c[b][0], bodies.c[b][1], bodies.a[b]};
    // Integrate velocities: gravity and the hull force; no damping.
    vel[b] = {bodies.v[b][0] + h * (0.0f + inv_m * fx), bodies.v[b][1] + h * (GRAVITY_Y + inv_m * fy), bodies.w[b]};
  }

  // Contact constraints from the positions at the start of the step, then warm start.
  ContactConstraint cons[N_BODIES][SLOTS_PER_BODY];
  float ni[N_BODIES][SLOTS_PER_BODY][2], ti[N_BODIES][SLOTS_PER_BODY][2];
  for (int b : ISLAND_BODY_ORDER) {
    const MassData mp = mass_of(b);
    for (int k = 0; k < SLOTS_PER_BODY; ++k) {
      const Slot& sl = slots[b][k];
      cons[b][k] = init_contact(mp, sl, pos[b].x, pos[b].y, pos[b].a);
      for (int i = 0; i < 2; ++i) {
        ni[b][k][i] = dt_ratio * sl.ni[i];
        ti[b][k][i] = dt_ratio * sl.ti[i];
      }
      warm_start(mp, cons[b][k], ni[b][k], ti[b][k], vel[b].x, vel[b].y, vel[b].w);
    }
  }
  JointConstraint jcons[2];
  float jimp[2][3], jmot[2];
  for (int j : JOINT_ORDER) {
    const int b = j + 1;
    for (int i = 0; i < 3; ++i) jimp[j][i] = joints.impulse[j][i];
    jmot[j] = joints.motor[j];
    jcons[j] = init_joint(j, jimp[j], jmot[j], joints.limit[j], pos[HULL].a, pos[b].a, dt_ratio);
    warm_joint(j, jcons[j], jimp[j], jmot[j], vel[HULL], vel[b]);
  }

  // Velocity iterations: joints, then each body's contacts in order. Different
  // bodies' contacts do not interact (the ground is static).
  for (int it = 0; it < velocity_iterations; ++it) {
    for (int j : JOINT_ORDER) solve_joint(j, jcons[j], jimp[j], jmot[j], vel[HULL], vel[j + 1], h);
    for (int b : ISLAND_BODY_ORDER) {
      const MassData mp = mass_of(b);
      for (int k = 0; k < SLOTS_PER_BODY; ++k) solve_contact(mp, cons[b][k], ni[b][k], ti[b][k], vel[b].x, vel[b].y, vel[b].w);
    }
  }

  // StoreImpulses: only the points the velocity solver used.
  for (int b = 0; b < N_BODIES; ++b) {
    for (int k = 0; k < SLOTS_PER_BODY; ++k) {
      const bool used1 = cons[b][k].pc == 2;
      out.ni[b][k][0] = ni[b][k][0];
      out.ti[b][k][0] = ti[b][k][0];
      out.ni[b][k][1] = used1 ? ni[b][k][1] : slots[b][k].ni[1];
      out.ti[b][k][1] = used1 ? ti[b][k][1] : slots[b][k].ti[1];
    }
  }

  // Integrate positions.
  for (int b = 0; b < N_BODIES; ++b) integrate(h, pos[b].x, pos[b].y, pos[b].a, vel[b].x, vel[b].y, vel[b].w);

  // Position iterations: contacts then joints, stop once both are within slop.
  bool solved = false;
  for (int it = 0; it < position_iterations && !solved; ++it) {
    float min_sep = 0.0f;
    for (int b : ISLAND_BODY_ORDER) {
      const MassData mp = mass_of(b);
      for (int k = 0; k < SLOTS_PER_BODY; ++k)
        solve_contact_position(mp, slots[b][k], pos[b].x, pos[b].y, pos[b].a, BAUMGARTE, min_sep);
    }
    bool ok = min_sep >= -3.0f * LINEAR_SLOP;
    for (int j : JOINT_ORDER) {
      const bool jok = joint_position(j, jcons[j].limit, pos[HULL], pos[j + 1]);
      ok = ok && jok;
    }
    solved = ok;
  }

  for (int b = 0; b < N_BODIES; ++b) {
    out.bodies.c[b][0] = pos[b].x;
    out.bodies.c[b][1] = pos[b].y;
    out.bodies.a[b] = pos[b].a;
    out.bodies.v[b][0] = vel[b].x;
    out.bodies.v[b][1] = vel[b].y;
    out.bodies.w[b] = vel[b].w;
  }
  for (int j = 0; j < 2; ++j) {
    for (int i = 0; i < 3; ++i) out.joints.impulse[j][i] = jimp[j][i];
    out.joints.motor[j] = jmot[j];
    out.joints.limit[j] = jcons[j].limit;
  }
  out.solved = solved;
  return out;
}

// b2Island::SolveTOI for body b alone with its TOI contacts (the TOI contact first;
// impulses start at zero). pos: the pose at the time of impact; h: the sub-step.
// Returns the pose after TOI position correction (pos_toi), the pose after
// integrating h (pos_end), and the new velocity (vel, in place).
inline void solve_toi(int b, const Pos& pos, Vel& vel, const Slot slots[SLOTS_PER_BODY], float h,
                      int velocity_iterations, Pos& pos_toi, Pos& pos_end) {
  const MassData mp = mass_of(b);
  Pos p = pos;
  for (int it = 0; it < TOI_POSITION_ITERATIONS; ++it) {
    float min_sep = 0.0f;
    for (int k = 0; k < SLOTS_PER_BODY; ++k) solve_contact_position(mp, slots[k], p.x, p.y, p.a, TOI_BAUMGARTE, min_sep);
    if (min_sep >= -1.5f * LINEAR_SLOP) break;
  }
  pos_toi = p;
  ContactConstraint cons[SLOTS_PER_BODY];
  float ni[SLOTS_PER_BODY][2] = {}, ti[SLOTS_PER_BODY][2] = {};
  for (int k = 0; k < SLOTS_PER_BODY; ++k) cons[k] = init_contact(mp, slots[k], p.x, p.y, p.a);
  for (int it = 0; it < velocity_iterations; ++it)
    for (int k = 0; k < SLOTS_PER_BODY; ++k) solve_contact(mp, cons[k], ni[k], ti[k], vel.x, vel.y, vel.w);
  pos_end = p;
  integrate(h, pos_end.x, pos_end.y, pos_end.a, vel.x, vel.y, vel.w);
}

}  // namespace ll
