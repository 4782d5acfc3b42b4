"""VSFL_REQUIRE_NATIVE=1 (CI): where a compiler is present but a native kernel does not build,
the native tests fail instead of skipping; without it they skip. The build is broken on purpose
with a compiler that always fails (`CXX=/bin/false`) and an empty kernel cache."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pytest(tmp_path, required: bool) -> subprocess.CompletedProcess:
    env = {**os.environ, "CXX": "/bin/false", "VSFL_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("VSFL_REQUIRE_NATIVE", None)
    if required:
        env["VSFL_REQUIRE_NATIVE"] = "1"
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "tests/test_native_kernel.py"],
                          check=False, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_a_broken_native_build_skips_by_default_and_fails_when_required(tmp_path):
    skipped = _pytest(tmp_path, required=False)
    assert skipped.returncode == 0 and " skipped" in skipped.stdout and "passed" not in skipped.stdout, skipped.stdout
    failed = _pytest(tmp_path, required=True)
    assert failed.returncode != 0
    assert "VSFL_REQUIRE_NATIVE=1 and a compiler is present, but the native physics kernel does not build" in failed.stdout
