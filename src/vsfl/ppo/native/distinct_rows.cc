// The distinct rows of a minibatch (see distinct_rows.h): the hash table that finds them, the
// check of the residuals the encoders read, and the call vsfl_distinct_rows.

#include "distinct_rows.h"

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

namespace vsfl {
namespace {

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

}  // namespace

std::vector<DistinctRange> DistinctRanges(const std::vector<DistinctRows>& d, bool with_actions) {
  std::vector<DistinctRange> ranges;
  for (int64_t g = 0; g < static_cast<int64_t>(d.size()); ++g)
    for (int kind = 0; kind < (with_actions ? 2 : 1); ++kind)
      for (int64_t b = 0; b < d[g].counts[kind]; b += kDistinctChunk)
        ranges.push_back(DistinctRange{g, kind == 1, b, std::min<int64_t>(d[g].counts[kind], b + kDistinctChunk)});
  return ranges;
}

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


}  // namespace vsfl
