"""The CPU kernel of `vsfl.physics.jax_sim`, built from `chipmunk_lanes.cc` on first use.

`jax_sim.run_frames` computes the same Chipmunk steps two ways:

- "xla": the pure-JAX kernel (any backend; the reference the native kernel is tested against);
- "native": an XLA FFI custom call for the CPU, C++ with GCC vector extensions, that runs each
  group of scenes (four SIMD vectors, whose solver dependency chains overlap: 32 scenes with
  AVX2; x86-64 builds leave AVX-512 out, see COMPILE_FLAGS) through all its frames with its state in L1, and finishes balls at rest in closed
  form (same bits). It is several times faster than the XLA kernel on the CPU (figures:
  benchmarks/RESULTS.md, `vsfl bench sim`).

`jax_sim` picks "native" on the CPU when this module can build it (`available()`), else "xla";
`PhysicsParams.kernel` or the environment variable `VSFL_PHYSICS_KERNEL` (auto, xla, native)
chooses explicitly.

Building needs a C++17 compiler (`$CXX`, else `c++`/`g++`/`clang++` on the PATH) and takes a few
seconds once per machine; the library is cached under `$VSFL_CACHE_DIR` (default
`~/.cache/vsfl`), keyed by the source, the jaxlib version and the CPU's instruction set, and
written atomically so that concurrent processes can build it at the same time. Without a
compiler, `available()` is False, a one-line warning says why, and the XLA kernel is used.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsfl import native_build
from vsfl.native_build import NativeBuildError

SOURCE = Path(__file__).with_name("chipmunk_lanes.cc")
TARGET_NAME = "vsfl_run_frames"
HANDLER_SYMBOL = "VsflRunFrames"
COMPILE_FLAGS = (
    "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC",
    # IEEE float32 as XLA computes it: no FMA contraction, no reassociation.
    "-ffp-contract=off", "-fno-math-errno",
) + (
    # The kernel's AVX-512 code path (16-float vectors, gathers and masked scatters) gave wrong
    # trajectories on an AMD Zen 4 VM (2026-12-21): an untrained policy solved 30.9% of the
    # dr-fresh suite against 41.2% with the XLA kernel and with this kernel built for AVX2, and
    # tests/test_cli_checkpoints.py and the headroom tests failed. Until that path is found and
    # fixed, x86-64 builds leave AVX-512 out and run the 8-float AVX2 path (on an AVX2 CPU this
    # flag changes nothing). The lane layout is not the fault: forced to 16-float vectors with
    # plain loops instead of the three AVX-512 intrinsics, an AVX2 build gives the right 41.2%
    # (benchmarks/RESULTS.md, "PLR⊥ at 5 M steps").
    ("-mno-avx512f",) if platform.machine() in ("x86_64", "AMD64") else ()
)
BALL_FIELDS = 9
PARAM_FIELDS = 9
SCENE_FIELDS = 5
MAX_BLOCKS = 16
MAX_SLOTS = 4


class NativeKernelError(NativeBuildError):
    """The native kernel cannot be built or loaded (the message says why, in one line)."""


_LIBRARY = native_build.NativeLibrary(SOURCE, COMPILE_FLAGS, {TARGET_NAME: HANDLER_SYMBOL}, NativeKernelError,
                                      "the native CPU physics kernel", "using the XLA kernel")


def library_path() -> Path:
    """The cached library of this machine, jax version and source."""
    return native_build.library_path(SOURCE, COMPILE_FLAGS)


build = _LIBRARY.build
"""Compile the kernel unless the cached library exists; return its path. Raises
NativeKernelError naming the problem (no compiler, compile error, unwritable cache)."""
available = _LIBRARY.available
"""True when the native kernel is built (or builds now) and registered with XLA; else one warning."""
require = _LIBRARY.require
"""Build and register the kernel, raising NativeKernelError if that is impossible."""
instruction_set = _LIBRARY.instruction_set
"""The vector instruction set the kernel was compiled for here ("AVX-512", "AVX2", ...)."""


def _raw_call(settings: tuple, ball, jn, jt, age, active, scene, radius, params, budget, floor):
    """The custom call itself: arrays with ONE trailing lane axis (see chipmunk_lanes.cc)."""
    max_frames, substeps, iterations, slots, persistence, never_touched = settings
    lanes = ball.shape[-1]
    n_blocks = jn.shape[0]
    result_types = (
        jax.ShapeDtypeStruct((BALL_FIELDS, lanes), jnp.float32),
        jax.ShapeDtypeStruct((n_blocks, lanes), jnp.float32),
        jax.ShapeDtypeStruct((n_blocks, lanes), jnp.float32),
        jax.ShapeDtypeStruct((n_blocks, lanes), jnp.int32),
        jax.ShapeDtypeStruct((lanes,), jnp.int32),
    )
    call = jax.ffi.ffi_call(TARGET_NAME, result_types)
    return call(
        ball, jn, jt, age, active, scene, radius, params, budget, floor,
        max_frames=np.int64(max_frames), substeps=np.int64(substeps), iterations=np.int64(iterations),
        slots=np.int64(slots), persistence=np.int64(persistence), never_touched=np.int64(never_touched),
    )


@functools.cache
def _lane_call(settings: tuple):
    """`_raw_call` with a vmap rule that folds any new batch axis into the lane axis."""

    @jax.custom_batching.custom_vmap
    def call(*args):
        return _raw_call(settings, *args)

    @call.def_vmap
    def call_batched(axis_size, in_batched, *args):
        def fold(x, batched):
            x = jnp.moveaxis(x, 0, -1) if batched else jnp.broadcast_to(x[..., None], x.shape + (axis_size,))
            return x.reshape(x.shape[:-2] + (x.shape[-2] * axis_size,))

        outs = call(*(fold(x, b) for x, b in zip(args, in_batched, strict=True)))

        def unfold(x):
            x = x.reshape(x.shape[:-1] + (x.shape[-1] // axis_size, axis_size))
            return jnp.moveaxis(x, -1, 0)

        outs = tuple(unfold(x) for x in outs)
        return outs, tuple(True for _ in outs)

    return call


def run_lanes(settings: tuple, ball, jn, jt, age, active, scene, radius, params, budget, floor):
    """Run the native kernel on arrays with one trailing lane axis; composes with `jax.vmap`.

    settings: (max_frames, substeps, iterations, slots, persistence, never_touched), static.
    Shapes as in chipmunk_lanes.cc. Returns (ball, jn, jt, age, frames_run).
    """
    n_blocks = jn.shape[0]
    if n_blocks > MAX_BLOCKS:
        raise ValueError(f"the native kernel takes at most {MAX_BLOCKS} blocks, got {n_blocks}")
    if not 1 <= settings[3] <= MAX_SLOTS:
        raise ValueError(f"the native kernel takes 1 to {MAX_SLOTS} contact slots, got {settings[3]}")
    require()
    return _lane_call(tuple(int(v) for v in settings))(
        ball, jn, jt, age, active, scene, radius, params, budget, floor
    )
