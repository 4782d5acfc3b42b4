"""Child processes the library starts (the embedded model's server, the online generator worker)."""

from __future__ import annotations

import subprocess


def terminate(process: subprocess.Popen, grace_s: float) -> None:
    """End `process` if it still runs: SIGTERM, then SIGKILL after `grace_s` seconds; waits for it."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=grace_s)
