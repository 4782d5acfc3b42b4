"""The ACCEL mutator: one object moved per edit, eliminable flag flipped with probability 0.5."""

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.game.level import Level
from vsfl.game.level_arrays import MAX_BLOCKS, from_level
from vsfl.generators import is_valid, make_mutator, mutate_level, template_arrays
from vsfl.generators.geometry import num_eliminable
from vsfl.generators.mutator import MAX_EDIT_OFFSET, edit_once

N = 4000


def _changes(before, after):
    """(N, 9) bool: which template objects (8 blocks, ball) moved; (N, 8) which flags changed."""
    moved_blocks = np.any(np.abs(np.asarray(after.block_a)[:, :8] - np.asarray(before.block_a)[:8]) > 0, axis=-1)
    moved_ball = np.any(np.abs(np.asarray(after.ball)[:, :2] - np.asarray(before.ball)[:2]) > 0, axis=-1)
    flips = np.asarray(after.eliminable)[:, :8] != np.asarray(before.eliminable)[:8]
    return np.concatenate([moved_blocks, moved_ball[:, None]], axis=1), flips


def test_one_edit_changes_exactly_one_object_and_flips_half_the_time():
    base = template_arrays()
    keys = jax.random.split(jax.random.key(0), N)
    after = jax.jit(jax.vmap(lambda k: mutate_level(k, base, 1)))(keys)
    moved, flips = _changes(base, after)
    assert np.all(moved.sum(axis=1) == 1)
    # the flipped block (if any) is the moved one; the ball's "flag" never changes
    assert np.all(flips.sum(axis=1) <= 1)
    assert np.all(~flips | moved[:, :8])
    # object chosen uniformly among 9: ball 1/9
    assert abs(moved[:, 8].mean() - 1 / 9) < 0.02
    block_edits = ~moved[:, 8]
    flip_rate = flips.any(axis=1)[block_edits].mean()
    assert abs(flip_rate - 0.5) < 0.03  # ~3550 block edits: standard error 0.008
    # moves are small: at most MAX_EDIT_OFFSET per axis, rigid for blocks
    da = np.asarray(after.block_a)[:, :8] - np.asarray(base.block_a)[:8]
    db = np.asarray(after.block_b)[:, :8] - np.asarray(base.block_b)[:8]
    np.testing.assert_allclose(da, db, atol=1e-4)
    assert np.abs(da).max() <= MAX_EDIT_OFFSET + 1e-4
    assert np.abs(np.asarray(after.ball)[:, :2] - np.asarray(base.ball)[:2]).max() <= MAX_EDIT_OFFSET + 1e-4
    assert np.all(np.asarray(after.ball)[:, 2] == 20.0)
    assert bool(jnp.all(jax.vmap(is_valid)(after)))


def test_edit_record_matches_the_change():
    base = template_arrays()
    for seed in range(20):
        after, record = edit_once(jax.random.key(seed), base)
        slot = int(record["slot"])
        if slot == MAX_BLOCKS:
            np.testing.assert_allclose(np.asarray(after.ball[:2] - base.ball[:2]), np.asarray(record["offset"]),
                                       atol=1e-4)
            assert not bool(record["flipped"])
        else:
            np.testing.assert_allclose(np.asarray(after.block_a[slot] - base.block_a[slot]),
                                       np.asarray(record["offset"]), atol=1e-4)
            assert bool(after.eliminable[slot] != base.eliminable[slot]) == bool(record["flipped"])


def test_at_most_six_eliminable_after_many_edits():
    blocks = tuple(((50.0 + 50 * i, 300.0), (80.0 + 50 * i, 300.0)) for i in range(10))
    source = from_level(Level(blocks=blocks, balls=((300.0, 100.0, 20.0),), eli=(1,) * 6 + (0,) * 5,
                              dynamic=(0,) * 10 + (1,)))
    keys = jax.random.split(jax.random.key(1), 500)
    after = jax.jit(jax.vmap(lambda k: mutate_level(k, source, 40)))(keys)
    counts = np.asarray(jax.vmap(num_eliminable)(after))
    assert counts.max() <= 6 and counts.min() < 6  # flips to 0 still happen
    assert not np.any(np.asarray(after.eliminable)[:, 10:])  # padding never eliminable
    assert bool(jnp.all(jax.vmap(is_valid)(after)))


def test_n_edits_zero_and_traced():
    base = template_arrays()
    same = mutate_level(jax.random.key(0), base, 0)
    for field in ("block_a", "block_b", "ball", "eliminable"):
        np.testing.assert_array_equal(np.asarray(getattr(same, field)), np.asarray(getattr(base, field)))
    mutate = jax.jit(mutate_level)
    three = mutate(jax.random.key(2), base, jnp.int32(3))
    # a traced n_edits gives the same result as a Python int, and three edits are the
    # composition of the three single edits with fold_in(key, i)
    np.testing.assert_array_equal(np.asarray(three.ball), np.asarray(mutate_level(jax.random.key(2), base, 3).ball))
    level = base
    for i in range(3):
        level = edit_once(jax.random.fold_in(jax.random.key(2), i), level)[0]
    np.testing.assert_allclose(np.asarray(three.block_a), np.asarray(level.block_a))


def test_same_key_same_mutation_and_offset_parameter():
    base = template_arrays()
    a = mutate_level(jax.random.key(9), base, 5)
    b = mutate_level(jax.random.key(9), base, 5)
    np.testing.assert_array_equal(np.asarray(a.block_a), np.asarray(b.block_a))
    tiny = make_mutator(max_offset=1.0, flip_prob=0.0)
    after = jax.vmap(lambda k: tiny(k, base, 1))(jax.random.split(jax.random.key(0), 300))
    assert np.abs(np.asarray(after.block_a) - np.asarray(base.block_a)).max() <= 1.0
    np.testing.assert_array_equal(np.asarray(after.eliminable), np.broadcast_to(base.eliminable, (300, MAX_BLOCKS)))
