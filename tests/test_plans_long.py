"""Click plans on the batched (jax) backend: the plan is data, so its length never changes what
is compiled, and long plans, repeated clicks and clicks that hit another block agree with the
pymunk reference."""

from __future__ import annotations

import contextlib
import logging
import time

import jax
import numpy as np
import pytest

from vsfl import constants as C
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.game.level_arrays import stack
from vsfl.game.plans import MAX_REMOVALS, parse_plan, plan_removals, simulate_plan_pymunk, simulate_plans_jax


class _Compiles(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.programs: list[str] = []

    def emit(self, record):
        message = record.getMessage()
        if message.startswith("Compiling"):
            self.programs.append(message.split(" with ")[0])


@contextlib.contextmanager
def count_compiles():
    """The XLA programs compiled inside the block (`jax.log_compiles`)."""
    handler = _Compiles()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles():
            yield handler.programs
    finally:
        logger.removeHandler(handler)


def random_long_plan(level: Level, n: int, rng: np.random.Generator) -> list[list[float]]:
    eli = level.eliminable_blocks
    return [[int(rng.integers(0, C.TIME_LIMIT_S * C.PHYSICS_FPS + 1)) / C.PHYSICS_FPS, int(rng.choice(eli))]
            for _ in range(n)]


def test_plan_length_does_not_change_what_is_compiled():
    level = template()
    rng = np.random.default_rng(0)
    simulate_plans_jax(level, [[[0.5, 1]]])  # compiles the programs for a batch of up to 8 plans
    with count_compiles() as programs:
        simulate_plans_jax(level, [[[0.5, 1]]])
        simulate_plans_jax(level, [random_long_plan(level, 200, rng)])
        simulate_plans_jax(level, [random_long_plan(level, 2000, rng), [], [[3.3, 0]]])
    assert programs == []


def test_a_thousand_click_plan_is_fast():
    level = template()
    plan = random_long_plan(level, 1000, np.random.default_rng(1))
    simulate_plans_jax(level, [[[0.5, 1]]])
    start = time.perf_counter()
    got = simulate_plans_jax(level, [plan])[0]
    assert time.perf_counter() - start < 5.0  # was still compiling after 590 s
    ref = simulate_plan_pymunk(level, plan)
    assert got.solved == ref.solved and (not ref.solved or abs(got.time_s - ref.time_s) <= 2 / C.PHYSICS_FPS + 1e-9)


def _two_overlapping_eliminable_blocks() -> Level:
    """Block 0 (short) lies on block 1 (long): a click on block 1's centre removes block 0 first
    (the first block in config order whose rectangle holds the point), a second click on the
    same centre then removes block 1, and the ball, resting on them, falls through the hole."""
    blocks = (
        ((280.0, 300.0), (320.0, 300.0)),
        ((200.0, 300.0), (400.0, 300.0)),
        ((0.0, 200.0), (100.0, 200.0)),
    )
    return Level(blocks, ((300.0, 269.0, 20.0),), (1, 1, 0, 0), (0, 0, 0, 1)).check()


def test_click_rule_and_removals():
    level = _two_overlapping_eliminable_blocks()
    batch = stack([level] * 4)
    parsed = [parse_plan(level, p) for p in ([[1.0, 1]], [[1.0, 1], [2.0, 1]], [[0.5, 0]] * 50 + [[2.0, 1]], [])]
    frames, blocks = plan_removals(batch, parsed)
    assert frames.shape == blocks.shape == (4, MAX_REMOVALS)
    assert frames[0].tolist() == [60] + [-1] * (MAX_REMOVALS - 1) and blocks[0, 0] == 0
    assert frames[1, :2].tolist() == [60, 120] and blocks[1, :2].tolist() == [0, 1]
    # the second click on block 0's centre removes block 1 (its rectangle holds that point too);
    # the other 49 clicks remove nothing
    assert frames[2].tolist() == [30, 30] + [-1] * (MAX_REMOVALS - 2) and blocks[2, :2].tolist() == [0, 1]
    assert (frames[3] == -1).all()


@pytest.mark.parametrize("clicks", [0, 1, 2, 50, 200])
def test_long_plans_agree_with_pymunk(clicks):
    rng = np.random.default_rng(clicks)
    level = _two_overlapping_eliminable_blocks()
    plans = [random_long_plan(level, clicks, rng) for _ in range(3)]
    if clicks >= 2:
        plans.append([[1.0, 1]] * clicks)  # the same centre clicked again and again
    plans.append([[1.0, 1], [2.0, 1]] + [[2.0, 0]] * clicks)
    for lv in (level, template()):
        lv_plans = plans if lv is level else [random_long_plan(lv, clicks, rng) for _ in range(4)]
        fast = simulate_plans_jax(lv, lv_plans)
        for plan, got in zip(lv_plans, fast):
            ref = simulate_plan_pymunk(lv, plan)
            assert got.solved == ref.solved, plan
            if ref.solved:
                assert abs(got.time_s - ref.time_s) <= 2 / C.PHYSICS_FPS + 1e-9
    fast = simulate_plans_jax(level, [[[1.0, 1], [2.0, 1]], [[1.0, 1]]])
    assert fast[0].solved and fast[0].time_s > 2.0  # both blocks gone at 2 s
    assert not fast[1].solved  # block 1 still holds the ball
