"""Procedural Shift and Rotate (thesis Appendix B) and their exclusion rules."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.game.level import Level
from vsfl.generators import is_valid, make_procedural_rotate, make_procedural_shift, sample_arrays, template_arrays
from vsfl.generators import procedural as P

N = 3000
T = template_arrays()
T_A, T_B, T_BALL = np.asarray(T.block_a)[:8], np.asarray(T.block_b)[:8], np.asarray(T.ball)


def _lengths(a, b):
    return np.linalg.norm(b - a, axis=-1)


def _angle(a, b):
    d = b - a
    return np.arctan2(d[..., 1], d[..., 0])


@pytest.mark.parametrize("name", ["procedural-shift", "procedural-rotate"])
def test_outputs_pass_both_exclusion_rules(name):
    batch = sample_arrays(name, 0, N)
    xy = np.asarray(batch.ball)[:, :2]
    assert xy.min() >= 20.0 and xy.max() <= 580.0
    assert bool(jnp.all(jax.vmap(P.accepted)(batch))) and bool(jnp.all(jax.vmap(is_valid)(batch)))


def test_ball_exclusion_rule_boundaries():
    def with_ball(x, y):
        return T.replace(ball=jnp.array([x, y, 20.0]))

    assert bool(P.ball_included(with_ball(20.0, 580.0))) and bool(P.ball_included(with_ball(580.0, 20.0)))
    for x, y in [(19.9, 300.0), (580.1, 300.0), (300.0, 19.9), (300.0, 580.1)]:
        assert not bool(P.ball_included(with_ball(x, y)))


@pytest.mark.slow
def test_raw_rotate_draws_do_get_excluded():
    """Before the rules some Rotate draws put the ball outside [20, 580] (so the rule matters)."""
    keys = jax.random.split(jax.random.key(0), 5000)
    raw = jax.vmap(P.rotate_once, (0, None))(keys, T)
    included = np.asarray(jax.vmap(P.ball_included)(raw))
    assert 0.01 < 1 - included.mean() < 0.2
    shifted = jax.vmap(P.shift_once, (0, None))(keys, T)
    in_world = np.asarray(jax.vmap(P.accepted)(shifted))
    # Shift's ramp leaves the world when offset_x > 270: P = 130 / 500 = 0.26
    assert abs((1 - in_world.mean()) - 0.26) < 0.025


def test_shift_offsets_follow_appendix_b():
    batch = sample_arrays("procedural-shift", 1, N)
    a, b = np.asarray(batch.block_a)[:, :8], np.asarray(batch.block_b)[:, :8]
    da, db = a - T_A, b - T_B
    np.testing.assert_allclose(da, db, atol=1e-3)  # every block translates
    upper, other = da[:, 0], da[:, 2]
    np.testing.assert_allclose(da[:, 1], upper, atol=1e-3)  # ramp and stopper share one offset
    np.testing.assert_allclose(da[:, 2:], np.broadcast_to(other[:, None], da[:, 2:].shape), atol=1e-3)
    ox, oy = upper[:, 0], upper[:, 1]
    assert ox.min() >= -100 - 1e-3 and ox.max() <= 270 + 1e-3  # 400 in Appendix B; > 270 leaves the world
    assert oy.min() >= -100 - 1e-3 and oy.max() <= 300 + 1e-3
    assert ox.max() > 250 and oy.max() > 280 and oy.min() < -90
    assert np.all(np.abs(other[:, 0]) <= 100 + 1e-3)
    low, high = -100 + oy, np.minimum(100 + oy, 180)
    lo, hi = np.minimum(low, high), np.maximum(low, high)
    assert np.all((other[:, 1] >= lo - 1e-3) & (other[:, 1] <= hi + 1e-3))
    assert np.any(low > high)  # the reversed-interval case happens and is handled
    dball = np.asarray(batch.ball)[:, :2] - T_BALL[:2]
    assert dball[:, 0].min() >= -30 - 1e-3 and dball[:, 0].max() <= 200 + 1e-3
    assert dball[:, 1].min() >= -100 - 1e-3 and dball[:, 1].max() <= 0 + 1e-3


def test_rotate_preserves_lengths_and_turns_about_the_first_block_centre():
    batch = sample_arrays("procedural-rotate", 2, N)
    a, b = np.asarray(batch.block_a)[:, :8], np.asarray(batch.block_b)[:, :8]
    np.testing.assert_allclose(_lengths(a, b), np.broadcast_to(_lengths(T_A, T_B), (N, 8)), atol=2e-3)
    ball = np.asarray(batch.ball)[:, :2]
    centre = (a[:, 0] + b[:, 0]) / 2
    t_centre = (T_A[0] + T_B[0]) / 2
    # the ball, the ramp's end points and the stopper's keep their distances to the ramp centre
    for got, want in [(ball, T_BALL[:2]), (a[:, 0], T_A[0]), (b[:, 1], T_B[1]), (a[:, 1], T_A[1])]:
        np.testing.assert_allclose(np.linalg.norm(got - centre, axis=-1), np.linalg.norm(want - t_centre),
                                   atol=2e-3)
    # one angle for ramp, stopper and ball, within [-pi/4, pi/4]
    turn = (_angle(a[:, 0], b[:, 0]) - _angle(T_A[0], T_B[0]) + np.pi) % (2 * np.pi) - np.pi
    turn_stopper = (_angle(a[:, 1], b[:, 1]) - _angle(T_A[1], T_B[1]) + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(turn, turn_stopper, atol=1e-4)
    turn_ball = _angle(centre, ball) - _angle(t_centre, T_BALL[:2])
    np.testing.assert_allclose(np.cos(turn_ball - turn), 1.0, atol=1e-5)
    assert turn.min() >= -math.pi / 4 - 1e-4 and turn.max() <= math.pi / 4 + 1e-4
    assert turn.min() < -0.7 and turn.max() > 0.7
    # the lower structure is only translated (by one offset), never turned
    da = a[:, 2:] - T_A[2:]
    np.testing.assert_allclose(da, b[:, 2:] - T_B[2:], atol=1e-3)
    np.testing.assert_allclose(da, np.broadcast_to(da[:, :1], da.shape), atol=1e-3)


def test_rotate_by_hand_computed_angle():
    """rotate_points on a known case: (1, 0) about the origin by +pi/2 goes to (0, 1) (clockwise
    on screen, since y points down)."""
    from vsfl.generators.geometry import rotate_points

    got = rotate_points(jnp.array([[1.0, 0.0], [2.0, 1.0]]), jnp.array([1.0, 1.0]), jnp.float32(math.pi / 2))
    np.testing.assert_allclose(np.asarray(got), [[2.0, 1.0], [1.0, 2.0]], atol=1e-6)


@pytest.mark.parametrize("make", [make_procedural_shift, make_procedural_rotate])
def test_batched_equals_one_by_one(make):
    generate = make()
    keys = jax.random.split(jax.random.key(4), 16)
    batch = jax.jit(jax.vmap(generate))(keys)
    for i in (0, 7, 15):
        one = jax.jit(generate)(keys[i])
        np.testing.assert_allclose(np.asarray(batch.block_a[i]), np.asarray(one.block_a), atol=1e-5)
        np.testing.assert_allclose(np.asarray(batch.ball[i]), np.asarray(one.ball), atol=1e-5)


def test_never_acceptable_source_returns_the_source():
    # a block spanning the whole diagonal leaves the world under any nonzero shift
    source = Level(blocks=(((0.0, 0.0), (600.0, 600.0)), ((300.0, 100.0), (300.0, 120.0)),
                           ((100.0, 400.0), (250.0, 400.0))),
                   balls=((120.0, 120.0, 20.0),), eli=(1, 1, 0, 0), dynamic=(0, 0, 0, 1))
    level = make_procedural_shift(source, max_tries=8)(jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(level.block_b[0]), [600.0, 600.0])
    np.testing.assert_array_equal(np.asarray(level.ball), [120.0, 120.0, 20.0])
