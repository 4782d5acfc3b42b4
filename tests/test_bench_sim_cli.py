"""`vsfl bench sim`: a tiny run measures every kernel next to the references; bad options are
one-line errors."""

import json
import subprocess
import sys

import pytest
from tests.native_required import skip_unless_built

from vsfl.physics import native


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "vsfl.cli", *args],
                          check=False, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
@skip_unless_built(native, "the native physics kernel")
def test_bench_sim_measures_both_kernels_and_the_references(tmp_path):
    out = tmp_path / "sim.json"
    result = run_cli("bench", "sim", "--batches", "2,64", "--repeats", "1", "--reference-seconds", "0.5",
                     "--json", str(out))
    assert result.returncode == 0, result.stderr
    rows = json.loads(out.read_text())["results"]
    names = {(r["name"], r["batch"]) for r in rows}
    for kernel in ("native", "xla"):
        for what in ("physics", "env"):
            assert {(f"jax {what} ({kernel})", 2), (f"jax {what} ({kernel})", 64)} <= names
    assert {"iphyre on-the-fly env", "pymunk physics", "pymunk env"} <= {r["name"] for r in rows}
    assert all(r["per_second"] > 0 and r["sim_seconds_per_second"] > 0 for r in rows)


def test_bench_sim_refuses_an_unknown_kernel():
    result = run_cli("bench", "sim", "--kernels", "native,cuda")
    assert result.returncode != 0
    assert "--kernels" in (result.stderr + result.stdout) and "Traceback" not in result.stderr
