"""Run a batched function across all local devices (the CPU cores exposed by
`vsfl.configure_xla`, or the GPUs).

`device_parallel(fn)` returns a function with the same signature and results as
`jax.jit(fn)` for arguments whose leaves all have the same leading batch axis: the batch is
cut into one shard per device and run with `jax.pmap`. Falls back to `jax.jit(fn)` when there
is one device or the batch does not divide evenly.
"""

from __future__ import annotations

import functools

import jax


def device_count() -> int:
    return jax.local_device_count()


def device_parallel(fn):
    jitted = jax.jit(fn)
    pmapped = jax.pmap(fn)

    @functools.wraps(fn)
    def run(*args):
        leaves = jax.tree.leaves(args)
        batch = leaves[0].shape[0] if leaves else 0
        devices = device_count()
        if devices <= 1 or batch % devices or batch < devices:
            return jitted(*args)
        sharded = jax.tree.map(lambda x: x.reshape((devices, batch // devices) + x.shape[1:]), args)
        out = pmapped(*sharded)
        return jax.tree.map(lambda x: x.reshape((batch,) + x.shape[2:]), out)

    return run
