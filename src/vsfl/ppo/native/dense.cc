// Dense-layer gradients in training: vsfl_dense_grads (a layer's weight gradients) and
// vsfl_tanh_dense_bwd (the whole backward of a tanh layer).

#include <algorithm>
#include <cstdint>
#include <vector>

#include "calls.h"
#include "simd.h"

namespace vsfl {
namespace {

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

}  // namespace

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

}  // namespace vsfl
