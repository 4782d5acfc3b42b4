// The encoders of the towers kernel: the observation layout and the encoder widths compiled in
// (checked against vsfl.ppo.native.WIDTHS when the library is loaded), a group's weights, and the
// encoders' forward layers on lane blocks, shared by the training calls (encoders.cc) and the
// whole-tower forward (tower.cc).

#ifndef VSFL_PPO_NATIVE_ENCODERS_H_
#define VSFL_PPO_NATIVE_ENCODERS_H_

#include <cstdint>
#include <vector>

#include "calls.h"
#include "simd.h"

namespace vsfl {

constexpr int kRows = 12;         // object rows
constexpr int kFeatures = 9;      // floats per object row
constexpr int kSlots = 7;         // action rows
constexpr int kObs = 122;         // floats per observation
constexpr int kActionsAt = kRows * kFeatures;  // 108: where the action rows start
// The encoder widths compiled in, reported by VsflCompiledShape (ffi.cc): vsfl.ppo.native refuses
// a library whose widths are not its WIDTHS, so change both together.
constexpr int kH1 = 32;           // object encoder hidden width
constexpr int kE = 16;            // object encoder output width
constexpr int kHA = 8;            // action encoder hidden width
constexpr int kEA = 16;           // action encoder output width
constexpr int kFeat = 2 * kE + kSlots * kEA;  // 144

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


// Groups and samples from the shapes; an error message when they do not fit the contract.
struct Layout {
  int64_t groups = 0, samples = 0;
  const char* error = nullptr;
};

// Checks the observation and encoder shapes, then loads every group's encoder weights.
ffi::Error ReadEncoders(ffi::Buffer<ffi::F32>& obs, ffi::Buffer<ffi::F32>& w1, ffi::Buffer<ffi::F32>& b1,
                        ffi::Buffer<ffi::F32>& w2, ffi::Buffer<ffi::F32>& b2, ffi::Buffer<ffi::F32>& a1,
                        ffi::Buffer<ffi::F32>& c1, ffi::Buffer<ffi::F32>& a2, ffi::Buffer<ffi::F32>& c2, Layout& l,
                        std::vector<Weights>& weights);

}  // namespace vsfl

#endif  // VSFL_PPO_NATIVE_ENCODERS_H_
