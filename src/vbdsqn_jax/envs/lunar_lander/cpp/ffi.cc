// XLA FFI handlers of the native LunarLander step (CPU). Every handler loops over the
// worlds of its batch (all leading dimensions flattened), each stepped alone by
// scalar code, so a world's bits never depend on the batch around it.
//
// The EnvState crosses the boundary as its 29 pytree leaves, in the order of
// `visit_state` below (native.py's STATE_LEAVES lists the same order and shapes).

#include <cstring>
#include <string>
#include <vector>

#include "env.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace ll {
namespace {

constexpr int N_STATE_LEAVES = 29;

// Calls f(pointer, count) for every leaf of an EnvState, in the interface order.
template <class F>
void visit_state(EnvState& s, F&& f) {
  World& w = s.world;
  Pairs& p = w.pairs;
  f(&w.bodies.c[0][0], 6);
  f(w.bodies.a, 3);
  f(&w.bodies.v[0][0], 6);
  f(w.bodies.w, 3);
  f(&w.joints.impulse[0][0], 6);
  f(w.joints.motor, 2);
  f(w.joints.limit, 2);
  f(&p.exists[0][0], NB * NE);
  f(&p.key[0][0], NB * NE);
  f(&p.touching[0][0], NB * NE);
  f(&p.count[0][0], NB * NE);
  f(&p.kind[0][0], NB * NE);
  f(&p.normal[0][0][0], NB * NE * 2);
  f(&p.point[0][0][0], NB * NE * 2);
  f(&p.points[0][0][0][0], NB * NE * 4);
  f(&p.ids[0][0][0], NB * NE * 2);
  f(&p.ni[0][0][0], NB * NE * 2);
  f(&p.ti[0][0][0], NB * NE * 2);
  f(&w.fat[0][0], NB * 4);
  f(w.sleep_time, NB);
  f(&w.awake, 1);
  f(w.leg_contact, 2);
  f(&w.game_over, 1);
  f(&w.key_counter, 1);
  f(&w.stepped, 1);
  f(s.smooth_y, CHUNKS);
  f(&s.prev_shaping, 1);
  f(&s.last_action, 1);
  f(&s.time, 1);
}

ffi::DataType dtype_of(float*) { return ffi::DataType::F32; }
ffi::DataType dtype_of(int32_t*) { return ffi::DataType::S32; }
ffi::DataType dtype_of(bool*) { return ffi::DataType::PRED; }

ffi::Error mismatch(const char* what, int index) {
  return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                    std::string("lunar lander native step: ") + what + " " + std::to_string(index) +
                        " has the wrong dtype or size");
}

// Reads buffer `buf` (n worlds) for world i into dst.
template <class T>
void read_leaf(const ffi::AnyBuffer& buf, size_t i, T* dst, size_t count) {
  const T* src = static_cast<const T*>(buf.untyped_data()) + i * count;
  std::memcpy(dst, src, count * sizeof(T));
}

void read_leaf(const ffi::AnyBuffer& buf, size_t i, bool* dst, size_t count) {
  const uint8_t* src = static_cast<const uint8_t*>(buf.untyped_data()) + i * count;
  for (size_t k = 0; k < count; ++k) dst[k] = src[k] != 0;
}

template <class T>
void write_leaf(ffi::AnyBuffer& buf, size_t i, const T* src, size_t count) {
  T* dst = static_cast<T*>(buf.untyped_data()) + i * count;
  std::memcpy(dst, src, count * sizeof(T));
}

void write_leaf(ffi::AnyBuffer& buf, size_t i, const bool* src, size_t count) {
  uint8_t* dst = static_cast<uint8_t*>(buf.untyped_data()) + i * count;
  for (size_t k = 0; k < count; ++k) dst[k] = src[k] ? 1 : 0;
}

bool fits(const ffi::AnyBuffer& buf, ffi::DataType dtype, size_t n, size_t count) {
  return buf.element_type() == dtype && buf.element_count() == n * count;
}

ffi::Error check_state(const ffi::AnyBuffer* leaves, size_t n, const char* what) {
  EnvState probe;
  int k = 0;
  bool ok = true;
  int bad = -1;
  visit_state(probe, [&](auto* ptr, size_t count) {
    if (ok && !fits(leaves[k], dtype_of(ptr), n, count)) {
      ok = false;
      bad = k;
    }
    ++k;
  });
  return ok ? ffi::Error::Success() : mismatch(what, bad);
}

void load_state(const ffi::AnyBuffer* leaves, size_t i, EnvState& s) {
  int k = 0;
  visit_state(s, [&](auto* ptr, size_t count) { read_leaf(leaves[k++], i, ptr, count); });
}

void store_state(ffi::AnyBuffer* leaves, size_t i, EnvState& s) {
  int k = 0;
  visit_state(s, [&](auto* ptr, size_t count) { write_leaf(leaves[k++], i, ptr, count); });
}

ffi::Error get_args(const ffi::RemainingArgs& args, size_t n_args, std::vector<ffi::AnyBuffer>& out) {
  out.reserve(n_args);
  for (size_t k = 0; k < n_args; ++k) {
    auto b = args.get<ffi::AnyBuffer>(k);
    if (b.has_error()) return b.error();
    out.push_back(*b);
  }
  return ffi::Error::Success();
}

ffi::Error get_rets(const ffi::RemainingRets& rets, size_t n_rets, std::vector<ffi::AnyBuffer>& out) {
  out.reserve(n_rets);
  for (size_t k = 0; k < n_rets; ++k) {
    auto b = rets.get<ffi::AnyBuffer>(k);
    if (b.has_error()) return b.error();
    out.push_back(**b);
  }
  return ffi::Error::Success();
}

#define LL_TRY(expr)                    \
  do {                                  \
    ffi::Error _err = (expr);           \
    if (_err.failure()) return _err;    \
  } while (0)

// args: state leaves, action i32, dispersion f32 [2] (+ heights f32 [12], force f32 [2],
// max_steps i32 when auto_reset). rets: obs f32 [8], state leaves, reward f32,
// terminated pred, outcome i32 (+ truncated pred, final_obs f32 [8] when auto_reset).
ffi::Error step_impl(ffi::RemainingArgs args, ffi::RemainingRets rets, int64_t velocity_iterations,
                     int64_t position_iterations, bool auto_reset) {
  const size_t n_args = N_STATE_LEAVES + (auto_reset ? 5 : 2);
  const size_t n_rets = 1 + N_STATE_LEAVES + 3 + (auto_reset ? 2 : 0);
  if (args.size() != n_args || rets.size() != n_rets)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "lunar lander native step: wrong number of operands");
  std::vector<ffi::AnyBuffer> in_v, out_v;
  LL_TRY(get_args(args, n_args, in_v));
  LL_TRY(get_rets(rets, n_rets, out_v));
  const ffi::AnyBuffer* in = in_v.data();
  ffi::AnyBuffer* out = out_v.data();
  const ffi::AnyBuffer& action = in[N_STATE_LEAVES];
  const size_t n = action.element_count();
  if (action.element_type() != ffi::DataType::S32) return mismatch("action", 0);
  LL_TRY(check_state(in, n, "state input leaf"));
  LL_TRY(check_state(out + 1, n, "state output leaf"));
  const ffi::AnyBuffer& disp = in[N_STATE_LEAVES + 1];
  if (!fits(disp, ffi::DataType::F32, n, 2)) return mismatch("dispersion", 0);
  if (!fits(out[0], ffi::DataType::F32, n, OBS_SIZE)) return mismatch("obs", 0);
  ffi::AnyBuffer& reward = out[1 + N_STATE_LEAVES];
  ffi::AnyBuffer& terminated = out[2 + N_STATE_LEAVES];
  ffi::AnyBuffer& outcome_out = out[3 + N_STATE_LEAVES];
  if (!fits(reward, ffi::DataType::F32, n, 1) || !fits(terminated, ffi::DataType::PRED, n, 1) ||
      !fits(outcome_out, ffi::DataType::S32, n, 1))
    return mismatch("scalar result", 0);
  if (auto_reset) {
    if (!fits(in[N_STATE_LEAVES + 2], ffi::DataType::F32, n, CHUNKS + 1) ||
        !fits(in[N_STATE_LEAVES + 3], ffi::DataType::F32, n, 2) ||
        !fits(in[N_STATE_LEAVES + 4], ffi::DataType::S32, n, 1) || !fits(out[4 + N_STATE_LEAVES], ffi::DataType::PRED, n, 1) ||
        !fits(out[5 + N_STATE_LEAVES], ffi::DataType::F32, n, OBS_SIZE))
      return mismatch("reset operand", 0);
  }
  const Iterations it{int(velocity_iterations), int(position_iterations)};
  const int32_t* actions = static_cast<const int32_t*>(action.untyped_data());
  const float* dispersion = static_cast<const float*>(disp.untyped_data());
  EnvState s;
  for (size_t i = 0; i < n; ++i) {
    load_state(in, i, s);
    float obs[OBS_SIZE];
    bool term;
    const float r = step_with_dispersion(s, actions[i], dispersion + 2 * i, it, obs, term);
    static_cast<float*>(reward.untyped_data())[i] = r;
    static_cast<uint8_t*>(terminated.untyped_data())[i] = term ? 1 : 0;
    static_cast<int32_t*>(outcome_out.untyped_data())[i] = outcome(s.world);
    if (auto_reset) {
      const int32_t max_steps = static_cast<const int32_t*>(in[N_STATE_LEAVES + 4].untyped_data())[i];
      const bool truncated = s.time >= max_steps;
      static_cast<uint8_t*>(out[4 + N_STATE_LEAVES].untyped_data())[i] = truncated ? 1 : 0;
      write_leaf(out[5 + N_STATE_LEAVES], i, obs, OBS_SIZE);
      if (term || truncated) {
        const float* heights = static_cast<const float*>(in[N_STATE_LEAVES + 2].untyped_data()) + (CHUNKS + 1) * i;
        const float* force = static_cast<const float*>(in[N_STATE_LEAVES + 3].untyped_data()) + 2 * i;
        reset_from_draws(heights, force, it, s, obs);
      }
    }
    write_leaf(out[0], i, obs, OBS_SIZE);
    store_state(out + 1, i, s);
  }
  return ffi::Error::Success();
}

ffi::Error Step(ffi::RemainingArgs args, ffi::RemainingRets rets, int64_t vi, int64_t pi) {
  return step_impl(args, rets, vi, pi, false);
}

ffi::Error StepAutoReset(ffi::RemainingArgs args, ffi::RemainingRets rets, int64_t vi, int64_t pi) {
  return step_impl(args, rets, vi, pi, true);
}

// args: heights f32 [12], force f32 [2]. rets: obs f32 [8], state leaves.
ffi::Error Reset(ffi::AnyBuffer heights, ffi::AnyBuffer force, ffi::RemainingRets rets, int64_t vi, int64_t pi) {
  const size_t n = force.element_count() / 2;
  if (!fits(heights, ffi::DataType::F32, n, CHUNKS + 1) || !fits(force, ffi::DataType::F32, n, 2))
    return mismatch("reset draw", 0);
  if (rets.size() != 1 + N_STATE_LEAVES)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "lunar lander native reset: wrong number of results");
  std::vector<ffi::AnyBuffer> out_v;
  LL_TRY(get_rets(rets, 1 + N_STATE_LEAVES, out_v));
  ffi::AnyBuffer* out = out_v.data();
  if (!fits(out[0], ffi::DataType::F32, n, OBS_SIZE)) return mismatch("obs", 0);
  LL_TRY(check_state(out + 1, n, "state output leaf"));
  const Iterations it{int(vi), int(pi)};
  EnvState s;
  for (size_t i = 0; i < n; ++i) {
    float obs[OBS_SIZE];
    reset_from_draws(static_cast<const float*>(heights.untyped_data()) + (CHUNKS + 1) * i,
                     static_cast<const float*>(force.untyped_data()) + 2 * i, it, s, obs);
    write_leaf(out[0], i, obs, OBS_SIZE);
    store_state(out + 1, i, s);
  }
  return ffi::Error::Success();
}

// Test entry point: collide_edge_polygon. args: shape i32 (0 hull, 1 leg), edge f32 [4],
// xf f32 [4] (sin, cos, px, py). rets: count i32, kind i32, normal f32 [2],
// point f32 [2], points f32 [2, 2], ids i32 [2].
ffi::Error Collide(ffi::Buffer<ffi::S32> shape, ffi::Buffer<ffi::F32> edge, ffi::Buffer<ffi::F32> xf,
                   ffi::ResultBuffer<ffi::S32> count, ffi::ResultBuffer<ffi::S32> kind,
                   ffi::ResultBuffer<ffi::F32> normal, ffi::ResultBuffer<ffi::F32> point,
                   ffi::ResultBuffer<ffi::F32> points, ffi::ResultBuffer<ffi::S32> ids) {
  const size_t n = shape.element_count();
  if (edge.element_count() != 4 * n || xf.element_count() != 4 * n || normal->element_count() != 2 * n ||
      points->element_count() != 4 * n)
    return mismatch("collide operand", 0);
  for (size_t i = 0; i < n; ++i) {
    const float* x = xf.typed_data() + 4 * i;
    const Manifold m = collide_edge_polygon(shape.typed_data()[i] == 0 ? HULL_SHAPE : LEG_SHAPE,
                                            edge.typed_data() + 4 * i, Xf{x[0], x[1], x[2], x[3]});
    count->typed_data()[i] = m.count;
    kind->typed_data()[i] = m.kind;
    for (int k = 0; k < 2; ++k) {
      normal->typed_data()[2 * i + k] = m.normal[k];
      point->typed_data()[2 * i + k] = m.point[k];
      points->typed_data()[4 * i + 2 * k] = m.points[k][0];
      points->typed_data()[4 * i + 2 * k + 1] = m.points[k][1];
      ids->typed_data()[2 * i + k] = m.ids[k];
    }
  }
  return ffi::Error::Success();
}

// Test entry point: time_of_impact. args: shape i32, edge f32 [4], sweep f32 [9]
// (local centre [2], c0 [2], a0, c [2], a, alpha0). rets: state i32, t f32.
ffi::Error TimeOfImpact(ffi::Buffer<ffi::S32> shape, ffi::Buffer<ffi::F32> edge, ffi::Buffer<ffi::F32> sweep,
                        ffi::ResultBuffer<ffi::S32> state, ffi::ResultBuffer<ffi::F32> t) {
  const size_t n = shape.element_count();
  if (edge.element_count() != 4 * n || sweep.element_count() != 9 * n) return mismatch("toi operand", 0);
  for (size_t i = 0; i < n; ++i) {
    const float* r = sweep.typed_data() + 9 * i;
    const Sweep sw{{r[0], r[1]}, {r[2], r[3]}, r[4], {r[5], r[6]}, r[7], r[8]};
    state->typed_data()[i] =
        time_of_impact(shape.typed_data()[i] == 0 ? HULL_SHAPE : LEG_SHAPE, edge.typed_data() + 4 * i, sw, t->typed_data()[i]);
  }
  return ffi::Error::Success();
}

}  // namespace
}  // namespace ll

// The hash of the sources and flags this library was built from (native_build.py
// passes it as -DVBDSQN_SOURCE_HASH). A source checkout compares it with its own
// sources, reading it from the file's bytes (native_build.built_hash) so that a stale
// library is never loaded; the exported function lets a loaded library say it too.
#ifndef VBDSQN_SOURCE_HASH
#define VBDSQN_SOURCE_HASH "unknown"
#endif
extern "C" const char kLunarLanderSourceHash[] = "vbdsqn-lunar-lander-sources:" VBDSQN_SOURCE_HASH;
extern "C" const char* LunarLanderSourceHash() { return kLunarLanderSourceHash + 28; }

XLA_FFI_DEFINE_HANDLER_SYMBOL(LunarLanderStep, ll::Step,
                              ffi::Ffi::Bind()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<int64_t>("velocity_iterations")
                                  .Attr<int64_t>("position_iterations"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(LunarLanderStepAutoReset, ll::StepAutoReset,
                              ffi::Ffi::Bind()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<int64_t>("velocity_iterations")
                                  .Attr<int64_t>("position_iterations"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(LunarLanderReset, ll::Reset,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .RemainingRets()
                                  .Attr<int64_t>("velocity_iterations")
                                  .Attr<int64_t>("position_iterations"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(LunarLanderCollide, ll::Collide,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(LunarLanderTimeOfImpact, ll::TimeOfImpact,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
