"""Expose every CPU core to JAX as its own device (set before JAX starts its backend).

XLA:CPU runs one program on about one core; several host devices, each running a shard of a
batch under `jax.pmap`, use them all (measured on the 2-core CI machine: ~2x for the
simulator). vsfl therefore asks for one CPU device per core through
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` unless the user already set that flag
or ``VSFL_CPU_DEVICES`` (an integer; 1 turns this off). Plain `jax.jit` code still runs on the
first device, so nothing else changes. It only takes effect if JAX has not yet initialised its
backend when vsfl is imported.
"""

from __future__ import annotations

import os

_FLAG = "--xla_force_host_platform_device_count"


def configure_cpu_devices() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG in flags:
        return
    count = int(os.environ.get("VSFL_CPU_DEVICES", os.cpu_count() or 1))
    if count > 1:
        os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={count}".strip()
