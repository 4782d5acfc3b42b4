"""Parity of the JAX backend with the pymunk reference at 60 Hz.

For each case (a level and a click plan) both backends simulate the plan (`vsfl.game.plans`);
a case agrees when both say solved or both say not solved within 15 s. For agreeing cases we
also compare the ball centre at t = 1, 2, 3, 5 s (while unsolved) and report how far the JAX
trajectory is from the reference.

Level families: the thesis template, the I-PHYRE games the fast backend can run (one ball,
static blocks; from the `iphyre` package) and random variations of the template (§5.1
generator). Random plans click each eliminable block with probability `click_probability` at
a time uniform in [0, `max_click_time_s`], on the 60 Hz frame grid.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np

from vsfl.game.builtin import iphyre_fast_games, template
from vsfl.game.level import Level
from vsfl.game.plans import PlanResult, simulate_plan_pymunk, simulate_plans_jax


@dataclasses.dataclass
class ParityRow:
    """Agreement over one family of levels."""

    family: str
    levels: int
    cases: int
    agree: int
    solved_reference: int
    solved_jax: int
    deviations_px: list[float]

    @property
    def agreement(self) -> float:
        return self.agree / self.cases if self.cases else float("nan")

    def summary(self) -> dict:
        dev = np.asarray(self.deviations_px) if self.deviations_px else np.zeros(1)
        return {
            "family": self.family,
            "levels": self.levels,
            "cases": self.cases,
            "agreement": self.agreement,
            "solved_reference": self.solved_reference,
            "solved_jax": self.solved_jax,
            "deviation_median_px": float(np.median(dev)),
            "deviation_p90_px": float(np.percentile(dev, 90)),
            "deviation_max_px": float(dev.max()),
        }


def random_plans(level: Level, n: int, rng: np.random.Generator, click_probability: float = 0.7,
                 max_click_time_s: float = 8.0, fps: int = 60) -> list[list[list[float]]]:
    """`n` random plans for `level` (see the module docstring)."""
    plans = []
    for _ in range(n):
        plan = []
        for block in level.eliminable_blocks:
            if rng.random() < click_probability:
                frame = int(rng.integers(0, int(max_click_time_s * fps) + 1))
                plan.append([frame / fps, block])
        plans.append(plan)
    return plans


def _deviation(reference: PlanResult, candidate: PlanResult) -> list[float]:
    out = []
    for key, ref_xy in reference.ball_xy.items():
        got = candidate.ball_xy.get(key)
        if ref_xy is not None and got is not None:
            out.append(float(np.hypot(ref_xy[0] - got[0], ref_xy[1] - got[1])))
    return out


def compare(family: str, levels: Sequence[Level], plans_per_level: int, seed: int,
            progress: Callable[[int], None] | None = None, contact_slots: int = 2) -> ParityRow:
    """Every level with the no-op plan and `plans_per_level - 1` random plans."""
    rng = np.random.default_rng(seed)
    cases = []
    for level in levels:
        cases += [(level, plan) for plan in [[]] + random_plans(level, plans_per_level - 1, rng)]
    return compare_cases(family, cases, progress, contact_slots, num_levels=len(levels))


def compare_cases(family: str, cases: Sequence[tuple[Level, list]], progress: Callable[[int], None] | None = None,
                  contact_slots: int = 2, num_levels: int | None = None) -> ParityRow:
    """Simulate every (level, plan) case on both backends and tally agreement."""
    case_levels = [lv for lv, _ in cases]
    case_plans = [plan for _, plan in cases]
    fast = simulate_plans_jax(case_levels, case_plans, contact_slots=contact_slots)
    levels = num_levels if num_levels is not None else len({lv.stable_hash() for lv in case_levels})
    row = ParityRow(family, levels, len(case_plans), 0, 0, 0, [])
    for level, plan, got in zip(case_levels, case_plans, fast):
        ref = simulate_plan_pymunk(level, plan)
        row.solved_reference += ref.solved
        row.solved_jax += got.solved
        if ref.solved == got.solved:
            row.agree += 1
            row.deviations_px += _deviation(ref, got)
        if progress:
            progress(1)
    return row


def families(random_levels: int, seed: int) -> dict[str, list[Level]]:
    """The level families of the parity table."""
    from vsfl.generators import sample_levels

    out = {"template": [template()]}
    try:
        out["iphyre"] = list(iphyre_fast_games().values())
    except ImportError:
        pass
    out["random variations"] = sample_levels("random", seed, random_levels)
    return out


def run_parity(random_levels: int = 500, plans_per_level: int = 20, seed: int = 0,
               progress_factory=None, contact_slots: int = 2) -> tuple[list[ParityRow], float]:
    """All families; returns the rows and the wall time in seconds."""
    start = time.time()
    rows = []
    for family, levels in families(random_levels, seed).items():
        n_plans = plans_per_level * (10 if family == "template" else 1)
        total = len(levels) * n_plans
        progress = progress_factory(family, total) if progress_factory else None
        rows.append(compare(family, levels, n_plans, seed, progress, contact_slots))
    return rows, time.time() - start
