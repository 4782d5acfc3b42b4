// The FFI bindings of the towers kernel's calls (calls.h), what the library was compiled for
// (the instruction set, as vsfl bench reports it) and the shape it was compiled for (checked by
// vsfl.ppo.native when it loads the library).

#include <cstdint>

#include "calls.h"
#include "encoders.h"
#include "simd.h"

namespace ffi = xla::ffi;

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

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflEncode, vsfl::Encode,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("relu")
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs
                                  VSFL_WEIGHT_ARGS
                                  VSFL_DISTINCT_ROW_ARGS
                                  .Ret<ffi::Buffer<ffi::F32>>());  // features

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflDistinctRows, vsfl::FindDistinct,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // obs
                                  .Ret<ffi::Buffer<ffi::S32>>()    // object_id
                                  .Ret<ffi::Buffer<ffi::S32>>()    // object_src
                                  .Ret<ffi::Buffer<ffi::S32>>()    // action_id
                                  .Ret<ffi::Buffer<ffi::S32>>()    // action_src
                                  .Ret<ffi::Buffer<ffi::S32>>());  // counts

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflEncodeBwd, vsfl::EncodeBwd,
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflTowerForward, vsfl::TowerForward,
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflDenseGrads, vsfl::DenseGrads,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // x
                                  .Arg<ffi::Buffer<ffi::F32>>()    // g
                                  .Ret<ffi::Buffer<ffi::F32>>()    // d kernel
                                  .Ret<ffi::Buffer<ffi::F32>>());  // d bias

XLA_FFI_DEFINE_HANDLER_SYMBOL(VsflTanhDenseBwd, vsfl::TanhDenseBwd,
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
extern "C" const char* VsflInstructionSet() { return vsfl::kInstructionSet; }

// The observation layout and encoder widths compiled in: object rows, floats per object row,
// action rows, object encoder hidden and output widths, action encoder hidden and output widths.
extern "C" void VsflCompiledShape(int32_t* shape) {
  const int32_t compiled[7] = {vsfl::kRows, vsfl::kFeatures, vsfl::kSlots, vsfl::kH1, vsfl::kE, vsfl::kHA, vsfl::kEA};
  for (int i = 0; i < 7; ++i) shape[i] = compiled[i];
}
