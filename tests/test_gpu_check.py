"""benchmarks/gpu_check.sh as a dry run on the CPU (GPU_CHECK_PRESET=tiny, GPU_CHECK_ALLOW_CPU=1):
every section runs (the GPU-marked tests skip, with their reason), and the record
gpu_check.json holds sane figures (a positive agent-steps/s per lane count, the comparison's
summary for DR and V-SFL) beside readable plots. Without GPU_CHECK_ALLOW_CPU a CPU backend is
refused in one line before any work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.sh"


def environment(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GPU_CHECK_")}
    return dict(env, PYTHON=sys.executable, COLUMNS="200", **extra)


def test_a_cpu_backend_is_refused_without_allow_cpu(tmp_path):
    done = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out")], check=False, capture_output=True, text=True,
                          env=environment(JAX_PLATFORMS="cpu"), timeout=300)
    assert done.returncode == 2
    assert "JAX computes on the CPU here" in done.stderr and "GPU_CHECK_ALLOW_CPU=1" in done.stderr
    assert not (tmp_path / "out" / "gpu_check.json").exists()
    usage = subprocess.run(["bash", str(SCRIPT)], check=False, capture_output=True, text=True, env=environment(), timeout=60)
    assert usage.returncode == 2 and "usage:" in usage.stderr


@pytest.mark.slow
def test_the_check_runs_on_the_cpu_at_the_tiny_preset_and_writes_its_record(tmp_path):
    out = tmp_path / "check"
    done = subprocess.run(["bash", str(SCRIPT), str(out)], check=False, capture_output=True, text=True, timeout=1500,
                          env=environment(GPU_CHECK_PRESET="tiny", GPU_CHECK_ALLOW_CPU="1", GPU_CHECK_LANES="1,2",
                                          GPU_CHECK_BUDGET_S="1200", JAX_PLATFORMS="cpu",
                                          XLA_FLAGS="--xla_backend_optimization_level=0 "
                                                    "--xla_llvm_disable_expensive_passes=true"))
    assert done.returncode == 0, done.stderr[-3000:] + (out / "gpu_check.log").read_text()[-3000:]
    record = json.loads((out / "gpu_check.json").read_text())
    assert record["preset"] == "tiny" and record["environment"]["backend"] == "cpu"
    assert record["environment"]["jax_in_tested_range"] in (True, None)
    tests = record["tests"]
    assert tests["rc"] == 0 and tests["tests"] >= 5 and tests["skipped"] == tests["tests"]
    assert all(c["outcome"] == "skipped" and "needs a GPU JAX backend" in c["detail"] for c in tests["cases"])
    lanes = record["lanes"]
    assert lanes["rc"] == 0 and [r["lanes"] for r in lanes["results"]] == [1, 2]
    assert all(r["agent_steps_per_s"] > 0 and r["steps_per_chunk"] == r["lanes"] * 8 * 32 * 2
               for r in lanes["results"])
    assert lanes["goal"]["met"] is False and lanes["thesis_grid"]["minutes_at_least"] > 0
    compare = record["compare"]
    assert compare["rc"] == 0 and compare["steps_per_seed"] >= 8 * 32 and compare["steps_per_seed"] % (8 * 32) == 0
    summary = compare["summary"]
    assert [run["label"] for run in summary["runs"]] == ["dr", "v-sfl"]
    for run in summary["runs"]:
        assert set(run["sets"]) == set(summary["sets"]) and summary["sets"]
        assert all(0.0 <= s["mean"] <= 1.0 and s["lanes"] == 3 for s in run["sets"].values())
    for name in ("lanes.png", "compare-plots/zero_shot_curves.png", "compare-plots/zero_shot_box.png"):
        assert name in record["plots"]
        with Image.open(out / name) as image:
            assert image.size[0] > 100 and image.size[1] > 100
    for method in ("dr", "v-sfl"):
        lines = (out / "compare" / method / "metrics.jsonl").read_text().splitlines()
        assert json.loads(lines[-1])["charts/train_steps"] == compare["steps_per_seed"]
