"""Running the real `vsfl` entry point in subprocesses, one at a time or a few at once."""

from __future__ import annotations

import subprocess
import sys

VSFL = [sys.executable, "-m", "vsfl.cli"]


def run(env, *args, timeout=600) -> subprocess.CompletedProcess:
    """`vsfl ARGS` with environment `env`, output captured."""
    return subprocess.run([*VSFL, *map(str, args)],
                          check=False, capture_output=True, text=True, env=env, timeout=timeout)


def run_all(env, commands: list[list], parallel: int = 2, timeout: float = 900) -> list[subprocess.CompletedProcess]:
    """Run commands `parallel` at a time, each for at most `timeout` seconds (then every one
    still running is killed and `subprocess.TimeoutExpired` raised); results in order."""
    results: list[subprocess.CompletedProcess | None] = [None] * len(commands)
    pending = list(enumerate(commands))
    running: list[tuple[int, subprocess.Popen]] = []
    while pending or running:
        while pending and len(running) < parallel:
            i, args = pending.pop(0)
            running.append((i, subprocess.Popen([*VSFL, *map(str, args)], stdout=subprocess.PIPE,
                                                stderr=subprocess.PIPE, text=True, env=env)))
        i, process = running.pop(0)
        try:
            out, err = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for _, other in [(i, process), *running]:
                other.kill()
                other.communicate()
            raise
        results[i] = subprocess.CompletedProcess(process.args, process.returncode, out, err)
    return results  # type: ignore[return-value]
