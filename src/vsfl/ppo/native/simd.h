// SIMD helpers of the towers kernel (the calls are listed in calls.h): 16-float vectors on the
// target's registers, their loads, stores and broadcasts, tanh and the activations, and the
// 16 x 16 transposes of the lane-block layout. No XLA here.

#ifndef VSFL_PPO_NATIVE_SIMD_H_
#define VSFL_PPO_NATIVE_SIMD_H_

#include <algorithm>
#include <cstdint>
#include <cstring>

namespace vsfl {

// Register tiles are sized for the target's registers. The code works in 16-float vectors
// (v16): one register each with AVX-512 (32 registers), two with AVX/AVX2 and four with SSE/NEON
// (16 registers). A tile of accumulators sized for AVX-512 spills on a CPU without it, so each
// tile (encoders.cc, tower.cc, dense.cc) takes its shape from these constants. The shape only
// changes which outputs are computed together, never the order in which an output's terms are
// summed: every build computes the same arithmetic (and the AVX2 and AVX-512 builds, both with
// FMA, the same bits).
#if defined(__AVX512F__)
constexpr int kNative = 16;        // floats per SIMD register
constexpr int kColumnGroup = 16;   // outputs per accumulator group of a lane-block layer
constexpr int kTileRows = 6;       // rows of a dense register tile
constexpr int kTileVectors = 4;    // registers across a dense register tile (6 x 64 floats)
constexpr int kDenseColumns = 8;   // outputs per group of the inference MLP, two lane blocks at once
constexpr int64_t kDenseRows = 1 << 30;  // inputs per pass of the inference MLP (all)
constexpr int kOuterA = 4, kOuterB = 4, kOuterB1 = 4;  // per-lane outer-product tiles
constexpr char kInstructionSet[] = "AVX-512";
#elif defined(__AVX__)
constexpr int kNative = 8;
constexpr int kColumnGroup = 4;
constexpr int kTileRows = 6;
constexpr int kTileVectors = 2;    // 6 x 16 floats: 12 of the 16 AVX registers
constexpr int kDenseColumns = 2;
constexpr int64_t kDenseRows = 64;
constexpr int kOuterA = 2, kOuterB = 2, kOuterB1 = 1;
#if defined(__AVX2__)
constexpr char kInstructionSet[] = "AVX2";
#else
constexpr char kInstructionSet[] = "AVX";
#endif
#else
constexpr int kNative = 4;
constexpr int kColumnGroup = 2;
constexpr int kTileRows = 6;
constexpr int kTileVectors = 2;    // 6 x 8 floats: 12 of the 16 SSE registers
constexpr int kDenseColumns = 1;
constexpr int64_t kDenseRows = 64;
constexpr int kOuterA = 1, kOuterB = 2, kOuterB1 = 1;
constexpr char kInstructionSet[] = "SSE/NEON (128-bit)";
#endif
constexpr int kTileColumns = kNative * kTileVectors;

// One SIMD register of floats (of int32 lanes).
typedef float vn __attribute__((vector_size(kNative * sizeof(float))));
typedef int32_t vni __attribute__((vector_size(kNative * sizeof(int32_t))));
typedef float v8 __attribute__((vector_size(32)));  // storage of the 8-wide action encoder weights

// One float in every lane of a register, as one broadcast instruction.
inline vn BroadcastNative(float a) {
  const vn v = {a};
  return __builtin_shuffle(v, vni{});
}

#if defined(__AVX512F__)
// 16 floats are one register: GCC's vector extension type, with its operators, ?: on masks and
// __builtin_shuffle.
typedef vn v16;
typedef vni v16i;
inline v16 Select(v16i mask, v16 a, v16 b) { return mask ? a : b; }
inline bool Any(v16i mask) {
  int32_t bits = 0;
  for (int l = 0; l < 16; ++l) bits |= mask[l];
  return bits != 0;
}
#else
// 16 floats as kPack registers, every operator register by register. (A GCC vector type of 16
// floats on a CPU with narrower registers is kept in memory and moved piecewise: with it, the
// update ran at 15% of the matmul rate on an AVX2 CPU and the lane blocks several times slower.)
constexpr int kPack = 16 / kNative;
struct v16i {
  vni r[kPack];
};
struct v16 {
  vn r[kPack];
  float operator[](int i) const { return r[i / kNative][i % kNative]; }
  float& operator[](int i) { return reinterpret_cast<float*>(r)[i]; }
};
#define VSFL_V16_OPERATOR(op)                                                            \
  inline v16 operator op(const v16& a, const v16& b) {                                   \
    v16 c;                                                                               \
    for (int i = 0; i < kPack; ++i) c.r[i] = a.r[i] op b.r[i];                           \
    return c;                                                                            \
  }                                                                                      \
  inline v16 operator op(const v16& a, float b) {                                        \
    v16 c;                                                                               \
    for (int i = 0; i < kPack; ++i) c.r[i] = a.r[i] op b;                                \
    return c;                                                                            \
  }                                                                                      \
  inline v16 operator op(float a, const v16& b) {                                        \
    v16 c;                                                                               \
    for (int i = 0; i < kPack; ++i) c.r[i] = a op b.r[i];                                \
    return c;                                                                            \
  }                                                                                      \
  inline v16& operator op##=(v16 & a, const v16& b) {                                    \
    for (int i = 0; i < kPack; ++i) a.r[i] = a.r[i] op b.r[i];                           \
    return a;                                                                            \
  }
VSFL_V16_OPERATOR(+)
VSFL_V16_OPERATOR(-)
VSFL_V16_OPERATOR(*)
VSFL_V16_OPERATOR(/)
#undef VSFL_V16_OPERATOR
#define VSFL_V16_COMPARISON(op)                                                          \
  inline v16i operator op(const v16& a, const v16& b) {                                  \
    v16i c;                                                                              \
    for (int i = 0; i < kPack; ++i) c.r[i] = a.r[i] op b.r[i];                           \
    return c;                                                                            \
  }
VSFL_V16_COMPARISON(>)
VSFL_V16_COMPARISON(<)
VSFL_V16_COMPARISON(==)
VSFL_V16_COMPARISON(!=)
#undef VSFL_V16_COMPARISON
inline v16 operator-(const v16& a) {
  v16 c;
  for (int i = 0; i < kPack; ++i) c.r[i] = -a.r[i];
  return c;
}
inline v16i& operator|=(v16i& a, const v16i& b) {
  for (int i = 0; i < kPack; ++i) a.r[i] |= b.r[i];
  return a;
}
inline v16 Select(const v16i& mask, const v16& a, const v16& b) {
  v16 c;
  for (int i = 0; i < kPack; ++i) c.r[i] = mask.r[i] ? a.r[i] : b.r[i];
  return c;
}
inline bool Any(const v16i& mask) {
  vni bits = mask.r[0];
  for (int i = 1; i < kPack; ++i) bits |= mask.r[i];
  int32_t any = 0;
  for (int l = 0; l < kNative; ++l) any |= bits[l];
  return any != 0;
}
inline vn Select(vni mask, vn a, vn b) { return mask ? a : b; }
#endif

template <typename V>
inline V Load(const float* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}
template <typename V>
inline void Store(float* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}
// One float in every lane of a v16.
inline v16 Broadcast(float a) {
#if defined(__AVX512F__)
  return BroadcastNative(a);
#else
  v16 v;
  for (int i = 0; i < kPack; ++i) v.r[i] = BroadcastNative(a);
  return v;
#endif
}
template <typename V>
inline V Splat(float a);
template <>
inline v16 Splat<v16>(float a) {
  return Broadcast(a);
}

// tanh(x) = x P(x^2) / Q(x^2) on |x| <= 9 (beyond, tanh rounds to +-1 in float32), with P of
// degree 6 and Q of degree 3 fitted here to tanh's relative error on [0, 9] (Sanathanan-Koerner
// iterations in float64: 2.2e-8; evaluated in float32: within 3.0e-7 of tanh, about 2.5 ulp).
// The result is clamped to [-1, 1] so that 1 - tanh^2 is never negative.
template <typename V>
__attribute__((always_inline)) inline V Tanh(V x) {
  const V limit = Splat<V>(9.0f);
  x = Select(x > limit, limit, x);
  x = Select(x < -limit, -limit, x);
  const V s = x * x;
  V p = Splat<V>(-8.95379125e-14f);
  p = p * s + 5.45984383e-11f;
  p = p * s - 2.06048655e-08f;
  p = p * s + 1.12483604e-05f;
  p = p * s + 3.11298325e-03f;
  p = p * s + 1.30921051e-01f;
  p = p * s + 9.99999997e-01f;
  V q = Splat<V>(2.55926802e-04f);
  q = q * s + 2.45311674e-02f;
  q = q * s + 4.64254344e-01f;
  q = q * s + 1.0f;
  V t = x * p / q;
  const V one = Splat<V>(1.0f);
  t = Select(t > one, one, t);
  return Select(t < -one, -one, t);
}

template <bool kRelu, typename V>
__attribute__((always_inline)) inline V Activate(V x) {
  if constexpr (kRelu) {
    const V zero = {};
    return Select(x > zero, x, zero);
  } else {
    return Tanh(x);
  }
}

// d activation / d input, from the activation's output y.
template <bool kRelu, typename V>
__attribute__((always_inline)) inline V Slope(V y) {
  if constexpr (kRelu) {
    const V zero = {};
    return Select(y > zero, Splat<V>(1.0f), zero);
  } else {
    return 1.0f - y * y;
  }
}

inline v16 Max(v16 a, v16 b) { return Select(b > a, b, a); }

// ---------------------------------------------------------------------------------------------
// Lane blocks: the encoders run on kLanes samples (acting) or kLanes distinct rows (training) at
// a time with one per vector lane, so every product is a full-width multiply-add by a broadcast
// weight, the activations (and, for samples, the pool over rows) are lane-wise, and nothing is
// reduced across lanes until a chunk's weight gradients are summed. Observations, rows and
// feature (gradients) are transposed into and out of this layout 16 x 16 at a time in registers.

constexpr int kLanes = 16;

// Swaps the off-diagonal s x s blocks of every 2s x 2s block of the kNative x kNative matrix m
// (rows are registers); rounds s = kNative / 2, ..., 2, 1 together transpose it.
template <int s>
inline void TransposeRound(vn* m) {
  vni lo, hi;
  for (int l = 0; l < kNative; ++l) {
    lo[l] = (l & s) ? kNative + l - s : l;
    hi[l] = (l & s) ? kNative + l : l + s;
  }
  for (int i = 0; i < kNative; ++i) {
    if (i & s) continue;
    const vn a = m[i], b = m[i + s];
    m[i] = __builtin_shuffle(a, b, lo);
    m[i + s] = __builtin_shuffle(a, b, hi);
  }
}

template <int s>
inline void TransposeRounds(vn* m) {
  TransposeRound<s>(m);
  if constexpr (s > 1) TransposeRounds<s / 2>(m);
}

// Transposes the 16 x 16 matrix m (rows are v16): each kNative x kNative block in registers,
// the blocks then trading places.
inline void Transpose16(v16* m) {
#if defined(__AVX512F__)
  TransposeRounds<8>(m);
#else
  v16 t[16];
  for (int bi = 0; bi < kPack; ++bi)
    for (int bj = 0; bj < kPack; ++bj) {
      vn b[kNative];
      for (int q = 0; q < kNative; ++q) b[q] = m[bi * kNative + q].r[bj];
      TransposeRounds<kNative / 2>(b);
      for (int q = 0; q < kNative; ++q) t[bj * kNative + q].r[bi] = b[q];
    }
  for (int i = 0; i < 16; ++i) m[i] = t[i];
#endif
}

// rows x 16t.. of a [n][ld] block, transposed: out[c] = column 16t + c over the 16 rows (rows
// past n read as zero). `ld` floats per row; columns past `width` read as zero.
inline void LoadTransposed(const float* src, int n, int64_t ld, int width, v16* out, int columns) {
  for (int t = 0; 16 * t < columns; ++t) {
    v16 m[16];
    for (int s = 0; s < 16; ++s) {
      m[s] = v16{};
      if (s >= n) continue;
      const int c0 = 16 * t, c1 = std::min(width, c0 + 16);
      if (c1 - c0 == 16) {
        m[s] = Load<v16>(src + s * ld + c0);
      } else {
        for (int c = c0; c < c1; ++c) m[s][c - c0] = src[s * ld + c];
      }
    }
    Transpose16(m);
    for (int c = 0; c < 16; ++c) out[16 * t + c] = m[c];
  }
}

// The inverse: in[c] (column c over the samples) to rows of `columns` floats, for n samples.
inline void StoreTransposed(const v16* in, int columns, int n, int64_t ld, float* dst) {
  for (int t = 0; 16 * t < columns; ++t) {
    v16 m[16];
    for (int c = 0; c < 16; ++c) m[c] = in[16 * t + c];
    Transpose16(m);
    for (int s = 0; s < n; ++s) Store(dst + s * ld + 16 * t, m[s]);
  }
}

}  // namespace vsfl

#endif  // VSFL_PPO_NATIVE_SIMD_H_
