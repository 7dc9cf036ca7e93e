// gymnasium's LunarLander-v3 step (discrete actions, no wind), mirroring env.py: the
// engine impulses, one world step, the observation, the shaping reward and the
// termination rules; and reset from given draws. All randomness stays in JAX: the
// draws come in as inputs, so every function here is deterministic.
#pragma once

#include "world.h"

namespace ll {

inline constexpr int32_t OUTCOME_RUNNING = 0, OUTCOME_LANDED = 1, OUTCOME_CRASHED = 2, OUTCOME_OUT_OF_BOUNDS = 3;
inline constexpr int OBS_SIZE = 8;

struct EnvState {
  World world;
  float smooth_y[CHUNKS];
  float prev_shaping;
  int32_t last_action;
  int32_t time;
};

struct Iterations {
  int velocity, position;
};

// gymnasium's terrain: pad heights at H/4, then 0.33 * (h[i-1] + h[i] + h[i+1]);
// index -1 wraps to the last height.
inline void smooth_terrain(const float heights[CHUNKS + 1], float smooth_y[CHUNKS]) {
  float h[CHUNKS + 1];
  for (int i = 0; i <= CHUNKS; ++i) h[i] = heights[i];
  const int mid = CHUNKS / 2;
  for (int i = mid - 2; i < mid + 3; ++i) h[i] = HELIPAD_Y;
  for (int i = 0; i < CHUNKS; ++i) {
    const float prev = h[i == 0 ? CHUNKS : i - 1];
    smooth_y[i] = 0.33f * (prev + h[i] + h[i + 1]);
  }
}

// Bodies as gymnasium creates them, before the first step.
inline void initial_world(World& w) {
  const float pos[NB][3] = {{INITIAL_X, INITIAL_Y, 0.0f}, {LEG_X0[0], INITIAL_Y, LEG_ANGLE0[0]}, {LEG_X0[1], INITIAL_Y, LEG_ANGLE0[1]}};
  for (int b = 0; b < NB; ++b) {
    const float s = std::sin(pos[b][2]), c = std::cos(pos[b][2]);
    const Xf xf{s, c, pos[b][0], pos[b][1]};
    float lcx, lcy;
    local_center(b, lcx, lcy);
    // ResetMassData puts the centre at b2Mul(xf, localCenter).
    mul_xf(xf, lcx, lcy, w.bodies.c[b][0], w.bodies.c[b][1]);
    w.bodies.a[b] = pos[b][2];
    w.bodies.v[b][0] = w.bodies.v[b][1] = w.bodies.w[b] = 0.0f;
    initial_fat(b, xf, w.fat[b]);
    w.sleep_time[b] = 0.0f;
  }
  for (int j = 0; j < 2; ++j) {
    w.joints.impulse[j][0] = w.joints.impulse[j][1] = w.joints.impulse[j][2] = 0.0f;
    w.joints.motor[j] = 0.0f;
    w.joints.limit[j] = 0;
  }
  empty_pairs(w.pairs);
  w.awake = true;
  w.leg_contact[0] = w.leg_contact[1] = false;
  w.game_over = false;
  w.key_counter = 0;
  w.stepped = false;
}

// lander.position (the body origin, not the centre of mass).
inline void hull_origin(const World& w, float& px, float& py) {
  const Xf xf = origin(HULL, w.bodies.c[HULL][0], w.bodies.c[HULL][1], w.bodies.a[HULL]);
  px = xf.px;
  py = xf.py;
}

// gymnasium's 8-vector.
inline void observation(const World& w, float obs[OBS_SIZE]) {
  float px, py;
  hull_origin(w, px, py);
  obs[0] = (px - HALF_W) / HALF_W;
  obs[1] = (py - OBS_Y_OFFSET) / HALF_H;
  obs[2] = w.bodies.v[HULL][0] * OBS_VX_SCALE;
  obs[3] = w.bodies.v[HULL][1] * OBS_VY_SCALE;
  obs[4] = w.bodies.a[HULL];
  obs[5] = OBS_W_SCALE * w.bodies.w[HULL];
  obs[6] = w.leg_contact[0] ? 1.0f : 0.0f;
  obs[7] = w.leg_contact[1] ? 1.0f : 0.0f;
}

inline float shaping(const float o[OBS_SIZE]) {
  return -100.0f * std::sqrt(o[0] * o[0] + o[1] * o[1]) - 100.0f * std::sqrt(o[2] * o[2] + o[3] * o[3]) -
         100.0f * std::fabs(o[4]) + 10.0f * o[6] + 10.0f * o[7];
}

// Why the episode ended, by gymnasium's precedence: sleep wins.
inline int32_t outcome(const World& w) {
  float obs[OBS_SIZE];
  observation(w, obs);
  if (!w.awake) return OUTCOME_LANDED;
  if (w.game_over) return OUTCOME_CRASHED;
  if (std::fabs(obs[0]) >= 1.0f) return OUTCOME_OUT_OF_BOUNDS;
  return OUTCOME_RUNNING;
}

// Engine impulses on the hull, before world.Step; dispersion in U(-1, 1).
inline void apply_engines(World& w, int32_t action, const float dispersion[2], float& m_power, float& s_power) {
  const float d0 = dispersion[0] / SCALE;
  const float d1 = dispersion[1] / SCALE;
  const float ang = w.bodies.a[HULL];
  const float tip0 = std::sin(ang), tip1 = std::cos(ang);
  const float side0 = -tip1, side1 = tip0;
  float px, py;
  hull_origin(w, px, py);
  const bool main = action == 2;
  const bool side = action == 1 || action == 3;
  m_power = main ? 1.0f : 0.0f;
  s_power = side ? 1.0f : 0.0f;
  if (!(main || side)) return;
  float ix, iy, ptx, pty;
  if (main) {
    const float lever = MAIN_ENGINE_LEVER + 2.0f * d0;
    const float ox = tip0 * lever + side0 * d1;
    const float oy = -tip1 * lever - side1 * d1;
    ix = -ox * MAIN_ENGINE_POWER;
    iy = -oy * MAIN_ENGINE_POWER;
    ptx = px + ox;
    pty = py + oy;
  } else {
    const float direction = float(action - 2);
    const float arm = 3.0f * d1 + direction * SIDE_ENGINE_ARM;
    const float ox = tip0 * d0 + side0 * arm;
    const float oy = -tip1 * d0 - side1 * arm;
    ix = -ox * SIDE_ENGINE_POWER;
    iy = -oy * SIDE_ENGINE_POWER;
    ptx = px + ox - tip0 * SIDE_ENGINE_BACK;
    pty = py + oy + tip1 * SIDE_ENGINE_UP;
  }
  // b2Body::ApplyLinearImpulse (wake = True).
  const float cx = w.bodies.c[HULL][0], cy = w.bodies.c[HULL][1];
  w.bodies.v[HULL][0] = w.bodies.v[HULL][0] + HULL_INV_MASS * ix;
  w.bodies.v[HULL][1] = w.bodies.v[HULL][1] + HULL_INV_MASS * iy;
  w.bodies.w[HULL] = w.bodies.w[HULL] + HULL_INV_I * ((ptx - cx) * iy - (pty - cy) * ix);
  // Waking the hull resets its sleep timer; the island solve then wakes the legs.
  if (!w.awake)
    for (int b = 0; b < NB; ++b) w.sleep_time[b] = 0.0f;
  w.awake = true;
}

// reset_env with given draws: heights [12], force [2].
inline void reset_from_draws(const float heights[CHUNKS + 1], const float force[2], const Iterations& it, EnvState& s,
                             float obs[OBS_SIZE]) {
  smooth_terrain(heights, s.smooth_y);
  float edges[NE][4];
  terrain_edges(s.smooth_y, edges);
  initial_world(s.world);
  world_step(s.world, edges, force, it.velocity, it.position);
  observation(s.world, obs);
  s.prev_shaping = shaping(obs);
  s.last_action = 0;
  s.time = 0;
}

// step_env with the two dispersion draws given. Returns the reward; writes the
// observation and whether the episode terminated.
inline float step_with_dispersion(EnvState& s, int32_t action, const float dispersion[2], const Iterations& it,
                                  float obs[OBS_SIZE], bool& terminated) {
  float m_power, s_power;
  apply_engines(s.world, action, dispersion, m_power, s_power);
  float edges[NE][4];
  terrain_edges(s.smooth_y, edges);
  const float zero[2] = {0.0f, 0.0f};
  world_step(s.world, edges, zero, it.velocity, it.position);
  observation(s.world, obs);
  const float shape = shaping(obs);
  float reward = shape - s.prev_shaping - 0.3f * m_power - 0.03f * s_power;
  const bool crashed = s.world.game_over || std::fabs(obs[0]) >= 1.0f;
  const bool asleep = !s.world.awake;
  if (crashed) reward = -100.0f;
  if (asleep) reward = 100.0f;
  terminated = crashed || asleep;
  s.prev_shaping = shape;
  s.last_action = action;
  s.time = s.time + 1;
  return reward;
}

}  // namespace ll
