"""vsfl.native_build with a kernel of several sources and a header (a tiny C++ library written
here): the sources are compiled together, the cache key covers every source and header (a
changed header is a new library, never a stale one), and a compile error names its file and
leaves nothing in the cache."""

import ctypes

import pytest
from tests.native_required import REQUIRED

from vsfl import native_build

FLAGS = ("-O1", "-std=c++17", "-shared", "-fPIC")


@pytest.fixture(autouse=True)
def compiler_and_cache(monkeypatch, tmp_path):
    if native_build.compiler() is None:
        if REQUIRED:
            pytest.fail("VSFL_REQUIRE_NATIVE=1 but no C++ compiler is present")
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("VSFL_CACHE_DIR", str(tmp_path / "cache"))


def kernel(folder, scale: int = 3):
    """Two sources sharing a header: Value() = Twice(kScale) + 1, Twice in the other source."""
    folder.mkdir(exist_ok=True)
    (folder / "shared.h").write_text(f"constexpr int kScale = {scale};\nint Twice(int x);\n")
    (folder / "twice.cc").write_text('#include "shared.h"\nint Twice(int x) { return 2 * x; }\n')
    (folder / "value.cc").write_text('#include "shared.h"\nextern "C" int Value() { return Twice(kScale) + 1; }\n')
    return (folder / "value.cc", folder / "twice.cc")


def value(path) -> int:
    return ctypes.cdll.LoadLibrary(str(path)).Value()


def test_several_sources_are_compiled_into_one_library(tmp_path):
    sources = kernel(tmp_path / "k")
    assert native_build.kernel_files(sources) == (*sources, tmp_path / "k" / "shared.h")
    path = native_build.build(sources, FLAGS, name="tiny")
    assert path.name.startswith("tiny-") and value(path) == 7
    assert native_build.build(sources, FLAGS, name="tiny") == path  # cached
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no object files left behind


def test_the_cache_key_covers_every_source_and_header(tmp_path):
    sources = kernel(tmp_path / "k")
    first = native_build.library_path(sources, FLAGS)
    assert native_build.library_path(sources, FLAGS) == first
    kernel(tmp_path / "k", scale=5)  # only the header changes
    changed = native_build.library_path(sources, FLAGS)
    assert changed != first
    assert value(native_build.build(sources, FLAGS)) == 11  # built anew, not the stale library
    sources[1].write_text('#include "shared.h"\nint Twice(int x) { return x + x + 0; }\n')
    assert native_build.library_path(sources, FLAGS) != changed


def test_a_compile_error_names_the_source_and_leaves_nothing(tmp_path):
    sources = kernel(tmp_path / "k")
    sources[1].write_text('#include "shared.h"\nint Twice(int x) { return 2 * y; }\n')
    with pytest.raises(native_build.NativeBuildError, match=r"compiling twice\.cc with .* failed: .*error"):
        native_build.build(sources, FLAGS)
    assert not list((tmp_path / "cache").rglob("*.so")) and not list((tmp_path / "cache").rglob("*.o"))
