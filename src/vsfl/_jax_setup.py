"""XLA:CPU settings vsfl needs, applied before JAX starts its backend by `configure_xla()`:
the command line calls it first thing (`vsfl.cli.main`); a library user calls
`vsfl.configure_xla()` before the first JAX computation to get the same set-up (importing vsfl
changes nothing).

1. Expose every CPU core to JAX as its own device. XLA:CPU runs one program on about one core;
   several host devices, each running a shard of a batch under `jax.pmap`, use them all
   (measured on the 2-core CI machine: ~2x for the simulator). Set through
   ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` unless the user already set that flag
   or ``VSFL_CPU_DEVICES`` (an integer; 1 turns this off). Plain `jax.jit` code still runs on
   the first device.

2. XLA:CPU's concurrency-optimised thunk scheduler is turned OFF by default: with it, the jitted
   training chunk vmapped over 2 seeds deadlocked in 3 of 4 runs on the 2-core machine (every
   XLA worker parked on a condition variable, the host waiting forever); without it, 6 of 6
   finished. It makes the batched simulator ~25% faster, so the commands that only simulate
   (`vsfl bench sim`, `vsfl simulate`, ...) turn it back on with `allow_concurrent_scheduler()`
   before they compute anything. A user's own XLA_FLAGS setting always wins.

Both only take effect if JAX has not yet initialised its backend.

3. `enable_compilation_cache()` (`configure_xla(compilation_cache=True)`, as the command line does) keeps
   JAX's persistent compilation cache in `$VSFL_CACHE_DIR/jax` (else `~/.cache/vsfl/jax`), so
   a rerun of the same run compiles almost nothing (start-up times:
   benchmarks/RESULTS.md, "A whole run against its updates and SB3"). `VSFL_JAX_CACHE=off` turns it off (the tests do);
   a user's own `JAX_COMPILATION_CACHE_DIR` wins. The folder can be deleted at any time.
"""

from __future__ import annotations

import os

_DEVICES_FLAG = "--xla_force_host_platform_device_count"
_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
_user_chose_scheduler = _SCHEDULER_FLAG in os.environ.get("XLA_FLAGS", "")


def configure_xla(*, simulation_only: bool = False, compilation_cache: bool = False) -> None:
    """Apply items 1 and 2 of the module docstring (and 3 with `compilation_cache`);
    `simulation_only` re-enables the concurrent scheduler for a process that never trains.
    Idempotent; without effect once JAX has started its backend."""
    configure_cpu_devices()
    if simulation_only:
        allow_concurrent_scheduler()
    if compilation_cache:
        enable_compilation_cache()


def configure_cpu_devices() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _DEVICES_FLAG not in flags:
        count = int(os.environ.get("VSFL_CPU_DEVICES", os.cpu_count() or 1))
        if count > 1:
            flags = f"{flags} {_DEVICES_FLAG}={count}"
    if _SCHEDULER_FLAG not in flags:
        flags = f"{flags} {_SCHEDULER_FLAG}=false"
    os.environ["XLA_FLAGS"] = flags.strip()


def allow_concurrent_scheduler() -> None:
    """Re-enable XLA:CPU's concurrency-optimised scheduler for a simulation-only process
    (unless the user chose a setting). Call before the first JAX computation."""
    if _user_chose_scheduler:
        return
    flags = os.environ.get("XLA_FLAGS", "").replace(f"{_SCHEDULER_FLAG}=false", f"{_SCHEDULER_FLAG}=true")
    os.environ["XLA_FLAGS"] = flags


def compilation_cache_dir() -> str | None:
    """The folder `enable_compilation_cache` uses, or None when it is turned off
    (`VSFL_JAX_CACHE=off`) or the user chose one (`JAX_COMPILATION_CACHE_DIR`)."""
    if os.environ.get("VSFL_JAX_CACHE", "").lower() in ("off", "0", "no", "false"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    root = os.environ.get("VSFL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "vsfl")
    return os.path.join(root, "jax")


def enable_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache (item 3 of the module docstring). Programs
    that compile in under a second are not stored (JAX's default threshold)."""
    folder = compilation_cache_dir()
    if folder is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
