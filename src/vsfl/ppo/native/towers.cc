// A vsfl.ppo.networks.Tower as XLA FFI custom calls for the CPU (built and loaded by
// vsfl/ppo/native/__init__.py; see docs/ppo.md): the two shared encoders forward and backward
// (training), the whole tower forward (acting), and dense-layer weight gradients (training).
//
// A tower reads an observation of 122 floats as 12 object rows of 9 features and 7 action rows
// of 2 click coordinates. The object encoder 9 -> 32 -> 16 is applied to every row that is not
// all zero and pooled over those rows as [sum, max] (a scene without such rows pools to zeros);
// the action encoder 2 -> 8 -> 16 is applied to every action row and the 7 encodings are kept in
// slot order. The result is the tower's 144 encoder features, [sum 16, max 16, 7 x 16], exactly
// the function `vsfl.ppo.networks._encode_at_once` computes with XLA (same layout, same masks).
// Each dense layer is followed by the activation (tanh, or relu when the attribute relu is 1).
//
// Targets (every buffer float32, row-major; G = the leading "group" dims of the weights, one set
// of weights per group, e.g. one per seed under jax.vmap; B = samples per group):
//   vsfl_distinct_rows (obs [G.., B, 122]) -> the distinct-row residuals of each group's samples
//                     (object_id, object_src, action_id, action_src, counts; see "Distinct rows")
//   vsfl_encode      (obs [G.., B, 122], w1 [G.., 9, 32], b1 [G.., 32], w2 [G.., 32, 16],
//                     b2 [G.., 16], a1 [G.., 2, 8], c1 [G.., 8], a2 [G.., 8, 16], c2 [G.., 16],
//                     the 5 distinct-row residuals of obs) -> features [G.., B, 144]
//   vsfl_encode_bwd  (obs, the 8 weights, the 5 residuals, d features [G.., B, 144])
//                     -> the gradients of w1, b1, w2, b2, a1, c1, a2, c2 (shapes as the weights);
//                     the activations are recomputed (nothing else is stored between the
//                     forward and the backward call)
//   vsfl_tower_forward (obs, the 8 weights, mlp_0 kernel [G.., 144, h0], bias [G.., h0],
//                     mlp_1 kernel [G.., h0, h1], bias, head kernel [G.., h1, outputs], bias)
//                     -> outputs [G.., B, outputs]: the activation after each hidden layer, a
//                     linear head; h0, h1 multiples of 16, outputs <= 16
//   vsfl_dense_grads (x [G.., B, K], g [G.., B, N]) -> (x^T g [G.., K, N], sum of g over the B
//                     samples [G.., N]): a dense layer's weight gradients; N a multiple of 16
//   vsfl_tanh_dense_bwd (x [G.., B, K], y [G.., B, N], g [G.., B, N], kernel^T [G.., N, K])
//                     -> (dx [G.., B, K], d kernel [G.., K, N], d bias [G.., N]): the backward of
//                     y = tanh(x @ kernel + bias) given g = d loss / d y; K, N multiples of 16
// The observation gets no gradient (it is data). Ties in the max pool share the gradient
// equally among the tied rows, as jnp.max does.
//
// For training, the encoders run once per distinct object row and distinct action tuple of a
// minibatch (see "Distinct rows"), on lane blocks of 16 distinct rows; for acting (the whole
// tower), on blocks of kLanes = 16 samples with one sample per vector lane (see "Lane blocks").
// Work is cut into chunks of samples or distinct rows of one group, run on XLA's intra-op thread
// pool.
// Weight gradients are summed per chunk and the chunks are added in a fixed order, so results do
// not depend on the number of threads or on scheduling: the kernel is deterministic.
//
// tanh is computed here (not by libm) as a rational function within 3e-7 of tanh (see Tanh); its
// derivative is taken as 1 - tanh^2 from the output.

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kRows = 12;         // object rows
constexpr int kFeatures = 9;      // floats per object row
constexpr int kSlots = 7;         // action rows
constexpr int kObs = 122;         // floats per observation
constexpr int kActionsAt = kRows * kFeatures;  // 108: where the action rows start
constexpr int kH1 = 32;           // object encoder hidden width
constexpr int kE = 16;            // object encoder output width
constexpr int kHA = 8;            // action encoder hidden width
constexpr int kEA = 16;           // action encoder output width
constexpr int kFeat = 2 * kE + kSlots * kEA;  // 144
constexpr int64_t kChunk = 128;               // samples per work item

// Register tiles are sized for the target's registers. The code works in 16-float vectors
// (v16): one register each with AVX-512 (32 registers), two with AVX/AVX2 and four with SSE/NEON
// (16 registers). A tile of accumulators sized for AVX-512 spills on a CPU without it, so each
// tile below takes its shape from these constants. The shape only changes which outputs are
// computed together, never the order in which an output's terms are summed: every build computes
// the same arithmetic (and the AVX2 and AVX-512 builds, both with FMA, the same bits).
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

// The weights of one group. The vector layout (w1[k] is input k's row of W1, 32 floats = 2
// vectors) is also read as plain row-major float arrays by the lane-block code below.
struct Weights {
  v16 w1[kFeatures][2];
  v16 b1[2];
  v16 w2[kH1];       // row j of W2 (16 floats)
  v16 b2;
  v8 a1[2];          // row i of A1 (8 floats)
  v8 c1;
  v16 a2[kHA];       // row j of A2 (16 floats)
  v16 c2;
  const float* W1() const { return reinterpret_cast<const float*>(w1); }  // [9][32]
  const float* B1() const { return reinterpret_cast<const float*>(b1); }  // [32]
  const float* W2() const { return reinterpret_cast<const float*>(w2); }  // [32][16]
  const float* B2() const { return reinterpret_cast<const float*>(&b2); }
  const float* A1() const { return reinterpret_cast<const float*>(a1); }  // [2][8]
  const float* C1() const { return reinterpret_cast<const float*>(&c1); }
  const float* A2() const { return reinterpret_cast<const float*>(a2); }  // [8][16]
  const float* C2() const { return reinterpret_cast<const float*>(&c2); }
};

struct WeightPointers {
  const float *w1, *b1, *w2, *b2, *a1, *c1, *a2, *c2;
};

void LoadWeights(const WeightPointers& p, int64_t g, Weights& w) {
  std::memcpy(w.w1, p.w1 + g * kFeatures * kH1, sizeof(w.w1));
  std::memcpy(w.b1, p.b1 + g * kH1, sizeof(w.b1));
  std::memcpy(w.w2, p.w2 + g * kH1 * kE, sizeof(w.w2));
  std::memcpy(&w.b2, p.b2 + g * kE, sizeof(w.b2));
  std::memcpy(w.a1, p.a1 + g * 2 * kHA, sizeof(w.a1));
  std::memcpy(&w.c1, p.c1 + g * kHA, sizeof(w.c1));
  std::memcpy(w.a2, p.a2 + g * kHA * kEA, sizeof(w.a2));
  std::memcpy(&w.c2, p.c2 + g * kEA, sizeof(w.c2));
}

// ---------------------------------------------------------------------------------------------
// Lane blocks: the encoders run on kLanes samples (acting) or kLanes distinct rows (training) at
// a time with one per vector lane, so every product is a full-width multiply-add by a broadcast
// weight, the activations (and, for samples, the pool over rows) are lane-wise, and nothing is
// reduced across lanes until a chunk's weight gradients are summed. Observations, rows and
// feature (gradients) are transposed into and out of this layout 16 x 16 at a time in registers.

constexpr int kLanes = 16;
constexpr int kPadded = 128;  // an observation padded to whole vectors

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

// The observations of one block, samples in lanes.
struct LaneInput {
  v16 x[kPadded];          // x[f]: observation float f of every sample
  v16i present[kRows];     // object row r is not all zero
  v16i has_rows;           // the sample has at least one present row
  bool row_any[kRows];     // some sample of the block has row r
};

void LoadLanes(const float* obs, int n, LaneInput& in) {
  LoadTransposed(obs, n, kObs, kObs, in.x, kPadded);
  const v16 zero = {};
  in.has_rows = v16i{};
  for (int r = 0; r < kRows; ++r) {
    v16i p = in.x[r * kFeatures] != zero;
    for (int k = 1; k < kFeatures; ++k) p |= in.x[r * kFeatures + k] != zero;
    in.present[r] = p;
    in.has_rows |= p;
    in.row_any[r] = Any(p);
  }
}

// The second layer of either encoder on a lane block: z[0..16) = act(B + sum_j h[j] W[j][.]) for
// kIn hidden activations h and W [kIn][16] row-major (both encoders output 16 floats).
template <bool kRelu, int kIn>
inline void EncodingLayer(const v16* h, const float* W, const float* B, v16* z) {
  static_assert(kE == 16 && kEA == 16, "both encoders output 16 floats");
  for (int u0 = 0; u0 < 16; u0 += kColumnGroup) {
    v16 acc[kColumnGroup];
    for (int u = 0; u < kColumnGroup; ++u) acc[u] = Splat<v16>(B[u0 + u]);
    for (int j = 0; j < kIn; ++j) {
      const v16 hj = h[j];
      for (int u = 0; u < kColumnGroup; ++u) acc[u] += hj * W[j * 16 + u0 + u];
    }
    for (int u = 0; u < kColumnGroup; ++u) z[u0 + u] = Activate<kRelu>(acc[u]);
  }
}

// One block of 16 object rows, one row per lane (x[k]: feature k of every row): the hidden
// activations h[0..32) and the encodings z[0..16) of the object encoder.
template <bool kRelu>
inline void ObjectRowLanes(const Weights& w, const v16* x, v16* h, v16* z) {
  const float *W1 = w.W1(), *B1 = w.B1();
  for (int j0 = 0; j0 < kH1; j0 += kColumnGroup) {
    v16 acc[kColumnGroup];
    for (int j = 0; j < kColumnGroup; ++j) acc[j] = Splat<v16>(B1[j0 + j]);
    for (int k = 0; k < kFeatures; ++k) {
      const v16 xk = x[k];
      for (int j = 0; j < kColumnGroup; ++j) acc[j] += xk * W1[k * kH1 + j0 + j];
    }
    for (int j = 0; j < kColumnGroup; ++j) h[j0 + j] = Activate<kRelu>(acc[j]);
  }
  EncodingLayer<kRelu, kH1>(h, w.W2(), w.B2(), z);
}

// One block of 16 action-row tuples (the 7 click points of a scene), one tuple per lane
// (pts[2a], pts[2a + 1]: point a of every tuple): the hidden activations u[a][0..8) (when u is
// not null) and the encodings za[a * 16 + v] of the action encoder, slot by slot.
template <bool kRelu>
inline void ActionLanes(const Weights& w, const v16* pts, v16 (*u)[kHA], v16* za) {
  const float *A1 = w.A1(), *C1 = w.C1(), *A2 = w.A2(), *C2 = w.C2();
  for (int a = 0; a < kSlots; ++a) {
    const v16 p0 = pts[2 * a], p1 = pts[2 * a + 1];
    v16 u_local[kHA];
    v16* uu = u ? u[a] : u_local;
    for (int j = 0; j < kHA; ++j) uu[j] = Activate<kRelu>(C1[j] + p0 * A1[j] + p1 * A1[kHA + j]);
    EncodingLayer<kRelu, kHA>(uu, A2, C2, za + a * kEA);
  }
}

// feat[0..144): the encoder features of a block of 16 samples, one sample per lane (column-wise).
template <bool kRelu>
void ForwardLanes(const Weights& w, const LaneInput& in, v16* feat) {
  v16 sum[kE], mx[kE];
  for (int u = 0; u < kE; ++u) {
    sum[u] = v16{};
    mx[u] = Splat<v16>(-std::numeric_limits<float>::infinity());
  }
  v16 h[kH1], z[kE];
  for (int r = 0; r < kRows; ++r) {
    if (!in.row_any[r]) continue;
    ObjectRowLanes<kRelu>(w, in.x + r * kFeatures, h, z);
    const v16i p = in.present[r];
    for (int u = 0; u < kE; ++u) {
      sum[u] += Select(p, z[u], v16{});
      mx[u] = Select(p, Max(mx[u], z[u]), mx[u]);
    }
  }
  for (int u = 0; u < kE; ++u) {
    feat[u] = sum[u];
    feat[kE + u] = Select(in.has_rows, mx[u], v16{});
  }
  ActionLanes<kRelu>(w, in.x + kActionsAt, nullptr, feat + 2 * kE);
}

// Weight gradients summed over some samples, in the vector layout of Weights.
struct Grads {
  v16 w1[kFeatures][2] = {};
  v16 b1[2] = {};
  v16 w2[kH1] = {};
  v16 b2 = {};
  v8 a1[2] = {};
  v8 c1 = {};
  v16 a2[kHA] = {};
  v16 c2 = {};

  void Add(const Grads& o) {
    for (int k = 0; k < kFeatures; ++k) {
      w1[k][0] += o.w1[k][0];
      w1[k][1] += o.w1[k][1];
    }
    b1[0] += o.b1[0];
    b1[1] += o.b1[1];
    for (int j = 0; j < kH1; ++j) w2[j] += o.w2[j];
    b2 += o.b2;
    a1[0] += o.a1[0];
    a1[1] += o.a1[1];
    c1 += o.c1;
    for (int j = 0; j < kHA; ++j) a2[j] += o.a2[j];
    c2 += o.c2;
  }
};

// Weight gradients per lane (summed over the lanes at the end of a chunk).
struct LaneGrads {
  v16 w1[kFeatures][kH1];
  v16 b1[kH1];
  v16 w2[kH1][kE];
  v16 b2[kE];
  v16 a1[2][kHA];
  v16 c1[kHA];
  v16 a2[kHA][kEA];
  v16 c2[kEA];
};

// Lane i of the result: the sum of the lanes of v[i] (16 vectors).
inline v16 SumLanes16(const v16* v) {
  v16 m[16];
  for (int i = 0; i < 16; ++i) m[i] = v[i];
  Transpose16(m);
  v16 total = m[0];
  for (int l = 1; l < 16; ++l) total += m[l];
  return total;
}

// The same for n <= 16 vectors (the rest taken as zero), as n floats.
inline void SumLanes(const v16* v, int n, float* out) {
  v16 m[16];
  for (int i = 0; i < 16; ++i) m[i] = i < n ? v[i] : v16{};
  const v16 total = SumLanes16(m);
  for (int i = 0; i < n; ++i) out[i] = total[i];
}

void FoldLanes(const LaneGrads& lg, Grads& g) {
  for (int k = 0; k < kFeatures; ++k) {
    g.w1[k][0] = SumLanes16(lg.w1[k]);
    g.w1[k][1] = SumLanes16(lg.w1[k] + 16);
  }
  g.b1[0] = SumLanes16(lg.b1);
  g.b1[1] = SumLanes16(lg.b1 + 16);
  for (int j = 0; j < kH1; ++j) g.w2[j] = SumLanes16(lg.w2[j]);
  g.b2 = SumLanes16(lg.b2);
  for (int i = 0; i < 2; ++i) SumLanes(lg.a1[i], kHA, reinterpret_cast<float*>(&g.a1[i]));
  SumLanes(lg.c1, kHA, reinterpret_cast<float*>(&g.c1));
  for (int j = 0; j < kHA; ++j) g.a2[j] = SumLanes16(lg.a2[j]);
  g.c2 = SumLanes16(lg.c2);
}

// acc[a][b] += sum over the listed rows of p[row][a0 + a] * q[row][b0 + b], for an A x B tile of
// lane accumulators (p rows of stride sp vectors, q rows of stride sq vectors).
template <int A, int B>
inline void OuterTile(v16* acc, int ld, const v16* p, int sp, int a0, const v16* q, int sq, int b0, const int* rows,
                      int count) {
  v16 t[A][B];
  for (int a = 0; a < A; ++a)
    for (int b = 0; b < B; ++b) t[a][b] = acc[a * ld + b];
  for (int i = 0; i < count; ++i) {
    const v16* pr = p + rows[i] * sp + a0;
    const v16* qr = q + rows[i] * sq + b0;
    v16 qv[B];
    for (int b = 0; b < B; ++b) qv[b] = qr[b];
    for (int a = 0; a < A; ++a) {
      const v16 pv = pr[a];
      for (int b = 0; b < B; ++b) t[a][b] += pv * qv[b];
    }
  }
  for (int a = 0; a < A; ++a)
    for (int b = 0; b < B; ++b) acc[a * ld + b] = t[a][b];
}

void WriteGrads(const Grads& g, float* w1, float* b1, float* w2, float* b2, float* a1, float* c1, float* a2,
                float* c2) {
  for (int k = 0; k < kFeatures; ++k) {
    Store(w1 + k * kH1, g.w1[k][0]);
    Store(w1 + k * kH1 + 16, g.w1[k][1]);
  }
  Store(b1, g.b1[0]);
  Store(b1 + 16, g.b1[1]);
  for (int j = 0; j < kH1; ++j) Store(w2 + j * kE, g.w2[j]);
  Store(b2, g.b2);
  Store(a1, g.a1[0]);
  Store(a1 + kHA, g.a1[1]);
  Store(c1, g.c1);
  for (int j = 0; j < kHA; ++j) Store(a2 + j * kEA, g.a2[j]);
  Store(c2, g.c2);
}

// Runs body(i) for i in [0, n) on the caller and up to num_threads - 1 pool threads. Items are
// taken from a shared counter, so a pool thread that starts late finds nothing left and the caller
// never waits for work that has not started (no deadlock when every pool thread is busy).
template <typename Body>
void ParallelFor(ffi::ThreadPool& pool, int64_t n, const Body& body) {
  if (n <= 0) return;
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), n) - 1;
  if (helpers <= 0) {
    for (int64_t i = 0; i < n; ++i) body(i);
    return;
  }
  struct Work {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
    int64_t n = 0;
    const Body* body = nullptr;
  };
  auto work = std::make_shared<Work>();
  work->n = n;
  work->body = &body;
  auto drain = [](Work& w) {
    for (;;) {
      const int64_t i = w.next.fetch_add(1, std::memory_order_relaxed);
      if (i >= w.n) return;
      (*w.body)(i);
      w.done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t h = 0; h < helpers; ++h) pool.Schedule([work, drain] { drain(*work); });
  drain(*work);
  while (work->done.load(std::memory_order_acquire) < n) std::this_thread::yield();
}

// Groups and samples from the shapes; an error message when they do not fit the contract.
struct Layout {
  int64_t groups = 0, samples = 0;
  const char* error = nullptr;
};

int64_t LeadingProduct(ffi::Span<const int64_t> dims, size_t trailing) {
  int64_t p = 1;
  for (size_t i = 0; i + trailing < dims.size(); ++i) p *= dims[i];
  return p;
}

bool TrailingIs(ffi::Span<const int64_t> dims, std::initializer_list<int64_t> want) {
  if (dims.size() < want.size()) return false;
  size_t i = dims.size() - want.size();
  for (int64_t d : want)
    if (dims[i++] != d) return false;
  return true;
}

Layout GetLayout(ffi::Span<const int64_t> w2_dims, ffi::Span<const int64_t> a2_dims, ffi::Span<const int64_t> obs_dims,
                 int64_t obs_elements) {
  Layout l;
  if (!TrailingIs(w2_dims, {kH1, kE}) || !TrailingIs(a2_dims, {kHA, kEA})) {
    l.error = "vsfl_encode: the encoders must be 9 -> 32 -> 16 and 2 -> 8 -> 16";
    return l;
  }
  l.groups = LeadingProduct(w2_dims, 2);
  if (obs_dims.size() == 0 || obs_dims.back() != kObs || l.groups == 0 || obs_elements % (l.groups * kObs) != 0) {
    l.error = "vsfl_encode: observations must be (groups..., samples, 122)";
    return l;
  }
  l.samples = obs_elements / (l.groups * kObs);
  return l;
}

// Checks the observation and encoder shapes, then loads every group's encoder weights.
ffi::Error ReadEncoders(ffi::Buffer<ffi::F32>& obs, ffi::Buffer<ffi::F32>& w1, ffi::Buffer<ffi::F32>& b1,
                        ffi::Buffer<ffi::F32>& w2, ffi::Buffer<ffi::F32>& b2, ffi::Buffer<ffi::F32>& a1,
                        ffi::Buffer<ffi::F32>& c1, ffi::Buffer<ffi::F32>& a2, ffi::Buffer<ffi::F32>& c2, Layout& l,
                        std::vector<Weights>& weights) {
  l = GetLayout(w2.dimensions(), a2.dimensions(), obs.dimensions(), obs.element_count());
  if (l.error) return ffi::Error::InvalidArgument(l.error);
  if (!TrailingIs(w1.dimensions(), {kFeatures, kH1}) || !TrailingIs(a1.dimensions(), {2, kHA}))
    return ffi::Error::InvalidArgument("vsfl_encode: the encoders must be 9 -> 32 -> 16 and 2 -> 8 -> 16");
  const WeightPointers p{w1.typed_data(), b1.typed_data(), w2.typed_data(), b2.typed_data(),
                         a1.typed_data(), c1.typed_data(), a2.typed_data(), c2.typed_data()};
  weights.resize(l.groups);
  for (int64_t g = 0; g < l.groups; ++g) LoadWeights(p, g, weights[g]);
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// Distinct rows (training: vsfl_encode, vsfl_encode_bwd). Blocks are static and eliminated
// blocks are zero rows, so the object rows of a minibatch repeat: every sample of an episode
// has the rows of its level's blocks, and balls at rest repeat their rows too. Measured on
// 4,096-sample minibatches of Table C.1 rollouts, 30,000 present object rows hold ~450 distinct
// ones on the template and ~3,100 with a fresh random level per episode (DR); the 28,672 action
// rows, 3 and ~350 distinct 7-point tuples. So the encoders are applied once per distinct object
// row and once per distinct action tuple (rows compared bit for bit), in lane blocks of 16
// distinct rows; each sample's features are then pooled from the rows' encodings, and in the
// backward pass each distinct row's output gradient is the sum over the rows equal to it. The
// function is the same as encoding every row (the forward features are the same bits as the
// per-sample lane blocks', checked on rollout and random batches when this was written); the
// weight gradients differ only in the order of float sums. With no repeated rows at all, this
// costs the lookups (~0.3 ms per 4,096 samples) on top of the per-row work.
//
// vsfl_distinct_rows finds them once per minibatch (the actor's and the critic's encoders share
// the call) and returns, per group, the "distinct-row residuals" that vsfl_encode and
// vsfl_encode_bwd read:
//   object_id  int32 [B, 12]  the distinct-row id of each object row, -1 where the row is absent
//   object_src int32 [B * 12] for id u < counts[0], the offset in floats into the group's
//                             observations of the row's first occurrence (sample * 122 + 9 row)
//   action_id  int32 [B]      the distinct-tuple id of each sample's 7 action rows
//   action_src int32 [B]      for id t < counts[1], the sample of the tuple's first occurrence
//   counts     int32 [2]      distinct object rows, distinct action tuples
// Ids are given in order of first occurrence (samples in order, rows in order), so they, and
// every result, are deterministic.

constexpr int64_t kDistinctChunk = 128;  // distinct rows (or tuples) per work item
constexpr int kActionFloats = 2 * kSlots;

inline uint64_t Bits64(const float* p) {
  uint64_t v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

inline uint64_t Bits32(const float* p) {
  uint32_t v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

inline uint64_t FinishHash(uint64_t h) {
  h ^= h >> 31;
  h *= 0xD6E8FEB86659FD93ULL;
  return h ^ (h >> 32);
}

// Hashes of an object row's 9 floats and of a sample's 14 action floats (their bits).
inline uint64_t ObjectRowHash(const float* r) {
  return FinishHash(Bits64(r) * 0x9E3779B97F4A7C15ULL + Bits64(r + 2) * 0xC2B2AE3D27D4EB4FULL +
                    Bits64(r + 4) * 0x165667B19E3779F9ULL + Bits64(r + 6) * 0x85EBCA77C2B2AE63ULL +
                    Bits32(r + 8) * 0x27D4EB2F165667C5ULL);
}

inline uint64_t ActionTupleHash(const float* p) {
  static constexpr uint64_t kMultipliers[kSlots] = {0x9E3779B97F4A7C15ULL, 0xC2B2AE3D27D4EB4FULL,
                                                    0x165667B19E3779F9ULL, 0x85EBCA77C2B2AE63ULL,
                                                    0x27D4EB2F165667C5ULL, 0xFF51AFD7ED558CCDULL,
                                                    0xC4CEB9FE1A85EC53ULL};
  uint64_t h = 0;
  for (int a = 0; a < kSlots; ++a) h += Bits64(p + 2 * a) * kMultipliers[a];
  return FinishHash(h);
}

// An object row is present when one of its floats is not zero (as `x != 0` of the XLA form).
inline bool RowPresent(const float* r) {
  uint32_t bits = 0;
  for (int k = 0; k < kFeatures; ++k) bits |= static_cast<uint32_t>(Bits32(r + k)) & 0x7FFFFFFFu;
  return bits != 0;
}

// Dense ids 0, 1, ... of distinct keys of kWords floats (compared bit for bit), in order of first
// occurrence: an open-addressing table of ids that doubles at half load, with the keys and their
// hashes stored compactly by id, so that a lookup touches a few cache lines that stay hot (a
// minibatch has a few thousand distinct keys at most in practice). clear() keeps the memory.
template <int kWords>
class DistinctKeys {
 public:
  void clear() {
    hashes_.clear();
    keys_.clear();
    Rehash(kInitialSlots);
  }
  int32_t size() const { return static_cast<int32_t>(hashes_.size()); }
  // The id of the key (of this hash), a new one when the key was not seen before.
  int32_t Find(uint64_t hash, const float* key) {
    for (size_t i = hash & mask_;; i = (i + 1) & mask_) {
      const int32_t id = slots_[i];
      if (id < 0) {
        const int32_t fresh = size();
        slots_[i] = fresh;
        hashes_.push_back(hash);
        keys_.insert(keys_.end(), key, key + kWords);
        if (2 * hashes_.size() > slots_.size()) Rehash(2 * slots_.size());
        return fresh;
      }
      if (hashes_[id] == hash && std::memcmp(keys_.data() + static_cast<size_t>(id) * kWords, key,
                                             sizeof(float) * kWords) == 0)
        return id;
    }
  }

 private:
  static constexpr size_t kInitialSlots = 1024;
  void Rehash(size_t n) {
    slots_.assign(n, -1);
    mask_ = n - 1;
    for (size_t id = 0; id < hashes_.size(); ++id) {
      size_t i = hashes_[id] & mask_;
      while (slots_[i] >= 0) i = (i + 1) & mask_;
      slots_[i] = static_cast<int32_t>(id);
    }
  }
  std::vector<int32_t> slots_;
  std::vector<uint64_t> hashes_;
  std::vector<float> keys_;
  size_t mask_ = 0;
};

struct DistinctRows {
  int32_t* object_id;
  int32_t* object_src;
  int32_t* action_id;
  int32_t* action_src;
  int32_t* counts;
};

// Fills one group's distinct-row residuals from its observations [samples, 122].
void FindDistinctRows(const float* obs, int64_t samples, const DistinctRows& out) {
  thread_local DistinctKeys<kFeatures> objects;
  thread_local DistinctKeys<kActionFloats> actions;
  objects.clear();
  for (int64_t s = 0; s < samples; ++s) {
    for (int r = 0; r < kRows; ++r) {
      const float* row = obs + s * kObs + r * kFeatures;
      int32_t id = -1;
      if (RowPresent(row)) {
        const int32_t seen = objects.size();
        id = objects.Find(ObjectRowHash(row), row);
        if (id == seen) out.object_src[id] = static_cast<int32_t>(s * kObs + r * kFeatures);
      }
      out.object_id[s * kRows + r] = id;
    }
  }
  out.counts[0] = objects.size();
  actions.clear();
  for (int64_t s = 0; s < samples; ++s) {
    const int32_t seen = actions.size();
    const int32_t id = actions.Find(ActionTupleHash(obs + s * kObs + kActionsAt), obs + s * kObs + kActionsAt);
    if (id == seen) out.action_src[id] = static_cast<int32_t>(s);
    out.action_id[s] = id;
  }
  out.counts[1] = actions.size();
}

// x[0..9): distinct object rows src[0..n) of a lane block (lanes past n zero). Reading 16 floats
// from a row start stays inside its observation (at most float 99 + 16 of 122).
inline void LoadObjectRowLanes(const float* obs, const int32_t* src, int n, v16* x) {
  v16 m[16];
  for (int s = 0; s < 16; ++s) m[s] = s < n ? Load<v16>(obs + src[s]) : v16{};
  Transpose16(m);
  for (int k = 0; k < kFeatures; ++k) x[k] = m[k];
}

// pts[0..14): the action points of samples src[0..n) (lanes past n zero).
inline void LoadActionLanes(const float* obs, const int32_t* src, int n, v16* pts) {
  v16 m[16];
  for (int s = 0; s < 16; ++s) {
    m[s] = v16{};
    if (s < n) std::memcpy(&m[s], obs + static_cast<int64_t>(src[s]) * kObs + kActionsAt, sizeof(float) * kActionFloats);
  }
  Transpose16(m);
  for (int k = 0; k < kActionFloats; ++k) pts[k] = m[k];
}

// enc[u][0..16) for distinct object rows u in [u0, u1).
template <bool kRelu>
void EncodeObjectRows(const Weights& w, const float* obs, const int32_t* src, int64_t u0, int64_t u1, float* enc) {
  v16 x[kFeatures], h[kH1], z[kE];
  for (int64_t b0 = u0; b0 < u1; b0 += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, u1 - b0));
    LoadObjectRowLanes(obs, src + b0, n, x);
    ObjectRowLanes<kRelu>(w, x, h, z);
    StoreTransposed(z, kE, n, kE, enc + b0 * kE);
  }
}

// enc[t][0..112) for distinct action tuples t in [t0, t1).
template <bool kRelu>
void EncodeActionTuples(const Weights& w, const float* obs, const int32_t* src, int64_t t0, int64_t t1, float* enc) {
  v16 pts[kActionFloats], za[kSlots * kEA];
  for (int64_t b0 = t0; b0 < t1; b0 += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, t1 - b0));
    LoadActionLanes(obs, src + b0, n, pts);
    ActionLanes<kRelu>(w, pts, nullptr, za);
    StoreTransposed(za, kSlots * kEA, n, kSlots * kEA, enc + b0 * kSlots * kEA);
  }
}

// The features of samples [s0, s1) from the distinct encodings: the sum and max of the present
// rows' encodings in row order (the same bits as the lane blocks' pool) and the tuple's encodings.
void PoolSamples(const DistinctRows& d, const float* object_enc, const float* action_enc, int64_t s0, int64_t s1,
                 float* feat) {
  for (int64_t s = s0; s < s1; ++s) {
    v16 sum = {}, mx = Splat<v16>(-std::numeric_limits<float>::infinity());
    bool any = false;
    for (int r = 0; r < kRows; ++r) {
      const int32_t id = d.object_id[s * kRows + r];
      if (id < 0) continue;
      const v16 z = Load<v16>(object_enc + static_cast<int64_t>(id) * kE);
      sum += z;
      mx = Max(mx, z);
      any = true;
    }
    float* f = feat + s * kFeat;
    Store(f, sum);
    Store(f + kE, any ? mx : v16{});
    std::memcpy(f + 2 * kE, action_enc + static_cast<int64_t>(d.action_id[s]) * kSlots * kEA,
                sizeof(float) * kSlots * kEA);
  }
}

// The output gradients of one group's distinct rows, summed over the rows equal to each (in
// sample order): d_object[u][0..16) (before the activation's slope) from the sum and max pools,
// the max pool's gradient shared equally among tied rows, as jnp.max shares it; d_action[t][0..112).
void GatherRowGradients(const DistinctRows& d, int64_t samples, const float* object_enc, const float* dfeat,
                        float* d_object, float* d_action) {
  const v16 one = Splat<v16>(1.0f), zero = {};
  for (int64_t s = 0; s < samples; ++s) {
    const float* df = dfeat + s * kFeat;
    const int32_t* ids = d.object_id + s * kRows;
    v16 mx = Splat<v16>(-std::numeric_limits<float>::infinity());
    bool any = false;
    for (int r = 0; r < kRows; ++r) {
      if (ids[r] < 0) continue;
      mx = Max(mx, Load<v16>(object_enc + static_cast<int64_t>(ids[r]) * kE));
      any = true;
    }
    if (any) {
      v16 ties = {};
      for (int r = 0; r < kRows; ++r)
        if (ids[r] >= 0) ties += Select(Load<v16>(object_enc + static_cast<int64_t>(ids[r]) * kE) == mx, one, zero);
      const v16 dmax = Load<v16>(df + kE) / Select(ties > zero, ties, one);
      const v16 dsum = Load<v16>(df);
      for (int r = 0; r < kRows; ++r) {
        if (ids[r] < 0) continue;
        float* dz = d_object + static_cast<int64_t>(ids[r]) * kE;
        const v16 z = Load<v16>(object_enc + static_cast<int64_t>(ids[r]) * kE);
        Store(dz, Load<v16>(dz) + (dsum + Select(z == mx, dmax, zero)));
      }
    }
    float* da = d_action + static_cast<int64_t>(d.action_id[s]) * kSlots * kEA;
    for (int a = 0; a < kSlots; ++a) Store(da + a * kEA, Load<v16>(da + a * kEA) + Load<v16>(df + 2 * kE + a * kEA));
  }
}

// Weight gradients of the object encoder over distinct rows [u0, u1) (at most kDistinctChunk),
// given their output gradients d_object: the activations are recomputed per lane block, the
// products accumulated in per-lane register tiles, the lanes summed once at the end.
template <bool kRelu>
void ObjectRowsBackward(const Weights& w, const float* obs, const int32_t* src, const float* d_object, int64_t u0,
                        int64_t u1, Grads& g) {
  constexpr int kBlocks = kDistinctChunk / kLanes;
  const float* W2 = w.W2();
  v16 x[kBlocks][kFeatures], h[kBlocks][kH1], dz[kBlocks][kE], dh[kBlocks][kH1];
  int blocks[kBlocks], count = 0;
  for (int64_t b0 = u0; b0 < u1; b0 += kLanes, ++count) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, u1 - b0));
    v16 z[kE], dzin[kE];
    LoadObjectRowLanes(obs, src + b0, n, x[count]);
    ObjectRowLanes<kRelu>(w, x[count], h[count], z);
    LoadTransposed(d_object + b0 * kE, n, kE, kE, dzin, kE);
    for (int u = 0; u < kE; ++u) dz[count][u] = dzin[u] * Slope<kRelu>(z[u]);
    for (int j0 = 0; j0 < kH1; j0 += kColumnGroup) {
      v16 acc[kColumnGroup] = {};
      for (int u = 0; u < kE; ++u) {
        const v16 d = dz[count][u];
        for (int j = 0; j < kColumnGroup; ++j) acc[j] += d * W2[(j0 + j) * kE + u];
      }
      for (int j = 0; j < kColumnGroup; ++j) dh[count][j0 + j] = acc[j] * Slope<kRelu>(h[count][j0 + j]);
    }
    blocks[count] = count;
  }
  auto lg = std::make_unique<LaneGrads>();
  std::memset(lg.get(), 0, sizeof(LaneGrads));
  // W2 [j][u] += h[j] dz[u];  W1 [k][j] += x[k] dh[j];  biases.
  for (int j0 = 0; j0 < kH1; j0 += kOuterA)
    for (int u0 = 0; u0 < kE; u0 += kOuterB)
      OuterTile<kOuterA, kOuterB>(&lg->w2[j0][u0], kE, &h[0][0], kH1, j0, &dz[0][0], kE, u0, blocks, count);
  for (int k0 = 0; k0 < kFeatures; k0 += 3)
    for (int j0 = 0; j0 < kH1; j0 += kOuterB1)
      OuterTile<3, kOuterB1>(&lg->w1[k0][j0], kH1, &x[0][0], kFeatures, k0, &dh[0][0], kH1, j0, blocks, count);
  for (int i = 0; i < count; ++i) {
    for (int j = 0; j < kH1; ++j) lg->b1[j] += dh[i][j];
    for (int u = 0; u < kE; ++u) lg->b2[u] += dz[i][u];
  }
  FoldLanes(*lg, g);
}

// Weight gradients of the action encoder over distinct tuples [t0, t1), given d_action.
template <bool kRelu>
void ActionTuplesBackward(const Weights& w, const float* obs, const int32_t* src, const float* d_action, int64_t t0,
                          int64_t t1, Grads& g) {
  static constexpr int kAllSlots[kSlots] = {0, 1, 2, 3, 4, 5, 6};
  const float* A2 = w.A2();
  auto lg = std::make_unique<LaneGrads>();
  std::memset(lg.get(), 0, sizeof(LaneGrads));
  v16 pts[kActionFloats], u[kSlots][kHA], za[kSlots * kEA], dzin[kSlots * kEA];
  v16 dza[kSlots][kEA], dua[kSlots][kHA];
  for (int64_t b0 = t0; b0 < t1; b0 += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, t1 - b0));
    LoadActionLanes(obs, src + b0, n, pts);
    ActionLanes<kRelu>(w, pts, u, za);
    LoadTransposed(d_action + b0 * kSlots * kEA, n, kSlots * kEA, kSlots * kEA, dzin, kSlots * kEA);
    for (int a = 0; a < kSlots; ++a) {
      for (int v = 0; v < kEA; ++v) dza[a][v] = dzin[a * kEA + v] * Slope<kRelu>(za[a * kEA + v]);
      for (int j = 0; j < kHA; ++j) {
        v16 acc = {};
        for (int v = 0; v < kEA; ++v) acc += dza[a][v] * A2[j * kEA + v];
        dua[a][j] = acc * Slope<kRelu>(u[a][j]);
      }
    }
    for (int j0 = 0; j0 < kHA; j0 += kOuterA)
      for (int v0 = 0; v0 < kEA; v0 += kOuterB)
        OuterTile<kOuterA, kOuterB>(&lg->a2[j0][v0], kEA, &u[0][0], kHA, j0, &dza[0][0], kEA, v0, kAllSlots, kSlots);
    for (int a = 0; a < kSlots; ++a) {
      const v16 p0 = pts[2 * a], p1 = pts[2 * a + 1];
      for (int j = 0; j < kHA; ++j) {
        lg->a1[0][j] += p0 * dua[a][j];
        lg->a1[1][j] += p1 * dua[a][j];
        lg->c1[j] += dua[a][j];
      }
      for (int v = 0; v < kEA; ++v) lg->c2[v] += dza[a][v];
    }
  }
  FoldLanes(*lg, g);
}

// Checks the distinct-row residual buffers of `samples` samples per group; their pointers.
ffi::Error DistinctRowsOf(int64_t groups, int64_t samples, int32_t* object_id, int64_t object_id_n, int32_t* object_src,
                          int64_t object_src_n, int32_t* action_id, int64_t action_id_n, int32_t* action_src,
                          int64_t action_src_n, int32_t* counts, int64_t counts_n, std::vector<DistinctRows>& out) {
  if (samples * kObs >= (int64_t{1} << 31))
    return ffi::Error::InvalidArgument("distinct rows: at most 17,602,325 samples per call");
  if (object_id_n != groups * samples * kRows || object_src_n != groups * samples * kRows ||
      action_id_n != groups * samples || action_src_n != groups * samples || counts_n != groups * 2)
    return ffi::Error::InvalidArgument("distinct rows: residuals of the wrong size");
  out.resize(groups);
  for (int64_t g = 0; g < groups; ++g)
    out[g] = DistinctRows{object_id + g * samples * kRows, object_src + g * samples * kRows, action_id + g * samples,
                          action_src + g * samples, counts + 2 * g};
  return ffi::Error::Success();
}

// A range of one group's distinct object rows (action tuples when `actions`).
struct DistinctRange {
  int64_t group;
  bool actions;
  int64_t begin, end;
};

// Every group's distinct rows and tuples cut into ranges of kDistinctChunk.
std::vector<DistinctRange> DistinctRanges(const std::vector<DistinctRows>& d, bool with_actions) {
  std::vector<DistinctRange> ranges;
  for (int64_t g = 0; g < static_cast<int64_t>(d.size()); ++g)
    for (int kind = 0; kind < (with_actions ? 2 : 1); ++kind)
      for (int64_t b = 0; b < d[g].counts[kind]; b += kDistinctChunk)
        ranges.push_back(DistinctRange{g, kind == 1, b, std::min<int64_t>(d[g].counts[kind], b + kDistinctChunk)});
  return ranges;
}

// A scratch array of n floats per group (uninitialised, or zero when `zero`), n per group given.
struct PerGroup {
  std::vector<std::unique_ptr<float[]>> data;
  PerGroup(const std::vector<DistinctRows>& d, int kind, int64_t floats_per_row, bool zero) {
    for (const DistinctRows& rows : d) {
      const int64_t n = std::max<int64_t>(1, rows.counts[kind] * floats_per_row);
      data.emplace_back(zero ? new float[n]() : new float[n]);
    }
  }
  float* operator[](int64_t g) { return data[g].get(); }
};

// Reads the distinct-row residuals of `groups` x `samples` samples, checking their sizes and that
// every count, id and source is in range, so that residuals that did not come from
// FindDistinctRows for these observations are an error, not an out-of-bounds read.
ffi::Error ReadDistinctRows(int64_t groups, int64_t samples, ffi::Buffer<ffi::S32>& object_id,
                            ffi::Buffer<ffi::S32>& object_src, ffi::Buffer<ffi::S32>& action_id,
                            ffi::Buffer<ffi::S32>& action_src, ffi::Buffer<ffi::S32>& counts,
                            std::vector<DistinctRows>& d) {
  // The residuals are only read; the casts share DistinctRows with FindDistinctRows.
  if (ffi::Error error = DistinctRowsOf(
          groups, samples, const_cast<int32_t*>(object_id.typed_data()), object_id.element_count(),
          const_cast<int32_t*>(object_src.typed_data()), object_src.element_count(),
          const_cast<int32_t*>(action_id.typed_data()), action_id.element_count(),
          const_cast<int32_t*>(action_src.typed_data()), action_src.element_count(),
          const_cast<int32_t*>(counts.typed_data()), counts.element_count(), d);
      error.failure())
    return error;
  for (const DistinctRows& rows : d) {
    if (rows.counts[0] < 0 || rows.counts[0] > samples * kRows || rows.counts[1] < 0 || rows.counts[1] > samples ||
        (samples > 0 && rows.counts[1] == 0))
      return ffi::Error::InvalidArgument("distinct rows: distinct-row counts out of range");
    for (int64_t i = 0; i < samples * kRows; ++i)
      if (rows.object_id[i] >= rows.counts[0] || rows.object_id[i] < -1)
        return ffi::Error::InvalidArgument("distinct rows: a distinct-row id out of range");
    for (int64_t i = 0; i < rows.counts[0]; ++i)
      if (rows.object_src[i] < 0 || rows.object_src[i] > (samples - 1) * kObs + (kRows - 1) * kFeatures)
        return ffi::Error::InvalidArgument("distinct rows: a distinct-row source out of range");
    for (int64_t s = 0; s < samples; ++s)
      if (rows.action_id[s] < 0 || rows.action_id[s] >= rows.counts[1])
        return ffi::Error::InvalidArgument("distinct rows: a distinct-tuple id out of range");
    for (int64_t t = 0; t < rows.counts[1]; ++t)
      if (rows.action_src[t] < 0 || rows.action_src[t] >= samples)
        return ffi::Error::InvalidArgument("distinct rows: a distinct-tuple source out of range");
  }
  return ffi::Error::Success();
}

ffi::Error FindDistinct(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> obs, ffi::ResultBuffer<ffi::S32> object_id,
                        ffi::ResultBuffer<ffi::S32> object_src, ffi::ResultBuffer<ffi::S32> action_id,
                        ffi::ResultBuffer<ffi::S32> action_src, ffi::ResultBuffer<ffi::S32> counts) {
  const auto dims = obs.dimensions();
  if (dims.size() < 2 || dims.back() != kObs)
    return ffi::Error::InvalidArgument("vsfl_distinct_rows: observations must be (groups..., samples, 122)");
  const int64_t samples = dims[dims.size() - 2], groups = LeadingProduct(dims, 2);
  std::vector<DistinctRows> d;
  if (ffi::Error error = DistinctRowsOf(
          groups, samples, object_id->typed_data(), object_id->element_count(), object_src->typed_data(),
          object_src->element_count(), action_id->typed_data(), action_id->element_count(),
          action_src->typed_data(), action_src->element_count(), counts->typed_data(), counts->element_count(), d);
      error.failure())
    return error;
  ParallelFor(pool, groups, [&](int64_t g) { FindDistinctRows(obs.typed_data() + g * samples * kObs, samples, d[g]); });
  return ffi::Error::Success();
}

// The encodings of every group's distinct object rows and, when action_enc is not null, of its
// distinct action tuples (obs: `samples` observations per group).
void EncodeDistinct(ffi::ThreadPool& pool, bool relu, const std::vector<Weights>& weights, const float* obs,
                    int64_t samples, const std::vector<DistinctRows>& d, PerGroup& object_enc, PerGroup* action_enc) {
  const std::vector<DistinctRange> ranges = DistinctRanges(d, action_enc != nullptr);
  ParallelFor(pool, static_cast<int64_t>(ranges.size()), [&](int64_t i) {
    const DistinctRange& r = ranges[i];
    const float* og = obs + r.group * samples * kObs;
    const Weights& w = weights[r.group];
    if (r.actions) {
      (relu ? EncodeActionTuples<true> : EncodeActionTuples<false>)(w, og, d[r.group].action_src, r.begin, r.end,
                                                                    (*action_enc)[r.group]);
    } else {
      (relu ? EncodeObjectRows<true> : EncodeObjectRows<false>)(w, og, d[r.group].object_src, r.begin, r.end,
                                                                object_enc[r.group]);
    }
  });
}

ffi::Error Encode(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                  ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                  ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                  ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::S32> object_id, ffi::Buffer<ffi::S32> object_src,
                  ffi::Buffer<ffi::S32> action_id, ffi::Buffer<ffi::S32> action_src, ffi::Buffer<ffi::S32> counts,
                  ffi::ResultBuffer<ffi::F32> feat_out) {
  Layout l;
  std::vector<Weights> weights;
  if (ffi::Error error = ReadEncoders(obs, w1, b1, w2, b2, a1, c1, a2, c2, l, weights); error.failure()) return error;
  std::vector<DistinctRows> d;
  if (ffi::Error error = ReadDistinctRows(l.groups, l.samples, object_id, object_src, action_id, action_src, counts, d);
      error.failure())
    return error;
  PerGroup object_enc(d, 0, kE, false), action_enc(d, 1, kSlots * kEA, false);
  EncodeDistinct(pool, relu != 0, weights, obs.typed_data(), l.samples, d, object_enc, &action_enc);
  const int64_t per_group = (l.samples + kChunk - 1) / kChunk;
  float* feat = feat_out->typed_data();
  ParallelFor(pool, l.groups * per_group, [&](int64_t item) {
    const int64_t g = item / per_group, c = item % per_group;
    PoolSamples(d[g], object_enc[g], action_enc[g], c * kChunk, std::min(l.samples, (c + 1) * kChunk),
                feat + g * l.samples * kFeat);
  });
  return ffi::Error::Success();
}

ffi::Error EncodeBwd(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                     ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                     ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                     ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::S32> object_id, ffi::Buffer<ffi::S32> object_src,
                     ffi::Buffer<ffi::S32> action_id, ffi::Buffer<ffi::S32> action_src, ffi::Buffer<ffi::S32> counts,
                     ffi::Buffer<ffi::F32> dfeat, ffi::ResultBuffer<ffi::F32> dw1,
                     ffi::ResultBuffer<ffi::F32> db1, ffi::ResultBuffer<ffi::F32> dw2, ffi::ResultBuffer<ffi::F32> db2,
                     ffi::ResultBuffer<ffi::F32> da1, ffi::ResultBuffer<ffi::F32> dc1,
                     ffi::ResultBuffer<ffi::F32> da2, ffi::ResultBuffer<ffi::F32> dc2) {
  Layout l;
  std::vector<Weights> weights;
  if (ffi::Error error = ReadEncoders(obs, w1, b1, w2, b2, a1, c1, a2, c2, l, weights); error.failure()) return error;
  if (dfeat.element_count() != l.groups * l.samples * kFeat)
    return ffi::Error::InvalidArgument("vsfl_encode_bwd: feature gradients of the wrong size");
  std::vector<DistinctRows> d;
  if (ffi::Error error = ReadDistinctRows(l.groups, l.samples, object_id, object_src, action_id, action_src, counts, d);
      error.failure())
    return error;
  const float* o = obs.typed_data();
  // 1. The distinct object rows' encodings (the max pool's ties need them).
  PerGroup object_enc(d, 0, kE, false);
  EncodeDistinct(pool, relu != 0, weights, o, l.samples, d, object_enc, nullptr);
  // 2. Their output gradients, summed over equal rows in sample order.
  PerGroup d_object(d, 0, kE, true), d_action(d, 1, kSlots * kEA, true);
  ParallelFor(pool, l.groups, [&](int64_t g) {
    GatherRowGradients(d[g], l.samples, object_enc[g], dfeat.typed_data() + g * l.samples * kFeat, d_object[g],
                       d_action[g]);
  });
  // 3. The weight gradients per range, added in range order.
  const std::vector<DistinctRange> ranges = DistinctRanges(d, true);
  std::vector<Grads> parts(ranges.size());
  ParallelFor(pool, static_cast<int64_t>(ranges.size()), [&](int64_t i) {
    const DistinctRange& r = ranges[i];
    const float* og = o + r.group * l.samples * kObs;
    const Weights& w = weights[r.group];
    if (r.actions) {
      (relu ? ActionTuplesBackward<true> : ActionTuplesBackward<false>)(w, og, d[r.group].action_src,
                                                                        d_action[r.group], r.begin, r.end, parts[i]);
    } else {
      (relu ? ObjectRowsBackward<true> : ObjectRowsBackward<false>)(w, og, d[r.group].object_src, d_object[r.group],
                                                                    r.begin, r.end, parts[i]);
    }
  });
  std::vector<Grads> totals(l.groups);
  for (size_t i = 0; i < ranges.size(); ++i) totals[ranges[i].group].Add(parts[i]);
  for (int64_t g = 0; g < l.groups; ++g)
    WriteGrads(totals[g], dw1->typed_data() + g * kFeatures * kH1, db1->typed_data() + g * kH1,
               dw2->typed_data() + g * kH1 * kE, db2->typed_data() + g * kE, da1->typed_data() + g * 2 * kHA,
               dc1->typed_data() + g * kHA, da2->typed_data() + g * kHA * kEA, dc2->typed_data() + g * kEA);
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// The whole tower, forward only (inference: the rollout's actor, the critic of visited states):
// encoder features, then the MLP of two hidden layers and the head, all on lane blocks (the
// features come out of the encoders with one sample per lane, so every layer is a full-width
// multiply-add by a broadcast weight and needs no transpose until the outputs are stored).

constexpr int kColumns = 16;             // the head is computed as 16 outputs (zero-padded)
constexpr int64_t kInferenceChunk = 32;  // samples per work item

// y[j] = act(b[j] + sum_k x[k] W[k][j]) for j < N (a multiple of 16), for two lane blocks a and b
// at once (32 samples): each weight, broadcast once, feeds both blocks, which halves the weight
// traffic per multiply-add. W is [K, ldw] row-major. The inputs are taken kDenseRows at a time
// (all at once with AVX-512), the partial sums kept in y between them, so that the inputs and the
// weight rows read for one block of inputs stay in L1 (with AVX2's narrower column groups the
// inputs are read N / 2 times; 2 x K x 64 bytes of them did not fit). Each output's terms are
// added in the order of k either way.
template <int kActivation>  // 0: none, 1: tanh, 2: relu
void DenseLanes(const v16* xa, const v16* xb, int64_t K, const float* W, int64_t ldw, const float* b, int64_t N,
                v16* ya, v16* yb) {
  constexpr int kCols = kDenseColumns;
  for (int64_t k0 = 0; k0 < K; k0 += kDenseRows) {
    const int64_t k1 = std::min<int64_t>(K, k0 + kDenseRows);
    const bool first = k0 == 0, last = k1 == K;
    for (int64_t j0 = 0; j0 < N; j0 += kCols) {
      v16 acc_a[kCols], acc_b[kCols];
      for (int j = 0; j < kCols; ++j) {
        acc_a[j] = first ? Splat<v16>(b[j0 + j]) : ya[j0 + j];
        acc_b[j] = first ? Splat<v16>(b[j0 + j]) : yb[j0 + j];
      }
      for (int64_t k = k0; k < k1; ++k) {
        const v16 xka = xa[k], xkb = xb[k];
        const float* w = W + k * ldw + j0;
        for (int j = 0; j < kCols; ++j) {
          acc_a[j] += xka * w[j];
          acc_b[j] += xkb * w[j];
        }
      }
      for (int j = 0; j < kCols; ++j) {
        v16 va = acc_a[j], vb = acc_b[j];
        if (last) {
          if constexpr (kActivation == 1) {
            va = Activate<false>(va);
            vb = Activate<false>(vb);
          }
          if constexpr (kActivation == 2) {
            va = Activate<true>(va);
            vb = Activate<true>(vb);
          }
        }
        ya[j0 + j] = va;
        yb[j0 + j] = vb;
      }
    }
  }
}

template <bool kRelu>
void TowerChunk(const Weights& w, const float* obs, const float* m0k, const float* m0b, int64_t h0,
                const float* m1k, const float* m1b, int64_t h1, const float* head_k, const float* head_b,
                int64_t outputs, float* out, int64_t s0, int64_t s1) {
  constexpr int kHidden = kRelu ? 2 : 1;
  LaneInput in;
  v16 feat[2][kFeat], y[2][kColumns];
  std::vector<v16> x0(2 * h0), x1(2 * h1);
  for (int64_t t = s0; t < s1; t += 2 * kLanes) {
    int n[2];
    for (int half = 0; half < 2; ++half) {
      n[half] = static_cast<int>(std::clamp<int64_t>(s1 - t - half * kLanes, 0, kLanes));
      LoadLanes(obs + (t + half * kLanes) * kObs, n[half], in);
      ForwardLanes<kRelu>(w, in, feat[half]);
    }
    DenseLanes<kHidden>(feat[0], feat[1], kFeat, m0k, h0, m0b, h0, x0.data(), x0.data() + h0);
    DenseLanes<kHidden>(x0.data(), x0.data() + h0, h0, m1k, h1, m1b, h1, x1.data(), x1.data() + h1);
    DenseLanes<0>(x1.data(), x1.data() + h1, h1, head_k, kColumns, head_b, kColumns, y[0], y[1]);
    for (int half = 0; half < 2; ++half) {
      Transpose16(y[half]);
      for (int r = 0; r < n[half]; ++r)
        std::memcpy(out + (t + half * kLanes + r) * outputs, &y[half][r], sizeof(float) * outputs);
    }
  }
}

ffi::Error TowerForward(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                        ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                        ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                        ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::F32> m0k, ffi::Buffer<ffi::F32> m0b,
                        ffi::Buffer<ffi::F32> m1k, ffi::Buffer<ffi::F32> m1b, ffi::Buffer<ffi::F32> head_k,
                        ffi::Buffer<ffi::F32> head_b, ffi::ResultBuffer<ffi::F32> out) {
  Layout l;
  std::vector<Weights> weights;
  if (ffi::Error error = ReadEncoders(obs, w1, b1, w2, b2, a1, c1, a2, c2, l, weights); error.failure()) return error;
  auto d0 = m0k.dimensions(), d1 = m1k.dimensions(), dh = head_k.dimensions();
  if (d0.size() < 2 || d1.size() < 2 || dh.size() < 2)
    return ffi::Error::InvalidArgument("vsfl_tower_forward: MLP kernels must be matrices");
  const int64_t h0 = d0.back(), h1 = d1.back(), outputs = dh.back();
  if (d0[d0.size() - 2] != kFeat || d1[d1.size() - 2] != h0 || dh[dh.size() - 2] != h1 || h0 % kColumns ||
      h1 % kColumns || outputs < 1 || outputs > kColumns)
    return ffi::Error::InvalidArgument(
        "vsfl_tower_forward: the MLP must be 144 -> h0 -> h1 -> outputs, h0 and h1 multiples of 16, outputs <= 16");
  // The head padded to kColumns outputs with zero columns, per group.
  std::vector<float> head(l.groups * (h1 + 1) * kColumns, 0.0f);
  for (int64_t g = 0; g < l.groups; ++g) {
    float* hk = head.data() + g * (h1 + 1) * kColumns;
    for (int64_t k = 0; k < h1; ++k)
      std::memcpy(hk + k * kColumns, head_k.typed_data() + (g * h1 + k) * outputs, sizeof(float) * outputs);
    std::memcpy(hk + h1 * kColumns, head_b.typed_data() + g * outputs, sizeof(float) * outputs);
  }
  const int64_t per_group = (l.samples + kInferenceChunk - 1) / kInferenceChunk;
  auto body = [&](int64_t item) {
    const int64_t g = item / per_group, c = item % per_group;
    const int64_t s0 = c * kInferenceChunk, s1 = std::min(l.samples, s0 + kInferenceChunk);
    const float* og = obs.typed_data() + g * l.samples * kObs;
    const float* hk = head.data() + g * (h1 + 1) * kColumns;
    float* outg = out->typed_data() + g * l.samples * outputs;
    const float* k0 = m0k.typed_data() + g * kFeat * h0;
    const float* bb0 = m0b.typed_data() + g * h0;
    const float* k1 = m1k.typed_data() + g * h0 * h1;
    const float* bb1 = m1b.typed_data() + g * h1;
    if (relu) {
      TowerChunk<true>(weights[g], og, k0, bb0, h0, k1, bb1, h1, hk, hk + h1 * kColumns, outputs, outg, s0, s1);
    } else {
      TowerChunk<false>(weights[g], og, k0, bb0, h0, k1, bb1, h1, hk, hk + h1 * kColumns, outputs, outg, s0, s1);
    }
  };
  ParallelFor(pool, l.groups * per_group, body);
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// Dense-layer weight gradients: d kernel = x^T g and d bias = sum over samples of g, for x
// [B, K] and g [B, N] (N a multiple of 16). XLA:CPU computes x^T g, a product whose contraction
// runs over the 4,096 samples of a minibatch, ~1.4x slower than the forward product of the same
// size; here each work item accumulates register tiles of 6 kernel rows x 64 columns over the
// samples of its chunk, kBlockRows samples at a time so that the block of x and g it reads stays
// in L2. Chunks of one group are summed in a fixed order (deterministic). Measured alone at
// 4,096 x 256 by 4,096 x 256 on the 2-core machine: 2.1 ms against XLA's 3.4-3.6 ms.

constexpr int kBlockRows = 128;    // samples per cache block
constexpr int64_t kGradChunk = 2048;  // samples per work item (the last takes the remainder)

// C[0..R, 0..kNative CV) (+)= x[0..rows, 0..R)^T g[0..rows, 0..kNative CV); x, g with leading
// dims ldx, ldg.
template <int R, int CV>
void GradTile(const float* x, int64_t ldx, const float* g, int64_t ldg, float* c, int64_t ldc, int64_t rows,
              bool accumulate) {
  vn acc[R][CV];
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) acc[i][v] = accumulate ? Load<vn>(c + i * ldc + kNative * v) : vn{};
  for (int64_t m = 0; m < rows; ++m) {
    const float* gm = g + m * ldg;
    vn b[CV];
    for (int v = 0; v < CV; ++v) b[v] = Load<vn>(gm + kNative * v);
    const float* xm = x + m * ldx;
    for (int i = 0; i < R; ++i) {
      const vn a = BroadcastNative(xm[i]);
      for (int v = 0; v < CV; ++v) acc[i][v] += a * b[v];
    }
  }
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) Store(c + i * ldc + kNative * v, acc[i][v]);
}

using GradTileFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, int64_t, bool);

// The instantiation of a register-tile kernel for `rows` (1..6) rows and `cv` (1..4) registers
// of columns: Kernel::Fn<R, CV> names it.
template <typename Kernel, int R>
auto TileFor(int cv) {
  switch (cv) {
    case 1: return Kernel::template Fn<R, 1>;
    case 2: return Kernel::template Fn<R, 2>;
    case 3: return Kernel::template Fn<R, 3>;
    default: return Kernel::template Fn<R, 4>;
  }
}

template <typename Kernel>
auto TileFor(int rows, int cv) {
  switch (rows) {
    case 1: return TileFor<Kernel, 1>(cv);
    case 2: return TileFor<Kernel, 2>(cv);
    case 3: return TileFor<Kernel, 3>(cv);
    case 4: return TileFor<Kernel, 4>(cv);
    case 5: return TileFor<Kernel, 5>(cv);
    default: return TileFor<Kernel, 6>(cv);
  }
}

struct GradTiles {
  template <int R, int CV>
  static constexpr GradTileFn Fn = GradTile<R, CV>;
};

// Adds one cache block's weight gradients: dk [K, N] (+)= xb^T gb (overwritten unless
// accumulate) and db [N] += the column sums of gb, for xb [block, K] and gb [block, N].
void AddBlockGrads(const float* xb, const float* gb, int64_t block, int64_t k, int64_t n, bool accumulate,
                   float* dk, float* db) {
  for (int64_t i0 = 0; i0 < k; i0 += kTileRows) {
    const int r = static_cast<int>(std::min<int64_t>(kTileRows, k - i0));
    for (int64_t j0 = 0; j0 < n; j0 += kTileColumns) {
      const int cv = static_cast<int>(std::min<int64_t>(kTileColumns, n - j0) / kNative);
      TileFor<GradTiles>(r, cv)(xb + i0, k, gb + j0, n, dk + i0 * n + j0, n, block, accumulate);
    }
  }
  for (int64_t j = 0; j < n; j += kNative) {
    vn sum = Load<vn>(db + j);
    for (int64_t m = 0; m < block; ++m) sum += Load<vn>(gb + m * n + j);
    Store(db + j, sum);
  }
}

// dk [K, N] = x^T g and db [N] = column sums of g over `rows` samples (overwritten).
void DenseGradsChunk(const float* x, const float* g, int64_t rows, int64_t k, int64_t n, float* dk, float* db) {
  for (int64_t j = 0; j < n; j += kNative) Store(db + j, vn{});
  for (int64_t m0 = 0; m0 < rows; m0 += kBlockRows) {
    const int64_t block = std::min<int64_t>(kBlockRows, rows - m0);
    const float* xb = x + m0 * k;
    const float* gb = g + m0 * n;
    AddBlockGrads(xb, gb, block, k, n, m0 > 0, dk, db);
  }
}

// Runs chunk(group, first_sample, samples, d kernel, d bias) over chunks of kGradChunk samples of
// every group (the chunks depend on the sample count only, so the sums do not depend on the
// thread count) and adds each group's chunk results into its outputs in a fixed order
// (deterministic). Chunk 0 of each group writes the outputs; the others write scratch.
template <typename Chunk>
void SumOverSampleChunks(ffi::ThreadPool& pool, int64_t groups, int64_t samples, int64_t k, int64_t n, float* dk,
                         float* db, const Chunk& chunk) {
  const int64_t chunks = std::max<int64_t>(1, samples / kGradChunk);
  const int64_t per_chunk = (samples + chunks - 1) / chunks;
  // Reused between calls (each partial is overwritten in full); one per calling thread, as XLA
  // may run two such calls at once.
  thread_local std::vector<float> scratch;
  const size_t scratch_size = static_cast<size_t>(groups * (chunks - 1) * (k * n + n));
  if (scratch.size() < scratch_size) scratch.resize(scratch_size);
  float* const scratch_data = scratch.data();  // the pool threads must not name `scratch` (theirs)
  auto partial = [&](int64_t grp, int64_t c, float** pk, float** pb) {
    if (c == 0) {
      *pk = dk + grp * k * n;
      *pb = db + grp * n;
    } else {
      float* base = scratch_data + (grp * (chunks - 1) + (c - 1)) * (k * n + n);
      *pk = base;
      *pb = base + k * n;
    }
  };
  ParallelFor(pool, groups * chunks, [&](int64_t item) {
    const int64_t grp = item / chunks, c = item % chunks;
    const int64_t s0 = c * per_chunk, s1 = std::min(samples, s0 + per_chunk);
    float *pk, *pb;
    partial(grp, c, &pk, &pb);
    if (s1 > s0) {
      chunk(grp, s0, s1 - s0, pk, pb);
    } else {
      std::fill(pk, pk + k * n, 0.0f);
      std::fill(pb, pb + n, 0.0f);
    }
  });
  for (int64_t grp = 0; grp < groups; ++grp) {
    for (int64_t c = 1; c < chunks; ++c) {
      float *pk, *pb, *ok, *ob;
      partial(grp, c, &pk, &pb);
      partial(grp, 0, &ok, &ob);
      for (int64_t i = 0; i < k * n; i += kNative) Store(ok + i, Load<vn>(ok + i) + Load<vn>(pk + i));
      for (int64_t j = 0; j < n; j += kNative) Store(ob + j, Load<vn>(ob + j) + Load<vn>(pb + j));
    }
  }
}

ffi::Error DenseGrads(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g,
                      ffi::ResultBuffer<ffi::F32> dk_out, ffi::ResultBuffer<ffi::F32> db_out) {
  const auto x_dims = x.dimensions(), g_dims = g.dimensions(), dk_dims = dk_out->dimensions();
  if (x_dims.size() < 2 || g_dims.size() != x_dims.size() || dk_dims.size() != x_dims.size())
    return ffi::Error::InvalidArgument("vsfl_dense_grads: x and g must be (groups..., samples, features)");
  const int64_t k = x_dims.back(), n = g_dims.back();
  if (n % 16 != 0 || k <= 0)
    return ffi::Error::InvalidArgument("vsfl_dense_grads: g's features must be a positive multiple of 16");
  const int64_t groups = LeadingProduct(dk_dims, 2);
  if (groups <= 0 || x.element_count() % (groups * k) != 0 || g.element_count() != x.element_count() / k * n)
    return ffi::Error::InvalidArgument("vsfl_dense_grads: x and g must hold the same samples");
  const int64_t samples = x.element_count() / (groups * k);
  SumOverSampleChunks(pool, groups, samples, k, n, dk_out->typed_data(), db_out->typed_data(),
                      [&](int64_t grp, int64_t s0, int64_t rows, float* dk, float* db) {
                        const int64_t row0 = grp * samples + s0;
                        DenseGradsChunk(x.typed_data() + row0 * k, g.typed_data() + row0 * n, rows, k, n, dk, db);
                      });
  return ffi::Error::Success();
}

// The backward of y = tanh(x @ kernel + bias) in one pass over blocks of samples: the
// pre-activation gradient gp = g (1 - y^2) of a block is formed in cache, then feeds the weight
// gradients (as DenseGrads) and the input gradient dx = gp @ kernel^T, so neither gp nor a
// second read of g goes through memory.

// c[0..R, 0..kNative CV) = a[0..R, 0..n) @ b[0..n, 0..kNative CV); a, b, c with leading dims
// lda, ldb, ldc.
template <int R, int CV>
void ProductTile(const float* a, int64_t lda, const float* b, int64_t ldb, float* c, int64_t ldc, int64_t n) {
  vn acc[R][CV];
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) acc[i][v] = vn{};
  for (int64_t k = 0; k < n; ++k) {
    vn bk[CV];
    for (int v = 0; v < CV; ++v) bk[v] = Load<vn>(b + k * ldb + kNative * v);
    for (int i = 0; i < R; ++i) {
      const vn ai = BroadcastNative(a[i * lda + k]);
      for (int v = 0; v < CV; ++v) acc[i][v] += ai * bk[v];
    }
  }
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) Store(c + i * ldc + kNative * v, acc[i][v]);
}

using ProductTileFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, int64_t);

struct ProductTiles {
  template <int R, int CV>
  static constexpr ProductTileFn Fn = ProductTile<R, CV>;
};

// One chunk of `rows` samples: dx rows (overwritten), dk and db (overwritten) from x [rows, k],
// y and g [rows, n], wt [n, k].
void TanhDenseBwdChunk(const float* x, const float* y, const float* g, const float* wt, int64_t rows, int64_t k,
                       int64_t n, float* dx, float* dk, float* db) {
  thread_local std::vector<float> gp_buffer;
  if (gp_buffer.size() < static_cast<size_t>(kBlockRows * n)) gp_buffer.resize(kBlockRows * n);
  float* gp = gp_buffer.data();
  const vn one = BroadcastNative(1.0f);
  for (int64_t j = 0; j < n; j += kNative) Store(db + j, vn{});
  for (int64_t m0 = 0; m0 < rows; m0 += kBlockRows) {
    const int64_t block = std::min<int64_t>(kBlockRows, rows - m0);
    for (int64_t m = 0; m < block; ++m) {
      const float* ym = y + (m0 + m) * n;
      const float* gm = g + (m0 + m) * n;
      for (int64_t j = 0; j < n; j += kNative) {
        const vn yv = Load<vn>(ym + j);
        Store(gp + m * n + j, Load<vn>(gm + j) * (one - yv * yv));
      }
    }
    const float* xb = x + m0 * k;
    AddBlockGrads(xb, gp, block, k, n, m0 > 0, dk, db);
    float* dxb = dx + m0 * k;
    for (int64_t i0 = 0; i0 < block; i0 += kTileRows) {
      const int r = static_cast<int>(std::min<int64_t>(kTileRows, block - i0));
      for (int64_t j0 = 0; j0 < k; j0 += kTileColumns) {
        const int cv = static_cast<int>(std::min<int64_t>(kTileColumns, k - j0) / kNative);
        TileFor<ProductTiles>(r, cv)(gp + i0 * n, n, wt + j0, k, dxb + i0 * k + j0, k, n);
      }
    }
  }
}

ffi::Error TanhDenseBwd(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> y,
                        ffi::Buffer<ffi::F32> g, ffi::Buffer<ffi::F32> wt, ffi::ResultBuffer<ffi::F32> dx_out,
                        ffi::ResultBuffer<ffi::F32> dk_out, ffi::ResultBuffer<ffi::F32> db_out) {
  const auto x_dims = x.dimensions(), y_dims = y.dimensions(), dk_dims = dk_out->dimensions();
  if (x_dims.size() < 2 || y_dims.size() != x_dims.size() || dk_dims.size() != x_dims.size())
    return ffi::Error::InvalidArgument("vsfl_tanh_dense_bwd: x, y and g must be (groups..., samples, features)");
  const int64_t k = x_dims.back(), n = y_dims.back();
  if (n % 16 != 0 || k % 16 != 0 || n <= 0 || k <= 0)
    return ffi::Error::InvalidArgument("vsfl_tanh_dense_bwd: the layer's inputs and outputs must be multiples of 16");
  const int64_t groups = LeadingProduct(dk_dims, 2);
  if (groups <= 0 || x.element_count() % (groups * k) != 0 || y.element_count() != x.element_count() / k * n ||
      g.element_count() != y.element_count() || wt.element_count() != groups * n * k)
    return ffi::Error::InvalidArgument("vsfl_tanh_dense_bwd: x, y and g must hold the same samples");
  const int64_t samples = x.element_count() / (groups * k);
  SumOverSampleChunks(pool, groups, samples, k, n, dk_out->typed_data(), db_out->typed_data(),
                      [&](int64_t grp, int64_t s0, int64_t rows, float* dk, float* db) {
                        const int64_t row0 = grp * samples + s0;
                        TanhDenseBwdChunk(x.typed_data() + row0 * k, y.typed_data() + row0 * n,
                                          g.typed_data() + row0 * n, wt.typed_data() + grp * n * k, rows, k, n,
                                          dx_out->typed_data() + row0 * k, dk, db);
                      });
  return ffi::Error::Success();
}

}  // namespace

#define VSFL_WEIGHT_ARGS                  \
  .Arg<ffi::Buffer<ffi::F32>>() /* w1 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* b1 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* w2 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* b2 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* a1 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* c1 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* a2 */ \
      .Arg<ffi::Buffer<ffi::F32>>() /* c2 */

#define VSFL_DISTINCT_ROW_ARGS                    \
  .Arg<ffi::Buffer<ffi::S32>>() /* object_id */  \
      .Arg<ffi::Buffer<ffi::S32>>() /* object_src */ \
      .Arg<ffi::Buffer<ffi::S32>>() /* action_id */  \
      .Arg<ffi::Buffer<ffi::S32>>() /* action_src */ \
      .Arg<ffi::Buffer<ffi::S32>>() /* counts */

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflEncode, Encode,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("relu")
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs
                                  VSFL_WEIGHT_ARGS
                                  VSFL_DISTINCT_ROW_ARGS
                                  .Ret<ffi::Buffer<ffi::F32>>());  // features

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflDistinctRows, FindDistinct,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // obs
                                  .Ret<ffi::Buffer<ffi::S32>>()    // object_id
                                  .Ret<ffi::Buffer<ffi::S32>>()    // object_src
                                  .Ret<ffi::Buffer<ffi::S32>>()    // action_id
                                  .Ret<ffi::Buffer<ffi::S32>>()    // action_src
                                  .Ret<ffi::Buffer<ffi::S32>>());  // counts

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflEncodeBwd, EncodeBwd,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("relu")
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs
                                  VSFL_WEIGHT_ARGS
                                  VSFL_DISTINCT_ROW_ARGS
                                  .Arg<ffi::Buffer<ffi::F32>>()    // d features
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d w1
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d b1
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d w2
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d b2
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d a1
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d c1
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d a2
                                  .Ret<ffi::Buffer<ffi::F32>>());  // d c2

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflTowerForward, TowerForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("relu")
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs
                                  VSFL_WEIGHT_ARGS
                                  .Arg<ffi::Buffer<ffi::F32>>()    // mlp_0 kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()    // mlp_0 bias
                                  .Arg<ffi::Buffer<ffi::F32>>()    // mlp_1 kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()    // mlp_1 bias
                                  .Arg<ffi::Buffer<ffi::F32>>()    // head kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()    // head bias
                                  .Ret<ffi::Buffer<ffi::F32>>());  // outputs

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflDenseGrads, DenseGrads,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // x
                                  .Arg<ffi::Buffer<ffi::F32>>()    // g
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d kernel
                                  .Ret<ffi::Buffer<ffi::F32>>());  // d bias

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflTanhDenseBwd, TanhDenseBwd,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // x
                                  .Arg<ffi::Buffer<ffi::F32>>()    // y = tanh(x @ kernel + bias)
                                  .Arg<ffi::Buffer<ffi::F32>>()    // g = d loss / d y
                                  .Arg<ffi::Buffer<ffi::F32>>()    // kernel^T
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d x
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d kernel
                                  .Ret<ffi::Buffer<ffi::F32>>());  // d bias

// The vector instruction set this library was compiled for (what `vsfl bench` reports).
extern "C" const char* VsflInstructionSet() { return kInstructionSet; }
