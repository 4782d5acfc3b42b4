"""Settings every test process shares (and passes on to the `vsfl` subprocesses it starts)."""

import os

# The command line keeps JAX's persistent compilation cache (vsfl._jax_setup); the tests compile
# from scratch unless the caller chose a cache folder (`make test-fast` does).
os.environ.setdefault("VSFL_JAX_CACHE", "off")

# The XLA:CPU set-up of the command line (every core a JAX device), before any test uses JAX.
import vsfl

vsfl.configure_xla()
