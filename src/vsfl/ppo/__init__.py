"""PPO for the I-PHYRE game: networks, GAE, losses, rollout, update, the jitted training loop,
checkpoints and the host driver (see docs/ppo.md).

Importing this package turns off XLA:CPU's concurrency-optimised thunk scheduler (unless the
user's XLA_FLAGS already choose): with it, the jitted training chunk vmapped over 2 seeds
deadlocked in 3 of 4 runs on the 2-core machine (every XLA worker parked on a condition
variable, 0% CPU, the host waiting forever); without it, 6 of 6 finished. The flag only takes
effect if JAX has not started its backend yet, so import vsfl.ppo before computing anything.
"""

from __future__ import annotations

import os
import warnings

_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def _avoid_xla_cpu_scheduler_deadlock() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_enable_concurrency_optimized_scheduler" in flags:
        return
    os.environ["XLA_FLAGS"] = f"{flags} {_SCHEDULER_FLAG}".strip()
    try:
        from jax._src import xla_bridge

        started = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # pragma: no cover - a future jax
        started = False
    if started:
        warnings.warn("vsfl.ppo was imported after JAX started its backend: set XLA_FLAGS="
                      f"{_SCHEDULER_FLAG} before starting Python to avoid an XLA:CPU deadlock "
                      "in vmapped training", RuntimeWarning, stacklevel=2)


_avoid_xla_cpu_scheduler_deadlock()
