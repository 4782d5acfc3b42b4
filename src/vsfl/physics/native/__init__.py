"""The CPU kernel of `vsfl.physics.jax_sim`, built from `chipmunk_lanes.cc` on first use.

`jax_sim.run_frames` computes the same Chipmunk steps two ways:

- "xla": the pure-JAX kernel (any backend; the reference the native kernel is tested against);
- "native": an XLA FFI custom call for the CPU, C++ with GCC vector extensions, that runs each
  group of 64 scenes (four 16-float vectors, whose dependency chains overlap) through all its
  frames with its state in registers and L1. It is 5-10x faster on the CPU.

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

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.errors import UserError

SOURCE = Path(__file__).with_name("chipmunk_lanes.cc")
TARGET_NAME = "vsfl_run_frames"
HANDLER_SYMBOL = "VsflRunFrames"
COMPILE_FLAGS = (
    "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC",
    # IEEE float32 as XLA computes it: no FMA contraction, no reassociation.
    "-ffp-contract=off", "-fno-math-errno",
)
BALL_FIELDS = 9
PARAM_FIELDS = 9
SCENE_FIELDS = 5
MAX_BLOCKS = 16
MAX_SLOTS = 4


class NativeKernelError(UserError, RuntimeError):
    """The native kernel cannot be built or loaded (the message says why, in one line)."""


def cache_dir() -> Path:
    root = os.environ.get("VSFL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "vsfl"
    )
    return Path(root) / "kernels"


def compiler() -> str | None:
    """The C++ compiler to build with: `$CXX`, else the first of c++, g++, clang++ found."""
    if os.environ.get("CXX"):
        return os.environ["CXX"]
    for name in ("c++", "g++", "clang++"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _cpu_signature() -> str:
    """What -march=native depends on: the machine and the CPU's feature flags."""
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line
                break
    except OSError:
        pass
    return f"{platform.machine()}|{platform.processor()}|{flags}"


def library_path() -> Path:
    key = hashlib.sha256()
    key.update(SOURCE.read_bytes())
    key.update(jax.__version__.encode())
    key.update(" ".join(COMPILE_FLAGS).encode())
    key.update(_cpu_signature().encode())
    return cache_dir() / f"chipmunk_lanes-{key.hexdigest()[:20]}.so"


def build() -> Path:
    """Compile the kernel unless the cached library exists; return its path.

    Raises NativeKernelError naming the problem (no compiler, compile error, unwritable cache).
    """
    path = library_path()
    if path.exists():
        return path
    cxx = compiler()
    if cxx is None:
        raise NativeKernelError("no C++ compiler found (set CXX or install g++)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise NativeKernelError(f"cannot create the kernel cache {path.parent}: {error}") from error
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    command = [cxx, *COMPILE_FLAGS, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    try:
        try:
            done = subprocess.run(command, capture_output=True, text=True, check=False)
        except OSError as error:
            raise NativeKernelError(f"cannot run the C++ compiler {cxx}: {error}") from error
        if done.returncode != 0:
            first = next((line for line in done.stderr.splitlines() if "error" in line), done.stderr.strip()[:200])
            raise NativeKernelError(f"compiling {SOURCE.name} with {cxx} failed: {first}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


@functools.cache
def _register() -> None:
    library = ctypes.cdll.LoadLibrary(str(build()))
    capsule = jax.ffi.pycapsule(getattr(library, HANDLER_SYMBOL))
    jax.ffi.register_ffi_target(TARGET_NAME, capsule, platform="cpu")


@functools.cache
def available() -> bool:
    """True when the native kernel is built (or builds now) and registered with XLA."""
    try:
        _register()
    except (NativeKernelError, OSError) as error:
        # One line, without a source excerpt: "vsfl:0: RuntimeWarning: the native CPU ...".
        warnings.warn_explicit(f"the native CPU physics kernel is unavailable ({error}); using the XLA kernel",
                               RuntimeWarning, "vsfl", 0)
        return False
    return True


def require() -> None:
    """Build and register the kernel, raising NativeKernelError if that is impossible."""
    try:
        _register()
    except OSError as error:
        raise NativeKernelError(f"cannot load the native kernel: {error}") from error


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
