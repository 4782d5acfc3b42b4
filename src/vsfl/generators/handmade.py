"""The handmade test suite (thesis §4.4, Appendix E): 15 levels designed to be adversarial for a
policy trained on the template and its variations.

Each design breaks one habit a template-trained policy may have learnt: "click the stopper
first, then the ramp at about 3 s, when the ball is over the hole between the two floors";
"action 1 is the ramp, action 2 the stopper"; "two clicks"; "the ball rolls right"; "a visible
hole is the exit". Every design has a one-line rationale; `vsfl suites --regenerate handmade` finds a solving
click plan for each by exhaustive search on the pymunk reference backend
(`vsfl.generators.plan_search`), confirms it on the JAX game, confirms that doing nothing fails
on both, and measures `template_habit_share`: the share of the click sequences that solve the
template (as action sequences, so slot k means "the k-th eliminable block") that also solve
the level. 0 means no template solution transfers.

The designs were made before any policy was trained here, so "adversarial" is a design intent,
not a measured failure of a trained policy.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.generators.plan_search import (
    candidate_plans,
    play_plan,
    play_plans_jax,
    search_plan,
)

MAX_CLICKS = 3


@dataclasses.dataclass(frozen=True)
class Design:
    """A handmade level before its plan is searched: name, one-line rationale, geometry."""

    name: str
    rationale: str
    blocks: tuple
    eli: tuple[int, ...]
    ball: tuple[float, float, float]

    def level(self) -> Level:
        blocks = tuple((tuple(a), tuple(b)) for a, b in self.blocks)
        return Level(blocks=blocks, balls=(tuple(self.ball),), eli=tuple(self.eli) + (0,),
                     dynamic=(0,) * len(blocks) + (1,)).check(self.name)


# The template's parts, for reading the designs: ramp, stopper, then the lower structure
# (left floor, right floor, right wall, left lip, right lip, left wall); the hole is x 260-340.
RAMP = ((100.0, 150.0), (330.0, 200.0))
STOPPER = ((160.0, 100.0), (160.0, 130.0))
LOWER = (
    ((100.0, 400.0), (250.0, 400.0)), ((350.0, 400.0), (500.0, 400.0)), ((500.0, 300.0), (500.0, 380.0)),
    ((250.0, 360.0), (250.0, 380.0)), ((350.0, 360.0), (350.0, 380.0)), ((100.0, 300.0), (100.0, 380.0)),
)
BALL = (120.0, 120.0, 20.0)
TEMPLATE_ELI = (1, 1, 0, 0, 0, 0, 0, 0)

DESIGNS: tuple[Design, ...] = (
    Design("hm01-mirror",
           "The template mirrored left-right: the ball rolls left; the template's action sequence still solves it "
           "(by symmetry), but a policy keyed on x positions or rightward motion is confused.",
           (((270.0, 200.0), (500.0, 150.0)), ((440.0, 100.0), (440.0, 130.0)),
            ((350.0, 400.0), (500.0, 400.0)), ((100.0, 400.0), (250.0, 400.0)), ((100.0, 300.0), (100.0, 380.0)),
            ((350.0, 360.0), (350.0, 380.0)), ((250.0, 360.0), (250.0, 380.0)), ((500.0, 300.0), (500.0, 380.0))),
           TEMPLATE_ELI, (480.0, 120.0, 20.0)),
    Design("hm02-hole-under-ball",
           "The hole is right under the resting ball: click the ramp at once; the template's stopper-first habit "
           "rolls the ball past the hole.",
           (RAMP, STOPPER, ((40.0, 400.0), (90.0, 400.0)), ((170.0, 400.0), (500.0, 400.0)),
            ((500.0, 300.0), (500.0, 380.0)), ((90.0, 360.0), (90.0, 380.0)), ((170.0, 360.0), (170.0, 380.0)),
            ((40.0, 300.0), (40.0, 380.0))),
           TEMPLATE_ELI, BALL),
    Design("hm03-stopper-only",
           "Click only the stopper: the ball flies off the ramp's end over a walled floor and out on the open right; "
           "the template's ramp click drops it into that floor.",
           (RAMP, STOPPER, ((100.0, 400.0), (420.0, 400.0)), ((420.0, 340.0), (420.0, 380.0)),
            ((100.0, 300.0), (100.0, 380.0))),
           (1, 1, 0, 0, 0), BALL),
    Design("hm04-late-ramp",
           "A long 6-degree ramp makes the ball slow: the ramp must be clicked near 6.4 s, far later than the "
           "template's 2.8-4.0 s.",
           (((40.0, 120.0), (420.0, 160.0)), ((100.0, 60.0), (100.0, 95.0)),
            ((40.0, 400.0), (290.0, 400.0)), ((370.0, 400.0), (560.0, 400.0)), ((560.0, 200.0), (560.0, 380.0)),
            ((290.0, 360.0), (290.0, 380.0)), ((370.0, 360.0), (370.0, 380.0)), ((40.0, 300.0), (40.0, 380.0))),
           TEMPLATE_ELI, (68.0, 92.0, 20.0)),
    Design("hm05-steep-ramp",
           "A 30-degree ramp makes the ball fast: the ramp click comes near 2.0 s, before the template's window.",
           (((100.0, 150.0), (300.0, 265.0)), ((160.0, 115.0), (160.0, 155.0))) + LOWER,
           TEMPLATE_ELI, (129.0, 130.5, 20.0)),
    Design("hm06-hole-early",
           "The hole is moved left, under the ramp's middle: the ramp click comes near 1.2 s, before the "
           "template's window.",
           (RAMP, STOPPER, ((40.0, 400.0), (150.0, 400.0)), ((250.0, 400.0), (500.0, 400.0)),
            ((500.0, 300.0), (500.0, 380.0)), ((150.0, 360.0), (150.0, 380.0)), ((250.0, 360.0), (250.0, 380.0)),
            ((40.0, 300.0), (40.0, 380.0))),
           TEMPLATE_ELI, BALL),
    Design("hm07-decoys",
           "Three irrelevant eliminable blocks come first in the config, so the ramp and stopper are actions 4 and 5, "
           "not 1 and 2: a policy bound to action slots fails.",
           (((400.0, 60.0), (520.0, 60.0)), ((560.0, 150.0), (560.0, 250.0)), ((30.0, 480.0), (30.0, 560.0)),
            RAMP, STOPPER) + LOWER,
           (1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0), BALL),
    Design("hm08-slots-swapped",
           "The template with its first two blocks swapped in the config: action 1 is the stopper and action 2 the "
           "ramp; the same scene with other action slots.",
           (STOPPER, RAMP) + LOWER,
           TEMPLATE_ELI, BALL),
    Design("hm09-lid",
           "An eliminable lid covers the hole: three clicks (stopper, lid, ramp) where the template needs two.",
           (RAMP, STOPPER) + LOWER + (((260.0, 400.0), (340.0, 400.0)),),
           TEMPLATE_ELI + (1,), BALL),
    Design("hm10-double-stopper",
           "A second eliminable stopper halfway down the ramp: three clicks, and the ramp's timing depends on when "
           "the second stopper goes.",
           (RAMP, STOPPER, ((230.0, 145.0), (230.0, 160.0))) + LOWER,
           (1, 1, 1, 0, 0, 0, 0, 0, 0), BALL),
    Design("hm11-zigzag",
           "The ball rolls off the ramp onto a lower ramp that sends it back left: that lower ramp, not the top one, "
           "must be clicked as the ball passes over the hole, late (near 8.8 s).",
           (RAMP, ((230.0, 120.0), (230.0, 150.0)), ((180.0, 390.0), (470.0, 280.0)), ((490.0, 170.0), (490.0, 285.0)),
            ((60.0, 480.0), (250.0, 480.0)), ((340.0, 480.0), (540.0, 480.0)), ((250.0, 440.0), (250.0, 460.0)),
            ((340.0, 440.0), (340.0, 460.0)), ((60.0, 400.0), (60.0, 470.0)), ((540.0, 400.0), (540.0, 470.0))),
           (1, 1, 1, 0, 0, 0, 0, 0, 0, 0), (200.0, 139.0, 20.0)),
    Design("hm12-wall-exit",
           "The floor has no hole: the only way out is off its right end, past the eliminable right wall.",
           (RAMP, STOPPER, ((100.0, 400.0), (500.0, 400.0)), ((500.0, 300.0), (500.0, 380.0)),
            ((100.0, 300.0), (100.0, 380.0))),
           (1, 1, 0, 1, 0), BALL),
    Design("hm13-trap-hole",
           "The visible hole drops the ball into a closed cup (a trap): the exit is off the right floor's end once "
           "the eliminable right wall is gone, so the template's ramp click fails.",
           (RAMP, STOPPER) + LOWER + (((220.0, 520.0), (380.0, 520.0)), ((220.0, 450.0), (220.0, 510.0)),
                                      ((380.0, 450.0), (380.0, 510.0))),
           (1, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0), BALL),
    Design("hm14-big-ball",
           "A ball of radius 45 cannot pass the 80 px hole: the exit is the eliminable right floor; dropping the ball "
           "over the hole as in the template fails.",
           (RAMP, STOPPER) + LOWER,
           (1, 1, 0, 1, 0, 0, 0, 0), (105.0, 93.5, 45.0)),
    Design("hm15-ball-in-air",
           "The ball starts in mid-air over the ramp's middle, past the stopper: the stopper is irrelevant and the "
           "ramp click is timed from the landing.",
           (RAMP, STOPPER) + LOWER,
           TEMPLATE_ELI, (230.0, 40.0, 20.0)),
)

DESCRIPTION = (
    "15 hand-designed levels (thesis §4.4, Appendix E), each meant to break a habit of a policy trained on the "
    "template and its variations; each stores its rationale, a solving click plan found by exhaustive search on "
    "the pymunk reference backend (confirmed on the JAX game), and the failing no-op."
)


def design_levels() -> list[tuple[str, Level]]:
    """The 15 designs as (name, Level), without searching."""
    return [(d.name, d.level()) for d in DESIGNS]


def template_habits() -> list[list[tuple[float, int]]]:
    """Every 2-click plan on the decision grid that solves the template, as (time_s, action)
    with action k = the k-th eliminable block (1-based)."""
    level = template()
    eliminable = level.eliminable_blocks
    habits = []
    for plan in candidate_plans(level, 2):
        if play_plan(level, plan).solved:
            habits.append([(t, eliminable.index(b) + 1) for t, b in plan])
    return habits


def habit_share(level: Level, habits: list[list[tuple[float, int]]]) -> float:
    """The share of `habits` (action-form plans) that solve `level`; an action past the level's
    eliminable blocks is a no-op, as in the game."""
    eliminable = level.eliminable_blocks
    solved = 0
    for habit in habits:
        plan = [(t, eliminable[a - 1]) for t, a in habit if a <= len(eliminable)]
        solved += play_plan(level, plan).solved
    return solved / len(habits)


def solve_design(design: Design, habits: list[list[tuple[float, int]]]) -> dict[str, Any]:
    """Search, confirm and measure one design; returns its suite entry.

    Raises RuntimeError when the no-op solves the level or no plan with up to MAX_CLICKS clicks
    solves it on both backends (a design error)."""
    level = design.level()
    noop_pymunk = play_plan(level, [], stop_at_rest=False)
    noop_jax = play_plans_jax([level], [[]])[0]
    if noop_pymunk.solved or noop_jax.solved:
        raise RuntimeError(f"{design.name}: doing nothing solves it (pymunk {noop_pymunk.solved}, jax {noop_jax.solved})")

    def on_jax(plan) -> bool:
        return play_plans_jax([level], [plan])[0].solved

    result = search_plan(level, max_clicks=MAX_CLICKS, count_all=False, confirm=on_jax)
    if result.plan is None:
        raise RuntimeError(f"{design.name}: no plan of up to {MAX_CLICKS} clicks solves it ({result.tried} tried)")
    share = None
    if result.clicks <= 2:
        share = search_plan(level, max_clicks=result.clicks, count_all=True).solving_share
    plan = [[round(t, 6), int(b)] for t, b in result.plan]
    return {
        "name": design.name,
        "level": level,
        "rationale": design.rationale,
        "plan": plan,
        "checks": {
            "plan": {"pymunk": play_plan(level, plan, stop_at_rest=False).as_json(),
                     "jax": play_plans_jax([level], [plan])[0].as_json()},
            "noop": {"pymunk": noop_pymunk.as_json(), "jax": noop_jax.as_json()},
        },
        "min_clicks": result.clicks,
        "plans_tried": result.tried,
        "solving_share": None if share is None else round(share, 6),
        "template_habit_share": round(habit_share(level, habits), 6),
    }
