"""Simulator and env throughput (same as `vsfl bench sim`); run: python benchmarks/sim_speed.py"""

from vsfl.cli import main

if __name__ == "__main__":
    import sys

    sys.argv = ["vsfl", "bench", "sim", *sys.argv[1:]]
    main()
