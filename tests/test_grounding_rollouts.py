"""The random-policy work queue (`vsfl.grounding.random_policy`) and its early stopping.

Against independent references: full 15 s rollouts straight on the training env
(`vsfl.grounding.reference`, `vsfl.game.env.step`) with the same action sequences; levels whose
outcome is known by construction (free fall through a hole, a ball boxed in); reproducibility
from (seed, level, rollout) whatever the lanes, devices or job order; and the analytic pieces
of `early_stop` against the simulator.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.game import env as E
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.game.level_arrays import from_level, stack
from vsfl.generators import sample_levels, suite_levels
from vsfl.grounding import early_stop
from vsfl.grounding import random_policy as RP
from vsfl.grounding.reference import full_length_solved
from vsfl.physics import jax_sim

PARAMS = E.EnvParams()
SMALL = RP.QueueSettings(rollouts=48, lanes_per_device=128, iterations_per_call=8)


def free_fall_level() -> Level:
    """The ball hangs over a 100 px hole in a fixed floor; eliminable blocks elsewhere."""
    return Level(
        blocks=(
            ((100.0, 400.0), (250.0, 400.0)),
            ((350.0, 400.0), (500.0, 400.0)),
            ((450.0, 100.0), (550.0, 100.0)),
            ((50.0, 200.0), (150.0, 250.0)),
        ),
        balls=((300.0, 150.0, 20.0),),
        eli=(0, 0, 1, 1, 0),
        dynamic=(0, 0, 0, 0, 1),
    ).check()


def boxed_level() -> Level:
    """The ball sits in a closed box of fixed blocks; two eliminable blocks outside it."""
    return Level(
        blocks=(
            ((200.0, 400.0), (400.0, 400.0)),
            ((200.0, 250.0), (200.0, 400.0)),
            ((400.0, 250.0), (400.0, 400.0)),
            ((200.0, 250.0), (400.0, 250.0)),
            ((450.0, 500.0), (550.0, 500.0)),
            ((50.0, 100.0), (150.0, 100.0)),
        ),
        balls=((300.0, 360.0, 20.0),),
        eli=(0, 0, 0, 0, 1, 1, 0),
        dynamic=(0, 0, 0, 0, 0, 0, 1),
    ).check()


def test_decide_is_env_step():
    """The queue's observation-free step gives the training env's state, terminated, truncated."""
    levels = [template(), *sample_levels("random", 5, 3)]
    decide = jax.jit(lambda s, a: RP._decide(s, a, PARAMS))
    step = jax.jit(lambda k, s, a: E.step(k, s, a, PARAMS))
    for li, level in enumerate(levels):
        arrays = from_level(level)
        key = RP.job_key(0, li, 0)
        _, ref = E.reset_to_level(key, arrays, PARAMS)
        mine = RP._reset(arrays)
        for d in range(PARAMS.max_decisions + 2):
            action = RP.random_action(key, d)
            _, ref, _, term, trunc, _ = step(key, ref, action)
            mine, my_term, my_trunc = decide(mine, action)
            assert bool(term) == bool(my_term) and bool(trunc) == bool(my_trunc)
            for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(mine), strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_early_stopped_queue_equals_full_length_rollouts():
    """Per-episode success of the early-stopped queue = full 15 s rollouts on env.step, for the
    template, random variations, handmade and procedural levels."""
    levels = [
        template(),
        *sample_levels("random", 11, 14),
        *suite_levels("handmade")[:5],
        *suite_levels("procedural-shift")[:4],
    ]
    arrays = stack(levels)
    result = RP.play_random_policy(arrays, SMALL)
    reference = full_length_solved(arrays, SMALL.rollouts, SMALL.seed)
    np.testing.assert_array_equal(result.solved, reference)
    assert not np.any(result.outcome == RP.PENDING)
    # The early decisions did happen (this is not a vacuous comparison).
    early = np.isin(result.outcome, [RP.FALLING_OUT, RP.SETTLED, RP.COASTING, RP.FALLING_LATE])
    assert early.mean() > 0.5
    assert 0 < reference.mean() < 1


@pytest.mark.slow
def test_no_early_stop_plays_every_failure_to_the_time_limit():
    arrays = stack([template(), *sample_levels("random", 2, 3)])
    settings = RP.QueueSettings(rollouts=16, lanes_per_device=64, early_stop=False)
    result = RP.play_random_policy(arrays, settings)
    assert set(np.unique(result.outcome)) <= {RP.SOLVED, RP.TIME_LIMIT}
    assert np.all(result.decisions[result.outcome == RP.TIME_LIMIT] == PARAMS.max_decisions)
    np.testing.assert_array_equal(result.solved, full_length_solved(arrays, 16, 0))


def test_free_fall_over_a_hole_is_always_solved():
    level = free_fall_level()
    result = RP.play_random_policy(stack([level]), SMALL)
    assert result.solved.all()
    # Decided early: it is below the floor (y > 431) after 2.4 s (6 decisions), long before y = 600.
    assert result.decisions.max() <= 7
    # The no-op alone solves it on the reference env.
    _, state = E.reset_to_level(None, from_level(level), PARAMS)
    step = jax.jit(lambda s: E.step(None, s, jnp.int32(0), PARAMS))
    for _ in range(PARAMS.max_decisions):
        _, state, _, terminated, _, _ = step(state)
        if terminated:
            break
    assert bool(terminated)


def test_boxed_in_ball_is_never_solved_and_is_decided_early():
    result = RP.play_random_policy(stack([boxed_level()]), SMALL)
    assert not result.solved.any()
    # Decided early: resting on the fixed floor with nothing in reach (settled, or coasting at
    # zero speed, whichever is seen first).
    assert np.all(np.isin(result.outcome, [RP.SETTLED, RP.COASTING]))
    assert result.decisions.max() < 10


def test_mixed_pool_counts_match_construction():
    arrays = stack([free_fall_level(), boxed_level(), template()])
    counts = RP.play_random_policy(arrays, SMALL).solved.sum(axis=1)
    assert counts[0] == SMALL.rollouts and counts[1] == 0
    assert counts[2] == full_length_solved(stack([template()]), SMALL.rollouts, 0, level_ids=np.array([2])).sum()


@pytest.mark.slow
def test_outcomes_do_not_depend_on_lanes_devices_or_job_order():
    levels = stack([template(), *sample_levels("random", 3, 5)])
    base = RP.play_random_policy(levels, SMALL)
    for settings, devices in (
        (RP.QueueSettings(rollouts=48, lanes_per_device=16, iterations_per_call=3), None),
        (RP.QueueSettings(rollouts=48, lanes_per_device=200, iterations_per_call=5), 1),
    ):
        other = RP.play_random_policy(levels, settings, devices=devices)
        np.testing.assert_array_equal(other.outcome, base.outcome)
        np.testing.assert_array_equal(other.decisions, base.decisions)
    # A subset of jobs, given in shuffled order, plays the same episodes; the rest stay pending.
    jobs = np.random.default_rng(0).permutation(6 * 48)[:100]
    subset = RP.play_random_policy(levels, SMALL, jobs=jobs)
    flat, base_flat = subset.outcome.reshape(-1), base.outcome.reshape(-1)
    np.testing.assert_array_equal(flat[jobs], base_flat[jobs])
    assert np.all(np.delete(flat, jobs) == RP.PENDING)
    # A level played alone, keyed by its index in the pool, gives the same episodes.
    alone = RP.play_random_policy(jax.tree.map(lambda x: x[3:4], levels), SMALL, level_ids=np.array([3]))
    np.testing.assert_array_equal(alone.outcome[0], base.outcome[3])


def test_same_seed_same_results_other_seed_other_actions():
    levels = stack(sample_levels("random", 4, 4))
    a = RP.play_random_policy(levels, SMALL)
    b = RP.play_random_policy(levels, SMALL)
    np.testing.assert_array_equal(a.outcome, b.outcome)
    c = RP.play_random_policy(levels, dataclasses.replace(SMALL, seed=1))
    assert not np.array_equal(a.decisions, c.decisions)


def test_actions_are_a_function_of_seed_level_rollout_decision():
    key = RP.job_key(3, 7, 11)
    expected_key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(3), 7), 11)
    np.testing.assert_array_equal(np.asarray(key), np.asarray(expected_key))
    expected = jax.random.randint(jax.random.fold_in(expected_key, 5), (), 0, 7)
    assert int(RP.random_action(key, 5)) == int(expected)
    # Uniform over the 7 actions: 7 x 10,000 draws, each count within 5 standard errors.
    draws = np.asarray(jax.vmap(lambda d: RP.random_action(key, d))(jnp.arange(70_000)))
    counts = np.bincount(draws, minlength=7)
    assert counts.size == 7
    assert np.all(np.abs(counts - 10_000) < 5 * np.sqrt(70_000 * (1 / 7) * (6 / 7)))


def test_bad_job_ids_raise():
    with pytest.raises(ValueError, match="job ids"):
        RP.play_random_policy(stack([template()]), SMALL, jobs=np.array([SMALL.rollouts]))


# ------------------------------------------------------------------------------------ early_stop
def _ball_state(x, y, vx=0.0, vy=0.0, w=0.0, n_blocks=11):
    state = jax_sim.initial_state(jnp.array([x, y], jnp.float32), jnp.ones(n_blocks, bool))
    return state.replace(velocity=jnp.array([vx, vy], jnp.float32), angular_velocity=jnp.float32(w))


def test_free_flight_formula_matches_the_simulator():
    """y after n frames of free flight, by the formula, equals the simulator's (no blocks)."""
    level = from_level(
        Level(blocks=(((0.0, 0.0), (10.0, 0.0)),), balls=((300.0, 100.0, 20.0),), eli=(0, 0), dynamic=(0, 1))
    )
    state = jax_sim.initial_state(level.ball[:2], jnp.zeros_like(level.block_exists)).replace(
        velocity=jnp.array([3.0, -40.0], jnp.float32)
    )
    scene = E.scene_of(level)
    physics = PARAMS.physics()
    for frames in (1, 7, 60, 200):
        simulated = jax_sim.step_frames(state, scene, physics, frames)
        predicted = early_stop._free_flight_y(state, jnp.int32(frames), physics)
        assert abs(float(simulated.position[1]) - float(predicted)) < 1e-2


def test_clear_of_blocks_geometry():
    level = from_level(template())  # lowest block point y = 400, blocks span x in [100, 500]
    physics = PARAMS.physics()
    below = _ball_state(300.0, 400.0 + 10 + 20 + 2, vy=5.0)
    assert bool(early_stop.clear_of_blocks(level, below, physics))
    assert not bool(early_stop.clear_of_blocks(level, below.replace(velocity=jnp.array([0.0, -1.0])), physics))
    just_above = _ball_state(300.0, 400.0 + 10 + 20 + 0.5, vy=5.0)  # within the 1 px margin
    assert not bool(early_stop.clear_of_blocks(level, just_above, physics))
    right = _ball_state(500.0 + 10 + 20 + 2, 300.0, vx=1.0, vy=-30.0)
    assert bool(early_stop.clear_of_blocks(level, right, physics))
    assert not bool(early_stop.clear_of_blocks(level, right.replace(velocity=jnp.array([-1.0, 0.0])), physics))
    # A contact's bias velocity means it is not in free flight yet.
    assert not bool(early_stop.clear_of_blocks(level, below.replace(bias_velocity=jnp.array([0.0, 0.1])), physics))


def test_falls_out_in_time_and_too_late():
    physics = PARAMS.physics()
    # From rest at y = 550, 50 px take sqrt(2 * 50 / 100) = 1 s = 60 frames (+1 for the discrete step).
    ball = _ball_state(300.0, 550.0)
    assert bool(early_stop.falls_out_in_time(ball, jnp.int32(80), physics))
    assert not bool(early_stop.falls_out_in_time(ball, jnp.int32(50), physics))
    assert bool(early_stop.falls_out_too_late(ball, jnp.int32(50), physics))
    assert not bool(early_stop.falls_out_too_late(ball, jnp.int32(80), physics))


def test_blocks_in_reach():
    """In reach: present, eliminable, centre distance < ball radius 20 + block radius 10 + 1 px."""
    shelf = Level(
        blocks=(((100.0, 400.0), (300.0, 400.0)), ((400.0, 400.0), (500.0, 400.0))),
        balls=((200.0, 370.0, 20.0),),
        eli=(1, 0, 0),
        dynamic=(0, 0, 1),
    ).check()
    level = from_level(shelf)
    assert np.asarray(early_stop.blocks_in_reach(level, _ball_state(200.0, 370.0)))[0]  # 30 px
    assert np.asarray(early_stop.blocks_in_reach(level, _ball_state(200.0, 369.5)))[0]  # 30.5 px
    assert not np.asarray(early_stop.blocks_in_reach(level, _ball_state(200.0, 368.5))).any()  # 31.5 px
    # Past the end point the distance is to the end cap: (330, 390) is sqrt(30^2 + 10^2) = 31.6 px away.
    assert not np.asarray(early_stop.blocks_in_reach(level, _ball_state(330.0, 390.0))).any()
    # A fixed block never counts (nothing can click it), nor a removed one.
    assert not np.asarray(early_stop.blocks_in_reach(level, _ball_state(450.0, 370.0))).any()
    removed = _ball_state(200.0, 370.0).replace(block_active=jnp.zeros(11, bool))
    assert not np.asarray(early_stop.blocks_in_reach(level, removed)).any()


def test_rest_probe_needs_bit_identical_states():
    state = _ball_state(300.0, 370.0)
    probe = early_stop.probe_of(state)
    for _ in range(early_stop.REST_DECISIONS):
        probe = early_stop.update(probe, state)
    assert bool(probe.at_rest)
    nudged = state.replace(velocity=state.velocity + jnp.array([1e-7, 0.0]))
    assert int(early_stop.update(probe, nudged).still) == 0
    assert int(early_stop.update(probe, state.replace(block_active=state.block_active.at[0].set(False))).still) == 0


def test_coasting_on_a_long_fixed_floor():
    """A ball rolling at 2 px/s on a 500 px fixed floor with nothing near: it cannot get off in
    the time left; on an eliminable floor, or with a wall in its way, it is not coasting."""
    floor = Level(
        blocks=(((50.0, 400.0), (550.0, 400.0)), ((20.0, 100.0), (60.0, 100.0))),
        balls=((300.0, 370.0, 20.0),),
        eli=(0, 1, 0),
        dynamic=(0, 0, 1),
    ).check()
    level = from_level(floor)
    physics = PARAMS.physics()
    rolling = _ball_state(300.0, 370.0, vx=2.0, w=2.0 / 20.0)
    probe = early_stop.probe_of(rolling)
    assert bool(early_stop.coasts_to_the_limit(probe, level, rolling, jnp.int32(900), physics))
    # Too fast to stay on the floor for 15 s (needs 2 * 250 px / 15 s = 33 px/s at most).
    fast = _ball_state(300.0, 370.0, vx=40.0, w=2.0)
    assert not bool(early_stop.coasts_to_the_limit(early_stop.probe_of(fast), level, fast, jnp.int32(900), physics))
    # ... but fine with 1 s left.
    assert bool(early_stop.coasts_to_the_limit(early_stop.probe_of(fast), level, fast, jnp.int32(60), physics))
    # Slipping (spin does not match the speed): friction can change the speed.
    slipping = _ball_state(300.0, 370.0, vx=2.0, w=0.0)
    assert not bool(
        early_stop.coasts_to_the_limit(early_stop.probe_of(slipping), level, slipping, jnp.int32(60), physics)
    )
    # An eliminable floor could be clicked away.
    eli_floor = from_level(floor.replace(eli=(1, 1, 0)))
    assert not bool(early_stop.coasts_to_the_limit(probe, eli_floor, rolling, jnp.int32(60), physics))
    # A wall 40 px away, out of reach now but within reach of the path in 15 s (32 px travel)...
    wall = from_level(floor.replace(blocks=(*floor.blocks[:1], ((340.0, 300.0), (340.0, 380.0))), eli=(0, 0, 0)))
    assert not bool(early_stop.coasts_to_the_limit(probe, wall, rolling, jnp.int32(900), physics))
    # ... but not in 1 s (4 px).
    assert bool(early_stop.coasts_to_the_limit(probe, wall, rolling, jnp.int32(60), physics))
