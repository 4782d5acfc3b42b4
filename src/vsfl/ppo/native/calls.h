// A vsfl.ppo.networks.Tower as XLA FFI custom calls for the CPU (built and loaded by
// vsfl/ppo/native/__init__.py; see docs/ppo.md): the two shared encoders forward and backward
// (training), the whole tower forward (acting), and dense-layer weight gradients (training).
//
// The sources, one job each (compiled together into one library):
//   simd.h           16-float vectors, tanh, activations, 16 x 16 transposes
//   calls.h          this file: the calls' contract and declarations, the work loop on XLA's
//                    thread pool, shape checks
//   encoders.h/.cc   the encoders' widths and lane-block layers; vsfl_encode, vsfl_encode_bwd
//   distinct_rows.h/.cc  the distinct rows of a minibatch; vsfl_distinct_rows
//   tower.cc         the whole tower forward; vsfl_tower_forward
//   dense.cc         dense-layer gradients; vsfl_dense_grads, vsfl_tanh_dense_bwd
//   ffi.cc           the FFI bindings of the calls, the instruction set and compiled shape
//
// A tower reads an observation of 122 floats as 12 object rows of 9 features and 7 action rows
// of 2 click coordinates. The object encoder 9 -> 32 -> 16 is applied to every row that is not
// all zero and pooled over those rows as [sum, max] (a scene without such rows pools to zeros);
// the action encoder 2 -> 8 -> 16 is applied to every action row and the 7 encodings are kept in
// slot order. The result is the tower's 144 encoder features, [sum 16, max 16, 7 x 16], exactly
// the function `vsfl.ppo.reference_network.ReferenceTower` computes (same layout, same masks).
// Each dense layer is followed by the activation (tanh, or relu when the attribute relu is 1).
//
// Targets (every buffer float32, row-major; G = the leading "group" dims of the weights, one set
// of weights per group, e.g. one per seed under jax.vmap; B = samples per group):
//   vsfl_distinct_rows (obs [G.., B, 122]) -> the distinct-row residuals of each group's samples
//                     (object_id, object_src, action_id, action_src, counts; distinct_rows.h)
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
// minibatch (distinct_rows.h), on lane blocks of 16 distinct rows; for acting (the whole tower),
// on blocks of kLanes = 16 samples with one sample per vector lane ("Lane blocks", simd.h).
// Work is cut into chunks of samples or distinct rows of one group, run on XLA's intra-op thread
// pool.
// Weight gradients are summed per chunk and the chunks are added in a fixed order, so results do
// not depend on the number of threads or on scheduling: the kernel is deterministic.
//
// tanh is computed here (not by libm) as a rational function within 3e-7 of tanh (Tanh, simd.h);
// its derivative is taken as 1 - tanh^2 from the output.

#ifndef VSFL_PPO_NATIVE_CALLS_H_
#define VSFL_PPO_NATIVE_CALLS_H_

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <initializer_list>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace vsfl {

namespace ffi = xla::ffi;

// The calls, bound to their FFI targets in ffi.cc (arguments in the order of the bindings).
ffi::Error FindDistinct(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> obs, ffi::ResultBuffer<ffi::S32> object_id,
                        ffi::ResultBuffer<ffi::S32> object_src, ffi::ResultBuffer<ffi::S32> action_id,
                        ffi::ResultBuffer<ffi::S32> action_src, ffi::ResultBuffer<ffi::S32> counts);
ffi::Error Encode(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                  ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                  ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                  ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::S32> object_id, ffi::Buffer<ffi::S32> object_src,
                  ffi::Buffer<ffi::S32> action_id, ffi::Buffer<ffi::S32> action_src, ffi::Buffer<ffi::S32> counts,
                  ffi::ResultBuffer<ffi::F32> feat_out);
ffi::Error EncodeBwd(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                     ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                     ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                     ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::S32> object_id, ffi::Buffer<ffi::S32> object_src,
                     ffi::Buffer<ffi::S32> action_id, ffi::Buffer<ffi::S32> action_src, ffi::Buffer<ffi::S32> counts,
                     ffi::Buffer<ffi::F32> dfeat, ffi::ResultBuffer<ffi::F32> dw1,
                     ffi::ResultBuffer<ffi::F32> db1, ffi::ResultBuffer<ffi::F32> dw2, ffi::ResultBuffer<ffi::F32> db2,
                     ffi::ResultBuffer<ffi::F32> da1, ffi::ResultBuffer<ffi::F32> dc1,
                     ffi::ResultBuffer<ffi::F32> da2, ffi::ResultBuffer<ffi::F32> dc2);
ffi::Error TowerForward(ffi::ThreadPool pool, int64_t relu, ffi::Buffer<ffi::F32> obs, ffi::Buffer<ffi::F32> w1,
                        ffi::Buffer<ffi::F32> b1, ffi::Buffer<ffi::F32> w2, ffi::Buffer<ffi::F32> b2,
                        ffi::Buffer<ffi::F32> a1, ffi::Buffer<ffi::F32> c1, ffi::Buffer<ffi::F32> a2,
                        ffi::Buffer<ffi::F32> c2, ffi::Buffer<ffi::F32> m0k, ffi::Buffer<ffi::F32> m0b,
                        ffi::Buffer<ffi::F32> m1k, ffi::Buffer<ffi::F32> m1b, ffi::Buffer<ffi::F32> head_k,
                        ffi::Buffer<ffi::F32> head_b, ffi::ResultBuffer<ffi::F32> out);
ffi::Error DenseGrads(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g,
                      ffi::ResultBuffer<ffi::F32> dk_out, ffi::ResultBuffer<ffi::F32> db_out);
ffi::Error TanhDenseBwd(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> y,
                        ffi::Buffer<ffi::F32> g, ffi::Buffer<ffi::F32> wt, ffi::ResultBuffer<ffi::F32> dx_out,
                        ffi::ResultBuffer<ffi::F32> dk_out, ffi::ResultBuffer<ffi::F32> db_out);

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

// The product of the dims before the last `trailing` ones (the groups of a call).
inline int64_t LeadingProduct(ffi::Span<const int64_t> dims, size_t trailing) {
  int64_t p = 1;
  for (size_t i = 0; i + trailing < dims.size(); ++i) p *= dims[i];
  return p;
}

// Whether the last dims are `want`.
inline bool TrailingIs(ffi::Span<const int64_t> dims, std::initializer_list<int64_t> want) {
  if (dims.size() < want.size()) return false;
  size_t i = dims.size() - want.size();
  for (int64_t d : want)
    if (dims[i++] != d) return false;
  return true;
}

}  // namespace vsfl

#endif  // VSFL_PPO_NATIVE_CALLS_H_
