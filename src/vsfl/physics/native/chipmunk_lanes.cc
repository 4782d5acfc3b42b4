// CPU kernel of vsfl.physics.jax_sim: the same Chipmunk step, frame loop and stopping rule as
// `_chipmunk_step` / `_frames_lanes`, written for the CPU as an XLA FFI custom call.
//
// Why: XLA:CPU runs the JAX kernel as a sequence of fused loops that each stream the whole
// batch through memory, frame after frame. Here each group of `kWidth` scenes runs ALL its
// frames with its state in L1 before the next group starts, using GCC vector extensions: a
// group is kPack vectors of kNative floats, one SIMD register each (64 scenes with AVX-512,
// 32 with AVX2, 16 with SSE or NEON).
// - The narrow phase and the pre-step run one vector at a time, so that their working set (the
//   contact slots being filled) stays in registers; a block that no lane of a vector touches
//   only ages.
// - The sequential-impulse solver is one long chain of dependent operations per vector; it
//   interleaves the kPack = 4 vectors' independent chains to keep the vector units busy
//   (see solve_vectors). A slot that no lane of a vector uses is skipped: its
//   impulses and its normal are exactly zero, so it would change nothing.
// - Scenes whose ball is at rest are finished in closed form after one frame (see run_call).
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
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Floats per SIMD register of the target: with wider vectors GCC splits each operation, and the
// solver's interleaved chains then need more registers than the CPU has (measured here, same
// bits: built for AVX2, 8 lanes ran 38.8 M frames/s against 12.6 M with 16).
#if defined(__AVX512F__)
constexpr int kNative = 16;  // AVX-512
constexpr char kInstructionSet[] = "AVX-512";
#elif defined(__AVX__)
constexpr int kNative = 8;  // AVX, AVX2
#if defined(__AVX2__)
constexpr char kInstructionSet[] = "AVX2";
#else
constexpr char kInstructionSet[] = "AVX";
#endif
#else
constexpr int kNative = 4;  // SSE, NEON
constexpr char kInstructionSet[] = "SSE/NEON (128-bit)";
#endif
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

// The lanes of one group: which lane of the call each of its kWidth lanes is. `count` of them
// are valid; a partial group repeats its last valid lane and stores only the valid ones.
struct LaneMap {
  alignas(64) int32_t lane[kWidth];
  int64_t count;
  bool contiguous;  // kWidth valid lanes, consecutive from lane[0]

  static LaneMap consecutive(int64_t first, int64_t count) {
    LaneMap map;
    for (int l = 0; l < kWidth; ++l) map.lane[l] = static_cast<int32_t>(first + std::min<int64_t>(l, count - 1));
    map.count = count;
    map.contiguous = count == kWidth;
    return map;
  }
  static LaneMap listed(const int32_t* index, int64_t count) {
    LaneMap map;
    for (int l = 0; l < kWidth; ++l) map.lane[l] = index[std::min<int64_t>(l, count - 1)];
    map.count = count;
    map.contiguous = false;
    return map;
  }
};

// Element l of `v` := row[map.lane[l]], for vector `g` of a group (AVX-512: one gather).
template <typename H, typename T>
inline void gather_vector(H& v, const T* row, const LaneMap& map, int g) {
#if defined(__AVX512F__)
  static_assert(sizeof(H) == sizeof(__m512i) && sizeof(T) == 4, "16 lanes of 4 bytes per vector");
  const __m512i index = _mm512_load_si512(map.lane + g * kNative);
  const __m512i values = _mm512_i32gather_epi32(index, row, 4);
  std::memcpy(&v, &values, sizeof(H));
#else
  for (int l = 0; l < kNative; ++l) v[l] = row[map.lane[g * kNative + l]];
#endif
}

template <typename V, typename T>
inline V load(const T* row, const LaneMap& map) {
  V v;
  if (map.contiguous) {
    std::memcpy(&v, row + map.lane[0], sizeof(V));
  } else {
    for (int g = 0; g < kPack; ++g) gather_vector(v.h[g], row, map, g);
  }
  return v;
}

template <typename V, typename T>
inline void store(T* row, const LaneMap& map, V v) {
  if (map.contiguous) {
    std::memcpy(row + map.lane[0], &v, sizeof(V));
    return;
  }
  for (int g = 0; g < kPack; ++g) {
    const int64_t valid = std::min<int64_t>(kNative, map.count - g * kNative);
    if (valid <= 0) break;
#if defined(__AVX512F__)
    const __mmask16 mask = valid == kNative ? 0xFFFF : static_cast<__mmask16>((1u << valid) - 1);
    __m512i values;
    std::memcpy(&values, &v.h[g], sizeof(values));
    _mm512_mask_i32scatter_epi32(row, mask, _mm512_load_si512(map.lane + g * kNative), values, 4);
#else
    for (int l = 0; l < valid; ++l) row[map.lane[g * kNative + l]] = v.h[g][l];
#endif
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

// One SIMD vector of kNative lanes: the operations of the Pack helpers above, per vector.
inline hf hsplat(float a) { return hf{} + a; }
inline hi hsplati(int32_t a) { return hi{} + a; }
inline hf hsel(hi mask, hf a, hf b) { return mask ? a : b; }
inline hi hseli(hi mask, hi a, hi b) { return mask ? a : b; }
inline hf hmax(hf a, hf b) { return a > b ? a : b; }  // jnp.maximum for non-NaN inputs (MAXPS)
inline hf hmin(hf a, hf b) { return a < b ? a : b; }
inline hf hsqrt(hf a) {
  hf r;
  for (int l = 0; l < kNative; ++l) r[l] = std::sqrt(a[l]);
  return r;
}
inline bool hany(hi mask) {
#if defined(__AVX512F__)
  static_assert(sizeof(hi) == sizeof(__m512i), "one AVX-512 register per vector");
  return _mm512_test_epi32_mask(reinterpret_cast<__m512i>(mask), reinterpret_cast<__m512i>(mask)) != 0;
#else
  int32_t bits = 0;
  for (int l = 0; l < kNative; ++l) bits |= mask[l];
  return bits != 0;
#endif
}

// What the narrow phase and pre-step of one vector hand to the solver and the write-back.
struct VectorContacts {
  hf nx[kMaxSlots], ny[kMaxSlots], bias[kMaxSlots], bounce[kMaxSlots], jn[kMaxSlots], jt[kMaxSlots];
  hi used[kMaxSlots];
  hi rank[kMaxBlocks];  // slot of each block per lane (-1: not touching); valid for `touched` blocks
  uint32_t touched;     // bit i: block i touches the ball in at least one lane of the vector
  bool live[kMaxSlots]; // slot k is used in at least one lane of the vector
};

// Steps 1-5 of one Chipmunk step (see chipmunk_step) for vector g of the group.
template <int slots, bool unit_mass>
inline void collide_vector(Group& s, const GroupScene& c, const Settings& cfg, const BlockList& present, int g,
                           VectorContacts& out) {
  const hf zero = hsplat(0.0f), one = hsplat(1.0f);
  const hf dt = c.dt.h[g];
  const hf inv_mass = c.inv_mass.h[g];
  auto by_inv_mass = [&inv_mass](hf x) { return unit_mass ? x : x * inv_mass; };

  // 1. Positions, with last step's velocity and bias velocity.
  const hf x = s.x.h[g] + (s.vx.h[g] + s.bvx.h[g]) * dt;
  const hf y = s.y.h[g] + (s.vy.h[g] + s.bvy.h[g]) * dt;
  s.x.h[g] = x;
  s.y.h[g] = y;
  s.angle.h[g] = s.angle.h[g] + (s.w.h[g] + s.bw.h[g]) * dt;

  // 2. Narrow phase and slot assignment (touching blocks of lowest index first).
  hf slot_dx[kMaxSlots], slot_dy[kMaxSlots], slot_dsq[kMaxSlots], slot_jn[kMaxSlots], slot_jt[kMaxSlots];
  hf slot_sdx[kMaxSlots], slot_sdy[kMaxSlots];
  hi slot_warm[kMaxSlots], used[kMaxSlots];
  for (int k = 0; k < slots; ++k) {
    slot_dx[k] = slot_dy[k] = slot_dsq[k] = slot_jn[k] = slot_jt[k] = slot_sdx[k] = slot_sdy[k] = zero;
    slot_warm[k] = used[k] = hsplati(0);
  }
  hi count = hsplati(0);
  const hf min_dist = c.min_dist.h[g];
  const hf min_dist_sq = min_dist * min_dist;
  const hi never = hsplati(static_cast<int32_t>(cfg.never_touched));
  const hi persistence = hsplati(static_cast<int32_t>(cfg.persistence));
  out.touched = 0;
  for (int b = 0; b < present.count; ++b) {
    const int i = present.index[b];
    const hf ax = c.ax[i].h[g], ay = c.ay[i].h[g], dx = c.dx[i].h[g], dy = c.dy[i].h[g];
    hf t = (dx * (x - ax) + dy * (y - ay)) * c.inv_length_sq[i].h[g];
    t = hmin(hmax(t, zero), one);
    const hf delta_x = ax + dx * t - x;
    const hf delta_y = ay + dy * t - y;
    const hf dist_sq = delta_x * delta_x + delta_y * delta_y;
    const hi touching = (s.active[i].h[g] != 0) & (dist_sq < min_dist_sq);
    hi age = s.age[i].h[g] + 1;
    age = hseli(age < never, age, never);
    if (!hany(touching)) {  // no lane touches: no slot changes
      s.age[i].h[g] = age;
      continue;
    }
    out.touched |= 1u << i;
    const hi keep = age <= persistence;
    const hf cached_jn = hsel(keep, s.jn[i].h[g], zero);
    const hf cached_jt = hsel(keep, s.jt[i].h[g], zero);
    const hi warm = age == 1;
    const hi rank = hseli(touching, count, hsplati(-1));
    out.rank[i] = rank;
    count = count - touching;  // touching is -1 where true
    for (int k = 0; k < slots; ++k) {
      const hi mine = rank == k;
      slot_dx[k] = hsel(mine, delta_x, slot_dx[k]);
      slot_dy[k] = hsel(mine, delta_y, slot_dy[k]);
      slot_dsq[k] = hsel(mine, dist_sq, slot_dsq[k]);
      slot_jn[k] = hsel(mine, cached_jn, slot_jn[k]);
      slot_jt[k] = hsel(mine, cached_jt, slot_jt[k]);
      slot_sdx[k] = hsel(mine, dx, slot_sdx[k]);
      slot_sdy[k] = hsel(mine, dy, slot_sdy[k]);
      slot_warm[k] = slot_warm[k] | (mine & warm);
      used[k] = used[k] | mine;
    }
    s.age[i].h[g] = hseli(touching, hsplati(0), age);
  }
  for (int b = 0; b < present.absent_count; ++b) {
    const int i = present.absent[b];
    const hi age = s.age[i].h[g] + 1;
    s.age[i].h[g] = hseli(age < never, age, never);
  }

  // 3. Pre-step each slot that some lane uses (an unused slot changes nothing in steps 5-6:
  //    its impulses are zero and so is its normal, exactly).
  const hf vx = s.vx.h[g], vy = s.vy.h[g];
  for (int k = 0; k < slots; ++k) {
    out.used[k] = used[k];
    out.live[k] = hany(used[k]);
    if (!out.live[k]) continue;
    const hf dist = hsqrt(slot_dsq[k]);
    const hi safe = dist > zero;
    const hf inv_dist = one / hsel(safe, dist, one);
    hf nx = slot_dx[k] * inv_dist, ny = slot_dy[k] * inv_dist;
    if (hany(~safe)) {  // a ball centre on the segment (or an unused lane): the segment's normal
      const hf inv_seg = one / hsqrt(hmax(slot_sdx[k] * slot_sdx[k] + slot_sdy[k] * slot_sdy[k], hsplat(1e-12f)));
      nx = hsel(safe, nx, slot_sdy[k] * inv_seg);
      ny = hsel(safe, ny, -slot_sdx[k] * inv_seg);
    }
    const hf separation = dist - min_dist;
    out.nx[k] = nx;
    out.ny[k] = ny;
    out.bias[k] = -c.bias_coef.h[g] * hmin(zero, separation + c.slop.h[g]) / dt;
    out.bounce[k] = -(vx * nx + vy * ny) * c.elasticity.h[g];
    out.jn[k] = slot_jn[k];
    out.jt[k] = slot_jt[k];
  }

  // 4. Velocities.
  hf new_vx = vx + c.gx.h[g] * dt;
  hf new_vy = vy + c.gy.h[g] * dt;
  hf w = s.w.h[g];
  s.bvx.h[g] = zero;
  s.bvy.h[g] = zero;
  s.bw.h[g] = zero;

  // 5. Warm start.
  const hf spin = c.spin.h[g];
  for (int k = 0; k < slots; ++k) {
    if (!out.live[k]) continue;
    const hi on = used[k] & slot_warm[k];
    const hf jn_k = hsel(on, slot_jn[k], zero), jt_k = hsel(on, slot_jt[k], zero);
    new_vx = new_vx - by_inv_mass(out.nx[k] * jn_k - out.ny[k] * jt_k);
    new_vy = new_vy - by_inv_mass(out.ny[k] * jn_k + out.nx[k] * jt_k);
    w = w - spin * jt_k;
  }
  s.vx.h[g] = new_vx;
  s.vy.h[g] = new_vy;
  s.w.h[g] = w;
}

// Step 6 for the kPack vectors of the group, their dependency chains interleaved (measured with
// AVX-512, a 300-frame call: all four at once 7% faster than two pairs, 1.3x faster than one
// at a time).
template <int slots, bool unit_mass>
inline void solve_vectors(Group& s, const GroupScene& c, const Settings& cfg, VectorContacts* ct) {
  const hf zero = hsplat(0.0f);
  hf vx[kPack], vy[kPack], w[kPack], bvx[kPack], bvy[kPack];
  hf jn[slots][kPack], jt[slots][kPack], jb[slots][kPack];
  for (int p = 0; p < kPack; ++p) {
    vx[p] = s.vx.h[p];
    vy[p] = s.vy.h[p];
    w[p] = s.w.h[p];
    bvx[p] = bvy[p] = zero;
    for (int k = 0; k < slots; ++k) {
      jn[k][p] = ct[p].jn[k];
      jt[k][p] = ct[p].jt[k];
      jb[k][p] = zero;
    }
  }
  for (int64_t it = 0; it < cfg.iterations; ++it) {
    for (int k = 0; k < slots; ++k) {
#pragma GCC unroll 8
      for (int p = 0; p < kPack; ++p) {
        const VectorContacts& q = ct[p];
        if (!q.live[k]) continue;
        const hf mass = c.mass.h[p], inv_mass = c.inv_mass.h[p];
        auto by_mass = [&mass](hf x) { return unit_mass ? x : x * mass; };
        auto by_inv_mass = [&inv_mass](hf x) { return unit_mass ? x : x * inv_mass; };
        const hf nx = q.nx[k], ny = q.ny[k];
        const hf v_n = vx[p] * nx + vy[p] * ny;
        const hf v_t = vy[p] * nx - vx[p] * ny + c.radius.h[p] * w[p];
        const hf jn_new = hmax(jn[k][p] + by_mass(v_n - q.bounce[k]), zero);
        const hf jt_max = c.friction.h[p] * jn_new;
        const hf jt_new = hmin(hmax(jt[k][p] + v_t * c.tangent_mass.h[p], -jt_max), jt_max);
        const hf djn = hsel(q.used[k], jn_new - jn[k][p], zero);
        const hf djt = hsel(q.used[k], jt_new - jt[k][p], zero);
        const hf jb_new = hmax(jb[k][p] + by_mass(q.bias[k] + bvx[p] * nx + bvy[p] * ny), zero);
        const hf djb = hsel(q.used[k], jb_new - jb[k][p], zero);
        vx[p] = vx[p] - by_inv_mass(nx * djn - ny * djt);
        vy[p] = vy[p] - by_inv_mass(ny * djn + nx * djt);
        w[p] = w[p] - c.spin.h[p] * djt;
        bvx[p] = bvx[p] - by_inv_mass(nx * djb);
        bvy[p] = bvy[p] - by_inv_mass(ny * djb);
        jn[k][p] = jn[k][p] + djn;
        jt[k][p] = jt[k][p] + djt;
        jb[k][p] = jb[k][p] + djb;
      }
    }
  }
  for (int p = 0; p < kPack; ++p) {
    s.vx.h[p] = vx[p];
    s.vy.h[p] = vy[p];
    s.w.h[p] = w[p];
    s.bvx.h[p] = bvx[p];
    s.bvy.h[p] = bvy[p];
    for (int k = 0; k < slots; ++k) {
      ct[p].jn[k] = jn[k][p];
      ct[p].jt[k] = jt[k][p];
    }
  }
}

// One Chipmunk step of length scene.dt: see the module docstring of jax_sim.py. Steps 1-5 run
// vector by vector (their working set fits in registers); the solver interleaves the vectors.
// `unit_mass`: every scene of the group has ball mass 1, so the products by the mass and by its
// inverse (exactly 1) are left out; x * 1.0f == x, so the results are the same bits.
template <int slots, bool unit_mass>
inline void chipmunk_step(Group& s, const GroupScene& c, const Settings& cfg, const BlockList& present) {
  VectorContacts ct[kPack];
  bool any_live = false;
  for (int g = 0; g < kPack; ++g) {
    collide_vector<slots, unit_mass>(s, c, cfg, present, g, ct[g]);
    for (int k = 0; k < slots; ++k) any_live = any_live || ct[g].live[k];
  }
  if (!any_live) return;
  solve_vectors<slots, unit_mass>(s, c, cfg, ct);

  // Write the slots' accumulated impulses back to their blocks.
  for (int g = 0; g < kPack; ++g) {
    const VectorContacts& q = ct[g];
    for (uint32_t bits = q.touched; bits != 0; bits &= bits - 1) {
      const int i = __builtin_ctz(bits);
      for (int k = 0; k < slots; ++k) {
        if (!q.live[k]) continue;
        const hi mine = q.rank[i] == k;
        s.jn[i].h[g] = hsel(mine, q.jn[k], s.jn[i].h[g]);
        s.jt[i].h[g] = hsel(mine, q.jt[k], s.jt[i].h[g]);
      }
    }
  }
}

// The arrays of a call (see the contract at the top).
struct CallArrays {
  Rows<const float> ball, jn, jt;
  Rows<const int32_t> age, active;
  Rows<const float> scene;
  const float* radius;
  Rows<const float> params;
  const int32_t* budget;
  const float* floor;
  Rows<float> ball_out, jn_out, jt_out;
  Rows<int32_t> age_out;
  int32_t* frames_out;
};

inline vi same_bits(const vf& a, const vf& b) {
  vi r;
  for (int g = 0; g < kPack; ++g) r.h[g] = reinterpret_cast<const hi&>(a.h[g]) == reinterpret_cast<const hi&>(b.h[g]);
  return r;
}

// Run frames [frame_begin, frame_end) of the group `map`. With `first_pass`, the state comes from
// the inputs, frames_out is set and `at_rest` (per lane of the call) tells whether the ball's
// first frame left its whole state unchanged (see run_call); else the state comes from the
// results and frames_out is added to.
template <int slots>
void run_group(const LaneMap& map, int64_t frame_begin, int64_t frame_end, bool first_pass, const Settings& cfg,
               const CallArrays& a, uint8_t* at_rest) {
  const int n = static_cast<int>(cfg.blocks);
  const Rows<const float> ball{first_pass ? a.ball.data : a.ball_out.data, a.ball.lanes};
  const Rows<const float> jn{first_pass ? a.jn.data : a.jn_out.data, a.jn.lanes};
  const Rows<const float> jt{first_pass ? a.jt.data : a.jt_out.data, a.jt.lanes};
  const Rows<const int32_t> age{first_pass ? a.age.data : a.age_out.data, a.age.lanes};
  Group s;
  GroupScene c;
  vf* ball_fields[9] = {&s.x, &s.y, &s.vx, &s.vy, &s.angle, &s.w, &s.bvx, &s.bvy, &s.bw};
  for (int f = 0; f < 9; ++f) *ball_fields[f] = load<vf>(ball.row(f), map);
  for (int i = 0; i < n; ++i) {
    s.jn[i] = load<vf>(jn.row(i), map);
    s.jt[i] = load<vf>(jt.row(i), map);
    s.age[i] = load<vi>(age.row(i), map);
    s.active[i] = load<vi>(a.active.row(i), map);
    c.ax[i] = load<vf>(a.scene.row(0 * n + i), map);
    c.ay[i] = load<vf>(a.scene.row(1 * n + i), map);
    c.dx[i] = load<vf>(a.scene.row(2 * n + i), map);
    c.dy[i] = load<vf>(a.scene.row(3 * n + i), map);
    c.inv_length_sq[i] = load<vf>(a.scene.row(4 * n + i), map);
  }
  c.radius = load<vf>(a.radius, map);
  vf* param_fields[9] = {&c.dt, &c.gx, &c.gy, &c.friction, &c.elasticity, &c.mass, &c.block_radius, &c.slop,
                         &c.bias_coef};
  for (int f = 0; f < 9; ++f) *param_fields[f] = load<vf>(a.params.row(f), map);
  // 1 - bias^dt, computed once per distinct (bias, dt) in the group (usually one pair).
  float last_bias = std::nanf(""), last_dt = std::nanf(""), last_coef = 0.0f;
  for (int l = 0; l < kWidth; ++l) {
    const float bias = c.bias_coef.get(l), dt = c.dt.get(l);
    if (!(bias == last_bias && dt == last_dt)) {
      last_bias = bias;
      last_dt = dt;
      last_coef = 1.0f - std::pow(bias, dt);
    }
    c.bias_coef.set(l, last_coef);
  }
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
  const vi frame_budget = load<vi>(a.budget, map);
  const vf floor_y = load<vf>(a.floor, map);

  vi frames_run = splati(0);
  for (int64_t frame = frame_begin; frame < frame_end; ++frame) {
    const vi running = (splati(static_cast<int32_t>(frame)) < frame_budget) & (s.y <= floor_y);
    // Step the group in place; a stopped scene gets its ball back (its contact cache keeps
    // the new values, as in the JAX kernel).
    vf before[9];
    for (int f = 0; f < 9; ++f) before[f] = *ball_fields[f];
    const bool detect = first_pass && at_rest != nullptr && frame == frame_begin;
    vf jn_before[kMaxBlocks], jt_before[kMaxBlocks];
    vi touched_before[kMaxBlocks];
    if (detect) {
      for (int i = 0; i < n; ++i) {
        jn_before[i] = s.jn[i];
        jt_before[i] = s.jt[i];
        touched_before[i] = s.age[i] == 0;
      }
    }
    for (int64_t sub = 0; sub < cfg.substeps; ++sub) {
      if (unit_mass) {
        chipmunk_step<slots, true>(s, c, cfg, present);
      } else {
        chipmunk_step<slots, false>(s, c, cfg, present);
      }
    }
    if (detect) {
      vi rest = splati(-1);
      for (int f = 0; f < 9; ++f) rest = rest & same_bits(*ball_fields[f], before[f]);
      for (int i = 0; i < n; ++i) {
        rest = rest & same_bits(s.jn[i], jn_before[i]) & same_bits(s.jt[i], jt_before[i]) &
               ((s.age[i] == 0) == touched_before[i]);
      }
      for (int l = 0; l < map.count; ++l) at_rest[map.lane[l]] = rest.get(l) != 0;
    }
    for (int f = 0; f < 9; ++f) *ball_fields[f] = select(running, *ball_fields[f], before[f]);
    frames_run = frames_run - running;
  }

  for (int f = 0; f < 9; ++f) store<vf>(a.ball_out.row(f), map, *ball_fields[f]);
  for (int i = 0; i < n; ++i) {
    store<vf>(a.jn_out.row(i), map, s.jn[i]);
    store<vf>(a.jt_out.row(i), map, s.jt[i]);
    store<vi>(a.age_out.row(i), map, s.age[i]);
  }
  if (!first_pass) frames_run = frames_run + load<vi>(static_cast<const int32_t*>(a.frames_out), map);
  store<vi>(a.frames_out, map, frames_run);
}

// Balls at rest. When one frame leaves a scene's whole state unchanged, bit for bit (the ball,
// every block's cached impulses, and which blocks touch), every later frame of the call computes
// the same operations on the same values, so it leaves the state unchanged too: what a step
// computes depends on the floats and, through the contact cache (warm start, persistence), on
// which blocks touched in the step before; blocks that do not touch only age. Elimination cannot
// change during a call. (With substeps > 1 a block touched inside a frame but not at its end
// carries an age that the test above does not see, so the shortcut is taken with one substep.)
// So after the first frame, the scenes at rest are finished in closed form (the frames they
// still run, and the capped ages of the blocks they do not touch), and the others are gathered
// into dense groups for the remaining frames, ordered by how many blocks their ball touches: a
// group of balls in flight skips the solver, one of balls on one block skips slot 1. The
// results are the same bits as running every scene through every frame
// (tests/test_native_kernel.py checks it).
template <int slots>
void run_call(const Settings& cfg, const CallArrays& a, int64_t lanes) {
  auto run_consecutive_groups = [&](int64_t frame_end, uint8_t* at_rest) {
    for (int64_t lane0 = 0; lane0 < lanes; lane0 += kWidth) {
      run_group<slots>(LaneMap::consecutive(lane0, std::min<int64_t>(kWidth, lanes - lane0)), 0, frame_end, true,
                       cfg, a, at_rest);
    }
  };
  if (cfg.max_frames < 2 || cfg.substeps != 1 || lanes == 0) {
    run_consecutive_groups(cfg.max_frames, nullptr);
    return;
  }
  thread_local std::vector<uint8_t> at_rest;
  at_rest.assign(lanes, 0);
  run_consecutive_groups(1, at_rest.data());

  // At rest: the frames a scene still runs, and the ages of the blocks it does not touch.
  // Moving: grouped by how many blocks their ball touches now, so that a group whose balls are
  // all in flight skips the solver, and one whose balls touch one block each skips slot 1.
  thread_local std::vector<int32_t> by_contacts[3], moving;
  for (auto& bucket : by_contacts) bucket.clear();
  const int64_t later = cfg.max_frames - 1;
  const int32_t never = static_cast<int32_t>(cfg.never_touched);
  for (int64_t lane = 0; lane < lanes; ++lane) {
    if (!at_rest[lane]) {
      int touching = 0;
      for (int64_t i = 0; i < cfg.blocks; ++i) touching += a.age_out.row(i)[lane] == 0;
      by_contacts[std::min(touching, 2)].push_back(static_cast<int32_t>(lane));
      continue;
    }
    if (a.ball_out.row(1)[lane] <= a.floor[lane]) {
      const int64_t budget = std::min<int64_t>(a.budget[lane], cfg.max_frames);
      a.frames_out[lane] += static_cast<int32_t>(std::max<int64_t>(0, budget - 1));
    }
    for (int64_t i = 0; i < cfg.blocks; ++i) {
      int32_t& block_age = a.age_out.row(i)[lane];
      if (block_age != 0) block_age = static_cast<int32_t>(std::min<int64_t>(block_age + later, never));
    }
  }
  moving.clear();
  for (const auto& bucket : by_contacts) moving.insert(moving.end(), bucket.begin(), bucket.end());
  const int64_t count = static_cast<int64_t>(moving.size());
  const int32_t* index = moving.data();
  for (int64_t first = 0; first < count; first += kWidth) {
    run_group<slots>(LaneMap::listed(index + first, std::min<int64_t>(kWidth, count - first)), 1, cfg.max_frames, false, cfg,
                     a, nullptr);
  }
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
  const CallArrays a{{ball.typed_data(), lanes}, {jn.typed_data(), lanes}, {jt.typed_data(), lanes},
                     {age.typed_data(), lanes}, {active.typed_data(), lanes}, {scene.typed_data(), lanes},
                     radius.typed_data(), {params.typed_data(), lanes}, budget.typed_data(), floor.typed_data(),
                     {ball_out->typed_data(), lanes}, {jn_out->typed_data(), lanes}, {jt_out->typed_data(), lanes},
                     {age_out->typed_data(), lanes}, frames_out->typed_data()};
  auto* call = slots == 1 ? run_call<1> : slots == 2 ? run_call<2> : slots == 3 ? run_call<3> : run_call<4>;
  call(cfg, a, lanes);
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

// The vector instruction set this library was compiled for (what `vsfl bench` reports).
extern "C" const char* VsflInstructionSet() { return kInstructionSet; }
