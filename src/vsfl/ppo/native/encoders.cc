// The encoders in training (vsfl_encode, vsfl_encode_bwd): forward and backward over the distinct
// rows and tuples of a minibatch (distinct_rows.h), in lane blocks (encoders.h).

#include "encoders.h"

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <vector>

#include "distinct_rows.h"

namespace vsfl {
namespace {

constexpr int64_t kChunk = 128;               // samples per work item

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

}  // namespace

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

}  // namespace vsfl
