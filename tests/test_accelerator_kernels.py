"""Kernel choice on a non-CPU backend, without one: with JAX's default backend reported as "gpu",
"auto" resolves to the XLA kernels for the physics and the networks, their traced programs call
no native custom call, and asking for "native" is a one-line error. On the CPU the same calls
pick the native kernels where they build (the control). The real GPU checks are in test_gpu.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest
from jaxpr_primitives import ffi_targets

from vsfl.errors import UserError
from vsfl.game import env
from vsfl.game.builtin import template
from vsfl.game.level_arrays import from_level
from vsfl.physics import jax_sim
from vsfl.physics import native as physics_native
from vsfl.ppo import native as network_native
from vsfl.ppo import network_kernel, networks
from vsfl.ppo.config import PPOConfig


@pytest.fixture
def no_kernel_env(monkeypatch):
    monkeypatch.delenv(jax_sim.KERNEL_ENV, raising=False)
    monkeypatch.delenv(network_kernel.KERNEL_ENV, raising=False)
    return monkeypatch


def traced_targets():
    """FFI targets of an env step (physics) and of the actor's logits (networks), traced now."""
    config = PPOConfig()
    params_env = config.env_params()
    nets = networks.make_networks(config)
    level = from_level(template())
    obs, state = env.reset_to_level(None, level, params_env)
    params = nets.init(jax.random.PRNGKey(0))
    step = jax.make_jaxpr(lambda s: env.step(jax.random.PRNGKey(1), s, jnp.int32(0), params_env))(state)
    logits = jax.make_jaxpr(lambda o: nets.logits(params, o))(jnp.zeros((64, obs.shape[-1])))
    return ffi_targets(step), ffi_targets(logits)


def test_on_a_gpu_backend_auto_means_the_xla_kernels_and_no_custom_call_is_traced(no_kernel_env):
    no_kernel_env.setattr(jax, "default_backend", lambda: "gpu")
    assert jax_sim.resolve_kernel("auto") == "xla"
    assert not jax_sim.native_kernel_usable()
    assert network_kernel.choose_kernel("auto", PPOConfig()) is network_kernel.XLA
    no_kernel_env.setenv(jax_sim.KERNEL_ENV, "auto")
    no_kernel_env.setenv(network_kernel.KERNEL_ENV, "auto")
    assert jax_sim.resolve_kernel() == "xla"
    assert network_kernel.choose_kernel("auto", PPOConfig()) is network_kernel.XLA
    physics_targets, network_targets = traced_targets()
    assert physics_targets == set() and network_targets == set()


def test_the_native_kernels_asked_for_on_a_gpu_backend_are_a_one_line_error(no_kernel_env):
    no_kernel_env.setattr(jax, "default_backend", lambda: "gpu")
    for resolve in (lambda: jax_sim.resolve_kernel("native"),
                    lambda: network_kernel.choose_kernel("native", PPOConfig())):
        with pytest.raises(UserError) as caught:
            resolve()
        message = str(caught.value)
        assert "\n" not in message and "runs on the CPU backend only" in message and "computes on gpu" in message
    no_kernel_env.setenv(jax_sim.KERNEL_ENV, "native")
    with pytest.raises(UserError, match="VSFL_PHYSICS_KERNEL"):
        jax_sim.resolve_kernel("auto")


def test_on_the_cpu_the_same_calls_pick_the_native_kernels_where_they_build(no_kernel_env):
    assert jax.default_backend() == "cpu"
    physics = "native" if physics_native.available() else "xla"
    network = "native" if network_native.available() else "xla"
    assert jax_sim.resolve_kernel("auto") == physics
    chosen = network_kernel.choose_kernel("auto", PPOConfig())
    assert isinstance(chosen, network_kernel.NativeKernel if network == "native" else network_kernel.XlaKernel)
    physics_targets, network_targets = traced_targets()
    assert bool(physics_targets) == (physics == "native")
    assert bool(network_targets) == (network == "native")
