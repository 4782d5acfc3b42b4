// The whole tower forward (vsfl_tower_forward): encoders, MLP and head on lane blocks of samples.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "encoders.h"

namespace vsfl {
namespace {

constexpr int kPadded = 128;  // an observation padded to whole vectors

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

}  // namespace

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

}  // namespace vsfl
