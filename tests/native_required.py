"""Skipping the native-kernel tests where a kernel cannot be built, except under
`VSFL_REQUIRE_NATIVE=1` (set by `.ci/run`): there a kernel that does not build while a C++
compiler is present fails the run, so a broken build can never pass CI as a row of skips."""

from __future__ import annotations

import os

import pytest

from vsfl import native_build

REQUIRED = os.environ.get("VSFL_REQUIRE_NATIVE") == "1"


def built_or_skip(module, what: str) -> None:
    """Inside a test or fixture: return if `module`'s kernel is available; else fail under
    VSFL_REQUIRE_NATIVE=1 with a compiler present (naming why the build failed), else skip."""
    if module.available():
        return
    if REQUIRED and native_build.compiler() is not None:
        try:
            module.require()
        except native_build.NativeBuildError as exc:
            pytest.fail(f"VSFL_REQUIRE_NATIVE=1 and a compiler is present, but {what} does not build: {exc}")
    pytest.skip(f"{what} cannot be built here")


def skip_unless_built(module, what: str) -> pytest.MarkDecorator:
    """A module-level `pytestmark` with `built_or_skip`'s rule, decided at collection."""
    if not module.available() and REQUIRED and native_build.compiler() is not None:
        try:
            module.require()
        except native_build.NativeBuildError as exc:
            raise RuntimeError(f"VSFL_REQUIRE_NATIVE=1 and a compiler is present, but {what} does not build: "
                               f"{exc}") from None
    return pytest.mark.skipif(not module.available(), reason=f"{what} cannot be built here")
