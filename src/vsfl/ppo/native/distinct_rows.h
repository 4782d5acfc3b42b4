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

#ifndef VSFL_PPO_NATIVE_DISTINCT_ROWS_H_
#define VSFL_PPO_NATIVE_DISTINCT_ROWS_H_

#include <cstdint>
#include <vector>

#include "calls.h"
#include "encoders.h"

namespace vsfl {

constexpr int64_t kDistinctChunk = 128;  // distinct rows (or tuples) per work item
constexpr int kActionFloats = 2 * kSlots;

// One group's distinct-row residuals (the buffers above).
struct DistinctRows {
  int32_t* object_id;
  int32_t* object_src;
  int32_t* action_id;
  int32_t* action_src;
  int32_t* counts;
};

// Reads the distinct-row residuals of `groups` x `samples` samples, checking their sizes and that
// every count, id and source is in range, so that residuals that did not come from
// FindDistinctRows for these observations are an error, not an out-of-bounds read.
ffi::Error ReadDistinctRows(int64_t groups, int64_t samples, ffi::Buffer<ffi::S32>& object_id,
                            ffi::Buffer<ffi::S32>& object_src, ffi::Buffer<ffi::S32>& action_id,
                            ffi::Buffer<ffi::S32>& action_src, ffi::Buffer<ffi::S32>& counts,
                            std::vector<DistinctRows>& d);

// A range of one group's distinct object rows (action tuples when `actions`).
struct DistinctRange {
  int64_t group;
  bool actions;
  int64_t begin, end;
};

// Every group's distinct rows and tuples cut into ranges of kDistinctChunk.
std::vector<DistinctRange> DistinctRanges(const std::vector<DistinctRows>& d, bool with_actions);

}  // namespace vsfl

#endif  // VSFL_PPO_NATIVE_DISTINCT_ROWS_H_
