"""JAX vs pymunk outcome parity table (same as `vsfl bench parity`); run: python benchmarks/parity.py"""

from vsfl.cli import main

if __name__ == "__main__":
    import sys

    sys.argv = ["vsfl", "bench", "parity", *sys.argv[1:]]
    main()
