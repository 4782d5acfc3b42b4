"""vsfl: grounded environment curricula for physics-based control (V-SFL)."""

__version__ = "0.1.0"
