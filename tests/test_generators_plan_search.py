"""Click plans on the pymunk reference backend and their search."""

import pytest

from vsfl.game.builtin import template
from vsfl.generators.handmade import DESIGNS
from vsfl.generators.plan_search import (
    candidate_plans,
    decision_times,
    plan_actions,
    play_plan,
    play_plans_jax,
    search_plan,
)


def test_template_known_plan_and_noop():
    level = template()
    out = play_plan(level, [(0.0, 1), (3.2, 0)])
    assert out.solved and out.removed == (1, 0) and out.clicks_missed == 0
    assert out.time_s == pytest.approx(6.3, abs=1e-9)  # frame 378 of 60 Hz
    assert not play_plan(level, [(0.0, 1)]).solved  # the stopper alone: the ball lands on the right floor
    noop = play_plan(level, [], stop_at_rest=False)
    assert not noop.solved and noop.time_s == pytest.approx(15.0)
    # the early stop at rest gives the same verdict
    assert not play_plan(level, []).solved


def test_click_on_a_non_eliminable_block_misses():
    out = play_plan(template(), [(0.0, 2)])  # block 2 is the left floor
    assert out.clicks_missed == 1 and out.removed == ()
    with pytest.raises(ValueError, match="block 9"):
        play_plan(template(), [(0.0, 9)])


def test_decision_grid_and_candidates():
    times = decision_times()
    assert len(times) == 38 and times[0] == 0.0 and times[-1] == pytest.approx(14.8)
    assert len(list(candidate_plans(template(), 1))) == 2 * 38
    assert len(list(candidate_plans(template(), 2))) == 2 * 38 * 37 // 2
    first = next(iter(candidate_plans(template(), 2)))
    assert first == [(0.0, 0), (0.4, 1)]


def test_search_finds_the_one_click_solution():
    design = next(d for d in DESIGNS if d.name == "hm02-hole-under-ball")
    result = search_plan(design.level(), max_clicks=2)
    assert result.plan == [(0.0, 0)] and result.clicks == 1 and result.tried == 1


def test_search_on_template_needs_two_clicks_and_confirm_hook():
    calls = []

    def reject_first(plan):
        calls.append(plan)
        return len(calls) > 1

    result = search_plan(template(), max_clicks=2, confirm=reject_first)
    assert result.clicks == 2 and len(calls) == 2 and result.plan == calls[1]
    assert play_plan(template(), result.plan).solved


def test_plan_actions_and_jax_agreement():
    level = template()
    actions = plan_actions(level, [(0.0, 1), (3.2, 0)], 38)
    assert actions[0] == 2 and actions[8] == 1 and sum(actions) == 3
    with pytest.raises(ValueError, match="not a decision time"):
        plan_actions(level, [(0.1, 1)], 38)
    with pytest.raises(ValueError, match="not eliminable"):
        plan_actions(level, [(0.0, 2)], 38)
    with pytest.raises(ValueError, match="two clicks"):
        plan_actions(level, [(0.0, 1), (0.0, 0)], 38)
    out = play_plans_jax([level, level], [[(0.0, 1), (3.2, 0)], []])
    assert out[0].solved and out[0].time_s == pytest.approx(6.3, abs=1e-4) and out[0].removed == (0, 1)
    assert not out[1].solved
