"""PPO training speed at Table C.1 settings, per phase, vsfl vs the stack a user would otherwise
assemble (stable-baselines3 PPO on iphyre's on-the-fly env), measured in the same run.

    python benchmarks/train_speed.py [--json out.json] [--skip-baseline] [--processes 4]

Same as `vsfl bench train`; prints a markdown table for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import vsfl.ppo  # noqa: F401  (sets the XLA flags before JAX starts)
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.speed import format_report, run_bench_train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None)
    parser.add_argument("--skip-baseline", action="store_true")
    parser.add_argument("--processes", type=int, default=0, help="SB3 env worker processes (0: in-process)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline-iterations", type=int, default=3)
    args = parser.parse_args()
    import jax

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, "
          f"{jax.local_device_count()} CPU device(s), XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    results = run_bench_train(PPOConfig(), repeats=args.repeats, baseline_iterations=args.baseline_iterations,
                              baseline_processes=args.processes, skip_baseline=args.skip_baseline,
                              log=lambda m: print(m, flush=True))
    print("\n".join(format_report(results)))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
