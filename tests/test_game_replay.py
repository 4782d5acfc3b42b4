"""Replays on the pymunk reference (`vsfl.game.replay`): a plan replay agrees with
`simulate_plan_pymunk`, a policy's actions replay as the same game as the equivalent plan and as
`PymunkEnv` stepping them, and each click says which block it removed."""

import numpy as np
import pytest

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.plans import simulate_plan_pymunk
from vsfl.game.pymunk_env import PymunkEnv
from vsfl.game.replay import action_replay, plan_replay

PLAN = [[0.4, 1], [3.2, 0]]  # on the 0.4 s decision grid: decisions 1 and 8
ACTIONS = [0, 2, 0, 0, 0, 0, 0, 0, 1]  # action k clicks the k-th eliminable block: blocks 0, 1 -> actions 1, 2


def ball(frame):
    return np.array(frame.balls[0][:2])


def test_plan_replay_agrees_with_the_reference_simulation():
    level = template()
    replay = plan_replay(level, PLAN)
    reference = simulate_plan_pymunk(level, PLAN)
    assert replay.solved and reference.solved
    assert replay.time_s == pytest.approx(reference.time_s, abs=1e-9)
    assert [(c.frame, c.time_s, c.block, c.action) for c in replay.clicks] == [(24, 0.4, 1, None), (192, 3.2, 0, None)]
    for t in (1, 2, 3):  # the ball where the reference has it at t = 1, 2, 3 s
        np.testing.assert_allclose(ball(replay.frames[t * 60]), reference.ball_xy[str(t)], atol=1e-3)
    assert replay.frames[0].removed == frozenset() and replay.frames[-1].removed == frozenset({0, 1})


def test_actions_replay_as_the_equivalent_plan_and_as_the_env():
    level = template()
    assert level.eliminable_blocks == (0, 1)
    by_actions, by_plan = action_replay(level, ACTIONS), plan_replay(level, PLAN)
    assert len(by_actions.frames) == len(by_plan.frames) and by_actions.solved
    for a, b in zip(by_actions.frames, by_plan.frames):
        assert a.balls == b.balls and a.removed == b.removed
    assert [(c.frame, c.block, c.action) for c in by_actions.clicks] == [(24, 1, 2), (192, 0, 1)]
    env = PymunkEnv(level)
    env.reset()
    for action in [*ACTIONS, *[0] * C.NUM_ACTIONS * 10]:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert terminated and env.game.frame == len(by_actions.frames) - 1
    np.testing.assert_array_equal(env.game.ball_positions()[0], ball(by_actions.frames[-1]))


def test_clicks_that_remove_nothing_and_runs_to_the_limit():
    level = template()
    # action 2 twice: the stopper is gone the second time; action 5 names no block (padding)
    replay = action_replay(level, [2, 2, 5])
    assert [(c.frame, c.block) for c in replay.clicks] == [(0, 1), (24, None)]
    # the ramp kept: the ball does not fall out within the limit
    assert not replay.solved and replay.time_s == C.TIME_LIMIT_S
    assert len(replay.frames) == int(C.TIME_LIMIT_S * C.PHYSICS_FPS) + 1
    empty = plan_replay(level, [])
    assert not empty.solved and empty.clicks == [] and empty.time_s == C.TIME_LIMIT_S
    assert empty.kept_frames(15) == list(range(0, 901, 4))
    assert plan_replay(level, [[0.0, 1]]).kept_frames(15)[-1] == len(plan_replay(level, [[0.0, 1]]).frames) - 1


@pytest.mark.parametrize("actions, message", [([7], "outside Discrete"), ([-1], "outside Discrete")])
def test_bad_actions_are_refused(actions, message):
    with pytest.raises(UserError, match=message):
        action_replay(template(), actions)


def test_bad_plans_are_refused():
    with pytest.raises(UserError, match="fixed"):
        plan_replay(template(), [[0.0, 2]])
