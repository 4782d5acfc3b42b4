"""`vsfl bench ground`: how fast the random policy grounds a
pool, and the projected time for the thesis-scale target (10,000 levels x 500 rollouts).

The pool is `n_levels` levels of the §5.1 random generator (random variations of the
template). The figure is the wall time of `random_policy_success`, compilation included (estimated
compile time reported beside it).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import jax

from vsfl.generators import sample_levels
from vsfl.grounding.sample_complexity import random_policy_success

TARGET_LEVELS = 10_000
TARGET_ROLLOUTS = 500
TARGET_SECONDS = 600.0


@dataclasses.dataclass
class GroundingSpeed:
    levels: int
    rollouts: int
    lanes_per_device: int
    seconds: float
    compile_seconds: float
    mean_decisions: float
    outcomes: dict[str, int]
    machine: str
    load_average: tuple[float, float, float]
    cpu_seconds: float = 0.0
    """CPU time the process used while grounding (all threads): on a shared machine, the work
    itself; ``cpu_seconds / cores`` is the wall time it would take with every core to itself."""

    @property
    def episodes(self) -> int:
        return self.levels * self.rollouts

    @property
    def episodes_per_second(self) -> float:
        return self.episodes / self.seconds

    @property
    def projected_target_seconds(self) -> float:
        """Time for 10,000 x 500 at this rate (the pool's mix of outcomes assumed)."""
        return TARGET_LEVELS * TARGET_ROLLOUTS / self.episodes_per_second

    def lines(self) -> list[str]:
        return [
            (
                f"machine: {self.machine}; load average at start {self.load_average[0]:.2f} {self.load_average[1]:.2f} "
                f"{self.load_average[2]:.2f}"
            ),
            (
                f"pool: {self.levels} random-generator levels x {self.rollouts} rollouts = {self.episodes:,} episodes, "
                f"{self.lanes_per_device} lanes per device"
            ),
            (
                f"grounded in {self.seconds:.1f} s (compilation included, about {self.compile_seconds:.0f} s): "
                f"{self.episodes_per_second:,.0f} episodes/s, {self.mean_decisions:.2f} decisions per episode "
                f"({self.episodes_per_second * self.mean_decisions:,.0f} decisions/s)"
            ),
            "outcomes: " + ", ".join(f"{k} {v / self.episodes:.1%}" for k, v in self.outcomes.items()),
            (
                f"CPU time used: {self.cpu_seconds:.0f} s (with all {os.cpu_count()} cores to itself: about "
                f"{self.cpu_seconds / (os.cpu_count() or 1):.0f} s wall for this pool)"
            ),
            (
                f"projected for {TARGET_LEVELS:,} x {TARGET_ROLLOUTS}: {self.projected_target_seconds:.0f} s "
                f"(target {TARGET_SECONDS:.0f} s: {'met' if self.projected_target_seconds <= TARGET_SECONDS else 'NOT met'})"
            ),
        ]

    def to_json(self) -> dict:
        return {
            **dataclasses.asdict(self),
            "episodes": self.episodes,
            "episodes_per_second": self.episodes_per_second,
            "projected_target_seconds": self.projected_target_seconds,
        }


def machine_description() -> str:
    scheduler = "on" if "concurrency_optimized_scheduler=true" in os.environ.get("XLA_FLAGS", "") else "off"
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{jax.local_device_count()} JAX {jax.default_backend()} device(s), jax {jax.__version__}, "
        f"XLA:CPU concurrency scheduler {scheduler}"
    )


def bench_grounding(
    n_levels: int = 1000, rollouts: int = TARGET_ROLLOUTS, seed: int = 0, lanes_per_device: int = 2048, progress=None
) -> GroundingSpeed:
    """Ground `n_levels` random-generator levels with `rollouts` episodes each and time it."""
    levels = sample_levels("random", seed, n_levels)
    load = os.getloadavg()
    cpu_start = time.process_time()
    result = random_policy_success(
        levels, rollouts=rollouts, seed=seed, lanes_per_device=lanes_per_device, progress=progress
    )
    return GroundingSpeed(
        levels=n_levels,
        rollouts=rollouts,
        lanes_per_device=lanes_per_device,
        seconds=result.seconds,
        compile_seconds=result.compile_seconds,
        mean_decisions=result.mean_decisions,
        outcomes=result.outcomes,
        machine=machine_description(),
        load_average=load,
        cpu_seconds=time.process_time() - cpu_start,
    )


def check_early_stopping(n_levels: int, rollouts: int = TARGET_ROLLOUTS, seed: int = 0,
                         lanes_per_device: int = 2048) -> int:
    """How many of the first `n_levels` benchmark levels get a different success count from
    the early-stopped grounding than from full 15 s rollouts on the training env (0 when the
    early stopping changes no outcome)."""
    import numpy as np

    from vsfl.game.level_arrays import stack
    from vsfl.grounding.reference import full_length_solved

    levels = sample_levels("random", seed, n_levels)
    early = random_policy_success(levels, rollouts=rollouts, seed=seed, lanes_per_device=lanes_per_device)
    full = full_length_solved(stack(levels), rollouts, seed).sum(axis=1)
    return int(np.sum(early.successes != full))
