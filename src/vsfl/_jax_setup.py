"""XLA:CPU settings vsfl needs, applied before JAX starts its backend.

1. Expose every CPU core to JAX as its own device.

XLA:CPU runs one program on about one core; several host devices, each running a shard of a
batch under `jax.pmap`, use them all (measured on the 2-core CI machine: ~2x for the
simulator). vsfl therefore asks for one CPU device per core through
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` unless the user already set that flag
or ``VSFL_CPU_DEVICES`` (an integer; 1 turns this off). Plain `jax.jit` code still runs on the
first device, so nothing else changes. It only takes effect if JAX has not yet initialised its
backend when vsfl is imported.

2. Turn off XLA:CPU's concurrency-optimised thunk scheduler (unless XLA_FLAGS already choose):
with it, the jitted training chunk vmapped over 2 seeds deadlocked in 3 of 4 runs on the 2-core
machine (every XLA worker parked on a condition variable, the host waiting forever); without it,
6 of 6 finished.
"""

from __future__ import annotations

import os

_DEVICES_FLAG = "--xla_force_host_platform_device_count"
_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def configure_cpu_devices() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _DEVICES_FLAG not in flags:
        count = int(os.environ.get("VSFL_CPU_DEVICES", os.cpu_count() or 1))
        if count > 1:
            flags = f"{flags} {_DEVICES_FLAG}={count}"
    if _SCHEDULER_FLAG not in flags:
        flags = f"{flags} {_SCHEDULER_FLAG}=false"
    os.environ["XLA_FLAGS"] = flags.strip()
