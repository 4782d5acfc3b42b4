"""Grounding speed: the uniform random policy on a pool of random-generator levels.

    python benchmarks/grounding_speed.py [--levels 10000] [--rollouts 500] [--json out.json]

Prints levels x rollouts, seconds (compilation included), episodes/s, decisions/s, the outcome
mix of the early stopping, and the projected time for the target, 10,000 levels x 500 rollouts
in at most 10 minutes on the 2-core CPU. The same as ``vsfl bench ground`` (both run with XLA:CPU's
concurrency-optimised scheduler on, as vsfl's simulation-only commands do). With --check N it
also replays the first N levels as full 15 s rollouts on the training env and reports whether
the per-level success counts are identical.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from vsfl._jax_setup import allow_concurrent_scheduler

allow_concurrent_scheduler()  # simulation only, as `vsfl bench ground` (see vsfl._jax_setup); before any JAX work

from vsfl.generators import sample_levels
from vsfl.grounding.bench import bench_grounding


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, default=10_000)
    parser.add_argument("--rollouts", type=int, default=500)
    parser.add_argument("--lanes", type=int, default=2048, help="episodes in flight per device")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--check", type=int, default=0, metavar="N", help="compare the first N levels with full rollouts"
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    def progress(n, state={"done": 0, "next": 0}):  # noqa: B006 -- a tiny counter
        state["done"] += n
        if state["done"] >= state["next"]:
            print(f"  {state['done']:,} / {args.levels * args.rollouts:,} episodes", flush=True)
            state["next"] += max(1, args.levels * args.rollouts // 10)

    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}", flush=True)
    result = bench_grounding(args.levels, args.rollouts, seed=args.seed, lanes_per_device=args.lanes, progress=progress)
    for line in result.lines():
        print(line)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    figures = result.to_json()
    if args.check:
        from vsfl.game.level_arrays import stack
        from vsfl.grounding.reference import full_length_solved
        from vsfl.grounding.sample_complexity import random_policy_success

        levels = sample_levels("random", args.seed, args.levels)[: args.check]
        early = random_policy_success(levels, rollouts=args.rollouts, seed=args.seed, lanes_per_device=args.lanes)
        full = full_length_solved(stack(levels), args.rollouts, args.seed).sum(axis=1)
        differing = int(np.sum(early.successes != full))
        print(
            f"check: {args.check} levels x {args.rollouts}: per-level success counts differing from full "
            f"15 s rollouts: {differing}"
        )
        figures["check"] = {"levels": args.check, "levels_differing": differing}
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(figures, handle, indent=2)


if __name__ == "__main__":
    main()
