"""vsfl: grounded environment curricula for physics-based control (V-SFL)."""

from vsfl._jax_setup import configure_cpu_devices

configure_cpu_devices()

__version__ = "0.1.0"
