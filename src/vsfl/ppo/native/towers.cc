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
//   vsfl_encode      (obs [G.., B, 122], w1 [G.., 9, 32], b1 [G.., 32], w2 [G.., 32, 16],
//                     b2 [G.., 16], a1 [G.., 2, 8], c1 [G.., 8], a2 [G.., 8, 16], c2 [G.., 16])
//                     -> features [G.., B, 144]
//   vsfl_encode_bwd  (obs, the 8 weights, d features [G.., B, 144])
//                     -> the gradients of w1, b1, w2, b2, a1, c1, a2, c2 (shapes as the weights);
//                     the activations are recomputed in blocks of samples (nothing is stored
//                     between the forward and the backward call)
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
// The encoders run on blocks of kLanes = 16 samples with one sample per vector lane (see "Lane
// blocks" below). Work is cut into chunks of kChunk samples of one group, run on XLA's intra-op
// thread pool.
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

typedef float v16 __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));
typedef float v8 __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));

template <typename V> struct IntOf;
template <> struct IntOf<v16> { using type = v16i; };
template <> struct IntOf<v8> { using type = v8i; };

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
template <typename V>
inline V Splat(float a) {
  return V{} + a;
}
// One float in every lane, as one broadcast instruction (Splat's V{} + a also adds +0.0, which
// costs an instruction and a register in an inner loop).
inline v16 Broadcast(float a) {
  const v16 v = {a};
  return __builtin_shuffle(v, v16i{});
}

// tanh(x) = x P(x^2) / Q(x^2) on |x| <= 9 (beyond, tanh rounds to +-1 in float32), with P of
// degree 6 and Q of degree 3 fitted here to tanh's relative error on [0, 9] (Sanathanan-Koerner
// iterations in float64: 2.2e-8; evaluated in float32: within 3.0e-7 of tanh, about 2.5 ulp).
// The result is clamped to [-1, 1] so that 1 - tanh^2 is never negative.
template <typename V>
inline V Tanh(V x) {
  const V limit = Splat<V>(9.0f);
  x = x > limit ? limit : x;
  x = x < -limit ? -limit : x;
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
  t = t > one ? one : t;
  return t < -one ? -one : t;
}

template <bool kRelu, typename V>
inline V Activate(V x) {
  if constexpr (kRelu) {
    const V zero = {};
    return x > zero ? x : zero;
  } else {
    return Tanh(x);
  }
}

// d activation / d input, from the activation's output y.
template <bool kRelu, typename V>
inline V Slope(V y) {
  if constexpr (kRelu) {
    const V zero = {};
    return y > zero ? Splat<V>(1.0f) : zero;
  } else {
    return 1.0f - y * y;
  }
}

inline v16 Max(v16 a, v16 b) { return b > a ? b : a; }

inline bool Any(v16i mask) {
  int32_t bits = 0;
  for (int l = 0; l < 16; ++l) bits |= mask[l];
  return bits != 0;
}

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
// Lane blocks: the encoders run on kLanes samples at a time with one sample per vector lane, so
// every product is a full-width multiply-add by a broadcast weight, the activations and the pool
// over rows are lane-wise, and nothing is reduced across lanes until a chunk's weight gradients
// are summed. Observations and feature (gradients) are transposed into and out of this layout
// 16 x 16 at a time in registers.

constexpr int kLanes = 16;
constexpr int kPadded = 128;  // an observation padded to whole vectors

// Swaps the off-diagonal s x s blocks of every 2s x 2s block of the 16 x 16 matrix m (rows are
// vectors); rounds s = 8, 4, 2, 1 together transpose it.
template <int s>
inline void TransposeRound(v16* m) {
  v16i lo, hi;
  for (int l = 0; l < 16; ++l) {
    lo[l] = (l & s) ? 16 + l - s : l;
    hi[l] = (l & s) ? 16 + l : l + s;
  }
  for (int i = 0; i < 16; ++i) {
    if (i & s) continue;
    const v16 a = m[i], b = m[i + s];
    m[i] = __builtin_shuffle(a, b, lo);
    m[i + s] = __builtin_shuffle(a, b, hi);
  }
}

inline void Transpose16(v16* m) {
  TransposeRound<8>(m);
  TransposeRound<4>(m);
  TransposeRound<2>(m);
  TransposeRound<1>(m);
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

// The activations of one block that the backward pass needs.
struct LaneActivations {
  v16 h[kRows][kH1];   // object encoder hidden activations
  v16 z[kRows][kE];    // object encoder outputs
  v16 mx[kE];          // their max over the present rows
  v16 u[kSlots][kHA];  // action encoder hidden activations
  v16 za[kSlots][kEA]; // action encoder outputs
};

// feat[0..144): the block's encoder features (column-wise); with acts, the activations too.
template <bool kRelu>
void ForwardLanes(const Weights& w, const LaneInput& in, v16* feat, LaneActivations* acts) {
  const float *W1 = w.W1(), *B1 = w.B1(), *W2 = w.W2(), *B2 = w.B2();
  const float *A1 = w.A1(), *C1 = w.C1(), *A2 = w.A2(), *C2 = w.C2();
  v16 sum[kE], mx[kE];
  for (int u = 0; u < kE; ++u) {
    sum[u] = v16{};
    mx[u] = Splat<v16>(-std::numeric_limits<float>::infinity());
  }
  v16 h_local[kH1], z[kE];
  for (int r = 0; r < kRows; ++r) {
    if (!in.row_any[r]) continue;
    const v16* x = in.x + r * kFeatures;
    v16* h = acts ? acts->h[r] : h_local;
    for (int half = 0; half < 2; ++half) {
      v16 acc[16];
      for (int j = 0; j < 16; ++j) acc[j] = Splat<v16>(B1[16 * half + j]);
      for (int k = 0; k < kFeatures; ++k) {
        const v16 xk = x[k];
        for (int j = 0; j < 16; ++j) acc[j] += xk * W1[k * kH1 + 16 * half + j];
      }
      for (int j = 0; j < 16; ++j) h[16 * half + j] = Activate<kRelu>(acc[j]);
    }
    for (int u = 0; u < kE; ++u) z[u] = Splat<v16>(B2[u]);
    for (int j = 0; j < kH1; ++j) {
      const v16 hj = h[j];
      for (int u = 0; u < kE; ++u) z[u] += hj * W2[j * kE + u];
    }
    const v16i p = in.present[r];
    for (int u = 0; u < kE; ++u) {
      z[u] = Activate<kRelu>(z[u]);
      sum[u] += p ? z[u] : v16{};
      mx[u] = p ? Max(mx[u], z[u]) : mx[u];
      if (acts) acts->z[r][u] = z[u];
    }
  }
  for (int u = 0; u < kE; ++u) {
    mx[u] = in.has_rows ? mx[u] : v16{};
    feat[u] = sum[u];
    feat[kE + u] = mx[u];
    if (acts) acts->mx[u] = mx[u];
  }
  for (int a = 0; a < kSlots; ++a) {
    const v16 p0 = in.x[kActionsAt + 2 * a], p1 = in.x[kActionsAt + 2 * a + 1];
    v16 u_local[kHA];
    v16* uu = acts ? acts->u[a] : u_local;
    for (int j = 0; j < kHA; ++j) uu[j] = Activate<kRelu>(C1[j] + p0 * A1[j] + p1 * A1[kHA + j]);
    v16* za = feat + 2 * kE + a * kEA;
    for (int v = 0; v < kEA; ++v) za[v] = Splat<v16>(C2[v]);
    for (int j = 0; j < kHA; ++j) {
      const v16 uj = uu[j];
      for (int v = 0; v < kEA; ++v) za[v] += uj * A2[j * kEA + v];
    }
    for (int v = 0; v < kEA; ++v) {
      za[v] = Activate<kRelu>(za[v]);
      if (acts) acts->za[a][v] = za[v];
    }
  }
}

// Encoder features of samples [s0, s1) of one group, written row-major to feat.
template <bool kRelu>
void ForwardChunk(const Weights& w, const float* obs, float* feat, int64_t s0, int64_t s1) {
  LaneInput in;
  v16 f[kFeat];
  for (int64_t b0 = s0; b0 < s1; b0 += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, s1 - b0));
    LoadLanes(obs + b0 * kObs, n, in);
    ForwardLanes<kRelu>(w, in, f, nullptr);
    StoreTransposed(f, kFeat, n, kFeat, feat + b0 * kFeat);
  }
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

// Backward over samples [s0, s1) of one group, adding the weight gradients to g: per block, the
// activations are recomputed (cheaper than storing them in the forward call and reading them
// back), the output and hidden gradients computed lane-wise, and the weight gradients added to
// per-lane accumulators in register tiles; the lanes are summed once per chunk.
template <bool kRelu>
void BackwardChunk(const Weights& w, const float* obs, const float* dfeat, int64_t s0, int64_t s1, Grads& g) {
  const float *W2 = w.W2(), *A2 = w.A2();
  const v16 one = Splat<v16>(1.0f), zero = {};
  LaneInput in;
  LaneActivations act;
  v16 feat[kFeat], df[kFeat];
  v16 dz[kRows][kE], dh[kRows][kH1];
  v16 dza[kSlots][kEA], dua[kSlots][kHA];
  auto lg = std::make_unique<LaneGrads>();
  std::memset(lg.get(), 0, sizeof(LaneGrads));
  for (int64_t b0 = s0; b0 < s1; b0 += kLanes) {
    const int n = static_cast<int>(std::min<int64_t>(kLanes, s1 - b0));
    LoadLanes(obs + b0 * kObs, n, in);
    ForwardLanes<kRelu>(w, in, feat, &act);
    LoadTransposed(dfeat + b0 * kFeat, n, kFeat, kFeat, df, kFeat);

    // Object rows: the max pool's gradient is shared equally among tied rows.
    v16 dmax[kE];
    for (int u = 0; u < kE; ++u) {
      v16 ties = {};
      for (int r = 0; r < kRows; ++r)
        if (in.row_any[r]) ties += (in.present[r] & (act.z[r][u] == act.mx[u])) ? one : zero;
      dmax[u] = df[kE + u] / (ties > zero ? ties : one);
    }
    int rows[kRows], count = 0;
    for (int r = 0; r < kRows; ++r) {
      if (!in.row_any[r]) continue;
      rows[count++] = r;
      const v16i p = in.present[r];
      for (int u = 0; u < kE; ++u) {
        const v16 z = act.z[r][u];
        const v16 d = (df[u] + (z == act.mx[u] ? dmax[u] : zero)) * Slope<kRelu>(z);
        dz[r][u] = p ? d : zero;
      }
      for (int half = 0; half < 2; ++half) {
        v16 acc[16] = {};
        for (int u = 0; u < kE; ++u) {
          const v16 d = dz[r][u];
          for (int j = 0; j < 16; ++j) acc[j] += d * W2[(16 * half + j) * kE + u];
        }
        for (int j = 0; j < 16; ++j) dh[r][16 * half + j] = acc[j] * Slope<kRelu>(act.h[r][16 * half + j]);
      }
    }
    // W2 [j][u] += h[j] dz[u];  W1 [k][j] += x[k] dh[j];  biases.
    for (int j0 = 0; j0 < kH1; j0 += 4)
      for (int u0 = 0; u0 < kE; u0 += 4)
        OuterTile<4, 4>(&lg->w2[j0][u0], kE, &act.h[0][0], kH1, j0, &dz[0][0], kE, u0, rows, count);
    for (int k0 = 0; k0 < kFeatures; k0 += 3)
      for (int j0 = 0; j0 < kH1; j0 += 4)
        OuterTile<3, 4>(&lg->w1[k0][j0], kH1, in.x, kFeatures, k0, &dh[0][0], kH1, j0, rows, count);
    for (int i = 0; i < count; ++i) {
      const int r = rows[i];
      for (int j = 0; j < kH1; ++j) lg->b1[j] += dh[r][j];
      for (int u = 0; u < kE; ++u) lg->b2[u] += dz[r][u];
    }

    // Action rows.
    for (int a = 0; a < kSlots; ++a) {
      for (int v = 0; v < kEA; ++v) dza[a][v] = df[2 * kE + a * kEA + v] * Slope<kRelu>(act.za[a][v]);
      for (int j = 0; j < kHA; ++j) {
        v16 acc = {};
        for (int v = 0; v < kEA; ++v) acc += dza[a][v] * A2[j * kEA + v];
        dua[a][j] = acc * Slope<kRelu>(act.u[a][j]);
      }
    }
    static constexpr int kAllSlots[kSlots] = {0, 1, 2, 3, 4, 5, 6};
    for (int j0 = 0; j0 < kHA; j0 += 4)
      for (int v0 = 0; v0 < kEA; v0 += 4)
        OuterTile<4, 4>(&lg->a2[j0][v0], kEA, &act.u[0][0], kHA, j0, &dza[0][0], kEA, v0, kAllSlots, kSlots);
    for (int a = 0; a < kSlots; ++a) {
      const v16 p0 = in.x[kActionsAt + 2 * a], p1 = in.x[kActionsAt + 2 * a + 1];
      for (int j = 0; j < kHA; ++j) {
        lg->a1[0][j] += p0 * dua[a][j];
        lg->a1[1][j] += p1 * dua[a][j];
        lg->c1[j] += dua[a][j];
      }
      for (int v = 0; v < kEA; ++v) lg->c2[v] += dza[a][v];
    }
  }
  Grads chunk;
  FoldLanes(*lg, chunk);
  g.Add(chunk);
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

ffi::Error Encode(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                  ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                  ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                  ffi::Buffer<ffi::F32> c2, ffi::ResultBuffer<ffi::F32> feat_out) {
  Layout l;
  std::vector<Weights> weights;
  if (ffi::Error error = ReadEncoders(obs, w1, b1, w2, b2, a1, c1, a2, c2, l, weights); error.failure()) return error;
  const int64_t per_group = (l.samples + kChunk - 1) / kChunk;
  const float* o = obs.typed_data();
  float* feat = feat_out->typed_data();
  auto body = [&](int64_t item) {
    const int64_t g = item / per_group, c = item % per_group;
    const int64_t s0 = c * kChunk, s1 = std::min(l.samples, s0 + kChunk);
    const float* og = o + g * l.samples * kObs;
    float* fg = feat + g * l.samples * kFeat;
    if (relu) {
      ForwardChunk<true>(weights[g], og, fg, s0, s1);
    } else {
      ForwardChunk<false>(weights[g], og, fg, s0, s1);
    }
  };
  ParallelFor(pool, l.groups * per_group, body);
  return ffi::Error::Success();
}

ffi::Error EncodeBwd(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                     ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                     ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                     ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::F32> dfeat, ffi::ResultBuffer<ffi::F32> dw1,
                     ffi::ResultBuffer<ffi::F32> db1, ffi::ResultBuffer<ffi::F32> dw2, ffi::ResultBuffer<ffi::F32> db2,
                     ffi::ResultBuffer<ffi::F32> da1, ffi::ResultBuffer<ffi::F32> dc1,
                     ffi::ResultBuffer<ffi::F32> da2, ffi::ResultBuffer<ffi::F32> dc2) {
  Layout l;
  std::vector<Weights> weights;
  if (ffi::Error error = ReadEncoders(obs, w1, b1, w2, b2, a1, c1, a2, c2, l, weights); error.failure()) return error;
  if (dfeat.element_count() != l.groups * l.samples * kFeat)
    return ffi::Error::InvalidArgument("vsfl_encode_bwd: feature gradients of the wrong size");
  const int64_t per_group = (l.samples + kChunk - 1) / kChunk;
  std::vector<Grads> parts(std::max<int64_t>(1, l.groups * per_group));
  auto body = [&](int64_t item) {
    const int64_t g = item / per_group, c = item % per_group;
    const int64_t s0 = c * kChunk, s1 = std::min(l.samples, s0 + kChunk);
    const float* og = obs.typed_data() + g * l.samples * kObs;
    const float* dg = dfeat.typed_data() + g * l.samples * kFeat;
    if (relu) {
      BackwardChunk<true>(weights[g], og, dg, s0, s1, parts[item]);
    } else {
      BackwardChunk<false>(weights[g], og, dg, s0, s1, parts[item]);
    }
  };
  ParallelFor(pool, l.groups * per_group, body);
  for (int64_t g = 0; g < l.groups; ++g) {
    Grads total;
    for (int64_t c = 0; c < per_group; ++c) total.Add(parts[g * per_group + c]);
    WriteGrads(total, dw1->typed_data() + g * kFeatures * kH1, db1->typed_data() + g * kH1,
               dw2->typed_data() + g * kH1 * kE, db2->typed_data() + g * kE, da1->typed_data() + g * 2 * kHA,
               dc1->typed_data() + g * kHA, da2->typed_data() + g * kHA * kEA, dc2->typed_data() + g * kEA);
  }
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// The whole tower, forward only (inference: the rollout's actor, the critic of visited states):
// encoder features, then the MLP of two hidden layers and the head, all on lane blocks (the
// features come out of the encoders with one sample per lane, so every layer is a full-width
// multiply-add by a broadcast weight and needs no transpose until the outputs are stored).

constexpr int kColumns = 16;             // the head is computed as 16 outputs (zero-padded)
constexpr int64_t kInferenceChunk = 32;  // samples per work item

// y[j] = act(b[j] + sum_k x[k] W[k][j]) for j < N (a multiple of 8), for two lane blocks a and b
// at once (32 samples): each weight, broadcast once, feeds both blocks, which halves the weight
// traffic per multiply-add. W is [K, ldw] row-major.
template <int kActivation>  // 0: none, 1: tanh, 2: relu
void DenseLanes(const v16* xa, const v16* xb, int64_t K, const float* W, int64_t ldw, const float* b, int64_t N,
                v16* ya, v16* yb) {
  constexpr int kCols = 8;
  for (int64_t j0 = 0; j0 < N; j0 += kCols) {
    v16 acc_a[kCols], acc_b[kCols];
    for (int j = 0; j < kCols; ++j) acc_a[j] = acc_b[j] = Splat<v16>(b[j0 + j]);
    for (int64_t k = 0; k < K; ++k) {
      const v16 xka = xa[k], xkb = xb[k];
      const float* w = W + k * ldw + j0;
      for (int j = 0; j < kCols; ++j) {
        acc_a[j] += xka * w[j];
        acc_b[j] += xkb * w[j];
      }
    }
    for (int j = 0; j < kCols; ++j) {
      v16 va = acc_a[j], vb = acc_b[j];
      if constexpr (kActivation == 1) {
        va = Activate<false>(va);
        vb = Activate<false>(vb);
      }
      if constexpr (kActivation == 2) {
        va = Activate<true>(va);
        vb = Activate<true>(vb);
      }
      ya[j0 + j] = va;
      yb[j0 + j] = vb;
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
      ForwardLanes<kRelu>(w, in, feat[half], nullptr);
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

constexpr int kTileRows = 6;       // kernel rows of a register tile
constexpr int kBlockRows = 128;    // samples per cache block
constexpr int64_t kGradChunk = 2048;  // samples per work item (the last takes the remainder)

// C[0..R, 0..16 CV) (+)= x[0..rows, 0..R)^T g[0..rows, 0..16 CV); x, g with leading dims ldx, ldg.
template <int R, int CV>
void GradTile(const float* x, int64_t ldx, const float* g, int64_t ldg, float* c, int64_t ldc, int64_t rows,
              bool accumulate) {
  v16 acc[R][CV];
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) acc[i][v] = accumulate ? Load<v16>(c + i * ldc + 16 * v) : v16{};
  for (int64_t m = 0; m < rows; ++m) {
    const float* gm = g + m * ldg;
    v16 b[CV];
    for (int v = 0; v < CV; ++v) b[v] = Load<v16>(gm + 16 * v);
    const float* xm = x + m * ldx;
    for (int i = 0; i < R; ++i) {
      const v16 a = Broadcast(xm[i]);
      for (int v = 0; v < CV; ++v) acc[i][v] += a * b[v];
    }
  }
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) Store(c + i * ldc + 16 * v, acc[i][v]);
}

using GradTileFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, int64_t, bool);

// The instantiation of a register-tile kernel for `rows` (1..6) rows and `cv` (1..4) vectors of
// columns: Kernel::Fn<R, CV> names it.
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
    for (int64_t j0 = 0; j0 < n; j0 += 64) {
      const int cv = static_cast<int>(std::min<int64_t>(64, n - j0) / 16);
      TileFor<GradTiles>(r, cv)(xb + i0, k, gb + j0, n, dk + i0 * n + j0, n, block, accumulate);
    }
  }
  for (int64_t j = 0; j < n; j += 16) {
    v16 sum = Load<v16>(db + j);
    for (int64_t m = 0; m < block; ++m) sum += Load<v16>(gb + m * n + j);
    Store(db + j, sum);
  }
}

// dk [K, N] = x^T g and db [N] = column sums of g over `rows` samples (overwritten).
void DenseGradsChunk(const float* x, const float* g, int64_t rows, int64_t k, int64_t n, float* dk, float* db) {
  for (int64_t j = 0; j < n; j += 16) Store(db + j, v16{});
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
      for (int64_t i = 0; i < k * n; i += 16) Store(ok + i, Load<v16>(ok + i) + Load<v16>(pk + i));
      for (int64_t j = 0; j < n; j += 16) Store(ob + j, Load<v16>(ob + j) + Load<v16>(pb + j));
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

// c[0..R, 0..16 CV) = a[0..R, 0..n) @ b[0..n, 0..16 CV); a, b, c with leading dims lda, ldb, ldc.
template <int R, int CV>
void ProductTile(const float* a, int64_t lda, const float* b, int64_t ldb, float* c, int64_t ldc, int64_t n) {
  v16 acc[R][CV];
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) acc[i][v] = v16{};
  for (int64_t k = 0; k < n; ++k) {
    v16 bk[CV];
    for (int v = 0; v < CV; ++v) bk[v] = Load<v16>(b + k * ldb + 16 * v);
    for (int i = 0; i < R; ++i) {
      const v16 ai = Broadcast(a[i * lda + k]);
      for (int v = 0; v < CV; ++v) acc[i][v] += ai * bk[v];
    }
  }
  for (int i = 0; i < R; ++i)
    for (int v = 0; v < CV; ++v) Store(c + i * ldc + 16 * v, acc[i][v]);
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
  const v16 one = Splat<v16>(1.0f);
  for (int64_t j = 0; j < n; j += 16) Store(db + j, v16{});
  for (int64_t m0 = 0; m0 < rows; m0 += kBlockRows) {
    const int64_t block = std::min<int64_t>(kBlockRows, rows - m0);
    for (int64_t m = 0; m < block; ++m) {
      const float* ym = y + (m0 + m) * n;
      const float* gm = g + (m0 + m) * n;
      for (int64_t j = 0; j < n; j += 16) {
        const v16 yv = Load<v16>(ym + j);
        Store(gp + m * n + j, Load<v16>(gm + j) * (one - yv * yv));
      }
    }
    const float* xb = x + m0 * k;
    AddBlockGrads(xb, gp, block, k, n, m0 > 0, dk, db);
    float* dxb = dx + m0 * k;
    for (int64_t i0 = 0; i0 < block; i0 += kTileRows) {
      const int r = static_cast<int>(std::min<int64_t>(kTileRows, block - i0));
      for (int64_t j0 = 0; j0 < k; j0 += 64) {
        const int cv = static_cast<int>(std::min<int64_t>(64, k - j0) / 16);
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflEncode, Encode,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("relu")
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs
                                  VSFL_WEIGHT_ARGS
                                  .Ret<ffi::Buffer<ffi::F32>>());  // features

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflEncodeBwd, EncodeBwd,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("relu")
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs
                                  VSFL_WEIGHT_ARGS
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
