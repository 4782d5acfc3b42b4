"""The XLA set-up: importing vsfl changes no setting, `configure_xla` applies the command
line's, and each command module declares its own simulation-only commands; the installed jax
does not have the CPU miscompilation that excludes 0.10.2."""

import os
import subprocess
import sys

from vsfl import cli  # noqa: F401  (registers every command)
from vsfl.commands import SIMULATION_ONLY


def _flags_after(code: str) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "VSFL_CPU_DEVICES")}
    out = subprocess.run([sys.executable, "-c", code + "\nimport os; print(os.environ.get('XLA_FLAGS', ''))"],
                         capture_output=True, text=True, env=env, check=True)
    return out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""


def test_importing_vsfl_sets_nothing_and_configure_xla_sets_the_cli_flags():
    assert _flags_after("import vsfl, vsfl.cli, vsfl.ppo.train") == ""
    flags = _flags_after("import vsfl; vsfl.configure_xla()")
    assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in flags
    if (os.cpu_count() or 1) > 1:
        assert f"--xla_force_host_platform_device_count={os.cpu_count()}" in flags
    assert "scheduler=true" in _flags_after("import vsfl; vsfl.configure_xla(simulation_only=True)")


def test_commands_declare_themselves_simulation_only():
    assert {"simulate", "solve", "validate", "render", "suites", "ground", "headroom", "bench sim", "bench parity",
            "bench ground"} <= SIMULATION_ONLY
    assert not {"train", "finetune", "eval", "demo", "bench train", "bench run"} & SIMULATION_ONLY


def test_the_installed_jax_computes_a_vmapped_matrix_vector_reduction_right():
    """jax/jaxlib 0.10.2, excluded in pyproject.toml, returns a wrong sum here under jit on the
    CPU (jax-ml/jax#39103: 1,065,369,600 instead of 2**30 on the AMD VM); vsfl's training is
    vmapped matrix products followed by reductions."""
    import jax
    import jax.numpy as jnp

    n = 32_769
    i = jnp.arange(n, dtype=jnp.float32)
    x = jnp.stack((i, jnp.zeros_like(i), jnp.zeros_like(i)), axis=1)
    matrix = jnp.eye(3, dtype=jnp.float32)

    def f(x):
        return jax.vmap(lambda row: jnp.sum((matrix @ row) ** 2))(x)

    assert float(jax.jit(f)(x)[-1]) == float(f(x)[-1]) == float((n - 1) ** 2)
