"""vsfl: grounded environment curricula for physics-based control (V-SFL).

Importing vsfl configures nothing. Call `vsfl.configure_xla()` before the first JAX computation
to get the XLA:CPU set-up the command line uses (every core a JAX device; see `vsfl._jax_setup`).
"""

from vsfl._jax_setup import configure_xla

__version__ = "0.1.0"

__all__ = ["__version__", "configure_xla"]
