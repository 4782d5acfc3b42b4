// CPU kernel of vsfl.physics.jax_sim: the same Chipmunk step, frame loop and stopping rule as
// `_chipmunk_step` / `_frames_lanes`, written for the CPU as an XLA FFI custom call.
//
// Why: XLA:CPU runs the JAX kernel as a sequence of fused loops that each stream the whole
// batch through memory, frame after frame. Here each group of `kWidth` scenes runs ALL its
// frames with its state in registers and L1 before the next group starts, using GCC vector
// extensions: a group is kPack vectors of kNative floats (AVX-512 registers when the CPU has
// them). The sequential-impulse solver is one long chain of dependent operations per vector;
// kPack = 4 independent chains keep the vector units busy (measured: 2x over one vector).
//
// Contract (all arrays row-major, lanes = scenes, L lanes, N blocks):
//   ball      f32 (9, L): x, y, vx, vy, angle, w, bias vx, bias vy, bias w
//   jn, jt    f32 (N, L): accumulated normal / tangent impulses cached per block
//   age       s32 (N, L): steps since the ball last touched each block
//   active    s32 (N, L): 1 present, 0 padding or eliminated
//   scene     f32 (5, N, L): segment start x, y, direction x, y, 1/|direction|^2
//   radius    f32 (L): ball radius
//   params    f32 (9, L): dt (one Chipmunk step), gravity x, y, friction, elasticity, ball mass,
//                         block radius, collision slop, collision bias
//   budget    s32 (L): frames a scene may run;  floor f32 (L): a scene stops once y > floor
// Results: ball, jn, jt, age (same shapes as the inputs) and frames_run s32 (L).
// Attributes: max_frames, substeps, iterations, slots (<= kMaxSlots), persistence, never_touched.
//
// The arithmetic follows the JAX kernel operation for operation in float32 (no fast-math, no
// FMA contraction), so the two agree to rounding; tests/test_native_kernel.py checks it.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kNative = 16;  // floats per SIMD register with AVX-512 (GCC splits it without)
constexpr int kPack = 4;     // registers per group: independent dependency chains to overlap
constexpr int kWidth = kNative * kPack;  // scenes per group
constexpr int kMaxBlocks = 16;
constexpr int kMaxSlots = 4;

typedef float hf __attribute__((vector_size(kNative * sizeof(float))));
typedef int32_t hi __attribute__((vector_size(kNative * sizeof(int32_t))));

// kWidth lanes as kPack SIMD vectors; every operator works vector by vector.
template <typename H, typename S>
struct Pack {
  H h[kPack];
  S get(int l) const { return h[l / kNative][l % kNative]; }
  void set(int l, S value) { h[l / kNative][l % kNative] = value; }
};
using vf = Pack<hf, float>;
using vi = Pack<hi, int32_t>;

#define VSFL_BINARY(OP)                                                                          \
  template <typename H, typename S>                                                             \
  inline Pack<H, S> operator OP(const Pack<H, S>& a, const Pack<H, S>& b) {                     \
    Pack<H, S> r;                                                                               \
    for (int g = 0; g < kPack; ++g) r.h[g] = a.h[g] OP b.h[g];                                  \
    return r;                                                                                   \
  }                                                                                             \
  template <typename H, typename S>                                                             \
  inline Pack<H, S> operator OP(const Pack<H, S>& a, S b) {                                     \
    Pack<H, S> r;                                                                               \
    for (int g = 0; g < kPack; ++g) r.h[g] = a.h[g] OP b;                                       \
    return r;                                                                                   \
  }
VSFL_BINARY(+)
VSFL_BINARY(-)
VSFL_BINARY(*)
VSFL_BINARY(/)
VSFL_BINARY(&)
VSFL_BINARY(|)
#undef VSFL_BINARY

#define VSFL_COMPARE(OP)                                                                         \
  template <typename H, typename S>                                                             \
  inline vi operator OP(const Pack<H, S>& a, const Pack<H, S>& b) {                             \
    vi r;                                                                                       \
    for (int g = 0; g < kPack; ++g) r.h[g] = a.h[g] OP b.h[g];                                  \
    return r;                                                                                   \
  }                                                                                             \
  template <typename H, typename S>                                                             \
  inline vi operator OP(const Pack<H, S>& a, S b) {                                             \
    vi r;                                                                                       \
    for (int g = 0; g < kPack; ++g) r.h[g] = a.h[g] OP b;                                       \
    return r;                                                                                   \
  }
VSFL_COMPARE(<)
VSFL_COMPARE(<=)
VSFL_COMPARE(>)
VSFL_COMPARE(==)
VSFL_COMPARE(!=)
#undef VSFL_COMPARE

inline vf operator-(const vf& a) {
  vf r;
  for (int g = 0; g < kPack; ++g) r.h[g] = -a.h[g];
  return r;
}

inline vf splat(float a) {
  vf r;
  for (int g = 0; g < kPack; ++g) r.h[g] = hf{} + a;
  return r;
}
inline vi splati(int32_t a) {
  vi r;
  for (int g = 0; g < kPack; ++g) r.h[g] = hi{} + a;
  return r;
}
inline vf select(const vi& mask, const vf& a, const vf& b) {
  vf r;
  for (int g = 0; g < kPack; ++g) r.h[g] = mask.h[g] ? a.h[g] : b.h[g];
  return r;
}
inline vi selecti(const vi& mask, const vi& a, const vi& b) {
  vi r;
  for (int g = 0; g < kPack; ++g) r.h[g] = mask.h[g] ? a.h[g] : b.h[g];
  return r;
}
inline vf vmax(const vf& a, const vf& b) { return select(a > b, a, b); }  // jnp.maximum, non-NaN inputs
inline vf vmin(const vf& a, const vf& b) { return select(a < b, a, b); }
inline vf vsqrt(const vf& a) {
  vf r;
  for (int g = 0; g < kPack; ++g) {
    for (int l = 0; l < kNative; ++l) r.h[g][l] = std::sqrt(a.h[g][l]);
  }
  return r;
}
inline bool any(const vi& mask) {
  hi acc = mask.h[0];
  for (int g = 1; g < kPack; ++g) acc |= mask.h[g];
  int32_t bits = 0;
  for (int l = 0; l < kNative; ++l) bits |= acc[l];
  return bits != 0;
}

// A strided view: element (row, lane) of an (rows, L) array.
template <typename T>
struct Rows {
  T* data;
  int64_t lanes;
  T* row(int64_t r) const { return data + r * lanes; }
};

// Load kWidth lanes starting at `lane0`; past `lanes`, repeat the last valid lane.
template <typename V, typename T>
inline V load(const T* row, int64_t lane0, int64_t lanes) {
  V v;
  if (lane0 + kWidth <= lanes) {
    std::memcpy(&v, row + lane0, sizeof(V));
  } else {
    for (int l = 0; l < kWidth; ++l) v.set(l, row[std::min<int64_t>(lane0 + l, lanes - 1)]);
  }
  return v;
}

template <typename V, typename T>
inline void store(T* row, int64_t lane0, int64_t lanes, V v) {
  if (lane0 + kWidth <= lanes) {
    std::memcpy(row + lane0, &v, sizeof(V));
  } else {
    for (int l = 0; lane0 + l < lanes; ++l) row[lane0 + l] = v.get(l);
  }
}

struct Settings {
  int64_t max_frames, substeps, iterations, slots, persistence, never_touched, blocks;
};

// Blocks present in at least one scene of a group (elimination does not change during a call):
// the others cannot touch the ball; of their state only the age changes.
struct BlockList {
  int count = 0, absent_count = 0;
  int index[kMaxBlocks], absent[kMaxBlocks];
};

// The state of kWidth scenes.
struct Group {
  vf x, y, vx, vy, angle, w, bvx, bvy, bw;
  vf jn[kMaxBlocks], jt[kMaxBlocks];
  vi age[kMaxBlocks];
  vi active[kMaxBlocks];
};

struct GroupScene {
  vf ax[kMaxBlocks], ay[kMaxBlocks], dx[kMaxBlocks], dy[kMaxBlocks], inv_length_sq[kMaxBlocks];
  vf radius;
  // Parameters (per lane) and quantities derived from them once per group.
  vf dt, gx, gy, friction, elasticity, mass, block_radius, slop, bias_coef;
  vf inv_mass, tangent_mass, spin, min_dist;
};

// One Chipmunk step of length scene.dt: see the module docstring of jax_sim.py. `slots` is a
// template parameter so that the per-slot arrays below live in registers.
// `unit_mass`: every scene of the group has ball mass 1, so the products by the mass and by its
// inverse (exactly 1) are left out; x * 1.0f == x, so the results are the same bits.
template <int slots, bool unit_mass>
inline void chipmunk_step(Group& s, const GroupScene& c, const Settings& cfg, const BlockList& present) {
  auto by_mass = [&c](vf x) { return unit_mass ? x : x * c.mass; };
  auto by_inv_mass = [&c](vf x) { return unit_mass ? x : x * c.inv_mass; };
  const vf zero = splat(0.0f), one = splat(1.0f);
  const vf dt = c.dt;

  // 1. Positions, with last step's velocity and bias velocity.
  s.x = s.x + (s.vx + s.bvx) * dt;
  s.y = s.y + (s.vy + s.bvy) * dt;
  s.angle = s.angle + (s.w + s.bw) * dt;

  // 2. Narrow phase and slot assignment (touching blocks of lowest index first).
  vi rank[kMaxBlocks];
  vf slot_dx[kMaxSlots], slot_dy[kMaxSlots], slot_dsq[kMaxSlots], slot_jn[kMaxSlots], slot_jt[kMaxSlots];
  vf slot_sdx[kMaxSlots], slot_sdy[kMaxSlots];
  vi slot_warm[kMaxSlots], used[kMaxSlots];
  for (int k = 0; k < slots; ++k) {
    slot_dx[k] = slot_dy[k] = slot_dsq[k] = slot_jn[k] = slot_jt[k] = slot_sdx[k] = slot_sdy[k] = zero;
    slot_warm[k] = used[k] = splati(0);
  }
  vi count = splati(0);
  const vf min_dist_sq = c.min_dist * c.min_dist;
  for (int b = 0; b < present.count; ++b) {
    const int i = present.index[b];
    vf t = (c.dx[i] * (s.x - c.ax[i]) + c.dy[i] * (s.y - c.ay[i])) * c.inv_length_sq[i];
    t = vmin(vmax(t, zero), one);
    const vf delta_x = c.ax[i] + c.dx[i] * t - s.x;
    const vf delta_y = c.ay[i] + c.dy[i] * t - s.y;
    const vf dist_sq = delta_x * delta_x + delta_y * delta_y;
    const vi touching = (s.active[i] != 0) & (dist_sq < min_dist_sq);
    vi age = s.age[i] + 1;
    age = selecti(age < static_cast<int32_t>(cfg.never_touched), age, splati(static_cast<int32_t>(cfg.never_touched)));
    const vi keep = age <= static_cast<int32_t>(cfg.persistence);
    const vf cached_jn = select(keep, s.jn[i], zero);
    const vf cached_jt = select(keep, s.jt[i], zero);
    const vi warm = age == 1;
    rank[i] = selecti(touching, count, splati(-1));
    count = count - touching;  // touching is -1 where true
    for (int k = 0; k < slots; ++k) {
      const vi mine = rank[i] == k;
      slot_dx[k] = select(mine, delta_x, slot_dx[k]);
      slot_dy[k] = select(mine, delta_y, slot_dy[k]);
      slot_dsq[k] = select(mine, dist_sq, slot_dsq[k]);
      slot_jn[k] = select(mine, cached_jn, slot_jn[k]);
      slot_jt[k] = select(mine, cached_jt, slot_jt[k]);
      slot_sdx[k] = select(mine, c.dx[i], slot_sdx[k]);
      slot_sdy[k] = select(mine, c.dy[i], slot_sdy[k]);
      slot_warm[k] = slot_warm[k] | (mine & warm);
      used[k] = used[k] | mine;
    }
    s.age[i] = selecti(touching, splati(0), age);
  }

  const vi never = splati(static_cast<int32_t>(cfg.never_touched));
  for (int b = 0; b < present.absent_count; ++b) {
    const int i = present.absent[b];
    const vi age = s.age[i] + 1;
    s.age[i] = selecti(age < never, age, never);
  }

  // 3. Pre-step each slot.
  vf nx[kMaxSlots], ny[kMaxSlots], bias[kMaxSlots], bounce[kMaxSlots];
  for (int k = 0; k < slots; ++k) {
    const vf dist = vsqrt(slot_dsq[k]);
    const vi safe = dist > zero;
    const vf inv_dist = one / select(safe, dist, one);
    const vf inv_seg = one / vsqrt(vmax(slot_sdx[k] * slot_sdx[k] + slot_sdy[k] * slot_sdy[k], splat(1e-12f)));
    nx[k] = select(safe, slot_dx[k] * inv_dist, slot_sdy[k] * inv_seg);
    ny[k] = select(safe, slot_dy[k] * inv_dist, -slot_sdx[k] * inv_seg);
    const vf separation = dist - c.min_dist;
    bias[k] = -c.bias_coef * vmin(zero, separation + c.slop) / dt;
    bounce[k] = -(s.vx * nx[k] + s.vy * ny[k]) * c.elasticity;
  }

  // 4. Velocities.
  s.vx = s.vx + c.gx * dt;
  s.vy = s.vy + c.gy * dt;
  s.bvx = zero;
  s.bvy = zero;
  s.bw = zero;

  vi any_used = splati(0);
  // Slots that no scene of the group uses change nothing in steps 5-6: solve only the others.
  bool live[kMaxSlots];
  bool any_live = false;
  for (int k = 0; k < slots; ++k) {
    live[k] = any(used[k]);
    any_live = any_live || live[k];
  }
  if (!any_live) return;

  // 5. Warm start.
  for (int k = 0; k < slots; ++k) {
    const vi on = used[k] & slot_warm[k];
    const vf jn_k = select(on, slot_jn[k], zero), jt_k = select(on, slot_jt[k], zero);
    s.vx = s.vx - by_inv_mass(nx[k] * jn_k - ny[k] * jt_k);
    s.vy = s.vy - by_inv_mass(ny[k] * jn_k + nx[k] * jt_k);
    s.w = s.w - c.spin * jt_k;
  }

  // 6. Sequential impulses, iteration-major, contacts in slot order.
  vf jn[kMaxSlots], jt[kMaxSlots], jb[kMaxSlots];
  for (int k = 0; k < slots; ++k) {
    jn[k] = slot_jn[k];
    jt[k] = slot_jt[k];
    jb[k] = zero;
  }
  for (int64_t it = 0; it < cfg.iterations; ++it) {
    for (int k = 0; k < slots; ++k) {
      if (!live[k]) continue;
      const vf v_n = s.vx * nx[k] + s.vy * ny[k];
      const vf v_t = s.vy * nx[k] - s.vx * ny[k] + c.radius * s.w;
      const vf jn_new = vmax(jn[k] + by_mass(v_n - bounce[k]), zero);
      const vf jt_max = c.friction * jn_new;
      const vf jt_new = vmin(vmax(jt[k] + v_t * c.tangent_mass, -jt_max), jt_max);
      const vf djn = select(used[k], jn_new - jn[k], zero);
      const vf djt = select(used[k], jt_new - jt[k], zero);
      const vf jb_new = vmax(jb[k] + by_mass(bias[k] + s.bvx * nx[k] + s.bvy * ny[k]), zero);
      const vf djb = select(used[k], jb_new - jb[k], zero);
      s.vx = s.vx - by_inv_mass(nx[k] * djn - ny[k] * djt);
      s.vy = s.vy - by_inv_mass(ny[k] * djn + nx[k] * djt);
      s.w = s.w - c.spin * djt;
      s.bvx = s.bvx - by_inv_mass(nx[k] * djb);
      s.bvy = s.bvy - by_inv_mass(ny[k] * djb);
      jn[k] = jn[k] + djn;
      jt[k] = jt[k] + djt;
      jb[k] = jb[k] + djb;
    }
  }

  // Write the slots' accumulated impulses back to their blocks.
  for (int b = 0; b < present.count; ++b) {
    const int i = present.index[b];
    for (int k = 0; k < slots; ++k) {
      if (!live[k]) continue;
      const vi mine = rank[i] == k;
      s.jn[i] = select(mine, jn[k], s.jn[i]);
      s.jt[i] = select(mine, jt[k], s.jt[i]);
    }
  }
}

template <int slots>
void run_group(int64_t lane0, int64_t lanes, const Settings& cfg, Rows<const float> ball,
               Rows<const float> jn, Rows<const float> jt, Rows<const int32_t> age,
               Rows<const int32_t> active, Rows<const float> scene, const float* radius,
               Rows<const float> params, const int32_t* budget, const float* floor,
               Rows<float> ball_out, Rows<float> jn_out, Rows<float> jt_out, Rows<int32_t> age_out,
               int32_t* frames_out) {
  const int n = static_cast<int>(cfg.blocks);
  Group s;
  GroupScene c;
  vf* ball_fields[9] = {&s.x, &s.y, &s.vx, &s.vy, &s.angle, &s.w, &s.bvx, &s.bvy, &s.bw};
  for (int f = 0; f < 9; ++f) *ball_fields[f] = load<vf>(ball.row(f), lane0, lanes);
  for (int i = 0; i < n; ++i) {
    s.jn[i] = load<vf>(jn.row(i), lane0, lanes);
    s.jt[i] = load<vf>(jt.row(i), lane0, lanes);
    s.age[i] = load<vi>(age.row(i), lane0, lanes);
    s.active[i] = load<vi>(active.row(i), lane0, lanes);
    c.ax[i] = load<vf>(scene.row(0 * n + i), lane0, lanes);
    c.ay[i] = load<vf>(scene.row(1 * n + i), lane0, lanes);
    c.dx[i] = load<vf>(scene.row(2 * n + i), lane0, lanes);
    c.dy[i] = load<vf>(scene.row(3 * n + i), lane0, lanes);
    c.inv_length_sq[i] = load<vf>(scene.row(4 * n + i), lane0, lanes);
  }
  c.radius = load<vf>(radius, lane0, lanes);
  vf* param_fields[9] = {&c.dt, &c.gx, &c.gy, &c.friction, &c.elasticity, &c.mass, &c.block_radius, &c.slop,
                         &c.bias_coef};
  for (int f = 0; f < 9; ++f) *param_fields[f] = load<vf>(params.row(f), lane0, lanes);
  for (int l = 0; l < kWidth; ++l) c.bias_coef.set(l, 1.0f - std::pow(c.bias_coef.get(l), c.dt.get(l)));
  c.inv_mass = splat(1.0f) / c.mass;
  const vf inv_moment = splat(2.0f) * c.inv_mass / (c.radius * c.radius);
  c.tangent_mass = splat(1.0f) / (c.inv_mass + inv_moment * c.radius * c.radius);
  c.spin = inv_moment * c.radius;
  c.min_dist = c.radius + c.block_radius;
  BlockList present;
  for (int i = 0; i < n; ++i) {
    if (any(s.active[i])) {
      present.index[present.count++] = i;
    } else {
      present.absent[present.absent_count++] = i;
    }
  }
  bool unit_mass = true;
  for (int l = 0; l < kWidth; ++l) unit_mass = unit_mass && c.mass.get(l) == 1.0f;
  const vi frame_budget = load<vi>(budget, lane0, lanes);
  const vf floor_y = load<vf>(floor, lane0, lanes);

  vi frames_run = splati(0);
  for (int64_t frame = 0; frame < cfg.max_frames; ++frame) {
    const vi running = (splati(static_cast<int32_t>(frame)) < frame_budget) & (s.y <= floor_y);
    // Step the group in place; a stopped scene gets its ball back (its contact cache keeps
    // the new values, as in the JAX kernel).
    vf before[9];
    for (int f = 0; f < 9; ++f) before[f] = *ball_fields[f];
    for (int64_t sub = 0; sub < cfg.substeps; ++sub) {
      if (unit_mass) {
        chipmunk_step<slots, true>(s, c, cfg, present);
      } else {
        chipmunk_step<slots, false>(s, c, cfg, present);
      }
    }
    for (int f = 0; f < 9; ++f) *ball_fields[f] = select(running, *ball_fields[f], before[f]);
    frames_run = frames_run - running;
  }

  for (int f = 0; f < 9; ++f) store<vf>(ball_out.row(f), lane0, lanes, *ball_fields[f]);
  for (int i = 0; i < n; ++i) {
    store<vf>(jn_out.row(i), lane0, lanes, s.jn[i]);
    store<vf>(jt_out.row(i), lane0, lanes, s.jt[i]);
    store<vi>(age_out.row(i), lane0, lanes, s.age[i]);
  }
  store<vi>(frames_out, lane0, lanes, frames_run);
}

ffi::Error RunFrames(ffi::Buffer<ffi::F32> ball, ffi::Buffer<ffi::F32> jn, ffi::Buffer<ffi::F32> jt,
                     ffi::Buffer<ffi::S32> age, ffi::Buffer<ffi::S32> active, ffi::Buffer<ffi::F32> scene,
                     ffi::Buffer<ffi::F32> radius, ffi::Buffer<ffi::F32> params, ffi::Buffer<ffi::S32> budget,
                     ffi::Buffer<ffi::F32> floor, ffi::ResultBuffer<ffi::F32> ball_out,
                     ffi::ResultBuffer<ffi::F32> jn_out, ffi::ResultBuffer<ffi::F32> jt_out,
                     ffi::ResultBuffer<ffi::S32> age_out, ffi::ResultBuffer<ffi::S32> frames_out,
                     int64_t max_frames, int64_t substeps, int64_t iterations, int64_t slots,
                     int64_t persistence, int64_t never_touched) {
  const auto dims = jn.dimensions();
  if (dims.size() != 2) return ffi::Error::InvalidArgument("vsfl_run_frames: jn must be (blocks, lanes)");
  const int64_t blocks = dims[0], lanes = dims[1];
  if (blocks > kMaxBlocks) return ffi::Error::InvalidArgument("vsfl_run_frames: at most 16 blocks");
  if (slots < 1 || slots > kMaxSlots) return ffi::Error::InvalidArgument("vsfl_run_frames: slots must be 1..4");
  if (ball.element_count() != static_cast<size_t>(9 * lanes) ||
      scene.element_count() != static_cast<size_t>(5 * blocks * lanes) ||
      params.element_count() != static_cast<size_t>(9 * lanes)) {
    return ffi::Error::InvalidArgument("vsfl_run_frames: inconsistent shapes");
  }
  const Settings cfg{max_frames, substeps, iterations, slots, persistence, never_touched, blocks};
  auto* group = slots == 1 ? run_group<1> : slots == 2 ? run_group<2> : slots == 3 ? run_group<3> : run_group<4>;
  for (int64_t lane0 = 0; lane0 < lanes; lane0 += kWidth) {
    group(lane0, lanes, cfg, {ball.typed_data(), lanes}, {jn.typed_data(), lanes}, {jt.typed_data(), lanes},
              {age.typed_data(), lanes}, {active.typed_data(), lanes}, {scene.typed_data(), lanes},
              radius.typed_data(), {params.typed_data(), lanes}, budget.typed_data(), floor.typed_data(),
              {ball_out->typed_data(), lanes}, {jn_out->typed_data(), lanes}, {jt_out->typed_data(), lanes},
              {age_out->typed_data(), lanes}, frames_out->typed_data());
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflRunFrames, RunFrames,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // ball
                                  .Arg<ffi::Buffer<ffi::F32>>()  // jn
                                  .Arg<ffi::Buffer<ffi::F32>>()  // jt
                                  .Arg<ffi::Buffer<ffi::S32>>()  // age
                                  .Arg<ffi::Buffer<ffi::S32>>()  // active
                                  .Arg<ffi::Buffer<ffi::F32>>()  // scene
                                  .Arg<ffi::Buffer<ffi::F32>>()  // radius
                                  .Arg<ffi::Buffer<ffi::F32>>()  // params
                                  .Arg<ffi::Buffer<ffi::S32>>()  // budget
                                  .Arg<ffi::Buffer<ffi::F32>>()  // floor
                                  .Ret<ffi::Buffer<ffi::F32>>()  // ball
                                  .Ret<ffi::Buffer<ffi::F32>>()  // jn
                                  .Ret<ffi::Buffer<ffi::F32>>()  // jt
                                  .Ret<ffi::Buffer<ffi::S32>>()  // age
                                  .Ret<ffi::Buffer<ffi::S32>>()  // frames run
                                  .Attr<int64_t>("max_frames")
                                  .Attr<int64_t>("substeps")
                                  .Attr<int64_t>("iterations")
                                  .Attr<int64_t>("slots")
                                  .Attr<int64_t>("persistence")
                                  .Attr<int64_t>("never_touched"));
