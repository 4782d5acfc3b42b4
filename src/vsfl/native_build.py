"""Building and loading vsfl's native CPU kernels (XLA FFI custom calls written in C++).

A kernel is one or more C++ source files shipped in the package, with the headers next to them.
It is compiled on first use with the system C++ compiler (`$CXX`, else the first of c++, g++,
clang++ on the PATH) against jaxlib's FFI headers (several sources each to an object file, in
parallel, then linked into one library), and the shared library is cached under
`$VSFL_CACHE_DIR/kernels` (default `~/.cache/vsfl/kernels`). The cache key covers every source
and every header (`*.h`) in the sources' folders, the jax version, the compile flags and the
CPU's instruction set (the flags include -march=native, or the -march named by
$VSFL_NATIVE_MARCH); the library is written to a temporary file and renamed, so concurrent
processes can build the same kernel at once.

Users of this module: `vsfl.physics.native` (the physics frame loop) and `vsfl.ppo.native` (the
networks' shared encoders).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax

from vsfl.errors import UserError


class NativeBuildError(UserError, RuntimeError):
    """A native kernel cannot be built or loaded (the message says why, in one line)."""


def cache_dir() -> Path:
    """Where built kernels are kept: `$VSFL_CACHE_DIR/kernels`, else `~/.cache/vsfl/kernels`."""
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


def _cpu_flags_line() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return ""


def cpu_flags() -> set[str]:
    """The CPU's feature flags (from /proc/cpuinfo; empty where it is not readable)."""
    return set(_cpu_flags_line().partition(":")[2].split())


def cpu_signature() -> str:
    """What -march=native depends on: the machine and the CPU's feature flags."""
    return f"{platform.machine()}|{platform.processor()}|{_cpu_flags_line()}"


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo; the platform's processor string elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


MARCH_ENV = "VSFL_NATIVE_MARCH"
"""Environment variable: the CPU the native kernels are built for, as GCC's -march (default
"native", this machine's CPU; e.g. "x86-64-v3" for any AVX2 machine of a cluster)."""


def target_flags(flags: Sequence[str], error: type[NativeBuildError] = NativeBuildError) -> tuple[str, ...]:
    """`flags` with "-march=native" replaced by `-march=$VSFL_NATIVE_MARCH` when that is set.
    Raises `error` for a value that is not a plain -march name."""
    march = os.environ.get(MARCH_ENV, "").strip()
    if not march or march == "native":
        return tuple(flags)
    if not all(c.isalnum() or c in "-_." for c in march):
        raise error(f"{MARCH_ENV}={march!r} is not a -march name (e.g. native, x86-64-v3, haswell)")
    return tuple(f"-march={march}" if flag == "-march=native" else flag for flag in flags)


Sources = Path | Sequence[Path]
"""A kernel's C++ sources: one file, or several compiled together into one library."""


def _sources(sources: Sources) -> tuple[Path, ...]:
    return (sources,) if isinstance(sources, Path) else tuple(sources)


def kernel_files(sources: Sources) -> tuple[Path, ...]:
    """Every file a kernel's library is built from: its sources, then the headers (`*.h`) in their
    folders, which the sources include."""
    sources = _sources(sources)
    folders = sorted({source.parent for source in sources})
    return sources + tuple(header for folder in folders for header in sorted(folder.glob("*.h")))


def library_path(sources: Sources, flags: Sequence[str], name: str | None = None) -> Path:
    """The cached library of `sources` (and their headers) built with `flags` (after
    `target_flags`) on this machine and jax version; `name` (default: the first source's stem)
    begins its file name."""
    flags = target_flags(flags)
    key = hashlib.sha256()
    for path in kernel_files(sources):
        key.update(f"{path.name}\0{path.stat().st_size}\0".encode())
        key.update(path.read_bytes())
    key.update(jax.__version__.encode())
    key.update(" ".join(flags).encode())
    key.update(cpu_signature().encode())
    return cache_dir() / f"{name or _sources(sources)[0].stem}-{key.hexdigest()[:20]}.so"


def _compile(cxx: str, command: Sequence[str], what: str, error: type[NativeBuildError]) -> None:
    try:
        done = subprocess.run([cxx, *command], capture_output=True, text=True, check=False)
    except OSError as exc:
        raise error(f"cannot run the C++ compiler {cxx}: {exc}") from exc
    if done.returncode != 0:
        first = next((line for line in done.stderr.splitlines() if "error" in line), done.stderr.strip()[:200])
        raise error(f"compiling {what} with {cxx} failed: {first}")


def _compile_library(cxx: str, flags: Sequence[str], sources: tuple[Path, ...], output: str,
                     error: type[NativeBuildError]) -> None:
    """One compiler run for one source; several sources compiled to object files in parallel (one
    per CPU), then linked with `flags`."""
    include = ("-I", jax.ffi.include_dir())
    if len(sources) == 1:
        _compile(cxx, [*flags, *include, str(sources[0]), "-o", output], sources[0].name, error)
        return
    with tempfile.TemporaryDirectory(dir=Path(output).parent) as folder:
        objects = [str(Path(folder) / f"{i}-{source.stem}.o") for i, source in enumerate(sources)]
        object_flags = [flag for flag in flags if flag != "-shared"]
        with ThreadPoolExecutor(max_workers=max(1, min(len(sources), os.cpu_count() or 1))) as pool:
            runs = [pool.submit(_compile, cxx, [*object_flags, *include, "-c", str(source), "-o", obj], source.name,
                                error) for source, obj in zip(sources, objects, strict=True)]
            for run in runs:
                run.result()
        _compile(cxx, [*flags, *objects, "-o", output], f"(linking) {' '.join(s.name for s in sources)}", error)


def build(sources: Sources, flags: Sequence[str], error: type[NativeBuildError] = NativeBuildError,
          name: str | None = None) -> Path:
    """Compile `sources` unless their cached library exists; return the library's path.

    Raises `error` (a NativeBuildError) naming the problem: no compiler, a compile error, an
    unwritable cache. Nothing half-written is left in the cache.
    """
    flags = target_flags(flags, error)
    path = library_path(sources, flags, name)
    if path.exists():
        return path
    cxx = compiler()
    if cxx is None:
        raise error("no C++ compiler found (set CXX or install g++)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise error(f"cannot create the kernel cache {path.parent}: {exc}") from exc
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        _compile_library(cxx, flags, _sources(sources), tmp, error)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def build_and_register(sources: Sources, flags: Sequence[str], targets: Mapping[str, str],
                       error: type[NativeBuildError] = NativeBuildError, name: str | None = None,
                       check: Callable[[ctypes.CDLL], str | None] | None = None) -> None:
    """Build `sources` (see `build`), load the library, run `check` on it (a message it returns is
    raised as `error`: the library does not match what the Python side expects) and register each
    FFI target name -> handler symbol with XLA for the CPU. Raises `error` when the library cannot
    be built or loaded."""
    path = build(sources, flags, error, name)
    try:
        library = ctypes.cdll.LoadLibrary(str(path))
        problem = check(library) if check is not None else None
        if problem is None:
            for target, symbol in targets.items():
                jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
    except (OSError, AttributeError) as exc:
        raise error(f"cannot load the native kernel {path.name}: {exc}") from exc
    if problem is not None:
        raise error(f"the native kernel {path.name} does not match vsfl: {problem}")


class NativeLibrary:
    """One native kernel: its sources, flags, FFI targets, error type, library name and check
    (see `build_and_register`); built and registered at most once per process.

    `available()` answers whether it can run here (warning once, in one line, when it cannot:
    "<description> is unavailable (<why>); <fallback>"); `require()` raises the error instead.
    """

    def __init__(self, sources: Sources, flags: Sequence[str], targets: Mapping[str, str],
                 error: type[NativeBuildError], description: str, fallback: str, name: str | None = None,
                 check: Callable[[ctypes.CDLL], str | None] | None = None):
        self.sources, self.flags, self.targets = _sources(sources), tuple(flags), dict(targets)
        self.error, self.description, self.fallback = error, description, fallback
        self.name, self.check = name, check
        self._registered = False
        self._available: bool | None = None

    def build(self) -> Path:
        """Compile unless the cached library exists; return its path (see `build`)."""
        return build(self.sources, self.flags, self.error, self.name)

    def require(self) -> None:
        """Build and register the kernel, raising the library's error if that is impossible."""
        if not self._registered:
            build_and_register(self.sources, self.flags, self.targets, self.error, self.name, self.check)
            self._registered = True

    def instruction_set(self) -> str:
        """The vector instruction set the library was compiled for on this machine ("AVX-512",
        "AVX2", "AVX" or "SSE/NEON (128-bit)"), as the library itself reports it; "unavailable"
        when it cannot be built here."""
        if not self.available():
            return "unavailable"
        library = ctypes.cdll.LoadLibrary(str(self.build()))
        library.VsflInstructionSet.restype = ctypes.c_char_p
        return library.VsflInstructionSet().decode()

    def available(self) -> bool:
        """True when the kernel is built (or builds now) and registered with XLA."""
        if self._available is None:
            try:
                self.require()
                self._available = True
            except self.error as error:
                # One line, without a source excerpt: "vsfl:0: RuntimeWarning: the native CPU ...".
                warnings.warn_explicit(f"{self.description} is unavailable ({error}); {self.fallback}",
                                       RuntimeWarning, "vsfl", 0)
                self._available = False
        return self._available


def requested_kernel(requested: str, env_var: str, choices: Sequence[str], error: type[Exception],
                     what: str, field: str) -> str:
    """A kernel choice as the user made it: "auto" is replaced by `$env_var` when that is set;
    a name that is not one of `choices` raises `error` ("unknown <what> kernel ..."), and so
    does "native" when JAX's default backend is not the CPU (a GPU: the native kernels are
    CPU code; "auto" then means the XLA kernels)."""
    if requested == "auto":
        requested = os.environ.get(env_var, "auto").strip().lower() or "auto"
    if requested not in choices:
        raise error(f"unknown {what} kernel {requested!r} (from {env_var} or {field}); choose one of "
                    f"{', '.join(choices)}")
    backend = jax.default_backend()
    if requested == "native" and backend != "cpu":
        raise error(f"the native {what} kernel (from {env_var} or {field}) runs on the CPU backend only, and this "
                    f"process computes on {backend}: choose auto or xla")
    return requested
