"""`vsfl bench train` is registered and refuses bad arguments with exit code 2."""

import subprocess
import sys


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "vsfl.cli", *args],
                          check=False, capture_output=True, text=True, timeout=120)


def test_bench_train_is_listed():
    result = run_cli("bench", "train", "--help")
    assert result.returncode == 0
    assert "Training agent-steps/s" in result.stdout


def test_bench_train_refuses_bad_arguments():
    result = run_cli("bench", "train", "--repeats", "0")
    assert result.returncode == 2
    assert "repeats" in result.stderr
    result = run_cli("bench", "train", "--baseline-processes", "many")
    assert result.returncode == 2
