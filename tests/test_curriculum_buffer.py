"""The PLR level buffer: replay distribution (hand-computed), staleness clock, insertion rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.curriculum import buffer as B
from vsfl.game.builtin import template
from vsfl.game.level_arrays import from_level

TEMPLATE = from_level(template())


def level(i: float):
    """A distinct level per `i` (the template with its ball moved right by i pixels)."""
    return TEMPLATE.replace(ball=TEMPLATE.ball.at[0].add(jnp.float32(i)))


def filled_buffer(scores, capacity=None, temperature=0.3, rho=0.3):
    buf = B.empty_buffer(TEMPLATE, capacity or len(scores))
    for i, s in enumerate(scores):
        buf, accepted = B.insert(buf, level(i), s, temperature, rho)
        assert bool(accepted)
    return buf


def test_replay_distribution_matches_the_reference_values():
    # docs/references.md §4 / issue 4: beta 0.3, rho 0.3, scores inserted in this order, one tick per insert.
    buf = filled_buffer([0.1, 0.5, 0.3, 0.9])
    p = np.asarray(B.replay_distribution(buf, temperature=0.3, staleness_coef=0.3), np.float64)
    np.testing.assert_array_equal(np.round(p, 3), [0.156, 0.161, 0.066, 0.617])
    assert p.sum() == pytest.approx(1.0, abs=1e-6)


def test_counter_ticks_once_per_insert_and_stamps_the_slot():
    buf = filled_buffer([0.1, 0.5, 0.3, 0.9])
    assert int(buf.counter) == 4
    np.testing.assert_array_equal(np.asarray(buf.timestamps), [1, 2, 3, 4])
    # staleness (c - C_i) = [3, 2, 1, 0] -> P_C = [1/2, 1/3, 1/6, 0]
    np.testing.assert_allclose(B.staleness_weights(buf.timestamps, buf.filled, buf.counter), [1 / 2, 1 / 3, 1 / 6, 0],
                               rtol=1e-6)


def test_rank_weights_are_a_power_of_the_rank():
    scores = jnp.array([0.1, 0.5, 0.3, 0.9])
    h = np.array([4.0, 2.0, 3.0, 1.0]) ** (-1 / 0.3)
    np.testing.assert_allclose(B.rank_weights(scores, jnp.ones(4, bool), 0.3), h / h.sum(), rtol=1e-5)
    # rank-based: scaling the scores changes nothing (a temperature dividing the scores would)
    np.testing.assert_allclose(B.rank_weights(scores * 10, jnp.ones(4, bool), 0.3), h / h.sum(), rtol=1e-5)


def test_unfilled_slots_get_no_probability():
    buf = filled_buffer([0.2, 0.7], capacity=5)
    p = np.asarray(B.replay_distribution(buf, 0.3, 0.5))
    assert np.all(p[2:] == 0) and p.sum() == pytest.approx(1.0, abs=1e-6)
    # ranks among the two filled slots only: P_S = [2^-(1/.3), 1] / sum; staleness [1, 0]
    h = np.array([2.0 ** (-1 / 0.3), 1.0])
    np.testing.assert_allclose(p[:2], 0.5 * h / h.sum() + 0.5 * np.array([1.0, 0.0]), rtol=1e-5)


def test_degenerate_buffers_give_finite_distributions():
    empty = B.empty_buffer(TEMPLATE, 3)
    np.testing.assert_allclose(B.replay_distribution(empty, 0.3, 0.5), [1 / 3] * 3)
    one = filled_buffer([0.4], capacity=3)  # its staleness is 0: P_C falls back to uniform over filled
    np.testing.assert_allclose(B.replay_distribution(one, 0.3, 0.5), [1.0, 0.0, 0.0])
    ties = filled_buffer([0.0, 0.0, 0.0], temperature=0.01)
    p = np.asarray(B.replay_distribution(ties, 0.01, 0.0))
    assert np.isfinite(p).all() and p.sum() == pytest.approx(1.0, abs=1e-6)
    assert p[0] == pytest.approx(1.0)  # equal scores: the lower slot ranks first


def test_sampling_resets_the_drawn_slot_staleness():
    buf = filled_buffer([0.1, 0.5, 0.3])
    buf, slots = B.sample_replay(buf, jax.random.key(0), 2, temperature=0.3, staleness_coef=0.5)
    assert int(buf.counter) == 5
    slots = np.asarray(slots)
    assert int(buf.timestamps[slots[1]]) == 5  # the second draw is stamped with the counter after its tick
    if slots[0] != slots[1]:
        assert int(buf.timestamps[slots[0]]) == 4
    staleness = np.asarray(buf.counter - buf.timestamps)
    assert staleness[slots[1]] == 0


def test_each_draw_uses_the_distribution_left_by_the_previous_draws():
    buf = filled_buffer([0.1, 0.5, 0.3, 0.9])
    key = jax.random.key(7)
    after, slots = B.sample_replay(buf, key, 5, 0.3, 0.5)
    by_hand = buf
    for i, draw_key in enumerate(jax.random.split(key, 5)):
        p = B.replay_distribution(by_hand, 0.3, 0.5)
        slot = int(jax.random.choice(draw_key, 4, p=p))
        assert slot == int(slots[i])
        counter = by_hand.counter + 1
        by_hand = by_hand.replace(counter=counter, timestamps=by_hand.timestamps.at[slot].set(counter))
    np.testing.assert_array_equal(after.timestamps, by_hand.timestamps)
    assert int(after.counter) == 9


def test_sampling_follows_the_score_distribution_without_staleness():
    buf = filled_buffer([0.1, 0.5, 0.3, 0.9])
    expected = np.asarray(B.replay_distribution(buf, 0.3, 0.0))
    _, slots = jax.jit(lambda b, k: B.sample_replay(b, k, 20000, 0.3, 0.0))(buf, jax.random.key(1))
    frequency = np.bincount(np.asarray(slots), minlength=4) / 20000
    np.testing.assert_allclose(frequency, expected, atol=0.01)


def test_full_buffer_replaces_the_lowest_probability_slot_only_for_a_higher_score():
    buf = filled_buffer([0.5, 0.9], temperature=0.3, rho=0.3)
    rejected, ok = B.insert(buf, level(10), 0.1, 0.3, 0.3)
    assert not bool(ok)
    np.testing.assert_array_equal(rejected.scores, buf.scores)
    assert int(rejected.counter) == 3  # an offer ticks the clock even when refused
    # P = 0.7 [0.090, 0.910] + 0.3 [2/3, 1/3] = [0.263, 0.737]: slot 0 is the lowest
    accepted, ok = B.insert(rejected, level(11), 0.7, 0.3, 0.3)
    assert bool(ok)
    np.testing.assert_allclose(accepted.scores, [0.7, 0.9])
    assert float(accepted.levels.ball[0, 0]) == float(level(11).ball[0])
    assert int(accepted.timestamps[0]) == 4


def test_replacement_uses_replay_probability_not_the_lowest_score():
    # pure staleness (rho = 1): the freshest slot (score 0.9) has P = 0, so it is the one challenged
    buf = filled_buffer([0.2, 0.9], rho=1.0)
    after, ok = B.insert(buf, level(5), 0.5, 0.3, 1.0)
    assert not bool(ok)  # 0.5 beats slot 0's 0.2 but not the lowest-probability slot's 0.9
    np.testing.assert_allclose(after.scores, [0.2, 0.9])
    after, ok = B.insert(buf, level(6), 0.95, 0.3, 1.0)
    assert bool(ok)
    np.testing.assert_allclose(after.scores, [0.2, 0.95])


def test_non_finite_scores_are_never_inserted():
    buf = B.empty_buffer(TEMPLATE, 3)
    for bad in (jnp.nan, jnp.inf, -jnp.inf):
        buf, ok = B.insert(buf, level(1), bad, 0.3, 0.5)
        assert not bool(ok)
    assert int(B.num_filled(buf)) == 0


def test_duplicate_level_refreshes_its_slot():
    buf = filled_buffer([0.3, 0.6], capacity=4)
    again, ok = B.insert(buf, level(0), 0.8, 0.3, 0.5)
    assert bool(ok) and int(B.num_filled(again)) == 2
    np.testing.assert_allclose(again.scores[:2], [0.8, 0.6])
    assert int(again.timestamps[0]) == int(again.counter)
    twice, _ = B.insert(buf, level(0), 0.8, 0.3, 0.5, duplicate_check=False)
    assert int(B.num_filled(twice)) == 3


def test_batched_insert_equals_inserting_one_by_one():
    scores = jnp.array([0.4, 0.1, 0.8, 0.3, 0.6, 0.2, 0.9])
    levels = jax.tree.map(lambda *xs: jnp.stack(xs), *[level(i) for i in range(7)])
    batched, accepted = B.insert_batch(B.empty_buffer(TEMPLATE, 4), levels, scores, 0.3, 0.5)
    one_by_one = B.empty_buffer(TEMPLATE, 4)
    flags = []
    for i in range(7):
        one_by_one, ok = B.insert(one_by_one, level(i), scores[i], 0.3, 0.5)
        flags.append(bool(ok))
    np.testing.assert_array_equal(accepted, flags)
    for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(one_by_one), strict=True):
        np.testing.assert_array_equal(a, b)
    assert flags[:4] == [True] * 4 and not flags[5]  # 0.2 never beats the buffer's lowest-probability slot


def test_update_scores_averages_repeated_slots_and_skips_nan():
    buf = filled_buffer([0.1, 0.2, 0.3])
    new = B.update_scores(buf, jnp.array([0, 0, 2, 1]), jnp.array([0.5, 0.7, 0.9, jnp.nan]))
    np.testing.assert_allclose(new.scores, [0.6, 0.2, 0.9], rtol=1e-6)
    np.testing.assert_array_equal(new.timestamps, buf.timestamps)


def test_replay_waits_for_the_minimum_fill():
    buf = filled_buffer([0.1, 0.2], capacity=4)
    keys = jax.random.split(jax.random.key(3), 50)
    assert not any(bool(B.should_replay(buf, k, 1.0, 0.75)) for k in keys)
    assert all(bool(B.should_replay(buf, k, 1.0, 0.5)) for k in keys)
    assert not any(bool(B.should_replay(buf, k, 0.0, 0.5)) for k in keys)


def test_buffer_summaries():
    buf = filled_buffer([0.2, 0.6], capacity=4)
    assert float(B.mean_score(buf)) == pytest.approx(0.4)
    assert float(B.max_score(buf)) == pytest.approx(0.6)
    assert float(B.mean_score(B.empty_buffer(TEMPLATE, 2))) == 0.0
    with pytest.raises(ValueError, match="capacity"):
        B.empty_buffer(TEMPLATE, 0)
